//! [`Views`] of a loaded scene: its frames that have a depth map, cameras
//! at the depth maps' size (the scene's K scaled per axis, the engine's
//! resize convention), depth PNGs decoded with the scene's depth scale.

use super::protocol::Views;
use super::Camera;
use crate::error::{Error, Result};
use crate::scene::Scene;

/// Depth PNG units per metre when the scene does not say (millimetres).
pub const DEFAULT_DEPTH_SCALE: f32 = 1000.0;

/// The frames of a scene with depth.
pub struct SceneViews<'a> {
    scene: &'a Scene,
    /// Scene frame index of each view.
    pub frames: Vec<usize>,
    size: (u32, u32),
    scale: f32,
}

fn depth_err(path: &std::path::Path, reason: String) -> Error {
    Error::invalid(format!("depth map {}", path.display()), reason)
}

impl<'a> SceneViews<'a> {
    /// Every frame with a depth map; an error naming the scene when none
    /// has one (e.g. no `depth/` folder).
    pub fn new(scene: &'a Scene) -> Result<SceneViews<'a>> {
        let frames: Vec<usize> = scene
            .frames
            .iter()
            .filter(|f| f.depth_path.as_ref().is_some_and(|p| p.is_file()))
            .map(|f| f.index)
            .collect();
        let Some(&first) = frames.first() else {
            return Err(Error::invalid(
                format!("scene {}", scene.root.display()),
                "has no depth maps (no depth/ folder or no depth entries): GT depth is needed",
            ));
        };
        let path = scene.frames[first].depth_path.clone().unwrap_or_default();
        let size = image::image_dimensions(&path).map_err(|e| depth_err(&path, e.to_string()))?;
        Ok(SceneViews {
            scene,
            frames,
            size,
            scale: scene.depth_scale.unwrap_or(DEFAULT_DEPTH_SCALE),
        })
    }

    /// Only the views of these scene frames (those that have depth).
    pub fn restricted(&self, frames: &[usize]) -> SceneViews<'a> {
        SceneViews {
            scene: self.scene,
            frames: frames
                .iter()
                .copied()
                .filter(|f| self.frames.contains(f))
                .collect(),
            size: self.size,
            scale: self.scale,
        }
    }

    /// Depth map size.
    pub fn size(&self) -> (u32, u32) {
        self.size
    }
}

impl Views for SceneViews<'_> {
    fn len(&self) -> usize {
        self.frames.len()
    }

    fn camera(&self, i: usize) -> Result<Camera> {
        let f = self.scene.frame(self.frames[i])?;
        let mut k = self.scene.intrinsics_f64();
        let sx = f64::from(self.size.0) / f64::from(self.scene.width);
        let sy = f64::from(self.size.1) / f64::from(self.scene.height);
        k[0] = k[0].map(|v| v * sx);
        k[1] = k[1].map(|v| v * sy);
        Camera::new(&k, &f.pose, self.size.0, self.size.1)
    }

    fn depth(&self, i: usize) -> Result<Vec<f32>> {
        let f = self.scene.frame(self.frames[i])?;
        let path = f.depth_path.clone().unwrap_or_default();
        let img = image::open(&path).map_err(|e| depth_err(&path, e.to_string()))?;
        if img.width() != self.size.0 || img.height() != self.size.1 {
            return Err(depth_err(
                &path,
                format!(
                    "is {}x{}, the first depth map is {}x{}",
                    img.width(),
                    img.height(),
                    self.size.0,
                    self.size.1
                ),
            ));
        }
        let raw = img.into_luma16();
        Ok(raw
            .into_raw()
            .into_iter()
            .map(|v| f32::from(v) / self.scale)
            .collect())
    }
}

/// The camera of scene frame `frame` at the scene's image size (for its
/// colour image).
pub fn color_camera(scene: &Scene, frame: usize) -> Result<Camera> {
    let f = scene.frame(frame)?;
    Camera::new(&scene.intrinsics_f64(), &f.pose, scene.width, scene.height)
}

/// World-space bounds of the valid depth of every view (every `step`-th
/// pixel back-projected), for a fusion grid.
pub fn depth_bounds(
    views: &dyn Views,
    step: usize,
    max_depth: f32,
) -> Result<([f32; 3], [f32; 3])> {
    let mut lo = [f32::INFINITY; 3];
    let mut hi = [f32::NEG_INFINITY; 3];
    for i in 0..views.len() {
        let cam = views.camera(i)?;
        let d = views.depth(i)?;
        let m = &cam.world_to_cam;
        let t = cam.centre();
        for (p, &z) in d.iter().enumerate().step_by(step.max(1)) {
            if !(z > 0.0 && z < max_depth) {
                continue;
            }
            let (u, v) = (
                (p % cam.width as usize) as f32,
                (p / cam.width as usize) as f32,
            );
            let c = [(u - cam.cx) / cam.fx * z, (v - cam.cy) / cam.fy * z, z];
            for k in 0..3 {
                // world = Rᵀ c + centre
                let w = m[0][k] * c[0] + m[1][k] * c[1] + m[2][k] * c[2] + t[k];
                lo[k] = lo[k].min(w);
                hi[k] = hi[k].max(w);
            }
        }
    }
    if lo[0].is_nan() || lo[0] > hi[0] {
        return Err(Error::invalid(
            "GT depth",
            "no valid depth pixel in any frame",
        ));
    }
    Ok((lo, hi))
}
