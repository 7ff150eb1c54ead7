//! Bilinear ×2 upsampling, align_corners = False (shaders/upsample2x.comp).

use super::{check_storage, pipeline, registry};
use crate::error::{Error, Result};
use crate::vk::{Access, Context, Dispatch, Graph, Tensor};
use std::sync::Arc;

#[repr(C)]
#[derive(Clone, Copy, Debug, bytemuck::Pod, bytemuck::Zeroable)]
pub struct UpPush {
    pub c: u32,
    pub h: u32,
    pub w: u32,
    pub _pad: u32,
}
const _: () = assert!(std::mem::size_of::<UpPush>() == 16);

/// Interpolation weights are exact; one FP16 output rounding.
pub const TOLERANCE_F16: (f64, f64) = (2e-3, 5e-4);

const ACCESS: [Access; 2] = [Access::Read, Access::Write];

/// `x` `[C, H, W]` → `y` `[C, 2H, 2W]`.
pub fn record_up2(
    g: &mut Graph,
    ctx: &Arc<Context>,
    label: &str,
    x: &Tensor,
    y: &Tensor,
) -> Result<()> {
    check_storage(ctx, x)?;
    check_storage(ctx, y)?;
    let [c, h, w] = *x.shape() else {
        return Err(Error::tensor(x.name(), "expected [C, H, W]"));
    };
    if y.shape() != [c, 2 * h, 2 * w] {
        return Err(Error::tensor(
            y.name(),
            format!("expected [{c}, {}, {}]", 2 * h, 2 * w),
        ));
    }
    let p = pipeline::<UpPush>(ctx, &registry::UPSAMPLE2X, &ACCESS, &[])?;
    let push = UpPush {
        c: c as u32,
        h: h as u32,
        w: w as u32,
        _pad: 0,
    };
    g.dispatch(
        label,
        &p,
        &[x.into(), y.into()],
        &push,
        Dispatch::cover(y.numel() as u64, p.workgroup_size()[0]),
    )?;
    Ok(())
}

/// CPU twin (MODEL.md §3.3 formula).
pub fn reference_up2(x: &[f32], c: usize, h: usize, w: usize) -> Vec<f32> {
    let idx = |o: usize, n: usize| {
        let s = ((o as f32 + 0.5) * 0.5 - 0.5).max(0.0);
        let i0 = s as usize;
        (i0, (i0 + 1).min(n - 1), s - i0 as f32)
    };
    let mut out = Vec::with_capacity(c * 4 * h * w);
    for ch in 0..c {
        for oy in 0..2 * h {
            let (y0, y1, ly) = idx(oy, h);
            for ox in 0..2 * w {
                let (x0, x1, lx) = idx(ox, w);
                let v = |y: usize, xx: usize| x[(ch * h + y) * w + xx];
                out.push(
                    (1.0 - ly) * ((1.0 - lx) * v(y0, x0) + lx * v(y0, x1))
                        + ly * ((1.0 - lx) * v(y1, x0) + lx * v(y1, x1)),
                );
            }
        }
    }
    out
}
