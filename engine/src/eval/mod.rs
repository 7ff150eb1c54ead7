//! Reconstruction quality: the 3D mesh metrics and 2D depth metrics of the
//! papers, under the Atlas and TransformerFusion protocols (definitions and
//! sources in `docs/eval.md`), the GPU ops they need (depth rendering of a
//! mesh, TSDF fusion of depth maps) and vertex colouring.
//!
//! * [`metrics`]: pure code: sampling, down-sampling, nearest neighbours, the
//!   formulas;
//! * [`shapes`]: analytic meshes for tests.

pub mod metrics;
pub mod shapes;

/// How a distance is compared with the F-score threshold: Atlas and its
/// descendants count `d < t`, TransformerFusion counts `d <= t`.
#[derive(Clone, Copy, Debug, PartialEq, Eq, serde::Serialize)]
pub enum Comparison {
    Less,
    LessEqual,
}

/// The 3D metrics (metres and fractions).
#[derive(Clone, Copy, Debug, Default, PartialEq, serde::Serialize)]
pub struct MeshMetrics {
    /// Mean distance from predicted points to the GT.
    pub accuracy: f64,
    /// Mean distance from GT points to the prediction.
    pub completeness: f64,
    /// (accuracy + completeness) / 2.
    pub chamfer: f64,
    /// Share of predicted points within the threshold of the GT.
    pub precision: f64,
    /// Share of GT points within the threshold of the prediction.
    pub recall: f64,
    pub fscore: f64,
    pub threshold: f64,
    pub pred_points: usize,
    pub gt_points: usize,
}

/// The 2D depth metrics (metres, fractions), averaged over frames.
#[derive(Clone, Copy, Debug, Default, PartialEq, serde::Serialize)]
pub struct DepthMetrics {
    pub abs_diff: f64,
    pub abs_rel: f64,
    pub sq_rel: f64,
    pub rmse: f64,
    pub log_rmse: f64,
    /// δ < 1.25, 1.25², 1.25³.
    pub delta: [f64; 3],
    /// Share of pixels where the prediction has depth.
    pub complete: f64,
    /// Frames averaged.
    pub frames: usize,
    /// Valid pixels over all frames.
    pub pixels: usize,
}
