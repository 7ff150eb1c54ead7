//! MaxPool2d(2, stride 1, no padding) (shaders/maxpool2.comp).

use super::{record_chw_map, registry};
use crate::error::Result;
use crate::vk::{Context, Graph, Tensor};
use std::sync::Arc;

/// A max is exact in any storage.
pub const TOLERANCE: f64 = 0.0;

/// `x` `[C, H, W]` → `y` `[C, H-1, W-1]`.
pub fn record_max2(
    g: &mut Graph,
    ctx: &Arc<Context>,
    label: &str,
    x: &Tensor,
    y: &Tensor,
) -> Result<()> {
    record_chw_map(g, ctx, label, &registry::MAXPOOL2, x, y, |c, h, w| {
        (h >= 2 && w >= 2).then(|| [c, h - 1, w - 1])
    })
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
