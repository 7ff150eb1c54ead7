//! `y = x · s / total[0]` with `total` computed on the GPU (shaders/scale_by_sum.comp).

use super::{check_numel, check_storage, record_cover, registry};
use crate::error::Result;
use crate::vk::{Context, Graph, Tensor};
use std::sync::Arc;

#[repr(C)]
#[derive(Clone, Copy, Debug, bytemuck::Pod, bytemuck::Zeroable)]
pub struct ScalePush {
    pub n: u32,
    pub s: f32,
}
const _: () = assert!(std::mem::size_of::<ScalePush>() == 8);

/// One FP16 rounding of the output (see axpy).
pub const TOLERANCE: f64 = 4e-3;

pub fn record(
    g: &mut Graph,
    ctx: &Arc<Context>,
    label: &str,
    x: &Tensor,
    total: &Tensor,
    s: f32,
    y: &Tensor,
) -> Result<()> {
    let n = x.numel();
    check_storage(ctx, x)?;
    check_storage(ctx, y)?;
    check_numel(y, n)?;
    let bindings = [("X", x.into()), ("T", total.into()), ("Y", y.into())];
    let push = ScalePush { n: n as u32, s };
    record_cover(
        g,
        ctx,
        label,
        &registry::SCALE_BY_SUM,
        &bindings,
        &push,
        n as u64,
    )
}

/// CPU twin.
pub fn reference(x: &[f32], total: f32, s: f32) -> Vec<f32> {
    let k = if total != 0.0 { s / total } else { 0.0 };
    x.iter().map(|v| v * k).collect()
}
