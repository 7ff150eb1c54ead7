//! View-direction encoding (docs/design.md §3.4; shaders/view_encoding.comp),
//! written into channels `[coff, coff + 27)` of the view embedder's input.

use super::{check_storage, record_cover, registry};
use crate::error::{Error, Result};
use crate::vk::{Binding, Buffer, Context, Graph, Tensor};
use std::sync::Arc;

/// Channels of the encoding.
pub const CHANNELS: usize = 27;

#[repr(C)]
#[derive(Clone, Copy, Debug, bytemuck::Pod, bytemuck::Zeroable)]
pub struct ViewPush {
    pub h: u32,
    pub w: u32,
    pub coff: u32,
    pub mat_index: u32,
}
const _: () = assert!(std::mem::size_of::<ViewPush>() == 16);

/// sin/cos of arguments up to 8π in f32 plus one FP16 rounding.
pub const TOLERANCE_F16: (f64, f64) = (4e-3, 1e-3);

/// `M = R_c2w · K_s⁻¹` as three `[f32; 4]` rows (what the shader reads).
pub fn ray_matrix(pose_c2w: &[[f64; 4]; 4], k: &[[f64; 3]; 3], scale: f64) -> [[f32; 4]; 3] {
    let (fx, fy) = (k[0][0] * scale, k[1][1] * scale);
    let (cx, cy, skew) = (k[0][2] * scale, k[1][2] * scale, k[0][1] * scale);
    // K⁻¹ of an upper-triangular [[fx, s, cx], [0, fy, cy], [0, 0, 1]]
    let kinv = [
        [
            1.0 / fx,
            -skew / (fx * fy),
            (skew * cy - cx * fy) / (fx * fy),
        ],
        [0.0, 1.0 / fy, -cy / fy],
        [0.0, 0.0, 1.0],
    ];
    let mut m = [[0f32; 4]; 3];
    for (r, row) in m.iter_mut().enumerate() {
        for (c, v) in row.iter_mut().take(3).enumerate() {
            *v = (0..3).map(|j| pose_c2w[r][j] * kinv[j][c]).sum::<f64>() as f32;
        }
    }
    m
}

/// Records the encoding for a `[Ctot, h, w]` tensor, reading matrix
/// `mat_index` (3 rows of vec4) from `matrices`.
pub fn record(
    g: &mut Graph,
    ctx: &Arc<Context>,
    label: &str,
    matrices: &Arc<Buffer>,
    mat_index: u32,
    y: &Tensor,
    coff: usize,
) -> Result<()> {
    check_storage(ctx, y)?;
    let (ctot, h, w) = super::chw(y)?;
    if coff + CHANNELS > ctot {
        return Err(Error::tensor(
            y.name(),
            format!("no room for 27 channels at {coff}"),
        ));
    }
    let push = ViewPush {
        h: h as u32,
        w: w as u32,
        coff: coff as u32,
        mat_index,
    };
    let bytes = (u64::from(mat_index) + 1) * 48;
    let out = Binding::range(
        y.buffer(),
        (coff * h * w * y.dtype().size()) as u64,
        (CHANNELS * h * w * y.dtype().size()) as u64,
    );
    // The shader indexes from the tensor start; bind the whole prefix so the
    // declared write range covers exactly the encoding's channels.
    let out = Binding {
        offset: 0,
        size: Some(out.offset + out.size.unwrap_or(0)),
        ..out
    };
    let bindings = [
        ("M", Binding::range(matrices, 0, bytes).into()),
        ("Y", out.into()),
    ];
    let shader = &registry::VIEW_ENCODING;
    record_cover(g, ctx, label, shader, &bindings, &push, (h * w) as u64)
}

/// CPU twin for one pixel.
pub fn reference(m: &[[f32; 4]; 3], u: usize, v: usize) -> [f32; CHANNELS] {
    let q = [u as f32, v as f32, 1.0];
    let d: Vec<f32> = m
        .iter()
        .map(|r| r[0] * q[0] + r[1] * q[1] + r[2] * q[2])
        .collect();
    let n = (d[0] * d[0] + d[1] * d[1] + d[2] * d[2]).sqrt().max(1e-12);
    let e = [d[0] / n, d[1] / n, d[2] / n];
    let mut out = [0f32; CHANNELS];
    out[..3].copy_from_slice(&e);
    let mut f = std::f32::consts::PI;
    for k in 0..4 {
        for a in 0..3 {
            out[3 + 6 * k + a] = (f * e[a]).sin();
            out[3 + 6 * k + 3 + a] = (f * e[a]).cos();
        }
        f *= 2.0;
    }
    out
}
