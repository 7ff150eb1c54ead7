//! CPU f32 twin of the cost volume, written from docs/design.md §2 literally: it
//! derives the geometry from the raw poses itself, builds all 202 MLP inputs
//! in the model's channel order and runs the full first layer (none of the
//! GPU path's algebra), so it checks the GPU path's regrouping too.

use super::params::SOURCES;
use super::weights::{CvWeights, FEATURES, HIDDEN, MLP_IN};
use crate::scene::poses::{c2w_f32, k4_scaled, pose_distances, w2c_f32, CV_SCALE};
use glam::{Mat4, Vec3, Vec4};

/// One keyframe's inputs for the twin.
pub struct TwinInputs<'a> {
    /// Feature-map height and width (60×80 at 640×480).
    pub h: usize,
    pub w: usize,
    /// `[16, h, w]` of the keyframe, then of its 7 sources (cost-volume order).
    pub features: [&'a [f32]; SOURCES + 1],
    /// Camera-to-world poses (row-major, as read), keyframe first.
    pub poses: [[[f64; 4]; 4]; SOURCES + 1],
    /// Full-resolution intrinsics (K8 = K at 1/8).
    pub intrinsics: [[f32; 3]; 3],
    /// Plane depths.
    pub depths: &'a [f32],
    /// `cv_invalid_mask`: zero the volume.
    pub invalid: bool,
}

/// grid_sample(bilinear, align_corners = False, zeros) of a `[16, h, w]` map
/// at pixel coordinates (px, py) (pixel centres at +0.5).
fn sample(f: &[f32], h: usize, w: usize, px: f32, py: f32) -> [f32; FEATURES] {
    let mut out = [0f32; FEATURES];
    // The normalised grid of the reference, unnormalised as grid_sample does.
    let gx = 2.0 * px / w as f32 - 1.0;
    let gy = 2.0 * py / h as f32 - 1.0;
    let ix = ((gx + 1.0) * w as f32 - 1.0) / 2.0;
    let iy = ((gy + 1.0) * h as f32 - 1.0) / 2.0;
    if !(ix.is_finite() && iy.is_finite()) {
        return out;
    }
    let (x0, y0) = (ix.floor(), iy.floor());
    let (ax, ay) = (ix - x0, iy - y0);
    let corners = [
        (x0, y0, (1.0 - ax) * (1.0 - ay)),
        (x0 + 1.0, y0, ax * (1.0 - ay)),
        (x0, y0 + 1.0, (1.0 - ax) * ay),
        (x0 + 1.0, y0 + 1.0, ax * ay),
    ];
    for (cx, cy, wt) in corners {
        if cx < 0.0 || cy < 0.0 || cx > (w - 1) as f32 || cy > (h - 1) as f32 {
            continue;
        }
        let p = cy as usize * w + cx as usize;
        for (c, o) in out.iter_mut().enumerate() {
            *o += wt * f[c * h * w + p];
        }
    }
    out
}

fn normalize(v: Vec3) -> Vec3 {
    v / v.length().max(1e-12)
}

fn leaky(v: f32) -> f32 {
    if v > 0.0 {
        v
    } else {
        0.01 * v
    }
}

/// The cost volume `[C, D, h, w]`.
pub fn reference(wts: &CvWeights, inp: &TwinInputs<'_>) -> Vec<f32> {
    let (h, w, d, c) = (inp.h, inp.w, inp.depths.len(), wts.channels);
    let mut out = vec![0f32; c * d * h * w];
    if inp.invalid {
        return out;
    }
    let p_t = c2w_f32(&f32_pose(&inp.poses[0]));
    let t_inv = w2c_f32(&f32_pose(&inp.poses[0]));
    let k8 = k4_scaled(&inp.intrinsics, CV_SCALE);
    let k8_inv = k8.as_dmat4().inverse().as_mat4();
    let mut proj = [Mat4::IDENTITY; SOURCES];
    let mut centre = [Vec3::ZERO; SOURCES];
    let mut dist = [[0f32; 3]; SOURCES];
    for k in 0..SOURCES {
        let pk = f32_pose(&inp.poses[k + 1]);
        let e = w2c_f32(&pk) * p_t;
        let q = t_inv * c2w_f32(&pk);
        proj[k] = k8 * e;
        centre[k] = q.w_axis.truncate();
        dist[k] = pose_distances(&q);
    }
    let f0 = inp.features[0];
    let mut x = [0f32; MLP_IN];
    let mut h1 = [0f32; HIDDEN];
    let mut h2 = [0f32; HIDDEN];
    for (i, &depth) in inp.depths.iter().enumerate() {
        for y in 0..h {
            for xx in 0..w {
                let n = y * w + xx;
                let pix = Vec4::new(xx as f32 + 0.5, y as f32 + 0.5, 1.0, 0.0);
                let ray = (k8_inv * pix).truncate();
                let pt = depth * ray;
                let a0 = normalize(pt);
                for k in 0..SOURCES {
                    let yk = proj[k] * pt.extend(1.0);
                    let z = yk.z.max(1e-5);
                    let s = sample(inp.features[k + 1], h, w, yk.x / z, yk.y / z);
                    x[16 * k..16 * k + 16].copy_from_slice(&s);
                    x[128 + k] = 1.0; // mask: z' > 0 always
                    x[135 + k] = z;
                    let dot: f32 = (0..FEATURES).map(|ch| s[ch] * f0[ch * h * w + n]).sum();
                    x[143 + k] = dot;
                    let ak = normalize(pt - centre[k]);
                    x[150 + k] = a0.dot(ak) / (a0.length() * ak.length()).max(1e-5);
                    x[160 + 3 * k..163 + 3 * k].copy_from_slice(&ak.to_array());
                    x[181 + k] = dist[k][0];
                    x[188 + k] = dist[k][1];
                    x[195 + k] = dist[k][2];
                }
                for ch in 0..FEATURES {
                    x[112 + ch] = f0[ch * h * w + n];
                }
                x[142] = depth;
                x[157..160].copy_from_slice(&a0.to_array());
                mlp(wts, &x, &mut h1, &mut h2);
                for ch in 0..c {
                    let mut acc = f64::from(wts.b3[ch]);
                    for (o, hv) in h2.iter().enumerate() {
                        acc += f64::from(*hv) * f64::from(wts.w3[o * c + ch]);
                    }
                    out[(ch * d + i) * h * w + n] = acc as f32;
                }
            }
        }
    }
    out
}

/// Layers 1 and 2 (f64 accumulation) with their LeakyReLUs.
fn mlp(wts: &CvWeights, x: &[f32; MLP_IN], h1: &mut [f32; HIDDEN], h2: &mut [f32; HIDDEN]) {
    let mut acc = [0f64; HIDDEN];
    for (o, a) in acc.iter_mut().enumerate() {
        *a = f64::from(wts.b1[o]);
    }
    for (j, xv) in x.iter().enumerate() {
        let xv = f64::from(*xv);
        for (o, a) in acc.iter_mut().enumerate() {
            *a += xv * f64::from(wts.w1[j * HIDDEN + o]);
        }
    }
    for (o, v) in h1.iter_mut().enumerate() {
        *v = leaky(acc[o] as f32);
    }
    for (o, a) in acc.iter_mut().enumerate() {
        *a = f64::from(wts.b2[o]);
    }
    for (j, hv) in h1.iter().enumerate() {
        let hv = f64::from(*hv);
        for (o, a) in acc.iter_mut().enumerate() {
            *a += hv * f64::from(wts.w2[j * HIDDEN + o]);
        }
    }
    for (o, v) in h2.iter_mut().enumerate() {
        *v = leaky(acc[o] as f32);
    }
}

/// The pose rounded to f32 (as the reference holds it), widened back.
fn f32_pose(p: &[[f64; 4]; 4]) -> [[f64; 4]; 4] {
    p.map(|r| r.map(|v| f64::from(v as f32)))
}
