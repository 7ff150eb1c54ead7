//! Indirect dispatch arguments from a GPU-side count (shaders/indirect_args.comp).
//! The building block of every count-dependent stage: a node computes a count,
//! this writes `VkDispatchIndirectCommand`, the next node is dispatched with it.

use super::{pipeline, registry};
use crate::error::{Error, Result};
use crate::vk::{Binding, Buffer, BufferUsage, Context, DType, Dispatch, Graph, Tensor};
use std::sync::Arc;

#[repr(C)]
#[derive(Clone, Copy, Debug, bytemuck::Pod, bytemuck::Zeroable)]
pub struct IndirectPush {
    pub per_group: u32,
    pub count_index: u32,
}
const _: () = assert!(std::mem::size_of::<IndirectPush>() == 8);

/// A buffer for one `VkDispatchIndirectCommand`.
pub fn args_buffer(ctx: &Arc<Context>, name: &str) -> Result<Arc<Buffer>> {
    Ok(Arc::new(Buffer::new(ctx, name, 12, BufferUsage::INDIRECT)?))
}

/// Records a node writing `{ceil(count[count_index] / per_group), 1, 1}` to `args`.
pub fn record(
    g: &mut Graph,
    ctx: &Arc<Context>,
    label: &str,
    count: &Tensor,
    count_index: u32,
    per_group: u32,
    args: &Arc<Buffer>,
) -> Result<Dispatch> {
    if count.dtype() != DType::U32 || count.numel() <= count_index as usize {
        return Err(Error::tensor(
            count.name(),
            format!("needs a u32 at index {count_index}"),
        ));
    }
    let p = pipeline::<IndirectPush>(ctx, &registry::INDIRECT_ARGS, &[])?;
    g.dispatch(
        label,
        &p,
        &[
            ("C", count.into()),
            ("A", Binding::range(args, 0, 12).into()),
        ],
        &IndirectPush {
            per_group: per_group.max(1),
            count_index,
        },
        Dispatch::Fixed([1, 1, 1]),
    )?;
    Ok(Dispatch::Indirect {
        buffer: args.clone(),
        offset: 0,
    })
}

/// CPU twin.
pub fn reference(count: u32, per_group: u32) -> [u32; 3] {
    [count.div_ceil(per_group.max(1)).max(1), 1, 1]
}
