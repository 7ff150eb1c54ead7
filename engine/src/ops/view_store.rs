//! One view into a slot of a view store (shaders/view_store.comp): the
//! keyframe's RCCV, computed into a one-view scratch, lands in its slot of a
//! store kept as blocks of whole views ([`Tensor::views`]), with the slot
//! read on the GPU so the recorded graph serves every keyframe.

use super::{check_storage, pipeline, registry};
use crate::error::{Error, Result};
use crate::vk::{Binding, Bound, Context, Dispatch, Graph, Tensor, SEG_BUILDS};
use std::sync::Arc;

#[repr(C)]
#[derive(Clone, Copy, Debug, bytemuck::Pod, bytemuck::Zeroable)]
pub struct ViewStorePush {
    /// Vec4s per view.
    pub n4: u32,
    /// Views per block of the store.
    pub per_block: u32,
}
const _: () = assert!(std::mem::size_of::<ViewStorePush>() == 8);

/// A copy is exact.
pub const TOLERANCE: f64 = 0.0;

/// Views per block of a store: its block width over the view size, or all
/// of its views when it is one ordinary tensor.
pub fn views_per_block(store: &Tensor) -> usize {
    let views = store.shape().first().copied().unwrap_or(1).max(1);
    match store.blocks() {
        Some(b) => b.width / (store.numel() / views).max(1),
        None => views,
    }
}

/// Records the copy of `src` (one view: `store`'s shape without its first
/// axis) into view `slot[0]` of `store`. `slot` must hold a u32 below V.
pub fn record(
    g: &mut Graph,
    ctx: &Arc<Context>,
    label: &str,
    slot: Binding,
    src: &Tensor,
    store: &Tensor,
) -> Result<()> {
    check_storage(ctx, src)?;
    check_storage(ctx, store)?;
    let shape = store.shape();
    if shape.len() < 2 || src.shape() != &shape[1..] || src.numel() % 4 != 0 {
        return Err(Error::tensor(
            src.name(),
            format!(
                "a view of `{}` {shape:?} must have its shape without the first axis, \
                 a multiple of 4 elements; got {:?}",
                store.name(),
                src.shape()
            ),
        ));
    }
    // Built SEGMENTED only (4 and 8 bindings, vk::SEG_BUILDS): an ordinary
    // store is bound at every block binding (views_per_block = V keeps
    // block 0).
    let blocks = store.blocks().map_or(1, |b| b.count);
    let (shader, n) = if blocks <= SEG_BUILDS[0] {
        (&registry::VIEW_STORE, SEG_BUILDS[0])
    } else {
        (&registry::VIEW_STORE8, SEG_BUILDS[1])
    };
    let bindings = [
        ("Slot", slot.into()),
        ("Src", src.into()),
        ("dst", Bound::Each(store.block_bindings(n))),
    ];
    let p = pipeline::<ViewStorePush>(ctx, shader, &[])?;
    let n4 = (src.numel() / 4) as u64;
    g.dispatch(
        label,
        &p,
        &bindings,
        &ViewStorePush {
            n4: n4 as u32,
            per_block: views_per_block(store) as u32,
        },
        Dispatch::Fixed([n4.div_ceil(64).clamp(1, 4096) as u32, 1, 1]),
    )?;
    Ok(())
}

/// CPU twin: `store` (logical `[V, ...]` order) with view `v` replaced by `src`.
pub fn reference(store: &mut [f32], src: &[f32], v: usize) {
    let n = src.len();
    store[v * n..(v + 1) * n].copy_from_slice(src);
}
