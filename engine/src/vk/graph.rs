//! Command graphs: plain data, compiled once into a recorded command buffer
//! that is submitted many times.
//!
//! A node is a dispatch (pipeline, bindings by name, push constants, fixed
//! or indirect size, label) or a transfer (fill, copy). Every buffer access
//! is declared by the node (a dispatch's binding accesses are its shader's
//! qualifiers, from the pipeline's reflection), and the barriers are
//! derived from those declarations at compile time: a barrier is recorded only
//! before a node that reads what an earlier node wrote (RAW), writes what an
//! earlier node wrote (WAW) or overwrites what an earlier node still reads
//! (WAR), restricted to the overlapping byte ranges. Independent nodes run
//! back to back without barriers.
//!
//! Transients: a tensor made by [`Graph::transient_rows`] belongs to the
//! graph and has no memory of its own. At compile time its lifetime is the
//! span of nodes from its first use to its last; the graph packs all its
//! transients into one arena so that two whose lifetimes overlap never
//! share a byte ([`pack`]), binds each at its offset, and zero-fills each
//! right before its first use (so a run sees it as a fresh zeroed tensor).
//! The planner keys a transient's accesses by the arena's memory, so a
//! transient that reuses another's bytes waits for the other's last
//! access (a global memory barrier, as aliased resources need).

use super::buffer::{Arena, Buffer, DType, Tensor};
use super::context::Context;
use super::conv::{self, map_oom};
use super::pipeline::Pipeline;
use super::policy::BatchPlanner;
use super::shader::{BindingKind, TexelFormat};
use super::Access;
use crate::error::{Error, Result};
use ash::vk::{self, Handle};
use std::collections::HashMap;
use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::Arc;
use std::time::Instant;

/// A buffer range bound to one descriptor of a shader binding.
#[derive(Clone)]
pub struct Binding {
    pub buffer: Arc<Buffer>,
    pub offset: u64,
    /// Bytes from `offset`; `None` = to the end of the buffer.
    pub size: Option<u64>,
}

impl Binding {
    pub fn whole(buffer: &Arc<Buffer>) -> Binding {
        Binding {
            buffer: buffer.clone(),
            offset: 0,
            size: None,
        }
    }
    pub fn range(buffer: &Arc<Buffer>, offset: u64, size: u64) -> Binding {
        Binding {
            buffer: buffer.clone(),
            offset,
            size: Some(size),
        }
    }
    fn bytes(&self) -> u64 {
        self.size
            .unwrap_or_else(|| self.buffer.size().saturating_sub(self.offset))
    }
}

impl From<&Tensor> for Binding {
    fn from(t: &Tensor) -> Binding {
        if t.blocks().is_some() {
            // Larger than one descriptor: `dispatch` rejects it unless the
            // shader takes `block_bindings()`.
            return Binding::whole(t.buffer());
        }
        Binding {
            buffer: t.buffer().clone(),
            offset: 0,
            size: Some(t.bytes().max(4).next_multiple_of(4).min(t.buffer().size())),
        }
    }
}

/// What a dispatch binds to one named shader binding: a buffer range for
/// each of its descriptors.
#[derive(Clone)]
pub enum Bound {
    One(Binding),
    /// One range per descriptor of an array of blocks or a column-blocked
    /// binding (shaders/seg.glsl).
    Each(Vec<Binding>),
}

impl Bound {
    fn descriptors(&self) -> &[Binding] {
        match self {
            Bound::One(b) => std::slice::from_ref(b),
            Bound::Each(v) => v,
        }
    }
}

impl From<Binding> for Bound {
    fn from(b: Binding) -> Bound {
        Bound::One(b)
    }
}

impl From<&Tensor> for Bound {
    fn from(t: &Tensor) -> Bound {
        Bound::One(t.into())
    }
}

impl From<Vec<Binding>> for Bound {
    fn from(v: Vec<Binding>) -> Bound {
        Bound::Each(v)
    }
}

/// The bindings of a dispatch by shader binding name (the block name of
/// the GLSL declaration, see [`super::shader::ReflectedBinding::name`]),
/// in any order: `&[("X", x.into()), ("Y", y.into())]`.
pub type Named<'a> = [(&'a str, Bound)];

/// How many workgroups a dispatch runs.
#[derive(Clone)]
pub enum Dispatch {
    Fixed([u32; 3]),
    /// `VkDispatchIndirectCommand` (3 × u32) at `offset`, written by an earlier node.
    Indirect {
        buffer: Arc<Buffer>,
        offset: u64,
    },
}

impl Dispatch {
    /// Enough workgroups of `wg` threads to cover `n` items along x.
    pub fn cover(n: u64, wg: u32) -> Dispatch {
        Dispatch::Fixed([n.div_ceil(u64::from(wg.max(1))).max(1) as u32, 1, 1])
    }
}

enum NodeKind {
    Dispatch {
        pipeline: Arc<Pipeline>,
        bindings: Vec<Binding>,
        push: Vec<u8>,
        dispatch: Dispatch,
    },
    Fill {
        target: Binding,
        value: u32,
    },
    Copy {
        src: Binding,
        dst: Binding,
    },
}

struct Node {
    label: String,
    kind: NodeKind,
}

/// A graph under construction.
pub struct Graph {
    name: String,
    nodes: Vec<Node>,
    skip_barriers: bool,
    /// Tells its transients from other graphs'.
    id: u64,
    /// Its transients ([`Graph::transient_rows`]), in creation order.
    transients: Vec<Arc<Buffer>>,
}

static NEXT_GRAPH: AtomicU64 = AtomicU64::new(1);

/// Per-node GPU time from timestamp queries.
#[derive(Clone, Debug)]
pub struct NodeTiming {
    pub label: String,
    pub nanos: f64,
}

impl Graph {
    pub fn new(name: &str) -> Graph {
        Graph {
            name: name.to_string(),
            nodes: Vec::new(),
            skip_barriers: false,
            id: NEXT_GRAPH.fetch_add(1, Ordering::Relaxed),
            transients: Vec::new(),
        }
    }

    /// A `[rows, cols]` tensor of `dtype` laid out as [`Tensor::rows`]
    /// lays it out (column-blocked past one descriptor) that belongs to
    /// this graph: its memory is shared by lifetime with the graph's other
    /// transients, it reads as zeros at its first use in each run, the host
    /// cannot read or write it, and only this graph may use it (see the
    /// module docs).
    pub fn transient_rows(
        &mut self,
        ctx: &Arc<Context>,
        name: &str,
        rows: usize,
        cols: usize,
        dtype: DType,
    ) -> Result<Tensor> {
        let t = Tensor::transient_rows(ctx, name, rows, cols, dtype, self.id)?;
        Ok(self.own(t))
    }

    /// A transient ([`Graph::transient_rows`]) of any shape within the
    /// device's maxStorageBufferRange (not column-blocked).
    pub fn transient(
        &mut self,
        ctx: &Arc<Context>,
        name: &str,
        shape: &[usize],
        dtype: DType,
    ) -> Result<Tensor> {
        let t = Tensor::transient(ctx, name, shape, dtype, self.id)?;
        Ok(self.own(t))
    }

    /// `t`, listed among the graph's transients.
    fn own(&mut self, t: Tensor) -> Tensor {
        self.transients.push(t.buffer().clone());
        t
    }

    /// Records no derived barriers, and runs as one submission (so no fence
    /// wait between nodes hides a hazard). Only for the test proving that
    /// synchronization validation catches the hazards the derivation removes.
    #[doc(hidden)]
    pub fn without_derived_barriers(mut self) -> Self {
        self.skip_barriers = true;
        self
    }

    pub fn len(&self) -> usize {
        self.nodes.len()
    }
    pub fn is_empty(&self) -> bool {
        self.nodes.is_empty()
    }
    /// The nodes' labels in recording order (what a plan recorded).
    pub fn labels(&self) -> impl Iterator<Item = &str> {
        self.nodes.iter().map(|n| n.label.as_str())
    }

    fn err(&self, node: &str, reason: impl Into<String>) -> Error {
        Error::Graph {
            graph: self.name.clone(),
            node: node.to_string(),
            reason: reason.into(),
        }
    }

    /// Adds a dispatch. Every binding of the shader is bound by name, once;
    /// an unknown, missing or repeated name, or the wrong number of
    /// descriptors, is [`Error::InterfaceMismatch`]. `push` must be the host
    /// mirror of the shader's push block (its size was checked when the
    /// pipeline was created).
    /// The graph's name (its command buffer's label).
    pub fn name(&self) -> &str {
        &self.name
    }

    pub fn dispatch<P: bytemuck::Pod>(
        &mut self,
        label: &str,
        pipeline: &Arc<Pipeline>,
        bindings: &Named<'_>,
        push: &P,
        dispatch: Dispatch,
    ) -> Result<&mut Self> {
        let bindings = self.resolve(label, pipeline, bindings)?;
        let push = bytemuck::bytes_of(push).to_vec();
        self.dispatch_bytes(label, pipeline, bindings, push, dispatch)
    }

    /// The descriptors of `named` in the order of the pipeline's bindings.
    fn resolve(&self, label: &str, pipeline: &Pipeline, named: &Named<'_>) -> Result<Vec<Binding>> {
        let r = pipeline.reflection();
        let mismatch = |reason: String| Error::InterfaceMismatch {
            pipeline: pipeline.label().to_string(),
            reason: format!("graph `{}`, node `{label}`: {reason}", self.name),
        };
        for (i, (name, _)) in named.iter().enumerate() {
            if !r.bindings.iter().any(|b| b.name == *name) {
                let known: Vec<&str> = r.bindings.iter().map(|b| b.name.as_str()).collect();
                return Err(mismatch(format!(
                    "the shader has no binding `{name}` (it has {})",
                    known.join(", ")
                )));
            }
            if named[..i].iter().any(|(n, _)| n == name) {
                return Err(mismatch(format!("binding `{name}` is bound twice")));
            }
        }
        let mut out = Vec::with_capacity(pipeline.descriptor_count());
        for b in &r.bindings {
            let Some((_, bound)) = named.iter().find(|(n, _)| *n == b.name) else {
                return Err(mismatch(format!("binding `{}` is not bound", b.name)));
            };
            let d = bound.descriptors();
            if d.len() != b.count as usize {
                return Err(mismatch(format!(
                    "binding `{}` takes {} descriptors, got {}",
                    b.name,
                    b.count,
                    d.len()
                )));
            }
            out.extend_from_slice(d);
        }
        Ok(out)
    }

    /// A dispatch of `bindings` ([`Graph::resolve`]: one per descriptor,
    /// in binding order).
    fn dispatch_bytes(
        &mut self,
        label: &str,
        pipeline: &Arc<Pipeline>,
        bindings: Vec<Binding>,
        push: Vec<u8>,
        dispatch: Dispatch,
    ) -> Result<&mut Self> {
        if push.len() != pipeline.push_bytes() as usize {
            return Err(self.err(
                label,
                format!(
                    "push constants are {} bytes, pipeline `{}` expects {}",
                    push.len(),
                    pipeline.label(),
                    pipeline.push_bytes()
                ),
            ));
        }
        for (b, rb) in bindings.iter().zip(pipeline.descriptors()) {
            let (i, kind) = (&rb.name, rb.kind);
            let info = b.buffer.context().info();
            let align = info.limits.min_storage_buffer_offset_alignment.max(1);
            if kind == BindingKind::Storage && b.offset % align != 0 {
                return Err(self.err(
                    label,
                    format!(
                        "binding `{i}` offset {} is not a multiple of minStorageBufferOffsetAlignment ({align})",
                        b.offset
                    ),
                ));
            }
            if kind == BindingKind::Uniform {
                let max = u64::from(info.limits.max_uniform_buffer_range);
                let align = info.limits.min_uniform_buffer_offset_alignment.max(1);
                if b.bytes() > max || b.offset % align != 0 {
                    return Err(self.err(
                        label,
                        format!(
                            "uniform binding `{i}` (`{}`): {} bytes at offset {}; the limits are \
                             maxUniformBufferRange {max} and minUniformBufferOffsetAlignment {align}",
                            b.buffer.name(),
                            b.bytes(),
                            b.offset,
                        ),
                    ));
                }
            }
            if let BindingKind::Texel(f) = kind {
                let max = u64::from(info.limits.max_texel_buffer_elements);
                let align = info.limits.min_texel_buffer_offset_alignment.max(1);
                if b.bytes() / f.bytes() > max || b.offset % align != 0 {
                    return Err(self.err(
                        label,
                        format!(
                            "texel binding `{i}` (`{}`): {} texels of {} bytes at offset {}; the \
                             limits are maxTexelBufferElements {max} and \
                             minTexelBufferOffsetAlignment {align}",
                            b.buffer.name(),
                            b.bytes() / f.bytes(),
                            f.bytes(),
                            b.offset,
                        ),
                    ));
                }
            }
            let max = u64::from(info.limits.max_storage_buffer_range);
            if !matches!(kind, BindingKind::Texel(_)) && b.bytes() > max {
                return Err(self.err(
                    label,
                    format!(
                        "binding `{i}` (`{}`): {} bytes exceed maxStorageBufferRange ({max}); \
                         a column-blocked tensor needs a block-aware shader",
                        b.buffer.name(),
                        b.bytes(),
                    ),
                ));
            }
            if b.offset + b.bytes() > b.buffer.size() || b.bytes() == 0 {
                return Err(self.err(
                    label,
                    format!(
                        "binding `{i}` (`{}`): range {}+{} outside buffer of {} bytes",
                        b.buffer.name(),
                        b.offset,
                        b.bytes(),
                        b.buffer.size()
                    ),
                ));
            }
        }
        match &dispatch {
            Dispatch::Fixed(g) => {
                // maxComputeWorkGroupCount is at least 65535 per axis on every
                // conformant driver; larger grids are split by the caller.
                if g.contains(&0) || g.iter().any(|&v| v > 65535) {
                    return Err(self.err(label, format!("invalid workgroup count {g:?}")));
                }
            }
            Dispatch::Indirect { buffer, offset } => {
                if !buffer.is_indirect() {
                    return Err(self.err(
                        label,
                        format!(
                            "buffer `{}` was not created with BufferUsage::INDIRECT",
                            buffer.name()
                        ),
                    ));
                }
                if offset % 4 != 0 || offset + 12 > buffer.size() {
                    return Err(self.err(label, format!("indirect offset {offset} invalid")));
                }
            }
        }
        self.nodes.push(Node {
            label: label.to_string(),
            kind: NodeKind::Dispatch {
                pipeline: pipeline.clone(),
                bindings,
                push,
                dispatch,
            },
        });
        Ok(self)
    }

    /// Fills a range with a 32-bit value (`vkCmdFillBuffer`).
    pub fn fill(&mut self, label: &str, target: Binding, value: u32) -> Result<&mut Self> {
        if target.offset % 4 != 0
            || target.bytes() % 4 != 0
            || target.offset + target.bytes() > target.buffer.size()
        {
            return Err(self.err(
                label,
                "fill range must be 4-byte aligned and inside the buffer",
            ));
        }
        self.nodes.push(Node {
            label: label.to_string(),
            kind: NodeKind::Fill { target, value },
        });
        Ok(self)
    }

    /// Copies `src` into `dst` (same byte count).
    pub fn copy(&mut self, label: &str, src: Binding, dst: Binding) -> Result<&mut Self> {
        if src.bytes() != dst.bytes() || dst.offset + dst.bytes() > dst.buffer.size() {
            return Err(self.err(label, "copy ranges differ in size or exceed the buffer"));
        }
        self.nodes.push(Node {
            label: label.to_string(),
            kind: NodeKind::Copy { src, dst },
        });
        Ok(self)
    }

    /// Graph `name` as `record` records it, compiled: a stage's own graph.
    pub fn recorded(
        ctx: &Arc<Context>,
        name: &str,
        record: impl FnOnce(&mut Graph) -> Result<()>,
    ) -> Result<CompiledGraph> {
        let mut g = Graph::new(name);
        record(&mut g)?;
        g.compile(ctx)
    }

    /// Derives the barriers and records the command buffer (after placing
    /// the transients).
    pub fn compile(mut self, ctx: &Arc<Context>) -> Result<CompiledGraph> {
        self.place_transients(ctx)?;
        CompiledGraph::record(ctx, self)
    }

    /// Every buffer a node accesses.
    fn node_buffers(node: &Node) -> Vec<&Arc<Buffer>> {
        match &node.kind {
            NodeKind::Dispatch {
                bindings, dispatch, ..
            } => {
                let mut v: Vec<&Arc<Buffer>> = bindings.iter().map(|b| &b.buffer).collect();
                if let Dispatch::Indirect { buffer, .. } = dispatch {
                    v.push(buffer);
                }
                v
            }
            NodeKind::Fill { target, .. } => vec![&target.buffer],
            NodeKind::Copy { src, dst } => vec![&src.buffer, &dst.buffer],
        }
    }

    /// The node span of each of the graph's transients that a node uses
    /// (index into `transients`, first node, last node); a transient of
    /// another graph is an error.
    fn transient_spans(&self) -> Result<Vec<(usize, usize, usize)>> {
        let mut span: Vec<Option<(usize, usize)>> = vec![None; self.transients.len()];
        for (i, node) in self.nodes.iter().enumerate() {
            for b in Self::node_buffers(node) {
                let Some(t) = b.transient_state() else {
                    continue;
                };
                let mine = self.transients.iter().position(|x| Arc::ptr_eq(x, b));
                let Some(k) = mine.filter(|_| t.owner == self.id) else {
                    return Err(self.err(
                        &node.label,
                        format!("`{}` is a transient of another graph", b.name()),
                    ));
                };
                let s = span[k].get_or_insert((i, i));
                s.1 = i;
            }
        }
        Ok(span
            .iter()
            .enumerate()
            .filter_map(|(k, s)| s.map(|(a, b)| (k, a, b)))
            .collect())
    }

    /// Zero-fills each used transient right before its first use, packs
    /// them into one arena by lifetime and binds each at its offset.
    fn place_transients(&mut self, ctx: &Arc<Context>) -> Result<()> {
        let spans = self.transient_spans()?;
        if spans.is_empty() {
            return Ok(());
        }
        // The fills shift the nodes: each span now starts at its fill and
        // ends where its last node moved.
        let mut fills: Vec<(usize, usize)> = spans.iter().map(|&(k, a, _)| (a, k)).collect();
        fills.sort_unstable();
        let old = std::mem::take(&mut self.nodes);
        let mut moved = Vec::with_capacity(old.len());
        let mut fill_at = vec![0; self.transients.len()];
        let mut next = fills.iter().peekable();
        for (i, node) in old.into_iter().enumerate() {
            while let Some(&&(_, k)) = next.peek().filter(|f| f.0 == i) {
                let b = &self.transients[k];
                fill_at[k] = self.nodes.len();
                self.nodes.push(Node {
                    label: format!("{}.zero", b.name()),
                    kind: NodeKind::Fill {
                        target: Binding::whole(b),
                        value: 0,
                    },
                });
                next.next();
            }
            moved.push(self.nodes.len());
            self.nodes.push(node);
        }
        let spans: Vec<(usize, usize, usize)> = spans
            .iter()
            .map(|&(k, _, last)| (k, fill_at[k], moved[last]))
            .collect();
        let reqs: Vec<vk::MemoryRequirements> = spans
            .iter()
            .map(|&(k, _, _)| {
                let t = self.transients[k].transient_state();
                t.map(|t| t.requirements).unwrap_or_default()
            })
            .collect();
        let items: Vec<PackItem> = spans
            .iter()
            .zip(&reqs)
            .map(|(&(_, first, last), r)| PackItem {
                bytes: r.size,
                align: r.alignment.max(1),
                first,
                last,
            })
            .collect();
        let (offsets, total) = pack(&items);
        let types = reqs.iter().fold(u32::MAX, |m, r| m & r.memory_type_bits);
        if types == 0 {
            return Err(self.err("transients", "no memory type suits every transient"));
        }
        let req = vk::MemoryRequirements {
            size: total,
            alignment: items.iter().map(|i| i.align).max().unwrap_or(1),
            memory_type_bits: types,
        };
        let arena = Arena::new(ctx, &format!("{}.transients", self.name), total, req)?;
        for (&(k, _, _), off) in spans.iter().zip(offsets) {
            arena.bind(&self.transients[k], off)?;
        }
        Ok(())
    }
}

/// A transient to place: its size and alignment, and the span of nodes it
/// lives over.
#[derive(Clone, Copy, Debug)]
pub(crate) struct PackItem {
    pub bytes: u64,
    pub align: u64,
    pub first: usize,
    pub last: usize,
}

/// Byte offsets for `items` in one arena such that two items whose node
/// spans overlap never share a byte, and the arena's size: largest first,
/// each at the lowest aligned offset clear of the items already placed
/// that live at the same time (greedy first fit).
pub(crate) fn pack(items: &[PackItem]) -> (Vec<u64>, u64) {
    let mut order: Vec<usize> = (0..items.len()).collect();
    order.sort_by_key(|&i| (std::cmp::Reverse(items[i].bytes), items[i].first));
    let mut offsets = vec![0u64; items.len()];
    let mut placed: Vec<usize> = Vec::with_capacity(items.len());
    let mut total = 0u64;
    for i in order {
        let it = items[i];
        let mut busy: Vec<(u64, u64)> = placed
            .iter()
            .filter(|&&j| items[j].first <= it.last && it.first <= items[j].last)
            .map(|&j| (offsets[j], offsets[j] + items[j].bytes))
            .collect();
        busy.sort_unstable();
        let mut off = 0u64;
        for (start, end) in busy {
            if off + it.bytes <= start {
                break;
            }
            off = off.max(end.next_multiple_of(it.align));
        }
        offsets[i] = off;
        total = total.max(off + it.bytes);
        placed.push(i);
    }
    (offsets, total)
}

/// One declared access of a node.
#[derive(Clone, Copy)]
struct Use {
    buffer: vk::Buffer,
    /// The memory it touches: the buffer's handle, or for a transient its
    /// graph's arena ([`Arena::key`]), with `start..end` in that memory.
    key: u64,
    aliased: bool,
    start: u64,
    end: u64,
    write: bool,
    stage: vk::PipelineStageFlags,
    access: vk::AccessFlags,
}

fn overlaps(a: &Use, b: &Use) -> bool {
    a.key == b.key && a.start < b.end && b.start < a.end
}

fn node_uses(node: &Node) -> Vec<Use> {
    let mk =
        |b: &Binding, write: bool, (stage, access): (vk::PipelineStageFlags, vk::AccessFlags)| {
            let (key, base, aliased) = match b.buffer.alias() {
                Some((key, off)) => (key, off, true),
                None => (b.buffer.raw().as_raw(), 0, false),
            };
            Use {
                buffer: b.buffer.raw(),
                key,
                aliased,
                start: base + b.offset,
                end: base + b.offset + b.bytes(),
                write,
                stage,
                access,
            }
        };
    match &node.kind {
        NodeKind::Dispatch {
            pipeline,
            bindings,
            dispatch,
            ..
        } => {
            let mut uses: Vec<Use> = bindings
                .iter()
                .zip(pipeline.accesses())
                .flat_map(|(b, a)| {
                    // A read-write binding is a read and a write.
                    let mut v = Vec::new();
                    if matches!(a, Access::Read | Access::ReadWrite) {
                        v.push(mk(b, false, conv::shader_access(Access::Read)));
                    }
                    if conv::is_write(a) {
                        v.push(mk(b, true, conv::shader_access(Access::Write)));
                    }
                    v
                })
                .collect();
            if let Dispatch::Indirect { buffer, offset } = dispatch {
                uses.push(mk(
                    &Binding::range(buffer, *offset, 12),
                    false,
                    conv::indirect_access(),
                ));
            }
            uses
        }
        NodeKind::Fill { target, .. } => {
            vec![mk(target, true, conv::transfer_access(Access::Write))]
        }
        NodeKind::Copy { src, dst } => vec![
            mk(src, false, conv::transfer_access(Access::Read)),
            mk(dst, true, conv::transfer_access(Access::Write)),
        ],
    }
}

/// Barrier planning over the node list; pure, so it is unit-tested without a device.
#[derive(Default)]
struct BarrierPlanner {
    /// Accesses not yet ordered before later nodes by a barrier.
    pending: Vec<Use>,
}

struct PlannedBarrier {
    src_stage: vk::PipelineStageFlags,
    dst_stage: vk::PipelineStageFlags,
    buffers: Vec<(vk::Buffer, u64, u64, vk::AccessFlags, vk::AccessFlags)>,
    /// A global memory barrier (source and destination accesses) for
    /// writes to transients' shared memory, which a buffer barrier on one
    /// of the aliases does not cover.
    memory: Option<(vk::AccessFlags, vk::AccessFlags)>,
}

impl BarrierPlanner {
    /// Returns the barrier needed before a node with `uses`, and records them.
    fn before(&mut self, uses: &[Use]) -> Option<PlannedBarrier> {
        let mut hazard = vec![false; self.pending.len()];
        let mut dst_stage = vk::PipelineStageFlags::empty();
        let mut buffers = Vec::new();
        let mut memory: Option<(vk::AccessFlags, vk::AccessFlags)> = None;
        for u in uses {
            for (i, p) in self.pending.iter().enumerate() {
                if !overlaps(u, p) || !(u.write || p.write) {
                    continue;
                }
                hazard[i] = true;
                dst_stage |= u.stage;
                if p.write && p.aliased {
                    let (src, dst) = memory.unwrap_or_default();
                    memory = Some((src | p.access, dst | u.access));
                } else if p.write {
                    // RAW / WAW: make the earlier write visible to this access.
                    let start = u.start.max(p.start);
                    let end = u.end.min(p.end);
                    buffers.push((p.buffer, start, end - start, p.access, u.access));
                }
            }
        }
        let mut src_stage = vk::PipelineStageFlags::empty();
        let mut kept = Vec::with_capacity(self.pending.len());
        for (p, h) in self.pending.drain(..).zip(&hazard) {
            if *h {
                src_stage |= p.stage;
            } else {
                kept.push(p);
            }
        }
        self.pending = kept;
        self.pending.extend_from_slice(uses);
        if src_stage.is_empty() {
            return None;
        }
        Some(PlannedBarrier {
            src_stage,
            dst_stage,
            buffers,
            memory,
        })
    }
}

/// One submission of a run: a batch of consecutive nodes.
#[derive(Clone, Debug, PartialEq)]
pub struct BatchStat {
    /// The nodes it ran (indices into the graph's node list).
    pub nodes: std::ops::Range<usize>,
    /// GPU time from its first node's start to its last node's end
    /// (timestamps); `None` on a device without timestamps.
    pub gpu_ns: Option<f64>,
    /// Host time from the submit to the fence.
    pub wall_ns: f64,
    /// The GPU time the planner predicted for it from earlier measurements;
    /// `None` for a node measured for the first time (it ran alone) and for
    /// a one-batch graph.
    pub predicted_ns: Option<f64>,
}

/// The batch in flight.
#[derive(Clone, Copy, Debug)]
struct InFlight {
    start: usize,
    end: usize,
    since: Instant,
}

/// A recorded graph. Run it any number of times; between runs only buffer
/// contents (inputs, parameter buffers) change.
///
/// Each node is recorded into a command buffer of its own, so a run is
/// submitted as consecutive batches of nodes, each predicted to stay within
/// the context's [`crate::vk::SubmitPolicy`] budget (planned from the node
/// times measured so far, `vk::policy::BatchPlanner`). Splitting at node boundaries keeps the
/// derived barriers valid: a barrier orders against all earlier work in
/// submission order, whichever command buffer it came from.
pub struct CompiledGraph {
    ctx: Arc<Context>,
    name: String,
    pool: vk::CommandPool,
    /// One per node (one for an empty graph).
    cmds: Vec<vk::CommandBuffer>,
    fence: vk::Fence,
    desc_pool: vk::DescriptorPool,
    /// Two timestamps per node: its start and its end.
    query_pool: vk::QueryPool,
    labels: Vec<String>,
    barriers: usize,
    /// The submitted batch whose fence has not been seen signalled.
    in_flight: Option<InFlight>,
    /// The kept buffers are marked in use from the start of a run until its
    /// last batch completes.
    marked: bool,
    planner: BatchPlanner,
    /// Submit every node in one batch ([`Graph::without_derived_barriers`]).
    one_batch: bool,
    /// GPU time per node of the last complete run.
    node_ns: Option<Vec<f64>>,
    batches: Vec<BatchStat>,
    /// Everything the recording references, kept alive until the graph is dropped.
    _keep_buffers: Vec<Arc<Buffer>>,
    _keep_pipelines: Vec<Arc<Pipeline>>,
    /// The texel descriptors' buffer views, by (buffer, offset, range, format).
    views: HashMap<(vk::Buffer, u64, u64, TexelFormat), vk::BufferView>,
}

/// One node as a command buffer records it: its timestamp query pair, the
/// barrier planned before it, and the node (none for an empty graph).
type Part<'a> = (Option<u32>, Option<PlannedBarrier>, Option<&'a Node>);

impl CompiledGraph {
    fn record(ctx: &Arc<Context>, graph: Graph) -> Result<CompiledGraph> {
        let mut g = CompiledGraph {
            ctx: ctx.clone(),
            name: graph.name.clone(),
            pool: vk::CommandPool::null(),
            cmds: Vec::new(),
            fence: vk::Fence::null(),
            desc_pool: vk::DescriptorPool::null(),
            query_pool: vk::QueryPool::null(),
            labels: graph.nodes.iter().map(|n| n.label.clone()).collect(),
            barriers: 0,
            in_flight: None,
            marked: false,
            planner: BatchPlanner::new(node_classes(&graph.nodes)),
            one_batch: graph.skip_barriers,
            node_ns: None,
            batches: Vec::new(),
            _keep_buffers: Vec::new(),
            _keep_pipelines: Vec::new(),
            views: HashMap::new(),
        };
        // Drop destroys whatever was created, also on the error paths below.
        g.create_objects(&graph)?;
        let mut planner = BarrierPlanner::default();
        let n = graph.nodes.len();
        let timed = g.query_pool != vk::QueryPool::null();
        let mut parts: Vec<Part<'_>> = (0..n.max(1))
            .map(|i| {
                let node = graph.nodes.get(i);
                let barrier = node
                    .map(|nd| planner.before(&node_uses(nd)))
                    .and_then(|b| b.filter(|_| !graph.skip_barriers));
                (timed.then_some(2 * i as u32), barrier, node)
            })
            .collect();
        g.barriers = parts.iter().filter(|p| p.1.is_some()).count();
        if g.one_batch {
            // One command buffer for the whole graph (the hazard test:
            // synchronization validation sees hazards inside one).
            let cmd = g.cmds[0];
            g.record_cmd(cmd, true, true, &parts)?;
        } else {
            let last = parts.len() - 1;
            for (i, part) in parts.drain(..).enumerate() {
                let cmd = g.cmds[i];
                g.record_cmd(cmd, i == 0, i == last, std::slice::from_ref(&part))?;
            }
        }
        debug_assert!(n == 0 || g.one_batch || g.cmds.len() == n);
        g._keep_buffers.sort_by_key(|b| b.raw());
        g._keep_buffers.dedup_by_key(|b| b.raw());
        Ok(g)
    }

    /// The command pool and buffers, fence, descriptor pool and query pool.
    fn create_objects(&mut self, graph: &Graph) -> Result<()> {
        let ctx = self.ctx.clone();
        let device = &ctx.device;
        let name = &graph.name;
        let n_cmds = match self.one_batch {
            true => 1,
            false => graph.nodes.len().max(1) as u32,
        };
        // SAFETY: all handles are created on `device` and owned by `self`,
        // whose Drop destroys them.
        unsafe {
            let pool_info =
                vk::CommandPoolCreateInfo::default().queue_family_index(ctx.queue_family);
            self.pool = device
                .create_command_pool(&pool_info, None)
                .map_err(map_oom("vkCreateCommandPool"))?;
            ctx.track(1);
            ctx.name(self.pool, &format!("{name}.pool"));
            let alloc = vk::CommandBufferAllocateInfo::default()
                .command_pool(self.pool)
                .command_buffer_count(n_cmds)
                .level(vk::CommandBufferLevel::PRIMARY);
            self.cmds = device
                .allocate_command_buffers(&alloc)
                .map_err(map_oom("vkAllocateCommandBuffers"))?;
            for (i, c) in self.cmds.iter().enumerate() {
                let label = graph.nodes.get(i).map_or("empty", |n| n.label.as_str());
                ctx.name(*c, &format!("{name}.cmd.{i}.{label}"));
            }
            self.fence = device
                .create_fence(&vk::FenceCreateInfo::default(), None)
                .map_err(map_oom("vkCreateFence"))?;
            ctx.track(1);
            ctx.name(self.fence, &format!("{name}.fence"));
            self.desc_pool = create_descriptor_pool(&ctx, graph)?;
            if ctx.timestamps() && !graph.nodes.is_empty() {
                let info = vk::QueryPoolCreateInfo::default()
                    .query_type(vk::QueryType::TIMESTAMP)
                    .query_count(2 * graph.nodes.len() as u32);
                self.query_pool = device
                    .create_query_pool(&info, None)
                    .map_err(map_oom("vkCreateQueryPool"))?;
                ctx.track(1);
                ctx.name(self.query_pool, &format!("{name}.timestamps"));
            }
        }
        Ok(())
    }

    /// Records a command buffer of nodes (one, or all of a one-batch graph):
    /// per node its timestamps, the barrier the planner derived before it and
    /// the node; for the first and last command buffer the full barriers
    /// against the work before and after the graph.
    fn record_cmd(
        &mut self,
        cmd: vk::CommandBuffer,
        first: bool,
        last: bool,
        parts: &[Part<'_>],
    ) -> Result<()> {
        let ctx = self.ctx.clone();
        let device = &ctx.device;
        // SAFETY: `cmd` was allocated from this graph's pool and is recorded
        // once, here; every handle recorded is kept alive by `self`.
        unsafe {
            device
                .begin_command_buffer(cmd, &vk::CommandBufferBeginInfo::default())
                .map_err(map_oom("vkBeginCommandBuffer"))?;
            for (q, _, _) in parts {
                if let Some(q) = q {
                    device.cmd_reset_query_pool(cmd, self.query_pool, *q, 2);
                }
            }
            if first {
                // Order against whatever ran before on the queue (earlier
                // runs of this graph, uploads): submission order alone is no
                // dependency.
                full_barrier(device, cmd, vk::PipelineStageFlags::ALL_COMMANDS, false);
            }
            for (q, barrier, node) in parts {
                let stage = vk::PipelineStageFlags::BOTTOM_OF_PIPE;
                if let Some(q) = q {
                    device.cmd_write_timestamp(cmd, stage, self.query_pool, *q);
                }
                if let Some(b) = barrier {
                    record_barrier(device, cmd, b);
                }
                if let Some(node) = node {
                    self.record_node(cmd, node)?;
                }
                if let Some(q) = q {
                    device.cmd_write_timestamp(cmd, stage, self.query_pool, *q + 1);
                }
            }
            if last {
                // Make every write of the graph available to the host and to
                // the next submission.
                let dst = vk::PipelineStageFlags::ALL_COMMANDS | vk::PipelineStageFlags::HOST;
                full_barrier(device, cmd, dst, true);
            }
            device
                .end_command_buffer(cmd)
                .map_err(map_oom("vkEndCommandBuffer"))?;
        }
        Ok(())
    }

    /// Records the node itself (between debug labels).
    fn record_node(&mut self, cmd: vk::CommandBuffer, node: &Node) -> Result<()> {
        let ctx = self.ctx.clone();
        let device = &ctx.device;
        let label = std::ffi::CString::new(node.label.replace('\0', " ")).unwrap_or_default();
        // SAFETY: recording into a command buffer in the recording state;
        // every buffer and pipeline recorded is kept in `self`.
        unsafe {
            if let Some(d) = ctx.debug_device() {
                let l = vk::DebugUtilsLabelEXT::default().label_name(&label);
                d.cmd_begin_debug_utils_label(cmd, &l);
            }
            match &node.kind {
                NodeKind::Dispatch {
                    pipeline,
                    bindings,
                    push,
                    dispatch,
                } => {
                    let set = self.descriptor_set(node, pipeline, bindings)?;
                    device.cmd_bind_pipeline(cmd, vk::PipelineBindPoint::COMPUTE, pipeline.raw);
                    device.cmd_bind_descriptor_sets(
                        cmd,
                        vk::PipelineBindPoint::COMPUTE,
                        pipeline.layout,
                        0,
                        &[set],
                        &[],
                    );
                    if !push.is_empty() {
                        let stages = vk::ShaderStageFlags::COMPUTE;
                        device.cmd_push_constants(cmd, pipeline.layout, stages, 0, push);
                    }
                    match dispatch {
                        Dispatch::Fixed([x, y, z]) => device.cmd_dispatch(cmd, *x, *y, *z),
                        Dispatch::Indirect { buffer, offset } => {
                            device.cmd_dispatch_indirect(cmd, buffer.raw(), *offset);
                            self._keep_buffers.push(buffer.clone());
                        }
                    }
                    self._keep_buffers
                        .extend(bindings.iter().map(|b| b.buffer.clone()));
                    self._keep_pipelines.push(pipeline.clone());
                }
                NodeKind::Fill { target, value } => {
                    let t = target;
                    device.cmd_fill_buffer(cmd, t.buffer.raw(), t.offset, t.bytes(), *value);
                    self._keep_buffers.push(target.buffer.clone());
                }
                NodeKind::Copy { src, dst } => {
                    let region = vk::BufferCopy {
                        src_offset: src.offset,
                        dst_offset: dst.offset,
                        size: src.bytes(),
                    };
                    device.cmd_copy_buffer(cmd, src.buffer.raw(), dst.buffer.raw(), &[region]);
                    self._keep_buffers.push(src.buffer.clone());
                    self._keep_buffers.push(dst.buffer.clone());
                }
            }
            if let Some(d) = ctx.debug_device() {
                d.cmd_end_debug_utils_label(cmd);
            }
        }
        Ok(())
    }

    /// Allocates and writes the descriptor set of a dispatch.
    fn descriptor_set(
        &mut self,
        node: &Node,
        pipeline: &Pipeline,
        bindings: &[Binding],
    ) -> Result<vk::DescriptorSet> {
        let ctx = self.ctx.clone();
        let device = &ctx.device;
        let layouts = [pipeline.set_layout];
        let info = vk::DescriptorSetAllocateInfo::default()
            .descriptor_pool(self.desc_pool)
            .set_layouts(&layouts);
        // SAFETY: the pool was sized for every dispatch of the graph and the
        // buffers written are kept alive by the graph.
        unsafe {
            let set = device
                .allocate_descriptor_sets(&info)
                .map_err(map_oom("vkAllocateDescriptorSets"))?[0];
            ctx.name(set, &format!("{}.{}", self.name, node.label));
            let infos: Vec<vk::DescriptorBufferInfo> = bindings
                .iter()
                .map(|b| vk::DescriptorBufferInfo {
                    buffer: b.buffer.raw(),
                    offset: b.offset,
                    range: b.bytes(),
                })
                .collect();
            // A buffer view per texel descriptor (null for the others).
            let mut views = Vec::with_capacity(bindings.len());
            for (b, rb) in bindings.iter().zip(pipeline.descriptors()) {
                views.push(match rb.kind {
                    BindingKind::Texel(f) => {
                        self.texel_view(b, f, &format!("{}.{}.{}", self.name, node.label, rb.name))?
                    }
                    _ => vk::BufferView::null(),
                });
            }
            // One write per Vulkan binding, over its descriptors' run of
            // `infos` (or of `views`, for a texel binding).
            let mut first = 0;
            let mut writes: Vec<vk::WriteDescriptorSet> = Vec::new();
            for rb in &pipeline.reflection().bindings {
                for (n, count) in rb.vk_bindings() {
                    let run = first..first + count as usize;
                    first += count as usize;
                    let w = vk::WriteDescriptorSet::default()
                        .dst_set(set)
                        .dst_binding(n)
                        .descriptor_type(conv::descriptor_type(rb.kind));
                    writes.push(match rb.kind {
                        BindingKind::Texel(_) => w.texel_buffer_view(&views[run]),
                        _ => w.buffer_info(&infos[run]),
                    });
                }
            }
            device.update_descriptor_sets(&writes, &[]);
            Ok(set)
        }
    }

    /// The buffer view of format `f` over binding `b`'s range (whole
    /// texels): one per distinct range and format in the graph (a conv's
    /// row chunks and plane passes share theirs), named after its first
    /// user, destroyed with the graph.
    fn texel_view(&mut self, b: &Binding, f: TexelFormat, label: &str) -> Result<vk::BufferView> {
        let range = b.bytes() / f.bytes() * f.bytes();
        let key = (b.buffer.raw(), b.offset, range, f);
        if let Some(&view) = self.views.get(&key) {
            return Ok(view);
        }
        let info = vk::BufferViewCreateInfo::default()
            .buffer(b.buffer.raw())
            .format(conv::texel_format(f))
            .offset(b.offset)
            .range(range);
        // SAFETY: the buffer was created with STORAGE_TEXEL_BUFFER usage and
        // is kept alive by the graph; the range was checked against the
        // texel limits when the dispatch was added; `views` is destroyed in Drop.
        let view = unsafe { self.ctx.device.create_buffer_view(&info, None) }
            .map_err(map_oom("vkCreateBufferView"))?;
        self.ctx.track(1);
        self.ctx.name(view, label);
        self.views.insert(key, view);
        Ok(view)
    }

    pub fn name(&self) -> &str {
        &self.name
    }
    /// Number of pipeline barriers the derivation recorded between nodes.
    pub fn barrier_count(&self) -> usize {
        self.barriers
    }
    pub fn node_count(&self) -> usize {
        self.labels.len()
    }

    /// Runs the graph: submits its nodes as batches within the context's
    /// submission budget and waits for each. On an error (a timeout, a lost
    /// device) the batch in flight stays pending: the next run or the
    /// graph's teardown waits for it first.
    pub fn run(&mut self) -> Result<()> {
        self.run_with(&mut |_, _| {})
    }

    /// As [`CompiledGraph::run`], calling `progress(nodes done, nodes)`
    /// after each batch.
    pub fn run_with(&mut self, progress: &mut dyn FnMut(usize, usize)) -> Result<()> {
        self.settle()?;
        let policy = self.ctx.submit_policy();
        let budget_ns = policy.budget.as_nanos() as f64;
        let n = match self.one_batch {
            true => self.labels.len().max(1),
            false => self.cmds.len(),
        };
        self.batches.clear();
        self.node_ns = None;
        self.mark(true);
        let mut node_ns = vec![0.0; self.labels.len()];
        let mut start = 0;
        while start < n {
            let end = match self.one_batch {
                true => n,
                false => self.planner.next_end(start, budget_ns).clamp(start + 1, n),
            };
            let predicted_ns = match self.one_batch {
                true => None,
                false => self.planner.predicted(start, end),
            };
            let cmds = match self.one_batch {
                true => &self.cmds[..],
                false => &self.cmds[start..end],
            };
            self.ctx.submit_many(cmds, self.fence)?;
            let since = Instant::now();
            self.in_flight = Some(InFlight { start, end, since });
            self.settle()?;
            let wall_ns = since.elapsed().as_nanos() as f64;
            let stamps = self.raw_stamps(start, end)?;
            let period = f64::from(self.ctx.info().timestamp_period_ns);
            let per_node: Vec<f64> = match &stamps {
                Some(d) => d
                    .chunks(2)
                    .map(|p| p[1].saturating_sub(p[0]) as f64 * period)
                    .collect(),
                None => vec![wall_ns / (end - start) as f64; end - start],
            };
            if !self.labels.is_empty() {
                node_ns[start..end].copy_from_slice(&per_node);
            }
            self.planner.record(start, &per_node);
            let gpu_ns = stamps.as_ref().and_then(|d| {
                let (a, b) = (d.first()?, d.last()?);
                Some(b.saturating_sub(*a) as f64 * period)
            });
            self.batches.push(BatchStat {
                nodes: start..end,
                gpu_ns,
                wall_ns,
                predicted_ns,
            });
            progress(end.min(self.labels.len()), self.labels.len());
            start = end;
        }
        self.mark(false);
        self.node_ns = Some(node_ns);
        Ok(())
    }

    /// Waits for the batch in flight, if any (bounded by the fence timeout).
    /// It stays in flight when the wait fails.
    fn settle(&mut self) -> Result<()> {
        let Some(f) = self.in_flight else {
            return Ok(());
        };
        let what = format!(
            "graph `{}`, nodes {}..{} (`{}`…)",
            self.name,
            f.start,
            f.end,
            self.labels.get(f.start).map_or("", |s| s.as_str())
        );
        self.ctx.wait(self.fence, &what, f.since)?;
        self.in_flight = None;
        Ok(())
    }

    /// Waits for a submission left pending by a failed run (a timeout), so
    /// its buffers may be touched by the host again. A no-op otherwise.
    pub fn wait(&mut self) -> Result<()> {
        self.settle()?;
        self.mark(false);
        Ok(())
    }

    /// Marks (or unmarks) every kept buffer as in use by a submission, so a
    /// host write into a mapped buffer the GPU may still read is an error.
    fn mark(&mut self, busy: bool) {
        if self.marked == busy {
            return;
        }
        for b in &self._keep_buffers {
            b.mark_in_flight(busy);
        }
        self.marked = busy;
    }

    /// Raw timestamps of nodes `start..end` (two per node), if timestamps are on.
    fn raw_stamps(&self, start: usize, end: usize) -> Result<Option<Vec<u64>>> {
        if self.query_pool == vk::QueryPool::null() || end > self.labels.len() {
            return Ok(None);
        }
        let mut data = vec![0u64; 2 * (end - start)];
        // SAFETY: the queries were reset and written by the batch that just
        // completed (its fence signalled).
        let r = unsafe {
            self.ctx.device.get_query_pool_results(
                self.query_pool,
                2 * start as u32,
                &mut data,
                vk::QueryResultFlags::TYPE_64,
            )
        };
        match r {
            Ok(()) => Ok(Some(data)),
            Err(vk::Result::NOT_READY) => Ok(None),
            Err(e) => Err(map_oom("vkGetQueryPoolResults")(e)),
        }
    }

    /// The submissions of the last run, in order.
    pub fn batches(&self) -> &[BatchStat] {
        &self.batches
    }

    /// GPU time per node of the last complete run (None when the device has
    /// no timestamps or no run has completed).
    pub fn timings(&self) -> Result<Option<Vec<NodeTiming>>> {
        if self.query_pool == vk::QueryPool::null() {
            return Ok(None);
        }
        Ok(self.node_ns.as_ref().map(|ns| {
            self.labels
                .iter()
                .zip(ns)
                .map(|(l, &nanos)| NodeTiming {
                    label: l.clone(),
                    nanos,
                })
                .collect()
        }))
    }

    /// Before teardown: waits for the batch in flight; if that fails, waits
    /// for the whole device. Returns whether the objects may be freed (false
    /// only when the device could not be made idle and is not lost).
    fn settle_for_teardown(&mut self) -> bool {
        if let Err(e) = self.settle() {
            log::error!("waiting for graph `{}` before teardown: {e}", self.name);
            if let Err(e) = self.ctx.wait_idle() {
                if !matches!(e, Error::DeviceLost { .. }) {
                    log::error!(
                        "graph `{}`: the device could not be made idle ({e}); its memory is \
                         leaked rather than freed under a running shader",
                        self.name
                    );
                    return false;
                }
            }
        }
        self.in_flight = None;
        self.mark(false);
        true
    }
}

/// Node classes for the batch planner: one per (pipeline or transfer kind,
/// label prefix before the first '.'), so a level's convs share a class.
fn node_classes(nodes: &[Node]) -> Vec<usize> {
    let mut keys: Vec<(u64, &str)> = Vec::new();
    let mut classes: Vec<usize> = nodes
        .iter()
        .map(|n| {
            let kind = match &n.kind {
                NodeKind::Dispatch { pipeline, .. } => {
                    ash::vk::Handle::as_raw(pipeline.raw).wrapping_add(2)
                }
                NodeKind::Fill { .. } => 0,
                NodeKind::Copy { .. } => 1,
            };
            let prefix = n.label.split('.').next().unwrap_or("");
            let key = (kind, prefix);
            match keys.iter().position(|k| *k == key) {
                Some(i) => i,
                None => {
                    keys.push(key);
                    keys.len() - 1
                }
            }
        })
        .collect();
    if classes.is_empty() {
        // An empty graph still records one command buffer.
        classes.push(0);
    }
    classes
}

/// A descriptor pool sized for every dispatch of `graph` (null when it has none).
fn create_descriptor_pool(ctx: &Context, graph: &Graph) -> Result<vk::DescriptorPool> {
    let n_sets = graph
        .nodes
        .iter()
        .filter(|n| matches!(n.kind, NodeKind::Dispatch { .. }))
        .count() as u32;
    if n_sets == 0 {
        return Ok(vk::DescriptorPool::null());
    }
    // Descriptors of each kind over all dispatches.
    let (mut n_storage, mut n_uniform, mut n_texel) = (0u32, 0u32, 0u32);
    for n in &graph.nodes {
        if let NodeKind::Dispatch { pipeline, .. } = &n.kind {
            for b in &pipeline.reflection().bindings {
                match b.kind {
                    BindingKind::Storage => n_storage += b.count,
                    BindingKind::Uniform => n_uniform += b.count,
                    BindingKind::Texel(_) => n_texel += b.count,
                }
            }
        }
    }
    let sizes = [
        vk::DescriptorPoolSize {
            ty: vk::DescriptorType::STORAGE_TEXEL_BUFFER,
            descriptor_count: n_texel.max(1),
        },
        vk::DescriptorPoolSize {
            ty: vk::DescriptorType::STORAGE_BUFFER,
            descriptor_count: n_storage.max(1),
        },
        vk::DescriptorPoolSize {
            ty: vk::DescriptorType::UNIFORM_BUFFER,
            descriptor_count: n_uniform.max(1),
        },
    ];
    let info = vk::DescriptorPoolCreateInfo::default()
        .max_sets(n_sets)
        .pool_sizes(&sizes);
    // SAFETY: valid device; the caller owns and destroys the pool.
    let pool = unsafe { ctx.device.create_descriptor_pool(&info, None) }
        .map_err(map_oom("vkCreateDescriptorPool"))?;
    ctx.track(1);
    ctx.name(pool, &format!("{}.descriptors", graph.name));
    Ok(pool)
}

/// A full memory barrier from every earlier command to `dst` (with
/// host-read access when `to_host`).
///
/// # Safety
/// `cmd` must be in the recording state.
unsafe fn full_barrier(
    device: &ash::Device,
    cmd: vk::CommandBuffer,
    dst: vk::PipelineStageFlags,
    to_host: bool,
) {
    let mut dst_access = vk::AccessFlags::MEMORY_READ | vk::AccessFlags::MEMORY_WRITE;
    if to_host {
        dst_access |= vk::AccessFlags::HOST_READ;
    }
    let full = vk::MemoryBarrier::default()
        .src_access_mask(vk::AccessFlags::MEMORY_WRITE)
        .dst_access_mask(dst_access);
    // SAFETY: per the function's contract.
    unsafe {
        device.cmd_pipeline_barrier(
            cmd,
            vk::PipelineStageFlags::ALL_COMMANDS,
            dst,
            vk::DependencyFlags::empty(),
            &[full],
            &[],
            &[],
        )
    };
}

/// Records a planned barrier.
///
/// # Safety
/// `cmd` must be in the recording state and the barrier's buffers alive.
unsafe fn record_barrier(device: &ash::Device, cmd: vk::CommandBuffer, b: &PlannedBarrier) {
    let bufs: Vec<vk::BufferMemoryBarrier> = b
        .buffers
        .iter()
        .map(|(buf, off, size, src, dst)| {
            vk::BufferMemoryBarrier::default()
                .buffer(*buf)
                .offset(*off)
                .size(*size)
                .src_access_mask(*src)
                .dst_access_mask(*dst)
                .src_queue_family_index(vk::QUEUE_FAMILY_IGNORED)
                .dst_queue_family_index(vk::QUEUE_FAMILY_IGNORED)
        })
        .collect();
    let mem: Vec<vk::MemoryBarrier> = b
        .memory
        .iter()
        .map(|(src, dst)| {
            vk::MemoryBarrier::default()
                .src_access_mask(*src)
                .dst_access_mask(*dst)
        })
        .collect();
    // SAFETY: per the function's contract.
    unsafe {
        device.cmd_pipeline_barrier(
            cmd,
            b.src_stage,
            b.dst_stage,
            vk::DependencyFlags::empty(),
            &mem,
            &bufs,
            &[],
        )
    };
}

impl Drop for CompiledGraph {
    fn drop(&mut self) {
        if !self.settle_for_teardown() {
            // Leak: the objects may still be in use by the device.
            std::mem::forget(std::mem::take(&mut self._keep_buffers));
            std::mem::forget(std::mem::take(&mut self._keep_pipelines));
            return;
        }
        let d = &self.ctx.device;
        // SAFETY: nothing of the recording is pending (settled above); the
        // objects were created by `record` on this device and are destroyed once.
        unsafe {
            if self.query_pool != vk::QueryPool::null() {
                d.destroy_query_pool(self.query_pool, None);
                self.ctx.track(-1);
            }
            for (_, v) in self.views.drain() {
                d.destroy_buffer_view(v, None);
                self.ctx.track(-1);
            }
            if self.desc_pool != vk::DescriptorPool::null() {
                d.destroy_descriptor_pool(self.desc_pool, None);
                self.ctx.track(-1);
            }
            if self.fence != vk::Fence::null() {
                d.destroy_fence(self.fence, None);
                self.ctx.track(-1);
            }
            if self.pool != vk::CommandPool::null() {
                d.destroy_command_pool(self.pool, None);
                self.ctx.track(-1);
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use ash::vk::Handle;

    fn u(buf: u64, start: u64, end: u64, write: bool) -> Use {
        let (stage, access) = conv::shader_access(if write { Access::Write } else { Access::Read });
        Use {
            buffer: vk::Buffer::from_raw(buf),
            key: buf,
            aliased: false,
            start,
            end,
            write,
            stage,
            access,
        }
    }

    /// A use of transient `buf` bound at `base` of arena `arena`.
    fn t(arena: u64, buf: u64, base: u64, start: u64, end: u64, write: bool) -> Use {
        Use {
            key: arena,
            aliased: true,
            start: base + start,
            end: base + end,
            ..u(buf, start, end, write)
        }
    }

    #[test]
    fn aliased_transients_need_a_memory_barrier() -> Result<(), &'static str> {
        let arena = 1 << 63;
        let mut p = BarrierPlanner::default();
        // transient 1 at [0, 64) of the arena, written then read
        assert!(p.before(&[t(arena, 1, 0, 0, 64, true)]).is_none());
        assert!(p.before(&[t(arena, 1, 0, 0, 64, false)]).is_some());
        // transient 2 at [64, 128): other bytes, no hazard
        assert!(p.before(&[t(arena, 2, 64, 0, 64, true)]).is_none());
        // transient 3 reuses transient 1's bytes: WAR after its read
        let b = p
            .before(&[t(arena, 3, 0, 0, 32, true)])
            .ok_or("WAR: no barrier")?;
        assert!(b.memory.is_none() && b.buffers.is_empty());
        // reading transient 3 after its write: a global memory barrier,
        // not a buffer barrier
        let b = p
            .before(&[t(arena, 4, 16, 0, 8, false)])
            .ok_or("RAW: no barrier")?;
        assert!(b.buffers.is_empty());
        assert!(b.memory.is_some());
        // a plain buffer whose handle equals a transient's is other memory
        assert!(p.before(&[u(3, 0, 32, true)]).is_none());
        Ok(())
    }

    /// Checks a packing: no two items that live at once share a byte, every
    /// offset is aligned, the arena holds them all.
    fn check_pack(items: &[PackItem]) -> u64 {
        let (off, total) = pack(items);
        for (i, a) in items.iter().enumerate() {
            assert_eq!(off[i] % a.align, 0, "item {i} aligned");
            assert!(off[i] + a.bytes <= total);
            for (j, b) in items.iter().enumerate().skip(i + 1) {
                let live = a.first <= b.last && b.first <= a.last;
                let share = off[i] < off[j] + b.bytes && off[j] < off[i] + a.bytes;
                assert!(
                    !(live && share),
                    "items {i} and {j} share bytes: {items:?} {off:?}"
                );
            }
        }
        total
    }

    #[test]
    fn packing_shares_bytes_only_between_lifetimes() {
        let it = |bytes, align, first, last| PackItem {
            bytes,
            align,
            first,
            last,
        };
        // a chain of disjoint lifetimes packs into the largest
        assert_eq!(
            check_pack(&[it(100, 4, 0, 1), it(300, 4, 2, 3), it(200, 4, 4, 9)]),
            300
        );
        // all alive at once: the sum, each start aligned (0, 128, 192)
        assert_eq!(
            check_pack(&[it(100, 64, 0, 5), it(10, 64, 1, 2), it(50, 64, 2, 3)]),
            202
        );
        // one node apart still overlaps when the spans touch
        assert_eq!(check_pack(&[it(8, 4, 0, 3), it(8, 4, 3, 4)]), 16);
        assert_eq!(pack(&[]), (Vec::new(), 0));
        // random items: awkward sizes and alignments
        let mut x: u64 = 0x9e37_79b9_7f4a_7c15;
        let mut next = |m: u64| {
            x ^= x << 13;
            x ^= x >> 7;
            x ^= x << 17;
            x % m
        };
        for _ in 0..200 {
            let n = 1 + next(24) as usize;
            let items: Vec<PackItem> = (0..n)
                .map(|_| {
                    let first = next(40) as usize;
                    it(
                        1 + next(5000),
                        1 << next(9),
                        first,
                        first + next(12) as usize,
                    )
                })
                .collect();
            let total = check_pack(&items);
            let sum: u64 = items.iter().map(|i| i.bytes + i.align).sum();
            assert!(total <= sum, "{total} > {sum}");
        }
    }

    #[test]
    fn independent_nodes_need_no_barrier() {
        let mut p = BarrierPlanner::default();
        assert!(p.before(&[u(1, 0, 64, false), u(2, 0, 64, true)]).is_none());
        assert!(p.before(&[u(1, 0, 64, false), u(3, 0, 64, true)]).is_none());
        // disjoint slices of one buffer (concat by offsets)
        assert!(p.before(&[u(4, 0, 32, true)]).is_none());
        assert!(p.before(&[u(4, 32, 64, true)]).is_none());
    }

    #[test]
    fn raw_war_waw_need_barriers() -> Result<(), &'static str> {
        let mut p = BarrierPlanner::default();
        assert!(p.before(&[u(1, 0, 64, true)]).is_none());
        let b = p.before(&[u(1, 16, 32, false)]).ok_or("RAW: no barrier")?;
        assert_eq!(b.buffers.len(), 1);
        assert_eq!((b.buffers[0].1, b.buffers[0].2), (16, 16));
        // WAR: only an execution dependency
        let b = p.before(&[u(1, 0, 64, true)]).ok_or("WAR: no barrier")?;
        assert!(b.buffers.is_empty());
        // WAW
        let b = p.before(&[u(1, 0, 8, true)]).ok_or("WAW: no barrier")?;
        assert_eq!(b.buffers.len(), 1);
        Ok(())
    }

    #[test]
    fn read_after_read_is_free() {
        let mut p = BarrierPlanner::default();
        assert!(p.before(&[u(1, 0, 64, false)]).is_none());
        assert!(p.before(&[u(1, 0, 64, false)]).is_none());
    }
}
