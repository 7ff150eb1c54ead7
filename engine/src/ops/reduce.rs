//! Sum of all elements into one f32 (shaders/reduce_sum.comp, two passes).

use super::{check_storage, pipeline, registry};
use crate::error::{Error, Result};
use crate::vk::{Context, DType, Dispatch, Graph, Tensor};
use std::sync::Arc;

#[repr(C)]
#[derive(Clone, Copy, Debug, bytemuck::Pod, bytemuck::Zeroable)]
pub struct ReducePush {
    pub n: u32,
}
const _: () = assert!(std::mem::size_of::<ReducePush>() == 4);

/// f32 accumulation in a different order than the CPU twin: relative error
/// ~n·2⁻²⁴ of the sum of magnitudes.
pub const TOLERANCE: f64 = 1e-4;

/// Partial-sum workgroups used by the first pass (the size of `partials`).
pub const MAX_PARTIALS: usize = 256;

/// Number of first-pass workgroups for `n` elements.
pub fn partials_for(n: usize) -> usize {
    n.div_ceil(256).clamp(1, MAX_PARTIALS)
}

/// Records `total[0] = Σ x`. `partials` is an f32 scratch tensor of at least
/// [`partials_for`]`(n)` elements.
pub fn record(
    g: &mut Graph,
    ctx: &Arc<Context>,
    label: &str,
    x: &Tensor,
    partials: &Tensor,
    total: &Tensor,
) -> Result<()> {
    check_storage(ctx, x)?;
    let n = x.numel();
    let groups = partials_for(n);
    if partials.dtype() != DType::F32 || partials.numel() < groups {
        return Err(Error::tensor(
            partials.name(),
            format!("needs ≥ {groups} f32 elements"),
        ));
    }
    if total.dtype() != DType::F32 || total.numel() < 1 {
        return Err(Error::tensor(total.name(), "needs 1 f32 element"));
    }
    let p1 = pipeline::<ReducePush>(ctx, &registry::REDUCE_SUM, &[])?;
    let p2 = pipeline::<ReducePush>(ctx, &registry::REDUCE_SUM_F32, &[])?;
    g.dispatch(
        &format!("{label}.partial"),
        &p1,
        &[("X", x.into()), ("O", partials.into())],
        &ReducePush { n: n as u32 },
        Dispatch::Fixed([groups as u32, 1, 1]),
    )?;
    g.dispatch(
        &format!("{label}.final"),
        &p2,
        &[("X", partials.into()), ("O", total.into())],
        &ReducePush { n: groups as u32 },
        Dispatch::Fixed([1, 1, 1]),
    )?;
    Ok(())
}

/// CPU twin (f64 accumulation).
pub fn reference(x: &[f32]) -> f32 {
    x.iter().map(|v| f64::from(*v)).sum::<f64>() as f32
}
