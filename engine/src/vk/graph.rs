//! Command graphs: plain data, compiled once into a recorded command buffer
//! that is submitted many times.
//!
//! A node is a dispatch (pipeline, bindings, push constants, fixed or
//! indirect size, label) or a transfer (fill, copy). Every buffer access is
//! declared by the node (a dispatch's binding accesses come from its
//! pipeline, which were checked against the shader), and the barriers are
//! derived from those declarations at compile time: a barrier is recorded only
//! before a node that reads what an earlier node wrote (RAW), writes what an
//! earlier node wrote (WAW) or overwrites what an earlier node still reads
//! (WAR), restricted to the overlapping byte ranges. Independent nodes run
//! back to back without barriers.

use super::buffer::{Buffer, Tensor};
use super::context::Context;
use super::conv::{self, map_oom};
use super::pipeline::Pipeline;
use super::shader::BindingKind;
use super::Access;
use crate::error::{Error, Result};
use ash::vk;
use std::sync::Arc;

/// A buffer range bound to one descriptor of a shader binding (a dispatch
/// lists them in binding order; an array binding of N takes N in a row).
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
}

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
        }
    }

    /// Records no derived barriers. Only for the test proving that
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

    fn err(&self, node: &str, reason: impl Into<String>) -> Error {
        Error::Graph {
            graph: self.name.clone(),
            node: node.to_string(),
            reason: reason.into(),
        }
    }

    /// Adds a dispatch. `push` must be the host mirror of the shader's push
    /// block (its size was checked when the pipeline was created).
    pub fn dispatch<P: bytemuck::Pod>(
        &mut self,
        label: &str,
        pipeline: &Arc<Pipeline>,
        bindings: &[Binding],
        push: &P,
        dispatch: Dispatch,
    ) -> Result<&mut Self> {
        let push = bytemuck::bytes_of(push).to_vec();
        self.dispatch_bytes(label, pipeline, bindings, push, dispatch)
    }

    /// As [`Graph::dispatch`] for a shader without push constants.
    pub fn dispatch_np(
        &mut self,
        label: &str,
        pipeline: &Arc<Pipeline>,
        bindings: &[Binding],
        dispatch: Dispatch,
    ) -> Result<&mut Self> {
        self.dispatch_bytes(label, pipeline, bindings, Vec::new(), dispatch)
    }

    fn dispatch_bytes(
        &mut self,
        label: &str,
        pipeline: &Arc<Pipeline>,
        bindings: &[Binding],
        push: Vec<u8>,
        dispatch: Dispatch,
    ) -> Result<&mut Self> {
        // One entry per descriptor: an array binding of N takes N entries.
        let want = pipeline.descriptor_count();
        if bindings.len() != want {
            return Err(self.err(
                label,
                format!(
                    "pipeline `{}` has {want} descriptors, got {} bindings",
                    pipeline.label(),
                    bindings.len()
                ),
            ));
        }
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
        for (i, (b, kind)) in bindings.iter().zip(pipeline.descriptor_kinds()).enumerate() {
            let info = b.buffer.context().info();
            let align = info.min_storage_buffer_offset_alignment.max(1);
            if kind == BindingKind::Storage && b.offset % align != 0 {
                return Err(self.err(
                    label,
                    format!(
                        "binding {i} offset {} is not a multiple of minStorageBufferOffsetAlignment ({align})",
                        b.offset
                    ),
                ));
            }
            if kind == BindingKind::Uniform {
                let max = u64::from(info.max_uniform_buffer_range);
                let align = info.min_uniform_buffer_offset_alignment.max(1);
                if b.bytes() > max || b.offset % align != 0 {
                    return Err(self.err(
                        label,
                        format!(
                            "uniform binding {i} (`{}`): {} bytes at offset {}; the limits are \
                             maxUniformBufferRange {max} and minUniformBufferOffsetAlignment {align}",
                            b.buffer.name(),
                            b.bytes(),
                            b.offset,
                        ),
                    ));
                }
            }
            let max = u64::from(info.max_storage_buffer_range);
            if b.bytes() > max {
                return Err(self.err(
                    label,
                    format!(
                        "binding {i} (`{}`): {} bytes exceed maxStorageBufferRange ({max}); \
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
                        "binding {i} (`{}`): range {}+{} outside buffer of {} bytes",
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
                bindings: bindings.to_vec(),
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

    /// Derives the barriers and records the command buffer.
    pub fn compile(self, ctx: &Arc<Context>) -> Result<CompiledGraph> {
        CompiledGraph::record(ctx, self)
    }
}

/// One declared access of a node.
#[derive(Clone, Copy)]
struct Use {
    buffer: vk::Buffer,
    start: u64,
    end: u64,
    write: bool,
    stage: vk::PipelineStageFlags,
    access: vk::AccessFlags,
}

fn overlaps(a: &Use, b: &Use) -> bool {
    a.buffer == b.buffer && a.start < b.end && b.start < a.end
}

fn node_uses(node: &Node) -> Vec<Use> {
    let mk = |b: &Binding,
              write: bool,
              (stage, access): (vk::PipelineStageFlags, vk::AccessFlags)| Use {
        buffer: b.buffer.raw(),
        start: b.offset,
        end: b.offset + b.bytes(),
        write,
        stage,
        access,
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
}

impl BarrierPlanner {
    /// Returns the barrier needed before a node with `uses`, and records them.
    fn before(&mut self, uses: &[Use]) -> Option<PlannedBarrier> {
        let mut hazard = vec![false; self.pending.len()];
        let mut dst_stage = vk::PipelineStageFlags::empty();
        let mut buffers = Vec::new();
        for u in uses {
            for (i, p) in self.pending.iter().enumerate() {
                if !overlaps(u, p) || !(u.write || p.write) {
                    continue;
                }
                hazard[i] = true;
                dst_stage |= u.stage;
                if p.write {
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
        })
    }
}

/// A recorded graph. Submit it any number of times; between submits only
/// buffer contents (inputs, parameter buffers) change.
pub struct CompiledGraph {
    ctx: Arc<Context>,
    name: String,
    pool: vk::CommandPool,
    cmd: vk::CommandBuffer,
    fence: vk::Fence,
    desc_pool: vk::DescriptorPool,
    query_pool: vk::QueryPool,
    labels: Vec<String>,
    barriers: usize,
    pending: bool,
    /// Everything the recording references, kept alive until the graph is dropped.
    _keep_buffers: Vec<Arc<Buffer>>,
    _keep_pipelines: Vec<Arc<Pipeline>>,
}

impl CompiledGraph {
    fn record(ctx: &Arc<Context>, graph: Graph) -> Result<CompiledGraph> {
        let device = &ctx.device;
        let mut g = CompiledGraph {
            ctx: ctx.clone(),
            name: graph.name.clone(),
            pool: vk::CommandPool::null(),
            cmd: vk::CommandBuffer::null(),
            fence: vk::Fence::null(),
            desc_pool: vk::DescriptorPool::null(),
            query_pool: vk::QueryPool::null(),
            labels: graph.nodes.iter().map(|n| n.label.clone()).collect(),
            barriers: 0,
            pending: false,
            _keep_buffers: Vec::new(),
            _keep_pipelines: Vec::new(),
        };
        let name = &graph.name;
        // SAFETY: all handles are created on `device` and owned by `g`, whose
        // Drop destroys them (also on the error paths below).
        unsafe {
            let pool_info =
                vk::CommandPoolCreateInfo::default().queue_family_index(ctx.queue_family);
            g.pool = device
                .create_command_pool(&pool_info, None)
                .map_err(map_oom("vkCreateCommandPool"))?;
            ctx.track(1);
            ctx.name(g.pool, &format!("{name}.pool"));
            let alloc = vk::CommandBufferAllocateInfo::default()
                .command_pool(g.pool)
                .command_buffer_count(1)
                .level(vk::CommandBufferLevel::PRIMARY);
            g.cmd = device
                .allocate_command_buffers(&alloc)
                .map_err(map_oom("vkAllocateCommandBuffers"))?[0];
            ctx.name(g.cmd, &format!("{name}.cmd"));
            g.fence = device
                .create_fence(&vk::FenceCreateInfo::default(), None)
                .map_err(map_oom("vkCreateFence"))?;
            ctx.track(1);
            ctx.name(g.fence, &format!("{name}.fence"));

            let n_sets = graph
                .nodes
                .iter()
                .filter(|n| matches!(n.kind, NodeKind::Dispatch { .. }))
                .count() as u32;
            // Descriptors of each kind over all dispatches.
            let (mut n_storage, mut n_uniform) = (0u32, 0u32);
            for n in &graph.nodes {
                if let NodeKind::Dispatch { pipeline, .. } = &n.kind {
                    for b in &pipeline.reflection().bindings {
                        match b.kind {
                            BindingKind::Storage => n_storage += b.count,
                            BindingKind::Uniform => n_uniform += b.count,
                        }
                    }
                }
            }
            if n_sets > 0 {
                let sizes = [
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
                g.desc_pool = device
                    .create_descriptor_pool(&info, None)
                    .map_err(map_oom("vkCreateDescriptorPool"))?;
                ctx.track(1);
                ctx.name(g.desc_pool, &format!("{name}.descriptors"));
            }
            if ctx.timestamps() {
                let info = vk::QueryPoolCreateInfo::default()
                    .query_type(vk::QueryType::TIMESTAMP)
                    .query_count(graph.nodes.len() as u32 + 1);
                g.query_pool = device
                    .create_query_pool(&info, None)
                    .map_err(map_oom("vkCreateQueryPool"))?;
                ctx.track(1);
                ctx.name(g.query_pool, &format!("{name}.timestamps"));
            }

            let cmd = g.cmd;
            device
                .begin_command_buffer(cmd, &vk::CommandBufferBeginInfo::default())
                .map_err(map_oom("vkBeginCommandBuffer"))?;
            if g.query_pool != vk::QueryPool::null() {
                device.cmd_reset_query_pool(cmd, g.query_pool, 0, graph.nodes.len() as u32 + 1);
            }
            // Order against whatever ran before on the queue (earlier submits
            // of this graph, uploads): submission order alone is no dependency.
            let full = vk::MemoryBarrier::default()
                .src_access_mask(vk::AccessFlags::MEMORY_WRITE)
                .dst_access_mask(vk::AccessFlags::MEMORY_READ | vk::AccessFlags::MEMORY_WRITE);
            device.cmd_pipeline_barrier(
                cmd,
                vk::PipelineStageFlags::ALL_COMMANDS,
                vk::PipelineStageFlags::ALL_COMMANDS,
                vk::DependencyFlags::empty(),
                &[full],
                &[],
                &[],
            );
            if g.query_pool != vk::QueryPool::null() {
                device.cmd_write_timestamp(
                    cmd,
                    vk::PipelineStageFlags::BOTTOM_OF_PIPE,
                    g.query_pool,
                    0,
                );
            }

            let mut planner = BarrierPlanner::default();
            for (ni, node) in graph.nodes.iter().enumerate() {
                let uses = node_uses(node);
                let planned = planner.before(&uses).filter(|_| !graph.skip_barriers);
                if let Some(b) = planned {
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
                    device.cmd_pipeline_barrier(
                        cmd,
                        b.src_stage,
                        b.dst_stage,
                        vk::DependencyFlags::empty(),
                        &[],
                        &bufs,
                        &[],
                    );
                    g.barriers += 1;
                }
                let label =
                    std::ffi::CString::new(node.label.replace('\0', " ")).unwrap_or_default();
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
                        let layouts = [pipeline.set_layout];
                        let info = vk::DescriptorSetAllocateInfo::default()
                            .descriptor_pool(g.desc_pool)
                            .set_layouts(&layouts);
                        let set = device
                            .allocate_descriptor_sets(&info)
                            .map_err(map_oom("vkAllocateDescriptorSets"))?[0];
                        ctx.name(set, &format!("{name}.{}", node.label));
                        let infos: Vec<vk::DescriptorBufferInfo> = bindings
                            .iter()
                            .map(|b| vk::DescriptorBufferInfo {
                                buffer: b.buffer.raw(),
                                offset: b.offset,
                                range: b.bytes(),
                            })
                            .collect();
                        // One write per binding, over its descriptors' run of `infos`.
                        let mut first = 0;
                        let mut writes: Vec<vk::WriteDescriptorSet> = Vec::new();
                        for rb in &pipeline.reflection().bindings {
                            let run = &infos[first..first + rb.count as usize];
                            first += rb.count as usize;
                            writes.push(
                                vk::WriteDescriptorSet::default()
                                    .dst_set(set)
                                    .dst_binding(rb.binding)
                                    .descriptor_type(conv::descriptor_type(rb.kind))
                                    .buffer_info(run),
                            );
                        }
                        device.update_descriptor_sets(&writes, &[]);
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
                            device.cmd_push_constants(
                                cmd,
                                pipeline.layout,
                                vk::ShaderStageFlags::COMPUTE,
                                0,
                                push,
                            );
                        }
                        match dispatch {
                            Dispatch::Fixed([x, y, z]) => device.cmd_dispatch(cmd, *x, *y, *z),
                            Dispatch::Indirect { buffer, offset } => {
                                device.cmd_dispatch_indirect(cmd, buffer.raw(), *offset);
                                g._keep_buffers.push(buffer.clone());
                            }
                        }
                        g._keep_buffers
                            .extend(bindings.iter().map(|b| b.buffer.clone()));
                        g._keep_pipelines.push(pipeline.clone());
                    }
                    NodeKind::Fill { target, value } => {
                        device.cmd_fill_buffer(
                            cmd,
                            target.buffer.raw(),
                            target.offset,
                            target.bytes(),
                            *value,
                        );
                        g._keep_buffers.push(target.buffer.clone());
                    }
                    NodeKind::Copy { src, dst } => {
                        let region = vk::BufferCopy {
                            src_offset: src.offset,
                            dst_offset: dst.offset,
                            size: src.bytes(),
                        };
                        device.cmd_copy_buffer(cmd, src.buffer.raw(), dst.buffer.raw(), &[region]);
                        g._keep_buffers.push(src.buffer.clone());
                        g._keep_buffers.push(dst.buffer.clone());
                    }
                }
                if let Some(d) = ctx.debug_device() {
                    d.cmd_end_debug_utils_label(cmd);
                }
                if g.query_pool != vk::QueryPool::null() {
                    device.cmd_write_timestamp(
                        cmd,
                        vk::PipelineStageFlags::BOTTOM_OF_PIPE,
                        g.query_pool,
                        ni as u32 + 1,
                    );
                }
            }
            // Make every write of the graph available to the host and to the
            // next submission.
            device.cmd_pipeline_barrier(
                cmd,
                vk::PipelineStageFlags::ALL_COMMANDS,
                vk::PipelineStageFlags::ALL_COMMANDS | vk::PipelineStageFlags::HOST,
                vk::DependencyFlags::empty(),
                &[vk::MemoryBarrier::default()
                    .src_access_mask(vk::AccessFlags::MEMORY_WRITE)
                    .dst_access_mask(
                        vk::AccessFlags::MEMORY_READ
                            | vk::AccessFlags::MEMORY_WRITE
                            | vk::AccessFlags::HOST_READ,
                    )],
                &[],
                &[],
            );
            device
                .end_command_buffer(cmd)
                .map_err(map_oom("vkEndCommandBuffer"))?;
        }
        g._keep_buffers.sort_by_key(|b| b.raw());
        g._keep_buffers.dedup_by_key(|b| b.raw());
        Ok(g)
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

    /// Submits the recording. Waits for a previous submission first, so
    /// parameter buffers may be rewritten between calls.
    pub fn submit(&mut self) -> Result<Submission<'_>> {
        self.wait_pending()?;
        self.ctx.submit(self.cmd, self.fence)?;
        self.pending = true;
        Ok(Submission { graph: Some(self) })
    }

    /// Submits and waits.
    pub fn run(&mut self) -> Result<()> {
        self.submit()?.wait()
    }

    fn wait_pending(&mut self) -> Result<()> {
        if self.pending {
            self.pending = false;
            self.ctx.wait(self.fence, &self.name)?;
        }
        Ok(())
    }

    /// GPU time per node of the last completed submission (None when the
    /// device has no timestamps or nothing has completed).
    pub fn timings(&self) -> Result<Option<Vec<NodeTiming>>> {
        if self.query_pool == vk::QueryPool::null() || self.pending {
            return Ok(None);
        }
        let n = self.labels.len() + 1;
        let mut data = vec![0u64; n];
        // SAFETY: all queries were written by the completed submission.
        let r = unsafe {
            self.ctx.device.get_query_pool_results(
                self.query_pool,
                0,
                &mut data,
                vk::QueryResultFlags::TYPE_64,
            )
        };
        match r {
            Ok(()) => {}
            Err(vk::Result::NOT_READY) => return Ok(None),
            Err(e) => return Err(map_oom("vkGetQueryPoolResults")(e)),
        }
        let period = f64::from(self.ctx.info().timestamp_period_ns);
        Ok(Some(
            self.labels
                .iter()
                .enumerate()
                .map(|(i, l)| NodeTiming {
                    label: l.clone(),
                    nanos: data[i + 1].saturating_sub(data[i]) as f64 * period,
                })
                .collect(),
        ))
    }
}

/// An in-flight submission; it borrows the graph, so nothing the recording
/// references can be dropped or resubmitted until the fence has signalled.
/// Dropping it without `wait` waits.
pub struct Submission<'g> {
    graph: Option<&'g mut CompiledGraph>,
}

impl Submission<'_> {
    pub fn wait(mut self) -> Result<()> {
        match self.graph.take() {
            Some(g) => g.wait_pending(),
            None => Ok(()),
        }
    }
}

impl Drop for Submission<'_> {
    fn drop(&mut self) {
        if let Some(g) = self.graph.take() {
            if let Err(e) = g.wait_pending() {
                log::error!("waiting for graph `{}`: {e}", g.name);
            }
        }
    }
}

impl Drop for CompiledGraph {
    fn drop(&mut self) {
        if let Err(e) = self.wait_pending() {
            log::error!("waiting for graph `{}` before teardown: {e}", self.name);
            // SAFETY: the device must be idle before the recording's objects go.
            let _ = unsafe { self.ctx.device.device_wait_idle() };
        }
        let d = &self.ctx.device;
        // SAFETY: the recording is not pending (waited above); the objects
        // were created by `record` on this device and are destroyed once.
        unsafe {
            if self.query_pool != vk::QueryPool::null() {
                d.destroy_query_pool(self.query_pool, None);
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
            start,
            end,
            write,
            stage,
            access,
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
