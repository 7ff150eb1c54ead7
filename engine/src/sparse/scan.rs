//! Order-preserving exclusive prefix sum of u32 items on the GPU
//! (shaders/sparse_scan_reduce.comp, shaders/sparse_scan_apply.comp):
//! stream compaction for pruning and ranks in occupancy bitmaps.
//!
//! Two passes over blocks of [`BLOCK`] items: block sums, then per block the
//! sum of the earlier blocks' sums plus a workgroup scan. The item count is
//! host-known ([`ScanLen::Fixed`]) or read from a GPU count
//! ([`ScanLen::Gpu`], dispatched indirectly).

use super::{Recorder, Rows, NONE};
use crate::error::{Error, Result};
use crate::ops::indirect::grid;
use crate::ops::{pipeline, registry};
use crate::vk::{DType, SpecValue, Tensor};

/// Items per workgroup (256 threads × 4).
pub const BLOCK: usize = 1024;

#[repr(C)]
#[derive(Clone, Copy, Debug, bytemuck::Pod, bytemuck::Zeroable)]
pub struct ReducePush {
    pub n_fixed: u32,
    pub count_index: u32,
    pub cap: u32,
}
const _: () = assert!(std::mem::size_of::<ReducePush>() == 12);

#[repr(C)]
#[derive(Clone, Copy, Debug, bytemuck::Pod, bytemuck::Zeroable)]
pub struct ApplyPush {
    pub n_fixed: u32,
    pub count_index: u32,
    pub cap: u32,
    pub total_index: u32,
}
const _: () = assert!(std::mem::size_of::<ApplyPush>() == 16);

/// Integer scan: exact.
pub const TOLERANCE: f64 = 0.0;

/// How many items a scan covers.
#[derive(Clone, Copy)]
pub enum ScanLen<'a> {
    /// A host-known count.
    Fixed(u32),
    /// `min(count[index], cap)`, known only on the GPU.
    Gpu {
        count: &'a Tensor,
        index: u32,
        cap: u32,
    },
}

/// Length of the block-sum scratch tensor for up to `cap` items.
pub fn sums_len(cap: usize) -> usize {
    cap.div_ceil(BLOCK).max(1)
}

/// Records `out[i] = Σ_{i' < i} f(data[i'])` for the items of `len` and
/// `totals[total_index] = Σ f(data)`, where f is the identity or, with
/// `popcount`, the number of set bits. `sums` is u32 scratch of at least
/// [`sums_len`] elements.
#[allow(clippy::too_many_arguments)]
pub fn record(
    r: &mut Recorder<'_>,
    name: &str,
    data: &Tensor,
    len: ScanLen<'_>,
    popcount: bool,
    sums: &Tensor,
    out: &Tensor,
    totals: &Tensor,
    total_index: u32,
) -> Result<()> {
    let (n_fixed, count, count_index, cap) = match len {
        ScanLen::Fixed(n) => (n, data, NONE, n),
        ScanLen::Gpu { count, index, cap } => (0, count, index, cap),
    };
    let max_items = n_fixed.max(cap) as usize;
    for (t, n) in [
        (data, max_items),
        (out, max_items),
        (sums, sums_len(max_items)),
        (totals, total_index as usize + 1),
        (count, 1),
    ] {
        if t.dtype() != DType::U32 || t.numel() < n {
            return Err(Error::tensor(
                t.name(),
                format!("scan `{name}` needs a u32 tensor of ≥ {n} elements"),
            ));
        }
    }
    let spec = [(0, SpecValue::Bool(popcount))];
    let reduce = pipeline::<ReducePush>(&r.ctx, &registry::SPARSE_SCAN_REDUCE, &spec)?;
    let apply = pipeline::<ApplyPush>(&r.ctx, &registry::SPARSE_SCAN_APPLY, &spec)?;
    let dispatch = match len {
        ScanLen::Fixed(n) => grid(sums_len(n as usize) as u64)?,
        ScanLen::Gpu { count, index, cap } => {
            r.indirect(Rows::new(count, index, cap), BLOCK as u32, 1)?
        }
    };
    let label = r.label(&format!("{name}.reduce"));
    r.g.dispatch(
        &label,
        &reduce,
        &[("C", count.into()), ("D", data.into()), ("S", sums.into())],
        &ReducePush {
            n_fixed,
            count_index,
            cap,
        },
        dispatch.clone(),
    )?;
    let label = r.label(&format!("{name}.apply"));
    r.g.dispatch(
        &label,
        &apply,
        &[
            ("C", count.into()),
            ("D", data.into()),
            ("S", sums.into()),
            ("O", out.into()),
            ("T", totals.into()),
        ],
        &ApplyPush {
            n_fixed,
            count_index,
            cap,
            total_index,
        },
        dispatch,
    )?;
    Ok(())
}

/// CPU twin: (exclusive scan, total).
pub fn reference(data: &[u32], popcount: bool) -> (Vec<u32>, u32) {
    let mut acc = 0u32;
    let mut out = Vec::with_capacity(data.len());
    for &v in data {
        out.push(acc);
        acc = acc.wrapping_add(if popcount { v.count_ones() } else { v });
    }
    (out, acc)
}
