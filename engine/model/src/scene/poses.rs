//! Per-keyframe pose data for the cost volume (docs/design.md §2) and the
//! per-level projections (§3.4, §5.2), packed for a GPU params buffer.
//!
//! Precision follows the reference: poses and K are float32; inverses are
//! taken in float64 and stored float32 (T_w2c, K8⁻¹); the pose products
//! E_k, Q_k, K8·E_k and the projections P_ℓ are float32 (glam) products of
//! those float32 matrices; the pose distances are float32.

use super::keyframes::NUM_SOURCES;
use super::{Scene, SceneResult};
use crate::model::Level;
use glam::{DMat4, Mat4};

/// Feature scales of the three levels: coarse, medium, fine.
pub const LEVEL_SCALES: [f32; 3] = [
    1.0 / Level::Coarse.image_stride() as f32,
    1.0 / Level::Medium.image_stride() as f32,
    1.0 / Level::Fine.image_stride() as f32,
];
/// The image stride of the matching features and of the cost volume built
/// on them (1/8).
pub const CV_STRIDE: usize = 8;

/// The cost volume's intrinsics scale (K8 = K4 at 1/8).
pub const CV_SCALE: f32 = 1.0 / CV_STRIDE as f32;

/// A row-major 4×4 as four `[f32; 4]` rows.
pub type Rows4 = [[f32; 4]; 4];

/// Everything per keyframe that the cost volume and the view encoder need,
/// `#[repr(C)]` and [`bytemuck::Pod`] so it can be written to a GPU buffer
/// as is (std140/std430 compatible: only `vec4` rows, 2032 bytes).
///
/// Matrices are **row-major**: `m[r]` is row r. In GLSL declare them as
/// `vec4 m[4]` and use `dot(m[r], x)`, or as `mat4` (which then holds the
/// transpose) and multiply `x * M`.
///
/// Field order (byte offsets):
/// | offset | field | content |
/// |---|---|---|
/// | 0 | `src_from_cur[7]` | E_k = P_k⁻¹·P_t (current camera → source camera) |
/// | 448 | `src_proj[7]` | K8·E_k (current-camera point → source pixel at 1/8, homogeneous) |
/// | 896 | `cur_from_src[7]` | Q_k = P_t⁻¹·P_k (source camera → current camera) |
/// | 1344 | `src_center[7]` | (q_k, 0), q_k = Q_k[0:3, 3]: source centre in current-camera coords |
/// | 1456 | `pose_dist[7]` | (ρ_k, ρR_k, ρt_k, 0) of Q_k |
/// | 1568 | `k8` | K4 with rows 0, 1 × 1/8 |
/// | 1632 | `k8_inv` | K8⁻¹ (float64, stored float32) |
/// | 1696 | `proj[3]` | P_ℓ = K4_{s_ℓ}·T_w2c for s = 1/16, 1/8, 1/4 (coarse, medium, fine) |
/// | 1888 | `cam_to_world` | P_t (float32) |
/// | 1952 | `world_to_cam` | T_w2c = P_t⁻¹ (float64, stored float32) |
/// | 2016 | `info` | (frame index, cv_invalid flag, 0, 0) as u32 |
#[repr(C)]
#[derive(Clone, Copy, Debug, PartialEq, bytemuck::Pod, bytemuck::Zeroable)]
pub struct KeyframeParams {
    pub src_from_cur: [Rows4; NUM_SOURCES],
    pub src_proj: [Rows4; NUM_SOURCES],
    pub cur_from_src: [Rows4; NUM_SOURCES],
    pub src_center: [[f32; 4]; NUM_SOURCES],
    pub pose_dist: [[f32; 4]; NUM_SOURCES],
    pub k8: Rows4,
    pub k8_inv: Rows4,
    pub proj: [Rows4; 3],
    pub cam_to_world: Rows4,
    pub world_to_cam: Rows4,
    pub info: [u32; 4],
}

const _: () = assert!(std::mem::size_of::<KeyframeParams>() == 2032);
const _: () = assert!(std::mem::size_of::<KeyframeParams>() % 16 == 0);

/// glam matrix from row-major rows.
pub fn mat4_from_rows(r: &Rows4) -> Mat4 {
    Mat4::from_cols_array_2d(r).transpose()
}

/// Row-major rows of a glam matrix.
pub fn rows_of(m: &Mat4) -> Rows4 {
    m.transpose().to_cols_array_2d()
}

fn dmat4_from_rows(r: &[[f64; 4]; 4]) -> DMat4 {
    DMat4::from_cols_array_2d(r).transpose()
}

/// The pose as a float32 glam matrix.
pub fn c2w_f32(pose_f32: &[[f64; 4]; 4]) -> Mat4 {
    dmat4_from_rows(pose_f32).as_mat4()
}

/// T_w2c = pose⁻¹ computed in float64, stored float32.
pub fn w2c_f32(pose_f32: &[[f64; 4]; 4]) -> Mat4 {
    dmat4_from_rows(pose_f32).inverse().as_mat4()
}

/// K4 = K in a 4×4 identity, rows 0 and 1 multiplied by `s`.
pub fn k4_scaled(k: &[[f32; 3]; 3], s: f32) -> Mat4 {
    let mut r: Rows4 = [[0.0; 4]; 4];
    for i in 0..3 {
        r[i][..3].copy_from_slice(&k[i]);
    }
    r[3][3] = 1.0;
    for row in r.iter_mut().take(2) {
        for v in row.iter_mut() {
            *v *= s;
        }
    }
    mat4_from_rows(&r)
}

/// The three per-level projections P_ℓ = K4_{s_ℓ}·T_w2c of a frame (§3.4, §5.2).
pub fn level_projections(scene: &Scene, frame: usize) -> SceneResult<[Rows4; 3]> {
    let w2c = w2c_f32(&scene.frame(frame)?.pose_f32());
    Ok(LEVEL_SCALES.map(|s| rows_of(&(k4_scaled(&scene.intrinsics, s) * w2c))))
}

/// DVMVS/SimpleRecon pose distances of a relative pose, float32:
/// (ρ, ρR, ρt) with ρR = √(2(1 − min(3, tr R)/3)), ρt = ‖t‖, ρ = √(ρt² + ρR²).
pub fn pose_distances(q: &Mat4) -> [f32; 3] {
    let tr = q.x_axis.x + q.y_axis.y + q.z_axis.z;
    let r = (2.0 * (1.0 - tr.min(3.0) / 3.0)).sqrt();
    let t = q.w_axis.truncate().length();
    [(t * t + r * r).sqrt(), r, t]
}

/// [`KeyframeParams`] of keyframe `kf` with `sources` in cost-volume order;
/// `None` marks a keyframe without a tuple (its 7 sources are itself and
/// `info[1]` = 1, the `cv_invalid_mask` flag: zero its cost volume).
pub fn keyframe_params(
    scene: &Scene,
    kf: usize,
    sources: Option<&[usize; NUM_SOURCES]>,
) -> SceneResult<KeyframeParams> {
    let invalid = sources.is_none();
    let srcs = sources.copied().unwrap_or([kf; NUM_SOURCES]);
    let pt = scene.frame(kf)?.pose_f32();
    let p_t = c2w_f32(&pt);
    let t_inv = w2c_f32(&pt);
    let k8 = k4_scaled(&scene.intrinsics, CV_SCALE);
    let k8_inv = k8.as_dmat4().inverse().as_mat4();
    let mut out = KeyframeParams {
        src_from_cur: [[[0.0; 4]; 4]; NUM_SOURCES],
        src_proj: [[[0.0; 4]; 4]; NUM_SOURCES],
        cur_from_src: [[[0.0; 4]; 4]; NUM_SOURCES],
        src_center: [[0.0; 4]; NUM_SOURCES],
        pose_dist: [[0.0; 4]; NUM_SOURCES],
        k8: rows_of(&k8),
        k8_inv: rows_of(&k8_inv),
        proj: level_projections(scene, kf)?,
        cam_to_world: rows_of(&p_t),
        world_to_cam: rows_of(&t_inv),
        info: [kf as u32, u32::from(invalid), 0, 0],
    };
    for (s, &src) in srcs.iter().enumerate() {
        let ps = scene.frame(src)?.pose_f32();
        let e = w2c_f32(&ps) * p_t;
        let q = t_inv * c2w_f32(&ps);
        out.src_from_cur[s] = rows_of(&e);
        out.src_proj[s] = rows_of(&(k8 * e));
        out.cur_from_src[s] = rows_of(&q);
        let c = q.w_axis;
        out.src_center[s] = [c.x, c.y, c.z, 0.0];
        let d = pose_distances(&q);
        out.pose_dist[s] = [d[0], d[1], d[2], 0.0];
    }
    Ok(out)
}
