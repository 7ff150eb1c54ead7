//! Indirect dispatch arguments from a GPU-side count: the one builder of
//! every count-dependent stage (shaders/dispatch_args.comp). A node computes
//! a count, [`record`] (or an [`IndirectArgs`] set, which writes each
//! distinct request once) writes `VkDispatchIndirectCommand`, the next node
//! is dispatched with it.
//!
//! A request ([`Request`]) asks for `ceil(ceil(n / div) · mul / per_group)`
//! workgroups (at least one) for `n = min(count[index], cap)`, times
//! `groups_z` along z, and says how the kernel covers more than 65,535
//! workgroups along x ([`Cover`]): split into x · y (the kernel reads its
//! linear workgroup index, `WG_LINEAR` in shaders/dispatch.glsl) or clamped
//! (the kernel loops over the items with a grid stride). Chunked requests
//! ([`IndirectArgs::chunked`]) write one command per row chunk.

use super::{check_count, pipeline, registry};
use crate::error::{Error, Result};
use crate::vk::{Binding, Buffer, BufferUsage, Context, Dispatch, Graph, Tensor};
use std::ops::Range;
use std::sync::Arc;

/// Most workgroups along one dispatch axis that every device takes
/// (maxComputeWorkGroupCount's required minimum).
pub const MAX_GROUPS: u32 = 65_535;

/// Push block of shaders/dispatch_args.comp.
#[repr(C)]
#[derive(Clone, Copy, Debug, bytemuck::Pod, bytemuck::Zeroable)]
pub struct ArgsPush {
    pub count_index: u32,
    pub cap: u32,
    pub div: u32,
    pub mul: u32,
    pub per_group: u32,
    pub groups_z: u32,
    /// Commands written (one per row chunk; 1 = unchunked).
    pub chunks: u32,
    /// Rows per chunk (`u32::MAX` when unchunked).
    pub chunk_len: u32,
    /// Words between consecutive commands.
    pub slot_words: u32,
    /// 1: clamp x to [`MAX_GROUPS`] ([`Cover::GridStride`]); 0: split.
    pub grid_stride: u32,
}
const _: () = assert!(std::mem::size_of::<ArgsPush>() == 40);

/// How a kernel covers more than [`MAX_GROUPS`] workgroups along x.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Cover {
    /// Split into x · y; the kernel reads `WG_LINEAR` (shaders/dispatch.glsl).
    Split,
    /// At most [`MAX_GROUPS`] along x; the kernel loops with a grid stride.
    GridStride,
}

/// One indirect-dispatch request (see the module docs).
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct Request {
    pub index: u32,
    pub cap: u32,
    pub div: u32,
    pub mul: u32,
    pub per_group: u32,
    pub groups_z: u32,
    pub cover: Cover,
}

impl Request {
    /// `ceil(count[index] / per_group)` workgroups, split past [`MAX_GROUPS`].
    pub fn new(index: u32, per_group: u32) -> Request {
        Request {
            index,
            cap: u32::MAX,
            div: 1,
            mul: 1,
            per_group: per_group.max(1),
            groups_z: 1,
            cover: Cover::Split,
        }
    }
    /// Counts above `cap` are clamped to it.
    pub fn cap(self, cap: u32) -> Request {
        Request { cap, ..self }
    }
    /// `ceil(n / div) · mul` items instead of `n`.
    pub fn items(self, div: u32, mul: u32) -> Request {
        Request {
            div: div.max(1),
            mul: mul.max(1),
            ..self
        }
    }
    /// `groups_z` workgroups along z.
    pub fn z(self, groups_z: u32) -> Request {
        Request {
            groups_z: groups_z.max(1),
            ..self
        }
    }
    /// Clamped to [`MAX_GROUPS`] along x (the kernel grid-strides).
    pub fn grid_stride(self) -> Request {
        Request {
            cover: Cover::GridStride,
            ..self
        }
    }

    fn push(&self, chunks: u32, chunk_len: u32, slot_words: u32) -> ArgsPush {
        ArgsPush {
            count_index: self.index,
            cap: self.cap,
            div: self.div,
            mul: self.mul,
            per_group: self.per_group,
            groups_z: self.groups_z,
            chunks,
            chunk_len,
            slot_words,
            grid_stride: u32::from(self.cover == Cover::GridStride),
        }
    }
}

/// A buffer for one `VkDispatchIndirectCommand`.
pub fn args_buffer(ctx: &Arc<Context>, name: &str) -> Result<Arc<Buffer>> {
    Ok(Arc::new(Buffer::new(ctx, name, 12, BufferUsage::INDIRECT)?))
}

/// Records the node writing `chunks` commands of `req` into `args`,
/// `slot_words` words apart.
#[allow(clippy::too_many_arguments)]
fn record_node(
    g: &mut Graph,
    ctx: &Arc<Context>,
    label: &str,
    count: &Tensor,
    req: &Request,
    args: Binding,
    chunks: u32,
    chunk_len: u32,
    slot_words: u32,
) -> Result<()> {
    check_count(count, req.index)?;
    let p = pipeline::<ArgsPush>(ctx, &registry::DISPATCH_ARGS, &[])?;
    g.dispatch(
        label,
        &p,
        &[("C", count.into()), ("A", args.into())],
        &req.push(chunks, chunk_len, slot_words),
        Dispatch::Fixed([1, 1, 1]),
    )?;
    Ok(())
}

/// Records a node writing `req`'s command into `args` (one command) and
/// returns the dispatch that uses it.
pub fn record(
    g: &mut Graph,
    ctx: &Arc<Context>,
    label: &str,
    count: &Tensor,
    req: Request,
    args: &Arc<Buffer>,
) -> Result<Dispatch> {
    record_node(
        g,
        ctx,
        label,
        count,
        &req,
        Binding::range(args, 0, 12),
        1,
        u32::MAX,
        3,
    )?;
    Ok(Dispatch::Indirect {
        buffer: args.clone(),
        offset: 0,
    })
}

/// CPU twin: the command for count `n`, and with `chunk` = (c, len) that of
/// row chunk c of `len` rows (a chunk after the first with no rows has no
/// workgroups).
pub fn reference(n: u32, req: &Request, chunk: Option<(u32, u32)>) -> [u32; 3] {
    let total = n.min(req.cap);
    let (c, len) = chunk.unwrap_or((0, u32::MAX));
    let base = c.saturating_mul(len);
    let rows = (total - total.min(base)).min(len);
    let items = rows.div_ceil(req.div.max(1)) * req.mul.max(1);
    let mut groups = items.div_ceil(req.per_group.max(1));
    if c == 0 {
        groups = groups.max(1);
    }
    let z = req.groups_z.max(1);
    match req.cover {
        Cover::GridStride => [groups.min(MAX_GROUPS), u32::from(groups > 0), z],
        Cover::Split => {
            let gy = groups.div_ceil(MAX_GROUPS).max(1);
            [groups.div_ceil(gy), if groups == 0 { 0 } else { gy }, z]
        }
    }
}

/// Slots for indirect commands in one buffer, each at the device's
/// storage-buffer offset alignment (each is bound on its own).
pub struct ArgsPool {
    buf: Arc<Buffer>,
    stride: u64,
    slots: u32,
}

impl ArgsPool {
    pub fn new(ctx: &Arc<Context>, name: &str, slots: u32) -> Result<ArgsPool> {
        let stride = ctx
            .info()
            .limits
            .min_storage_buffer_offset_alignment
            .max(16);
        let buf = Buffer::new(ctx, name, stride * u64::from(slots), BufferUsage::INDIRECT)?;
        Ok(ArgsPool {
            buf: Arc::new(buf),
            stride,
            slots,
        })
    }
}

#[derive(Clone, Copy, PartialEq, Eq)]
struct ArgsKey {
    count: usize,
    req: Request,
    chunks: u32,
    chunk_len: u32,
}

/// The indirect arguments of one recording: each distinct (count element,
/// request) is written by one node, in a slot of an [`ArgsPool`] (chunked
/// requests in a buffer of their own), and reused by later dispatches. The
/// count must not change between the first request and the dispatches that
/// use it.
pub struct IndirectArgs<'p> {
    pool: &'p ArgsPool,
    used: Vec<(ArgsKey, u32)>,
    chunked: Vec<(ArgsKey, Arc<Buffer>)>,
}

impl<'p> IndirectArgs<'p> {
    pub fn new(pool: &'p ArgsPool) -> IndirectArgs<'p> {
        IndirectArgs {
            pool,
            used: Vec::new(),
            chunked: Vec::new(),
        }
    }

    fn key(count: &Tensor, req: &Request, chunks: u32, chunk_len: u32) -> Result<ArgsKey> {
        check_count(count, req.index)?;
        Ok(ArgsKey {
            count: Arc::as_ptr(count.buffer()) as usize,
            req: *req,
            chunks,
            chunk_len,
        })
    }

    /// The dispatch of `req` on `count`, recording its node (labelled
    /// `label`) the first time. More distinct requests than the pool's
    /// slots is [`Error::Graph`] naming `graph`.
    pub fn dispatch(
        &mut self,
        g: &mut Graph,
        ctx: &Arc<Context>,
        label: &str,
        count: &Tensor,
        req: Request,
    ) -> Result<Dispatch> {
        let key = Self::key(count, &req, 1, u32::MAX)?;
        if let Some((_, slot)) = self.used.iter().find(|(k, _)| *k == key) {
            return Ok(self.slot_dispatch(*slot));
        }
        let slot = self.used.len() as u32;
        if slot >= self.pool.slots {
            return Err(Error::Graph {
                graph: g.name().to_string(),
                node: label.to_string(),
                reason: format!("more than {} indirect argument slots", self.pool.slots),
            });
        }
        let at = Binding::range(&self.pool.buf, u64::from(slot) * self.pool.stride, 12);
        let words = (self.pool.stride / 4) as u32;
        record_node(g, ctx, label, count, &req, at, 1, u32::MAX, words)?;
        self.used.push((key, slot));
        Ok(self.slot_dispatch(slot))
    }

    /// `req` split into row chunks of `chunk_len` rows (rows = the `n`
    /// before `div`; a multiple of `req.div`): one dispatch per chunk, chunk
    /// c over rows `[c·chunk_len, (c+1)·chunk_len)`, returned with its row
    /// range. One node writes every chunk's command (once per distinct
    /// request); chunks past the count get no workgroups. One chunk is
    /// [`IndirectArgs::dispatch`] over rows `0..u32::MAX`.
    pub fn chunked(
        &mut self,
        g: &mut Graph,
        ctx: &Arc<Context>,
        label: &str,
        count: &Tensor,
        req: Request,
        chunk_len: u32,
    ) -> Result<Vec<(Dispatch, Range<u32>)>> {
        let chunk_len = chunk_len.max(req.div).next_multiple_of(req.div);
        let chunks = req.cap.div_ceil(chunk_len).max(1);
        if chunks == 1 {
            let d = self.dispatch(g, ctx, label, count, req)?;
            return Ok(vec![(d, 0..u32::MAX)]);
        }
        let key = Self::key(count, &req, chunks, chunk_len)?;
        let stride = self.pool.stride;
        let dispatches = |buf: &Arc<Buffer>| -> Vec<(Dispatch, Range<u32>)> {
            (0..chunks)
                .map(|c| {
                    let d = Dispatch::Indirect {
                        buffer: buf.clone(),
                        offset: u64::from(c) * stride,
                    };
                    let row0 = c * chunk_len;
                    (d, row0..row0.saturating_add(chunk_len))
                })
                .collect()
        };
        if let Some((_, buf)) = self.chunked.iter().find(|(k, _)| *k == key) {
            return Ok(dispatches(buf));
        }
        let bytes = stride * u64::from(chunks);
        let buf = Arc::new(Buffer::new(ctx, label, bytes, BufferUsage::INDIRECT)?);
        let words = (stride / 4) as u32;
        record_node(
            g,
            ctx,
            label,
            count,
            &req,
            Binding::whole(&buf),
            chunks,
            chunk_len,
            words,
        )?;
        let out = dispatches(&buf);
        self.chunked.push((key, buf));
        Ok(out)
    }

    fn slot_dispatch(&self, slot: u32) -> Dispatch {
        Dispatch::Indirect {
            buffer: self.pool.buf.clone(),
            offset: u64::from(slot) * self.pool.stride,
        }
    }
}

/// A fixed dispatch of `groups` workgroups as a 2D grid (the kernels read
/// `WG_LINEAR`); more than [`MAX_GROUPS`]² is an error.
pub fn grid(groups: u64) -> Result<Dispatch> {
    let groups = groups.max(1);
    let max = u64::from(MAX_GROUPS);
    let gy = groups.div_ceil(max);
    if gy > max {
        return Err(Error::invalid(
            "2D dispatch",
            format!("{groups} workgroups exceed {MAX_GROUPS}²"),
        ));
    }
    Ok(Dispatch::Fixed([groups.div_ceil(gy) as u32, gy as u32, 1]))
}
