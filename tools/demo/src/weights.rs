//! Deterministic, seeded, untrained weights for the reduced model (D = 32, C = 1), and the
//! output-layer calibration helpers.
//!
//! Every tensor of [`expected_tensors`] is filled from its own SplitMix64 stream, seeded by
//! `mix(seed, FNV-1a(name))`, so a tensor's values depend only on the seed and its name (not on
//! the table order) and are the same on every platform (integer arithmetic and one f64 multiply
//! per value). Scales, by [`TensorKind`]:
//!
//! | kind | values |
//! |---|---|
//! | conv / linear weight, sparse kernel | U(−b, b), b = √(3 / fan_in) (unit-variance gain, kaiming-uniform-like; fan_in = cin/g·kh·kw, in, or K·in) |
//! | bias (incl. folded BN shifts) | U(−[`BIAS_RANGE`], +[`BIAS_RANGE`]) |
//! | kept BN `<bn>.scale` / `<bn>.shift` | U(0.8, 1.2) / U(−0.05, 0.05) |
//! | LayerNorm weight / bias | U(0.9, 1.1) / U(−0.05, 0.05) |
//!
//! The values are f32 (rounded to the storage dtype when uploaded or serialised, like the
//! converter's output).
//!
//! # Output layers
//!
//! `output_layers.<level>` are torchsparse 1×1 convs without bias, applied to the UNet output
//! f ≥ 0 (it comes out of a ReLU). With random weights the share of voxels with logit > 0 can be
//! anything from 0 to 100 % and cannot be chosen without running the network on a scene. The
//! fixtures' remedy (fixtures README §1, point 3) maps the kernel to `w ← a·w + δ`, which gives
//! `logit' = a·logit + δ·Σf`: [`calibrate_output_layer`] applies it, and [`calibration_offset`]
//! picks δ from one level's logits and feature sums (the middle of the widest gap between
//! consecutive crossings inside a kept-share window). The end-to-end owner runs the levels in
//! order on the demo scene, calibrating each before the next.

use std::collections::BTreeMap;
use std::ops::RangeInclusive;

use cvrecon_model::model::{
    expected_tensors, HostModel, HostTensor, Level, ModelConfig, Provenance, StorageDtype,
    TensorKind,
};
use cvrecon_model::HostError;

use super::texture::mix64;
use super::Result;

/// Seed of the embedded default model.
pub const DEFAULT_MODEL_SEED: u64 = 0;

/// Half-width of the uniform distribution of every bias.
pub const BIAS_RANGE: f32 = 0.02;

/// Tag hashed into the provenance of seeded models.
const PROVENANCE_TAG: &str = "cvrecon-demo-weights/1";

/// The reduced model's config (D = 32, C = 1, K = 7, F = 16, 2 heads, 2 layers,
/// cha 80/40/24, UNet bases 32/16/8: the case-a checkpoint's, as `infer_config` reads it), with
/// a provenance that names the seed (`source_file` = `seeded-demo-<seed>`, `source_sha256` the
/// SHA-256 of `cvrecon-demo-weights/1 seed=<seed>`).
pub fn demo_config(seed: u64, dtype: StorageDtype) -> ModelConfig {
    let tag = format!("{PROVENANCE_TAG} seed={seed}");
    let provenance = Provenance {
        source_file: format!("seeded-demo-{seed}"),
        source_sha256: cvrecon_model::model::sha256_hex(tag.as_bytes()),
        converter: concat!("cvrecon-tools demo ", env!("CARGO_PKG_VERSION")).to_string(),
    };
    ModelConfig::released(32, 1, dtype, provenance)
}

/// The seeded reduced model: [`seeded_weights`] for [`demo_config`]`(seed, dtype)`.
pub fn seeded_model(seed: u64, dtype: StorageDtype) -> Result<HostModel> {
    seeded_weights(&demo_config(seed, dtype), seed)
}

/// The seeded model in another D × C configuration (e.g. the released 64 × 7):
/// [`seeded_weights`] for [`demo_config`] with `depth_planes` and `cv_channels` replaced.
pub fn seeded_model_dxc(
    seed: u64,
    dtype: StorageDtype,
    depth_planes: usize,
    cv_channels: usize,
) -> Result<HostModel> {
    let mut config = demo_config(seed, dtype);
    config.depth_planes = depth_planes;
    config.cv_channels = cv_channels;
    seeded_weights(&config, seed)
}

/// Fills every tensor of `config` with seeded values (see the module docs) and validates the
/// result through [`HostModel::new`]. Works for any valid config (e.g. D = 64, C = 7).
pub fn seeded_weights(config: &ModelConfig, seed: u64) -> Result<HostModel> {
    let mut tensors = BTreeMap::new();
    for spec in expected_tensors(config) {
        let mut rng = Stream::new(seed, &spec.name);
        let n = spec.numel();
        let (lo, hi) = range(&spec.kind);
        let data = (0..n).map(|_| rng.uniform(lo, hi)).collect();
        tensors.insert(
            spec.name,
            HostTensor {
                shape: spec.shape,
                data,
                kind: spec.kind,
            },
        );
    }
    Ok(HostModel::new(config.clone(), tensors)?)
}

/// The uniform range of a tensor kind.
fn range(kind: &TensorKind) -> (f64, f64) {
    let fan = |fan_in: usize| {
        let b = (3.0 / fan_in.max(1) as f64).sqrt();
        (-b, b)
    };
    match *kind {
        TensorKind::Conv2dWeight {
            cin_per_group,
            kh,
            kw,
            ..
        } => fan(cin_per_group * kh * kw),
        TensorKind::LinearWeight { inp, .. } => fan(inp),
        TensorKind::SparseKernel { volume, cin, .. } => fan(volume * cin),
        TensorKind::Bias => (-f64::from(BIAS_RANGE), f64::from(BIAS_RANGE)),
        TensorKind::BnScale => (0.8, 1.2),
        TensorKind::BnShift => (-0.05, 0.05),
        TensorKind::NormWeight => (0.9, 1.1),
        TensorKind::NormBias => (-0.05, 0.05),
    }
}

/// A SplitMix64 stream for one tensor.
struct Stream(u64);

impl Stream {
    fn new(seed: u64, name: &str) -> Self {
        // FNV-1a of the name.
        let mut h: u64 = 0xCBF2_9CE4_8422_2325;
        for b in name.bytes() {
            h = (h ^ u64::from(b)).wrapping_mul(0x0000_0100_0000_01B3);
        }
        Stream(mix64(seed ^ mix64(h)))
    }

    /// SplitMix64: [`mix64`] adds the increment to the state and mixes.
    fn next(&mut self) -> u64 {
        let z = self.0;
        self.0 = self.0.wrapping_add(0x9E37_79B9_7F4A_7C15);
        mix64(z)
    }

    /// Uniform in [lo, hi), rounded to f32.
    fn uniform(&mut self, lo: f64, hi: f64) -> f32 {
        let u = (self.next() >> 11) as f64 * (1.0 / (1u64 << 53) as f64);
        (lo + (hi - lo) * u) as f32
    }
}

/// Applies `w ← a·w + δ` to `output_layers.<level>.kernel` (so `logit' = a·logit + δ·Σf` on
/// the UNet output f) and re-validates the model.
pub fn calibrate_output_layer(
    model: &mut HostModel,
    level: Level,
    a: f32,
    delta: f32,
) -> Result<()> {
    if !(a.is_finite() && delta.is_finite()) {
        return Err(HostError::invalid(
            format!("output-layer calibration of {level}"),
            format!("a = {a} and δ = {delta} must be finite"),
        ));
    }
    let name = format!("output_layers.{level}.kernel");
    let mut tensors = model.tensors().clone();
    let t = tensors
        .get_mut(&name)
        .ok_or(cvrecon_model::model::ModelError::MissingTensor { name })?;
    for w in t.data.iter_mut() {
        *w = a * *w + delta;
    }
    *model = HostModel::new(model.config().clone(), tensors)?;
    Ok(())
}

/// Picks δ for [`calibrate_output_layer`] from one level's per-voxel `logits` and UNet-output
/// sums `feature_sums` (Σf ≥ 0) under the sign `a`: voxel i is kept after calibration iff
/// `a·logitᵢ + δ·Σfᵢ > 0`, i.e. iff δ > cᵢ = −a·logitᵢ/Σfᵢ (voxels with Σf = 0 are never
/// kept). Among the δ whose kept share (of all voxels) lies in `keep` (e.g. 0.40..=0.46), returns
/// the middle of the widest gap between consecutive crossings, which maximises every voxel's
/// distance from the threshold. `None` if the inputs differ in length, hold a non-finite value or
/// a negative sum, or no gap lies inside the window.
pub fn calibration_offset(
    logits: &[f32],
    feature_sums: &[f32],
    a: f32,
    keep: RangeInclusive<f64>,
) -> Option<f32> {
    if logits.len() != feature_sums.len() || logits.is_empty() || !a.is_finite() {
        return None;
    }
    let mut crossings = Vec::with_capacity(logits.len());
    for (&l, &s) in logits.iter().zip(feature_sums) {
        if !(l.is_finite() && s.is_finite()) || s < 0.0 {
            return None;
        }
        if s > 0.0 {
            crossings.push(-f64::from(a) * f64::from(l) / f64::from(s));
        }
    }
    crossings.sort_by(f64::total_cmp);
    let total = logits.len() as f64;
    // δ in (c[k-1], c[k]) keeps exactly k voxels.
    let mut best: Option<(f64, f64)> = None;
    for k in 1..crossings.len() {
        if !keep.contains(&(k as f64 / total)) {
            continue;
        }
        let gap = crossings[k] - crossings[k - 1];
        if gap > 0.0 && best.is_none_or(|(g, _)| gap > g) {
            best = Some((gap, 0.5 * (crossings[k] + crossings[k - 1])));
        }
    }
    best.map(|(_, delta)| delta as f32)
}
