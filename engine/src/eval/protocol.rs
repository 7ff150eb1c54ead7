//! The two published evaluation protocols (definitions and sources in
//! `docs/eval.md`) and the 2D depth evaluation, on the GPU ops of this
//! module (depth rendering, TSDF fusion, marching cubes).

use super::fuse::{mesh_from_depth, FusionGrid, TsdfFusion};
use super::metrics::{
    check_mesh, depth_metrics, mean_depth_metrics, mesh_metrics, sample_surface, voxel_down_sample,
    NearestIndex,
};
use super::render::DepthRenderer;
use super::{Camera, Comparison, DepthMetrics, MeshMetrics};
use crate::error::{Error, Result};
use crate::mesh::Mesh;
use crate::vk::{Context, DType, Tensor};
use std::sync::Arc;

/// An evaluation protocol.
#[derive(Clone, Copy, Debug, PartialEq, Eq, serde::Serialize)]
#[serde(rename_all = "lowercase")]
pub enum Protocol {
    /// Atlas / NeuralRecon / VoRTX: the prediction re-fused from its depth
    /// rendered where the GT is seen, vertices down-sampled to 2 cm, `d < t`.
    Atlas,
    /// TransformerFusion: area samples, predicted points hidden from every
    /// GT depth map dropped from accuracy and precision, 1 m clamp, `d <= t`.
    TransformerFusion,
}

impl Protocol {
    pub fn name(self) -> &'static str {
        match self {
            Protocol::Atlas => "atlas",
            Protocol::TransformerFusion => "transformerfusion",
        }
    }
}

/// Protocol parameters (the published values by default).
#[derive(Clone, Copy, Debug, PartialEq, serde::Serialize)]
pub struct EvalOptions {
    /// F-score threshold (m).
    pub threshold: f32,
    /// TransformerFusion: points sampled on each mesh.
    pub samples: usize,
    pub seed: u64,
    /// Atlas: voxel down-sampling of the vertices (m).
    pub down_sample: f32,
    /// Atlas: voxel size and truncation of the trimming re-fusion (m).
    pub trim_voxel: f32,
    pub trim_trunc: f32,
    /// TransformerFusion: distance clamp (m).
    pub max_dist: f32,
    /// TransformerFusion: voxel size of the visibility grid and the margin
    /// behind the observed depth that still counts as seen (m).
    pub visibility_voxel: f32,
    pub visibility_margin: f32,
    /// GT depths at or above this are invalid (m).
    pub max_depth: f32,
}

impl Default for EvalOptions {
    fn default() -> Self {
        EvalOptions {
            threshold: 0.05,
            samples: 200_000,
            seed: 0,
            down_sample: 0.02,
            trim_voxel: 0.04,
            trim_trunc: 0.12,
            max_dist: 1.0,
            visibility_voxel: 0.02,
            visibility_margin: 0.04,
            max_depth: 10.0,
        }
    }
}

/// The posed frames of a scene, as the protocols read them: a camera at the
/// depth maps' size and, where the scene has it, the GT depth (metres, 0 =
/// invalid).
pub trait Views {
    fn len(&self) -> usize;
    fn is_empty(&self) -> bool {
        self.len() == 0
    }
    fn camera(&self, i: usize) -> Result<Camera>;
    fn depth(&self, i: usize) -> Result<Vec<f32>>;
}

/// One protocol's result.
#[derive(Clone, Debug, serde::Serialize)]
pub struct ProtocolResult {
    pub protocol: Protocol,
    pub metrics: MeshMetrics,
    /// What was applied (trim, visibility mask) or left out, and why.
    pub notes: Vec<String>,
}

/// Axis-aligned bounds of the vertices of some meshes.
fn bounds(meshes: &[&Mesh]) -> ([f32; 3], [f32; 3]) {
    let mut lo = [f32::INFINITY; 3];
    let mut hi = [f32::NEG_INFINITY; 3];
    for v in meshes.iter().flat_map(|m| &m.vertices) {
        for k in 0..3 {
            lo[k] = lo[k].min(v[k]);
            hi[k] = hi[k].max(v[k]);
        }
    }
    (lo, hi)
}

/// Runs `protocol` on `pred` against `gt`; `views` (the scene's frames)
/// enable the trim (Atlas) and the visibility mask (TransformerFusion).
pub fn evaluate(
    ctx: &Arc<Context>,
    pred: &Mesh,
    gt: &Mesh,
    protocol: Protocol,
    opts: &EvalOptions,
    views: Option<&dyn Views>,
) -> Result<ProtocolResult> {
    check_mesh("prediction", pred)?;
    check_mesh("GT mesh", gt)?;
    if gt.faces.is_empty() || gt.vertices.is_empty() {
        return Err(Error::invalid("GT mesh", "is empty (no faces)"));
    }
    if pred.faces.is_empty() {
        return Err(Error::invalid("prediction", "has no faces"));
    }
    check_units(pred, gt)?;
    let job = Job {
        ctx,
        pred,
        gt,
        opts,
        views,
    };
    match protocol {
        Protocol::Atlas => atlas(job),
        Protocol::TransformerFusion => transformer_fusion(job),
    }
}

/// What a protocol runs on ([`evaluate`]'s arguments).
#[derive(Clone, Copy)]
struct Job<'a> {
    ctx: &'a Arc<Context>,
    pred: &'a Mesh,
    gt: &'a Mesh,
    opts: &'a EvalOptions,
    views: Option<&'a dyn Views>,
}

/// The metrics of predicted points `p` against GT points `g`, accuracy and
/// precision over `counted` (a subset of `p`), completeness and recall over
/// `g` against all of `p`.
fn score(
    p: &[[f32; 3]],
    g: &[[f32; 3]],
    counted: &[[f32; 3]],
    threshold: f32,
    cmp: Comparison,
    max_dist: f32,
) -> Result<MeshMetrics> {
    let ip = NearestIndex::new("prediction", p)?;
    let ig = NearestIndex::new("GT mesh", g)?;
    Ok(mesh_metrics(
        &ig.distances(counted),
        &ip.distances(g),
        threshold,
        cmp,
        max_dist,
    ))
}

/// Bounding-box diagonals further apart than this factor are taken for
/// meshes in different units (millimetres against metres is 1000).
pub const UNIT_RATIO: f64 = 20.0;

/// Rejects a prediction and GT whose sizes differ by more than
/// [`UNIT_RATIO`] (e.g. one in millimetres).
pub fn check_units(pred: &Mesh, gt: &Mesh) -> Result<()> {
    let diag = |m: &Mesh| {
        let (lo, hi) = bounds(&[m]);
        (0..3)
            .map(|k| f64::from(hi[k] - lo[k]).powi(2))
            .sum::<f64>()
            .sqrt()
    };
    let (a, b) = (diag(pred), diag(gt));
    let r = (a / b).max(b / a);
    if r.is_nan() || r > UNIT_RATIO {
        return Err(Error::invalid(
            "prediction and GT mesh",
            format!("bounding-box diagonals {a:.4} and {b:.4} differ by x{r:.1}: mismatched units (both must be metres)?"),
        ));
    }
    Ok(())
}

/// The prediction re-fused from its depth where the GT renders (VoRTX's
/// `depth_pred[gt_mask == 0] = 0`), at `trim_voxel` / `trim_trunc`.
fn trim(
    ctx: &Arc<Context>,
    pred: &Mesh,
    gt: &Mesh,
    opts: &EvalOptions,
    views: &dyn Views,
) -> Result<Mesh> {
    let cam0 = views.camera(0)?;
    let (lo, hi) = bounds(&[pred, gt]);
    let grid = FusionGrid::around(lo, hi, opts.trim_voxel, opts.trim_trunc, f32::MAX)?;
    let mut rp = DepthRenderer::new(ctx, pred)?;
    let mut rg = DepthRenderer::new(ctx, gt)?;
    mesh_from_depth(
        ctx,
        grid,
        views.len(),
        (cam0.width, cam0.height),
        &mut |i| {
            let cam = views.camera(i)?;
            let mut d = rp.render(&cam)?;
            let g = rg.render(&cam)?;
            for (d, g) in d.iter_mut().zip(&g) {
                if g.is_nan() || *g <= 0.0 {
                    *d = 0.0;
                }
            }
            Ok((cam, d))
        },
    )
}

fn atlas(job: Job<'_>) -> Result<ProtocolResult> {
    let (ctx, pred, gt, opts, views) = (job.ctx, job.pred, job.gt, job.opts, job.views);
    let mut notes = Vec::new();
    let trimmed;
    let pred = match views.filter(|v| !v.is_empty()) {
        Some(v) => {
            trimmed = trim(ctx, pred, gt, opts, v)?;
            notes.push(format!(
                "prediction trimmed: depth rendered into {} views where the GT is seen, re-fused at {} m (truncation {} m): {} vertices",
                v.len(),
                opts.trim_voxel,
                opts.trim_trunc,
                trimmed.vertices.len()
            ));
            if trimmed.vertices.is_empty() {
                return Err(Error::invalid(
                    "prediction",
                    "nothing is left after trimming to the GT's views",
                ));
            }
            &trimmed
        }
        None => {
            notes.push("prediction not trimmed (no scene views)".into());
            pred
        }
    };
    let p = voxel_down_sample(&pred.vertices, opts.down_sample);
    let g = voxel_down_sample(&gt.vertices, opts.down_sample);
    notes.push(format!(
        "vertices down-sampled at {} m: {} predicted, {} GT",
        opts.down_sample,
        p.len(),
        g.len()
    ));
    Ok(ProtocolResult {
        protocol: Protocol::Atlas,
        metrics: score(&p, &g, &p, opts.threshold, Comparison::Less, f32::INFINITY)?,
        notes,
    })
}

/// Visibility grid from the GT depth maps: a voxel is seen when some frame
/// sees it in front of (or within `visibility_margin` behind) its depth
/// (the fusion's weight > 0).
struct Visibility {
    grid: FusionGrid,
    seen: Vec<bool>,
}

impl Visibility {
    fn build(
        ctx: &Arc<Context>,
        lo: [f32; 3],
        hi: [f32; 3],
        opts: &EvalOptions,
        views: &dyn Views,
    ) -> Result<Visibility> {
        let cam0 = views.camera(0)?;
        let grid = FusionGrid::around(
            lo,
            hi,
            opts.visibility_voxel,
            opts.visibility_margin,
            opts.max_depth,
        )?;
        let target = Tensor::new(
            ctx,
            "visibility.tsdf",
            &[grid.points() as usize],
            DType::F32,
        )?;
        let mut f = TsdfFusion::new(ctx, grid, cam0.width, cam0.height, &target)?;
        for i in 0..views.len() {
            let d = views.depth(i)?;
            // Depths at max_depth or beyond are invalid (the GT loader's rule).
            let d: Vec<f32> = d
                .into_iter()
                .map(|v| if v < opts.max_depth { v } else { 0.0 })
                .collect();
            f.integrate(&[(views.camera(i)?, &d)])?;
        }
        let (_, w) = f.read()?;
        Ok(Visibility {
            grid,
            seen: w.iter().map(|&w| w > 0.0).collect(),
        })
    }

    /// TransformerFusion's test: the trilinear interpolation of the 0/1
    /// visibility (zero outside the grid) is ≥ 1 − 1e-5, i.e. all 8
    /// surrounding voxels are seen.
    fn visible(&self, p: [f32; 3]) -> bool {
        let g = &self.grid;
        let d = g.dims.map(|v| v as i64);
        let q: [f32; 3] = std::array::from_fn(|k| (p[k] - g.origin[k]) / g.voxel_size);
        let base = q.map(|v| v.floor() as i64);
        let frac: [f32; 3] = std::array::from_fn(|k| q[k] - base[k] as f32);
        let mut acc = 0f32;
        for c in 0..8 {
            let o = [c & 1, (c >> 1) & 1, (c >> 2) & 1];
            let idx: [i64; 3] = std::array::from_fn(|k| base[k] + o[k] as i64);
            let wgt: f32 = (0..3)
                .map(|k| if o[k] == 1 { frac[k] } else { 1.0 - frac[k] })
                .product();
            let inside = (0..3).all(|k| idx[k] >= 0 && idx[k] < d[k]);
            if inside && self.seen[((idx[0] * d[1] + idx[1]) * d[2] + idx[2]) as usize] {
                acc += wgt;
            }
        }
        acc >= 1.0 - 1e-5
    }
}

fn transformer_fusion(job: Job<'_>) -> Result<ProtocolResult> {
    let (ctx, pred, gt, opts, views) = (job.ctx, job.pred, job.gt, job.opts, job.views);
    let mut notes = Vec::new();
    let p = sample_surface("prediction", pred, opts.samples, opts.seed)?;
    let g = sample_surface("GT mesh", gt, opts.samples, opts.seed.wrapping_add(1))?;
    notes.push(format!(
        "{} points sampled by area on each mesh (seed {})",
        opts.samples, opts.seed
    ));
    let visible = match views.filter(|v| !v.is_empty()) {
        Some(v) => {
            let (lo, hi) = bounds(&[pred, gt]);
            let vis = Visibility::build(ctx, lo, hi, opts, v)?;
            let kept: Vec<[f32; 3]> = p.iter().copied().filter(|x| vis.visible(*x)).collect();
            notes.push(format!(
                "visibility from {} GT depth maps ({} m grid, {} m margin): {} of {} predicted points seen",
                v.len(),
                opts.visibility_voxel,
                opts.visibility_margin,
                kept.len(),
                p.len()
            ));
            if kept.is_empty() {
                notes.push("no predicted point is seen: all kept (the protocol's rule)".into());
                p.clone()
            } else {
                kept
            }
        }
        None => {
            notes.push("no visibility mask (no scene views)".into());
            p.clone()
        }
    };
    Ok(ProtocolResult {
        protocol: Protocol::TransformerFusion,
        metrics: score(
            &p,
            &g,
            &visible,
            opts.threshold,
            Comparison::LessEqual,
            opts.max_dist,
        )?,
        notes,
    })
}

/// The 2D metrics: `pred` rendered into `frames` of `views`, compared with
/// their GT depth, averaged over the frames with valid pixels.
pub fn evaluate_depth(
    ctx: &Arc<Context>,
    pred: &Mesh,
    views: &dyn Views,
    frames: &[usize],
    max_depth: f32,
) -> Result<Option<DepthMetrics>> {
    let mut r = DepthRenderer::new(ctx, pred)?;
    let mut per_frame = Vec::new();
    for &i in frames {
        let d = r.render(&views.camera(i)?)?;
        if let Some(m) = depth_metrics(&d, &views.depth(i)?, max_depth) {
            per_frame.push(m);
        }
    }
    Ok(mean_depth_metrics(&per_frame))
}

/// Distance from each vertex of `pred` to the GT surface (nearest of
/// `samples` area samples and the GT vertices), for an error-coloured mesh.
pub fn vertex_errors(pred: &Mesh, gt: &Mesh, samples: usize, seed: u64) -> Result<Vec<f32>> {
    let mut g = sample_surface("GT mesh", gt, samples, seed)?;
    g.extend_from_slice(&gt.vertices);
    Ok(NearestIndex::new("GT mesh", &g)?.distances(&pred.vertices))
}
