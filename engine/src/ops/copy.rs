//! Vectorised copy (shaders/copy_vec4.comp); the memory-bandwidth benchmark.

use super::{check_storage, pipeline, registry};
use crate::error::{Error, Result};
use crate::vk::{Context, Dispatch, Graph, SpecValue, Tensor};
use std::sync::Arc;

#[repr(C)]
#[derive(Clone, Copy, Debug, bytemuck::Pod, bytemuck::Zeroable)]
pub struct CopyPush {
    pub n4: u32,
}
const _: () = assert!(std::mem::size_of::<CopyPush>() == 4);

/// A copy is exact.
pub const TOLERANCE: f64 = 0.0;

/// Copies `x` to `y`; both hold a multiple of 4 elements. `items` vectors per
/// thread and loop trip (specialization constant 0).
pub fn record(
    g: &mut Graph,
    ctx: &Arc<Context>,
    label: &str,
    x: &Tensor,
    y: &Tensor,
    items: u32,
) -> Result<()> {
    check_storage(ctx, x)?;
    check_storage(ctx, y)?;
    if x.numel() % 4 != 0 || y.numel() != x.numel() {
        return Err(Error::tensor(
            x.name(),
            "copy_vec4 needs equal sizes, a multiple of 4",
        ));
    }
    let items = items.max(1);
    let p = pipeline::<CopyPush>(ctx, &registry::COPY_VEC4, &[(0, SpecValue::U32(items))])?;
    let n4 = (x.numel() / 4) as u64;
    let groups = n4.div_ceil(256 * u64::from(items)).min(4096);
    g.dispatch(
        label,
        &p,
        &[("X", x.into()), ("Y", y.into())],
        &CopyPush { n4: n4 as u32 },
        Dispatch::Fixed([groups.max(1) as u32, 1, 1]),
    )?;
    Ok(())
}
