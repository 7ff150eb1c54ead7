//! MaxPool2d(2, stride 1, no padding) (shaders/maxpool2.comp).

use super::{check_storage, pipeline, registry};
use crate::error::{Error, Result};
use crate::vk::{Access, Context, Dispatch, Graph, Tensor};
use std::sync::Arc;

#[repr(C)]
#[derive(Clone, Copy, Debug, bytemuck::Pod, bytemuck::Zeroable)]
pub struct PoolPush {
    pub c: u32,
    pub h: u32,
    pub w: u32,
    pub _pad: u32,
}
const _: () = assert!(std::mem::size_of::<PoolPush>() == 16);

/// A max is exact in any storage.
pub const TOLERANCE: f64 = 0.0;

const ACCESS: [Access; 2] = [Access::Read, Access::Write];

/// `x` `[C, H, W]` → `y` `[C, H-1, W-1]`.
pub fn record_max2(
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
    if h < 2 || w < 2 || y.shape() != [c, h - 1, w - 1] {
        return Err(Error::tensor(
            y.name(),
            format!(
                "expected [{c}, {}, {}]",
                h.saturating_sub(1),
                w.saturating_sub(1)
            ),
        ));
    }
    let p = pipeline::<PoolPush>(ctx, &registry::MAXPOOL2, &ACCESS, &[])?;
    let push = PoolPush {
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

/// CPU twin.
pub fn reference_max2(x: &[f32], c: usize, h: usize, w: usize) -> Vec<f32> {
    let (oh, ow) = (h - 1, w - 1);
    let mut out = Vec::with_capacity(c * oh * ow);
    for ch in 0..c {
        for y in 0..oh {
            for xx in 0..ow {
                let b = (ch * h + y) * w + xx;
                out.push(x[b].max(x[b + 1]).max(x[b + w]).max(x[b + w + 1]));
            }
        }
    }
    out
}
