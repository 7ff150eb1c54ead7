//! Reconstruction quality: the 3D mesh metrics and 2D depth metrics of the
//! papers, under the Atlas and TransformerFusion protocols (definitions and
//! sources in `docs/eval.md`), the GPU ops they need (depth rendering of a
//! mesh, TSDF fusion of depth maps) and vertex colouring.
//!
//! * [`metrics`]: pure code: sampling, down-sampling, nearest neighbours, the
//!   formulas;
//! * [`shapes`]: analytic meshes for tests.

pub mod color;
pub mod fuse;
pub mod metrics;
pub mod protocol;
pub mod render;
pub mod shapes;
pub mod views;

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

/// A pinhole camera (OpenCV: x right, y down, z forward; the ray of pixel
/// centre (u, v) is K⁻¹ [u, v, 1]) at an image size.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Camera {
    pub width: u32,
    pub height: u32,
    pub fx: f32,
    pub fy: f32,
    pub cx: f32,
    pub cy: f32,
    /// World → camera, rows of (R | t).
    pub world_to_cam: [[f32; 4]; 3],
}

impl Camera {
    /// From intrinsics K and a camera-to-world pose (inverted in f64).
    pub fn new(
        k: &[[f64; 3]; 3],
        cam_to_world: &[[f64; 4]; 4],
        width: u32,
        height: u32,
    ) -> crate::Result<Camera> {
        let bad = |r: String| crate::Error::invalid("camera", r);
        if k[0][1].abs() > 1e-9 * k[0][0].abs() {
            return Err(bad(format!(
                "intrinsics with skew ({}) are not supported",
                k[0][1]
            )));
        }
        if cam_to_world.iter().flatten().any(|v| !v.is_finite()) {
            return Err(bad("the pose is not finite".into()));
        }
        let r = |i: usize, j: usize| cam_to_world[i][j];
        let t = [r(0, 3), r(1, 3), r(2, 3)];
        // (R | t)⁻¹ = (Rᵀ | −Rᵀ t)
        let world_to_cam = std::array::from_fn(|i| {
            let row = [r(0, i), r(1, i), r(2, i)];
            let tt = -(row[0] * t[0] + row[1] * t[1] + row[2] * t[2]);
            [row[0] as f32, row[1] as f32, row[2] as f32, tt as f32]
        });
        let cam = Camera {
            width,
            height,
            fx: k[0][0] as f32,
            fy: k[1][1] as f32,
            cx: k[0][2] as f32,
            cy: k[1][2] as f32,
            world_to_cam,
        };
        cam.check()?;
        Ok(cam)
    }

    /// Checks the size and the focal lengths.
    pub fn check(&self) -> crate::Result<()> {
        let finite = [self.fx, self.fy, self.cx, self.cy]
            .iter()
            .chain(self.world_to_cam.iter().flatten())
            .all(|v| v.is_finite());
        if self.width == 0 || self.height == 0 || !finite || self.fx <= 0.0 || self.fy <= 0.0 {
            return Err(crate::Error::invalid(
                "camera",
                format!(
                    "{}x{} with fx {} fy {}: needs a non-empty image, finite values, positive focal lengths",
                    self.width, self.height, self.fx, self.fy
                ),
            ));
        }
        Ok(())
    }

    /// World point → camera coordinates.
    pub fn to_cam(&self, p: [f32; 3]) -> [f32; 3] {
        self.world_to_cam
            .map(|r| r[0] * p[0] + r[1] * p[1] + r[2] * p[2] + r[3])
    }

    /// Camera coordinates → pixel coordinates (u, v).
    pub fn to_pixel(&self, c: [f32; 3]) -> [f32; 2] {
        [
            self.fx * c[0] / c[2] + self.cx,
            self.fy * c[1] / c[2] + self.cy,
        ]
    }

    /// The camera centre in world coordinates (−Rᵀ t).
    pub fn centre(&self) -> [f32; 3] {
        let m = &self.world_to_cam;
        std::array::from_fn(|j| -(m[0][j] * m[0][3] + m[1][j] * m[1][3] + m[2][j] * m[2][3]))
    }
}
