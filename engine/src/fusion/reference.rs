//! CPU f32 twins of the fusion stage (docs/design.md §5), written from the spec
//! and independent of the GPU kernels' shortcuts: the fusion twin runs every
//! view of a voxel (visible or not) with the attention mask and the −9000
//! pooling weights exactly as the reference code, from the unfolded model
//! weights.

use super::{level_scale, LogDepth, RccvDims};
use crate::error::{Error, Result};
use crate::model::{HostModel, Level};

/// Where a voxel projects in one view (§5.2–5.4).
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Projection {
    /// (g_x, g_y, g_z): normalised image coordinates (align_corners = true,
    /// ±∞ → −2) and the log-depth coordinate (−1 for z < 0, −FLT_MAX for z = 0).
    pub g: [f32; 3],
    /// Camera depth z̃.
    pub z: f32,
    /// |g_x| ≤ 1, |g_y| ≤ 1 and z̃ > 0.
    pub visible: bool,
}

/// Voxel centre (§5.1) in f32: `idx·r + origin` (a multiply, then an add).
pub fn voxel_position(idx: [i32; 3], voxel_size: f32, origin: [f32; 3]) -> [f32; 3] {
    [0, 1, 2].map(|a| idx[a] as f32 * voxel_size + origin[a])
}

/// Projects `pos` with the row-major 4×4 `m` (P = K4_s·T_w2c) at a feature
/// map of `h`×`w` (§5.2–5.4), g_z normalised with `ld`.
pub fn project(pos: [f32; 3], m: &[f32; 16], h: usize, w: usize, ld: LogDepth) -> Projection {
    let row =
        |r: usize| m[4 * r] * pos[0] + m[4 * r + 1] * pos[1] + m[4 * r + 2] * pos[2] + m[4 * r + 3];
    let (xt, yt, zt) = (row(0), row(1), row(2));
    let norm = |t: f32, n: usize| {
        let g = 2.0 * (t / zt) / (n - 1) as f32 - 1.0;
        if g.is_infinite() {
            -2.0
        } else {
            g
        }
    };
    let gx = norm(xt, w);
    let gy = norm(yt, h);
    let gz = if zt > 0.0 {
        2.0 * (zt.ln() - ld.ln_near) / ld.ln_range - 1.0
    } else if zt == 0.0 {
        f32::MIN
    } else {
        -1.0
    };
    Projection {
        g: [gx, gy, gz],
        z: zt,
        visible: zt > 0.0 && gx.abs() <= 1.0 && gy.abs() <= 1.0,
    }
}

/// Lower corner index and the two corner weights along one axis, 0 for
/// corners outside `[0, n)` (zero padding) and for non-finite positions.
fn axis(t: f32, n: usize) -> (i64, f32, f32) {
    // Non-finite or far outside: no corner is in range (NaN compares false).
    if t.is_nan() || t.abs() >= 1.0e8 {
        return (-2, 0.0, 0.0);
    }
    let f = t.floor();
    let i0 = f as i64;
    let fr = t - f;
    let inside = |i: i64| i >= 0 && i < n as i64;
    (
        i0,
        if inside(i0) { 1.0 - fr } else { 0.0 },
        if inside(i0 + 1) { fr } else { 0.0 },
    )
}

/// Trilinear sample φ [D + C] of view `v` of the compact RCCV (§5.5) at `g`:
/// `ray` is `[V][h][w][D]`, `ctx` `[V][D][h][w][C]` (engine/model/src/layout.rs).
/// The ray part uses the plane-constant shortcut φ\[0:D\] = bilinear(F_cr)·W_z.
pub fn sample(ray: &[f32], ctx: &[f32], v: usize, g: [f32; 3], dims: RccvDims) -> Vec<f32> {
    let RccvDims {
        h,
        w,
        depth,
        cv_channels: cvc,
    } = dims;
    let unnorm = |gc: f32, n: usize| ((gc + 1.0) * 0.5) * (n - 1) as f32;
    let (x0, wx0, wx1) = axis(unnorm(g[0], w), w);
    let (y0, wy0, wy1) = axis(unnorm(g[1], h), h);
    let (z0, wz0, wz1) = axis(unnorm(g[2], depth), depth);
    let xs = [(x0, wx0), (x0 + 1, wx1)];
    let ys = [(y0, wy0), (y0 + 1, wy1)];
    let zs = [(z0, wz0), (z0 + 1, wz1)];
    let ok = |i: i64, n: usize| i >= 0 && i < n as i64;
    let mut out = vec![0f32; depth + cvc];
    let wz = wz0 + wz1;
    for (d, od) in out.iter_mut().enumerate().take(depth) {
        let mut acc = 0f32;
        for &(y, wy) in &ys {
            for &(x, wx) in &xs {
                if ok(y, h) && ok(x, w) {
                    let at = crate::layout::ray_index(v, y as usize, x as usize, d, h, w, depth);
                    acc += wy * wx * ray[at];
                }
            }
        }
        *od = acc * wz;
    }
    for c in 0..cvc {
        let mut acc = 0f32;
        for &(z, wzz) in &zs {
            for &(y, wy) in &ys {
                for &(x, wx) in &xs {
                    if ok(z, depth) && ok(y, h) && ok(x, w) {
                        let at = crate::layout::ctx_index(
                            v, z as usize, y as usize, x as usize, c, h, w, depth, cvc,
                        );
                        acc += wzz * wy * wx * ctx[at];
                    }
                }
            }
        }
        out[depth + c] = acc;
    }
    out
}

/// One pre-norm encoder layer's weights, as stored (`[in, out]`).
#[derive(Clone, Debug)]
pub struct LayerWeights {
    pub norm1: (Vec<f32>, Vec<f32>),
    pub norm2: (Vec<f32>, Vec<f32>),
    pub in_proj: (Vec<f32>, Vec<f32>),
    pub out_proj: (Vec<f32>, Vec<f32>),
    pub fc1: (Vec<f32>, Vec<f32>),
    pub fc2: (Vec<f32>, Vec<f32>),
}

/// The fusion weights of one level (docs/design.md §8.3b), unmodified.
#[derive(Clone, Debug)]
pub struct FusionWeights {
    pub level: Level,
    pub cha: usize,
    pub heads: usize,
    /// D + C (the sampled vector); the depth MLP takes one more input.
    pub sample_width: usize,
    pub depth_mlp: (Vec<f32>, Vec<f32>),
    pub proj_tsdf: (Vec<f32>, Vec<f32>),
    pub layers: Vec<LayerWeights>,
    pub norm: (Vec<f32>, Vec<f32>),
}

impl FusionWeights {
    /// Reads `mv_fusion.{level}.*` and `layer_norms.{level}.*`.
    pub fn from_model(model: &HostModel, level: Level) -> Result<FusionWeights> {
        let cfg = model.config();
        let cha = cfg.cha(level);
        let heads = cfg.attn_heads;
        if heads == 0 {
            return Err(mean_mode_error());
        }
        let nin = cfg.depth_planes + cfg.cv_channels + 1;
        let get = |name: String, shape: &[usize]| -> Result<Vec<f32>> {
            Ok(model.get(&name, shape)?.data.clone())
        };
        let p = format!("mv_fusion.{level}");
        let pair = |prefix: &str,
                    wname: &str,
                    bname: &str,
                    inp: usize,
                    out: usize|
         -> Result<(Vec<f32>, Vec<f32>)> {
            Ok((
                get(format!("{prefix}.{wname}"), &[inp, out])?,
                get(format!("{prefix}.{bname}"), &[out])?,
            ))
        };
        let ln = |prefix: String| -> Result<(Vec<f32>, Vec<f32>)> {
            Ok((
                get(format!("{prefix}.weight"), &[cha])?,
                get(format!("{prefix}.bias"), &[cha])?,
            ))
        };
        let mut layers = Vec::new();
        for i in 0..cfg.attn_layers {
            let q = format!("{p}.transformer.encoder_layers.{i}");
            layers.push(LayerWeights {
                norm1: ln(format!("{q}.norm1"))?,
                norm2: ln(format!("{q}.norm2"))?,
                in_proj: pair(
                    &format!("{q}.attn"),
                    "in_proj_weight",
                    "in_proj_bias",
                    cha,
                    3 * cha,
                )?,
                out_proj: pair(&format!("{q}.attn.out_proj"), "weight", "bias", cha, cha)?,
                fc1: pair(&format!("{q}.mlp.fc1"), "weight", "bias", cha, 2 * cha)?,
                fc2: pair(&format!("{q}.mlp.fc2"), "weight", "bias", 2 * cha, cha)?,
            });
        }
        Ok(FusionWeights {
            level,
            cha,
            heads,
            sample_width: nin - 1,
            depth_mlp: pair(&format!("{p}.depth_mlp"), "weight", "bias", nin, cha)?,
            proj_tsdf: pair(&format!("{p}.proj_tsdf_mlp"), "weight", "bias", cha, 1)?,
            layers,
            norm: ln(format!("layer_norms.{level}"))?,
        })
    }
}

/// The error for attention-free models (docs/design.md §5.10), which this engine omits.
pub(crate) fn mean_mode_error() -> Error {
    Error::invalid(
        "fusion",
        "attn_heads = 0 selects the masked-mean fusion of docs/design.md §5.10, which is not \
         implemented: with the RCCV it yields D + C channels where the UNet input slot expects \
         cha, so the released code cannot run it either",
    )
}

/// `x·W + b` for a row-major `[n, inp]` input and `[inp, out]` weight.
pub fn linear(x: &[f32], inp: usize, w: &[f32], b: &[f32]) -> Vec<f32> {
    let out = b.len();
    let n = x.len() / inp;
    let mut y = Vec::with_capacity(n * out);
    for r in 0..n {
        let xr = &x[r * inp..(r + 1) * inp];
        for o in 0..out {
            let mut acc = 0f32;
            for (i, xv) in xr.iter().enumerate() {
                acc += xv * w[i * out + o];
            }
            y.push(acc + b[o]);
        }
    }
    y
}

/// LayerNorm over rows of width `g.len()` (eps 1e-5, biased variance).
pub fn layer_norm(x: &[f32], g: &[f32], b: &[f32]) -> Vec<f32> {
    let c = g.len();
    let mut y = Vec::with_capacity(x.len());
    for row in x.chunks(c) {
        let mean = row.iter().sum::<f32>() / c as f32;
        let var = row.iter().map(|v| (v - mean) * (v - mean)).sum::<f32>() / c as f32;
        let rstd = 1.0 / (var + 1e-5).sqrt();
        y.extend(
            row.iter()
                .enumerate()
                .map(|(i, v)| (v - mean) * rstd * g[i] + b[i]),
        );
    }
    y
}

/// Fusion of one voxel (§5.6–5.9) over all its `n` views: `phi` is `[n][D+C]`,
/// `z` the camera depths, `visible` the visibility. Returns the fused feature
/// after the level's LayerNorm `[cha]`.
pub fn fuse_voxel(wts: &FusionWeights, phi: &[Vec<f32>], z: &[f32], visible: &[bool]) -> Vec<f32> {
    let (n, cha, heads) = (phi.len(), wts.cha, wts.heads);
    let nin = wts.sample_width + 1;
    let mut x = Vec::with_capacity(n * nin);
    for v in 0..n {
        x.extend_from_slice(&phi[v]);
        x.push((z[v] - 1.85) / 0.85);
    }
    let mut hs = linear(&x, nin, &wts.depth_mlp.0, &wts.depth_mlp.1);
    let dh = cha / heads;
    let scale = 1.0 / (dh as f32).sqrt();
    for l in &wts.layers {
        let y = layer_norm(&hs, &l.norm1.0, &l.norm1.1);
        let qkv = linear(&y, cha, &l.in_proj.0, &l.in_proj.1);
        let mut att = vec![0f32; n * cha];
        for hd in 0..heads {
            for i in 0..n {
                let q = &qkv[i * 3 * cha + hd * dh..i * 3 * cha + (hd + 1) * dh];
                let mut s = vec![f32::NEG_INFINITY; n];
                for (j, sj) in s.iter_mut().enumerate() {
                    if visible[j] || i == j {
                        let k =
                            &qkv[j * 3 * cha + cha + hd * dh..j * 3 * cha + cha + (hd + 1) * dh];
                        *sj = q.iter().zip(k).map(|(a, b)| a * b).sum::<f32>() * scale;
                    }
                }
                let m = s.iter().cloned().fold(f32::NEG_INFINITY, f32::max);
                let e: Vec<f32> = s.iter().map(|v| (v - m).exp()).collect();
                let sum: f32 = e.iter().sum();
                for (j, ej) in e.iter().enumerate() {
                    let vv = &qkv
                        [j * 3 * cha + 2 * cha + hd * dh..j * 3 * cha + 2 * cha + (hd + 1) * dh];
                    for c in 0..dh {
                        att[i * cha + hd * dh + c] += ej / sum * vv[c];
                    }
                }
            }
        }
        let o = linear(&att, cha, &l.out_proj.0, &l.out_proj.1);
        for (hv, ov) in hs.iter_mut().zip(&o) {
            *hv += ov;
        }
        let y = layer_norm(&hs, &l.norm2.0, &l.norm2.1);
        let mut f = linear(&y, cha, &l.fc1.0, &l.fc1.1);
        for v in f.iter_mut() {
            *v = v.max(0.0);
        }
        let f = linear(&f, 2 * cha, &l.fc2.0, &l.fc2.1);
        for (hv, fv) in hs.iter_mut().zip(&f) {
            *hv += fv;
        }
    }
    let lam = linear(&hs, cha, &wts.proj_tsdf.0, &wts.proj_tsdf.1);
    // Softmax over the n views (invisible: −9000) and one extra zero slot.
    let wv: Vec<f32> = (0..n)
        .map(|v| if visible[v] { lam[v] } else { -9000.0 })
        .collect();
    let m = wv.iter().cloned().fold(0f32, f32::max);
    let e: Vec<f32> = wv.iter().map(|v| (v - m).exp()).collect();
    let sum = e.iter().sum::<f32>() + (-m).exp();
    let mut pooled = vec![0f32; cha];
    for v in 0..n {
        for c in 0..cha {
            pooled[c] += e[v] / sum * hs[v * cha + c];
        }
    }
    layer_norm(&pooled, &wts.norm.0, &wts.norm.1)
}

/// Whole-stage twin for a voxel set: visible-view counts `[N]` and fused
/// features `[N][cha]`. `mats` are the per-view P matrices (row-major).
#[allow(clippy::too_many_arguments)]
pub fn fuse(
    wts: &FusionWeights,
    coords: &[[i32; 3]],
    voxel_size: f32,
    origin: [f32; 3],
    mats: &[[f32; 16]],
    ray: &[f32],
    ctx: &[f32],
    dims: RccvDims,
    ld: LogDepth,
) -> (Vec<u32>, Vec<f32>) {
    let mut counts = Vec::with_capacity(coords.len());
    let mut out = Vec::with_capacity(coords.len() * wts.cha);
    for idx in coords {
        let pos = voxel_position(*idx, voxel_size, origin);
        let pr: Vec<Projection> = mats
            .iter()
            .map(|m| project(pos, m, dims.h, dims.w, ld))
            .collect();
        let phi: Vec<Vec<f32>> = pr
            .iter()
            .enumerate()
            .map(|(v, q)| sample(ray, ctx, v, q.g, dims))
            .collect();
        let z: Vec<f32> = pr.iter().map(|q| q.z).collect();
        let vis: Vec<bool> = pr.iter().map(|q| q.visible).collect();
        counts.push(vis.iter().filter(|v| **v).count() as u32);
        out.extend(fuse_voxel(wts, &phi, &z, &vis));
    }
    (counts, out)
}

/// The level's projection matrix P = K4_s·T_w2c (§0.3, §5.2) as the
/// reference builds it: T_w2c = T_c2w⁻¹ inverted in f64 and stored f32,
/// K (3×3) scaled in rows 0 and 1 by the level's 1/16, 1/8 or 1/4, then the
/// product in f32. `pose_c2w` is row-major 4×4 (camera-to-world).
pub fn view_matrix(k: [[f32; 3]; 3], pose_c2w: [[f32; 4]; 4], level: Level) -> Result<[f32; 16]> {
    let inv = invert4(pose_c2w.map(|r| r.map(f64::from)))
        .ok_or_else(|| Error::invalid("fusion view matrix", "camera pose is singular"))?;
    let t = inv.map(|r| r.map(|v| v as f32));
    let s = level_scale(level);
    let mut k4 = [[0f32; 4]; 4];
    for (r, row) in k4.iter_mut().enumerate() {
        for (c, v) in row.iter_mut().enumerate() {
            *v = if r < 3 && c < 3 {
                k[r][c]
            } else if r == c {
                1.0
            } else {
                0.0
            };
            if r < 2 {
                *v *= s;
            }
        }
    }
    let mut m = [0f32; 16];
    for r in 0..4 {
        for c in 0..4 {
            let mut acc = 0f32;
            for (j, krow) in k4[r].iter().enumerate() {
                acc += krow * t[j][c];
            }
            m[4 * r + c] = acc;
        }
    }
    Ok(m)
}

/// 4×4 inverse by Gauss–Jordan elimination with partial pivoting.
fn invert4(a: [[f64; 4]; 4]) -> Option<[[f64; 4]; 4]> {
    let mut m = a;
    let mut inv = [[0f64; 4]; 4];
    for (i, row) in inv.iter_mut().enumerate() {
        row[i] = 1.0;
    }
    for col in 0..4 {
        let piv = (col..4).max_by(|&x, &y| m[x][col].abs().total_cmp(&m[y][col].abs()))?;
        if m[piv][col].abs() < 1e-300 {
            return None;
        }
        m.swap(col, piv);
        inv.swap(col, piv);
        let d = m[col][col];
        for c in 0..4 {
            m[col][c] /= d;
            inv[col][c] /= d;
        }
        for r in 0..4 {
            if r != col {
                let f = m[r][col];
                if f != 0.0 {
                    for c in 0..4 {
                        m[r][c] -= f * m[col][c];
                        inv[r][c] -= f * inv[col][c];
                    }
                }
            }
        }
    }
    Some(inv)
}
