//! Per-keyframe parameters of the cost volume (the GPU params buffer).

use crate::error::{Error, Result};
use crate::scene::poses::KeyframeParams;

/// Source views per keyframe (K, docs/design.md §2).
pub const SOURCES: usize = 7;
/// Feature slots per keyframe: the keyframe and its sources.
pub const SLOTS: usize = SOURCES + 1;
/// Largest plane count the params buffer holds.
pub const MAX_DEPTH: usize = 256;

/// Host mirror of `CvParams` in shaders/cv_common.glsl (std430; the two must agree).
///
/// Matrices are row-major rows (`vec4`), as in [`KeyframeParams`].
#[repr(C)]
#[derive(Clone, Copy, Debug, PartialEq, bytemuck::Pod, bytemuck::Zeroable)]
pub struct CvParams {
    /// Slot 0 = the keyframe, 1..=7 = the sources in cost-volume order: frame
    /// indices into the scene's feature buffer `[frames, 16, h, w]`.
    pub frames: [u32; SLOTS],
    /// Rows of K8⁻¹ (xyz).
    pub kinv: [[f32; 4]; 3],
    /// Rows 0..3 of K8·E_k per source: `proj[3k + r]`.
    pub proj: [[f32; 4]; 3 * SOURCES],
    /// (q_k, 0): source camera centre in current-camera coordinates.
    pub centre: [[f32; 4]; SOURCES],
    /// ρ_k (7), ρR_k (7), ρt_k (7), 0 (3).
    pub pose: [f32; 24],
    /// x: invalid (the keyframe has no source tuple: the volume is zeroed).
    pub flags: [u32; 4],
    /// Plane depths d_i (metres), the first D used.
    pub depth: [f32; MAX_DEPTH],
}
const _: () = assert!(std::mem::size_of::<CvParams>() == 1664);

/// Plane depths 0.25·20^{i/(D−1)} as the reference computes them in float32:
/// `exp(log(near) + log(far/near)·linspace(0, 1, D))` (torch's linspace
/// fills from both ends).
pub fn depth_planes(d: usize, near: f32, far: f32) -> Vec<f32> {
    let steps = d.max(2);
    let step = 1.0f32 / (steps - 1) as f32;
    let half = steps / 2;
    let (ln_near, ln_ratio) = (near.ln(), (far / near).ln());
    (0..d)
        .map(|i| {
            let r = if i < half {
                i as f32 * step
            } else {
                1.0 - (steps - 1 - i) as f32 * step
            };
            (ln_near + ln_ratio * r).exp()
        })
        .collect()
}

impl CvParams {
    /// Converts the scene's per-keyframe pose data (`KeyframeParams`, §2
    /// poses computed in float32) into the cost volume's params.
    ///
    /// `frames`: feature-buffer slots of the keyframe and its 7 sources;
    /// `depths`: the D plane depths ([`depth_planes`]).
    pub fn from_keyframe(
        kp: &KeyframeParams,
        frames: [u32; SLOTS],
        depths: &[f32],
    ) -> Result<CvParams> {
        if depths.is_empty() || depths.len() > MAX_DEPTH {
            return Err(Error::invalid(
                "cost volume depth planes",
                format!("{} planes, expected 1..={MAX_DEPTH}", depths.len()),
            ));
        }
        let mut p = CvParams {
            frames,
            kinv: [[0.0; 4]; 3],
            proj: [[0.0; 4]; 3 * SOURCES],
            centre: [[0.0; 4]; SOURCES],
            pose: [0.0; 24],
            flags: [kp.info[1], 0, 0, 0],
            depth: [0.0; MAX_DEPTH],
        };
        for r in 0..3 {
            p.kinv[r] = [kp.k8_inv[r][0], kp.k8_inv[r][1], kp.k8_inv[r][2], 0.0];
        }
        for k in 0..SOURCES {
            for r in 0..3 {
                p.proj[3 * k + r] = kp.src_proj[k][r];
            }
            p.centre[k] = kp.src_center[k];
            let [rho, rho_r, rho_t, _] = kp.pose_dist[k];
            p.pose[k] = rho;
            p.pose[SOURCES + k] = rho_r;
            p.pose[2 * SOURCES + k] = rho_t;
        }
        p.depth[..depths.len()].copy_from_slice(depths);
        p.validate()?;
        Ok(p)
    }

    /// Rejects non-finite geometry (a NaN pose would poison the whole volume).
    pub fn validate(&self) -> Result<()> {
        let finite = |v: &[f32]| v.iter().all(|x| x.is_finite());
        let ok = self.kinv.iter().all(|r| finite(r))
            && self.proj.iter().all(|r| finite(r))
            && self.centre.iter().all(|r| finite(r))
            && finite(&self.pose)
            && finite(&self.depth);
        if !ok {
            return Err(Error::invalid(
                "cost volume parameters",
                "non-finite pose, intrinsics or depth (check the keyframe and source poses)",
            ));
        }
        Ok(())
    }
}
