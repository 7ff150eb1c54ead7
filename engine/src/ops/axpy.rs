//! `z = a·x + y` (shaders/axpy.comp).

use super::{check_numel, check_storage, record_cover, registry};
use crate::error::Result;
use crate::vk::{Context, Graph, Tensor};
use std::sync::Arc;

/// Host mirror of the shader's push block.
#[repr(C)]
#[derive(Clone, Copy, Debug, bytemuck::Pod, bytemuck::Zeroable)]
pub struct AxpyPush {
    pub n: u32,
    pub a: f32,
}
const _: () = assert!(std::mem::size_of::<AxpyPush>() == 8);

/// One FP16 rounding of the result: |err| ≤ 2⁻¹¹·|z| ≤ 2⁻¹¹·max|z|; vs RMS
/// that is below 4e-3 for any non-degenerate input.
pub const TOLERANCE: f64 = 4e-3;

pub fn record(
    g: &mut Graph,
    ctx: &Arc<Context>,
    label: &str,
    a: f32,
    x: &Tensor,
    y: &Tensor,
    z: &Tensor,
) -> Result<()> {
    let n = x.numel();
    for t in [x, y, z] {
        check_storage(ctx, t)?;
        check_numel(t, n)?;
    }
    let bindings = [("X", x.into()), ("Y", y.into()), ("Z", z.into())];
    let push = AxpyPush { n: n as u32, a };
    record_cover(g, ctx, label, &registry::AXPY, &bindings, &push, n as u64)
}

/// CPU f32 twin.
pub fn reference(a: f32, x: &[f32], y: &[f32]) -> Vec<f32> {
    x.iter().zip(y).map(|(x, y)| a * x + y).collect()
}
