//! The cost volume (docs/design.md §2) on Vulkan: per keyframe, warp the 7
//! sources' matching features onto D log-spaced planes, build the 202 MLP
//! inputs per (plane, pixel) and run the 3-layer MLP, fused.
//!
//! # Algorithm (per keyframe, three dispatches of one recorded graph)
//!
//! 1. `cv_pack` (invocation = pixel): copies the 8 feature maps (keyframe
//!    and sources, picked from the scene's feature buffer by the params'
//!    frame indices) into a pixel-major scratch `[8][h·w][16]`, so a bilinear
//!    tap reads one pixel's 16 channels as one or two packed vectors; writes
//!    the per-pixel inputs `[f0, a0, 1, pose distances]`.
//! 2. `cv_base` (allowed algebra): the first layer's per-pixel part
//!    `base[n] = W·[f0, a0] + b1 + Σ mask rows + W·pose`, once per pixel
//!    instead of once per (plane, pixel).
//! 3. `cv_mlp`: blocks of 8 planes × 1 pixel. The 160-wide per-row input
//!    (warped features, z_k, plane depth, dot products, ray cosines, source
//!    rays) and both 128-wide hidden layers stay in shared memory and
//!    registers; each workgroup keeps its weight columns in registers.
//!
//! Per-keyframe data (the relative poses, K8⁻¹, pose distances, frame
//! indices, plane depths, the invalid flag) is a [`CvParams`] in a
//! host-visible params buffer: the recording never changes, resubmit it
//! after [`CostVolume::set_params`].
//!
//! # Why this shape (lavapipe)
//!
//! llvmpipe (Mesa 22.3) runs 8 invocations as one SIMD vector, but a buffer
//! or shared load whose offset is not a compile-time constant outside all
//! control flow becomes a per-lane scalar loop (~100+ cycles per access),
//! subgroup broadcasts are loops too, a dynamically indexed local array is
//! per-lane scalar code, and `fma` is split into mul + add. So cv_mlp
//! (a) gives each invocation 16 of the 128 output channels and keeps their
//! weight columns (≈4.7k floats) in registers for the whole workgroup,
//! (b) moves activations through shared memory 16 halves per access
//! (`u64vec4`; two `uvec4` without shaderInt64), each access feeding 256
//! multiply-adds, and (c) is unrolled textually (macros with constant
//! indices; spirv-opt's unroller is quadratic in memory on loops this big).
//! The first submit JIT-compiles cv_mlp in ~1–2 minutes on 2 cores; Mesa's
//! shader cache keeps it for later runs.
//!
//! # Degenerate poses
//!
//! A source identical to the keyframe gives zero pose distances and rays
//! equal to the keyframe ray; a point behind a source camera is clamped to
//! z' = 1e-5 (as the reference) and projects far outside the image, so its
//! samples are 0; normalisations use max(‖v‖, 1e-12) and the cosine
//! max(·, 1e-5). Every output stays finite. Non-finite poses are rejected by
//! [`CvParams::validate`].

mod params;
pub mod reference;
mod weights;

pub use params::{depth_planes, CvParams, MAX_DEPTH, SLOTS, SOURCES};
pub use weights::{CvWeights, FEATURES, HIDDEN, MAX_CHANNELS, MLP_IN};

use crate::error::{Error, Result};
use crate::ops::{check_storage, pipeline, record_cover, registry};
use crate::scene::poses::CV_STRIDE;
use crate::vk::{Binding, Context, DType, Dispatch, Graph, ParamBuffer, Tensor};
use std::sync::Arc;

#[repr(C)]
#[derive(Clone, Copy, Debug, bytemuck::Pod, bytemuck::Zeroable)]
pub struct CvPackPush {
    pub h: u32,
    pub w: u32,
}
const _: () = assert!(std::mem::size_of::<CvPackPush>() == 8);

#[repr(C)]
#[derive(Clone, Copy, Debug, bytemuck::Pod, bytemuck::Zeroable)]
pub struct CvBasePush {
    pub hw: u32,
    pub pixels_per_group: u32,
}
const _: () = assert!(std::mem::size_of::<CvBasePush>() == 8);

#[repr(C)]
#[derive(Clone, Copy, Debug, bytemuck::Pod, bytemuck::Zeroable)]
pub struct CvMlpPush {
    pub h: u32,
    pub w: u32,
    pub depth: u32,
    pub n_blocks: u32,
    pub blocks_per_group: u32,
    pub channels: u32,
}
const _: () = assert!(std::mem::size_of::<CvMlpPush>() == 24);

/// Against the CPU twin, relative to the twin's RMS, FP16 storage (features,
/// the row inputs and hidden layers rounded to half, f32 weights and
/// accumulation): (max, mean).
pub const TOLERANCE_F16: (f64, f64) = (3e-2, 3e-3);
/// FP32 storage: only the summation order and the regrouped first layer differ.
pub const TOLERANCE_F32: (f64, f64) = (1e-3, 1e-4);

/// Plane blocks per workgroup of cv_mlp (amortises the per-workgroup weight load).
const BLOCKS_PER_GROUP: usize = 64;
/// Pixels per workgroup of cv_base.
const PIXELS_PER_GROUP: usize = 64;

/// The cost volume's (and the matching features') size `(h, w)` for an
/// `h × w` image.
pub fn cv_size(h: usize, w: usize) -> (usize, usize) {
    (h / CV_STRIDE, w / CV_STRIDE)
}

/// Sizes of one cost volume.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct CostVolumeConfig {
    /// Feature-map height and width (60×80 at 640×480).
    pub h: usize,
    pub w: usize,
    /// D (a multiple of 8, at most [`MAX_DEPTH`]).
    pub depth_planes: usize,
    /// Frames the feature buffer `[frames, 16, h, w]` holds.
    pub frames: usize,
}

impl CostVolumeConfig {
    /// The cost volume of an `h × w` image (at the matching features'
    /// stride, [`CV_STRIDE`]) over `frames` feature slots.
    pub fn for_image(h: usize, w: usize, depth_planes: usize, frames: usize) -> CostVolumeConfig {
        let (h, w) = cv_size(h, w);
        CostVolumeConfig {
            h,
            w,
            depth_planes,
            frames,
        }
    }

    /// The feature-map size `(h, w)`.
    pub fn size(&self) -> (usize, usize) {
        (self.h, self.w)
    }
}

/// The cost-volume stage: weights, scratch, params buffer and pipelines.
pub struct CostVolume {
    ctx: Arc<Context>,
    cfg: CostVolumeConfig,
    channels: usize,
    params: ParamBuffer,
    packed: Tensor,
    pix_in: Tensor,
    base: Tensor,
    mlp_w: Tensor,
    base_w: Tensor,
}

impl CostVolume {
    pub fn new(
        ctx: &Arc<Context>,
        cfg: CostVolumeConfig,
        weights: &CvWeights,
    ) -> Result<CostVolume> {
        weights.check()?;
        let d = cfg.depth_planes;
        if d == 0 || d % 8 != 0 || d > MAX_DEPTH {
            return Err(Error::invalid(
                "cost volume",
                format!(
                    "{d} depth planes; the fused kernel needs a multiple of 8 up to {MAX_DEPTH}"
                ),
            ));
        }
        if cfg.h == 0 || cfg.w == 0 || cfg.frames == 0 {
            return Err(Error::invalid(
                "cost volume",
                format!("empty size {}x{} with {} frames", cfg.w, cfg.h, cfg.frames),
            ));
        }
        let hw = cfg.h * cfg.w;
        let act = |name: &str, shape: &[usize]| {
            Tensor::activation(ctx, &format!("cost_volume.{name}"), shape)
        };
        let mlp = weights::mlp_pack(weights);
        let bw = weights::base_pack(weights);
        Ok(CostVolume {
            ctx: ctx.clone(),
            cfg,
            channels: weights.channels,
            params: ParamBuffer::new(
                ctx,
                "cost_volume.params",
                std::mem::size_of::<CvParams>() as u64,
            )?,
            packed: act("packed_features", &[SLOTS, hw, FEATURES])?,
            pix_in: Tensor::new(
                ctx,
                "cost_volume.pixel_inputs",
                &[hw, weights::PIX_IN],
                DType::F32,
            )?,
            base: Tensor::new(ctx, "cost_volume.base", &[hw, HIDDEN], DType::F32)?,
            mlp_w: Tensor::from_f32(ctx, "cost_volume.mlp_pack", &[mlp.len()], DType::F32, &mlp)?,
            base_w: Tensor::from_f32(ctx, "cost_volume.base_pack", &[bw.len()], DType::F32, &bw)?,
        })
    }

    pub fn config(&self) -> CostVolumeConfig {
        self.cfg
    }

    /// C, the MLP output channels.
    pub fn channels(&self) -> usize {
        self.channels
    }

    /// Elements of the output `[C, D, h, w]`.
    pub fn output_len(&self) -> usize {
        self.channels * self.cfg.depth_planes * self.cfg.h * self.cfg.w
    }

    /// FLOPs per keyframe by BASELINES.md §3: 2·D·h·w·(202·128 + 128·128 + 128·C).
    pub fn flops(&self) -> u64 {
        flops(self.cfg.depth_planes, self.cfg.h, self.cfg.w, self.channels)
    }

    /// Writes the next keyframe's parameters (call between submits; the
    /// graph waits for its previous submit before returning).
    pub fn set_params(&self, p: &CvParams) -> Result<()> {
        p.validate()?;
        if let Some(f) = p.frames.iter().find(|&&f| f as usize >= self.cfg.frames) {
            return Err(Error::invalid(
                "cost volume parameters",
                format!(
                    "frame slot {f} outside the feature buffer's {} frames",
                    self.cfg.frames
                ),
            ));
        }
        self.params.write(0, std::slice::from_ref(p))
    }

    /// Appends the cost volume to `g`: reads `features` (`[frames, 16, h, w]`,
    /// storage dtype) at the params' frames, writes `output` (`C·D·h·w`
    /// storage-dtype elements, layout `[C, D, h, w]`).
    pub fn record(&self, g: &mut Graph, features: &Tensor, output: Binding) -> Result<()> {
        let ctx = &self.ctx;
        let (h, w, d) = (self.cfg.h, self.cfg.w, self.cfg.depth_planes);
        let hw = h * w;
        check_storage(ctx, features)?;
        if features.numel() != self.cfg.frames * FEATURES * hw {
            return Err(Error::tensor(
                features.name(),
                format!(
                    "has {} elements, expected [{}, {FEATURES}, {h}, {w}]",
                    features.numel(),
                    self.cfg.frames
                ),
            ));
        }
        let elem = features.dtype().size() as u64;
        let need = self.output_len() as u64 * elem;
        let have = output
            .size
            .unwrap_or_else(|| output.buffer.size().saturating_sub(output.offset));
        if have < need {
            return Err(Error::invalid(
                "cost volume output",
                format!("binding holds {have} bytes, [C, D, h, w] needs {need}"),
            ));
        }
        let params = Binding::whole(self.params.buffer());
        let bindings = [
            ("Params", params.clone().into()),
            ("Src", features.into()),
            ("Feat", (&self.packed).into()),
            ("PixIn", (&self.pix_in).into()),
        ];
        let push = CvPackPush {
            h: h as u32,
            w: w as u32,
        };
        let (label, shader) = ("cost_volume.pack", &registry::CV_PACK);
        record_cover(g, ctx, label, shader, &bindings, &push, hw as u64)?;
        let p = pipeline::<CvBasePush>(ctx, &registry::CV_BASE, &[])?;
        g.dispatch(
            "cost_volume.base",
            &p,
            &[
                ("PixIn", (&self.pix_in).into()),
                ("Wts", (&self.base_w).into()),
                ("Base", (&self.base).into()),
            ],
            &CvBasePush {
                hw: hw as u32,
                pixels_per_group: PIXELS_PER_GROUP as u32,
            },
            Dispatch::Fixed([hw.div_ceil(PIXELS_PER_GROUP) as u32, 1, 1]),
        )?;
        // 64-bit shared accesses halve llvmpipe's per-lane load loops.
        let shader = if ctx.policy().int64 {
            &registry::CV_MLP
        } else {
            &registry::CV_MLP_NO64
        };
        let p = pipeline::<CvMlpPush>(ctx, shader, &[])?;
        let n_blocks = hw * d / 8;
        let out = Binding {
            size: Some(need.next_multiple_of(4)),
            ..output
        };
        g.dispatch(
            "cost_volume.mlp",
            &p,
            &[
                ("Params", params.into()),
                ("Feat", (&self.packed).into()),
                ("Base", (&self.base).into()),
                ("Wts", (&self.mlp_w).into()),
                ("Out", out.into()),
            ],
            &CvMlpPush {
                h: h as u32,
                w: w as u32,
                depth: d as u32,
                n_blocks: n_blocks as u32,
                blocks_per_group: BLOCKS_PER_GROUP as u32,
                channels: self.channels as u32,
            },
            Dispatch::Fixed([n_blocks.div_ceil(BLOCKS_PER_GROUP) as u32, 1, 1]),
        )?;
        Ok(())
    }
}

/// FLOPs of one cost volume by BASELINES.md §3.
pub fn flops(d: usize, h: usize, w: usize, c: usize) -> u64 {
    2 * (d * h * w) as u64 * (MLP_IN * HIDDEN + HIDDEN * HIDDEN + HIDDEN * c) as u64
}
