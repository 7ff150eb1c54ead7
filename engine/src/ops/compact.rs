//! Unordered compaction of positive elements (shaders/compact_positive.comp)
//! and an indirect gather over the survivors (shaders/gather_scale.comp).

use super::{check_storage, pipeline, record_cover, registry};
use crate::error::{Error, Result};
use crate::vk::{Binding, Context, DType, Dispatch, Graph, Tensor};
use std::sync::Arc;

#[repr(C)]
#[derive(Clone, Copy, Debug, bytemuck::Pod, bytemuck::Zeroable)]
pub struct CompactPush {
    pub n: u32,
}
const _: () = assert!(std::mem::size_of::<CompactPush>() == 4);

#[repr(C)]
#[derive(Clone, Copy, Debug, bytemuck::Pod, bytemuck::Zeroable)]
pub struct GatherPush {
    pub s: f32,
}
const _: () = assert!(std::mem::size_of::<GatherPush>() == 4);

/// Gather is exact up to one FP16 rounding of s·x.
pub const TOLERANCE: f64 = 4e-3;

/// Records: zero `count`, then write the indices of `x > 0` to `idx` (any
/// order) and their number to `count[0]`.
pub fn record_compact(
    g: &mut Graph,
    ctx: &Arc<Context>,
    label: &str,
    x: &Tensor,
    count: &Tensor,
    idx: &Tensor,
) -> Result<()> {
    check_storage(ctx, x)?;
    if count.dtype() != DType::U32 || idx.dtype() != DType::U32 || idx.numel() < x.numel() {
        return Err(Error::tensor(
            idx.name(),
            "count and idx must be u32; idx as long as x",
        ));
    }
    g.fill(&format!("{label}.zero"), Binding::from(count), 0)?;
    let bindings = [("X", x.into()), ("C", count.into()), ("I", idx.into())];
    let push = CompactPush {
        n: x.numel() as u32,
    };
    let n = x.numel() as u64;
    record_cover(
        g,
        ctx,
        label,
        &registry::COMPACT_POSITIVE,
        &bindings,
        &push,
        n,
    )
}

/// Workgroup size of the gather (what its indirect arguments must be sized for).
pub fn gather_group_size(ctx: &Arc<Context>) -> Result<u32> {
    Ok(pipeline::<GatherPush>(ctx, &registry::GATHER_SCALE, &[])?.workgroup_size()[0])
}

/// Records `y[i] = s·x[idx[i]]` for `i < count[0]`, with the given (indirect) size.
/// `groups[0]` receives the workgroup count the dispatch ran with.
#[allow(clippy::too_many_arguments)]
pub fn record_gather(
    g: &mut Graph,
    ctx: &Arc<Context>,
    label: &str,
    count: &Tensor,
    idx: &Tensor,
    x: &Tensor,
    s: f32,
    y: &Tensor,
    groups: &Tensor,
    dispatch: Dispatch,
) -> Result<()> {
    check_storage(ctx, x)?;
    check_storage(ctx, y)?;
    let p = pipeline::<GatherPush>(ctx, &registry::GATHER_SCALE, &[])?;
    g.dispatch(
        label,
        &p,
        &[
            ("C", count.into()),
            ("I", idx.into()),
            ("X", x.into()),
            ("Y", y.into()),
            ("G", groups.into()),
        ],
        &GatherPush { s },
        dispatch,
    )?;
    Ok(())
}

/// CPU twin: the survivors' scaled values, sorted (the GPU order is unspecified).
pub fn reference(x: &[f32], s: f32) -> Vec<f32> {
    let mut v: Vec<f32> = x.iter().filter(|v| **v > 0.0).map(|v| s * v).collect();
    v.sort_by(f32::total_cmp);
    v
}
