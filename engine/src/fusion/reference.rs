//! CPU f32 twins of the fusion stage (docs/design.md §5), written from the spec
//! and independent of the GPU kernels' shortcuts: the fusion twin runs every
//! view of a voxel (visible or not) with the attention mask and the −9000
//! pooling weights exactly as the reference code, from the unfolded model
//! weights.

use super::{FusionWeights, LogDepth, RccvDims};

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
