//! Buffers, typed tensors and host-visible parameter buffers.

use super::context::Context;
use super::conv::map_oom;
use crate::error::{Error, Result};
use ash::vk::{self, Handle};
use gpu_allocator::vulkan::{Allocation, AllocationCreateDesc, AllocationScheme};
use gpu_allocator::MemoryLocation;
use half::f16;
use std::sync::atomic::{AtomicU32, AtomicU64, Ordering};
use std::sync::{Arc, Mutex, OnceLock};

/// Element type of a tensor.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash)]
pub enum DType {
    F16,
    F32,
    I32,
    U32,
    U8,
}

impl DType {
    pub fn size(self) -> usize {
        match self {
            DType::F16 => 2,
            DType::F32 | DType::I32 | DType::U32 => 4,
            DType::U8 => 1,
        }
    }
    pub fn name(self) -> &'static str {
        match self {
            DType::F16 => "f16",
            DType::F32 => "f32",
            DType::I32 => "i32",
            DType::U32 => "u32",
            DType::U8 => "u8",
        }
    }
    fn is_float(self) -> bool {
        matches!(self, DType::F16 | DType::F32)
    }
}

/// What a buffer is used for (every buffer is a storage, uniform and
/// storage texel buffer and a transfer source/destination).
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub struct BufferUsage {
    /// Also usable as indirect dispatch arguments.
    pub indirect: bool,
}

impl BufferUsage {
    pub const STORAGE: BufferUsage = BufferUsage { indirect: false };
    pub const INDIRECT: BufferUsage = BufferUsage { indirect: true };
    fn flags(self) -> vk::BufferUsageFlags {
        let mut f = vk::BufferUsageFlags::STORAGE_BUFFER
            | vk::BufferUsageFlags::UNIFORM_BUFFER
            | vk::BufferUsageFlags::STORAGE_TEXEL_BUFFER
            | vk::BufferUsageFlags::TRANSFER_SRC
            | vk::BufferUsageFlags::TRANSFER_DST;
        if self.indirect {
            f |= vk::BufferUsageFlags::INDIRECT_BUFFER;
        }
        f
    }
}

/// A buffer with its allocation but no reference to the context; owners
/// destroy it explicitly. Used for the context's own staging buffers.
pub(crate) struct RawBuffer {
    pub raw: vk::Buffer,
    pub size: u64,
    allocation: Option<Allocation>,
    name: String,
}

impl RawBuffer {
    pub fn new(
        ctx: &Context,
        name: &str,
        size: u64,
        usage: vk::BufferUsageFlags,
        location: MemoryLocation,
    ) -> Result<RawBuffer> {
        // Zero-sized buffers are invalid in Vulkan; round up so empty tensors work.
        let size = size.max(4).next_multiple_of(4);
        ctx.mem.check(name, size)?;
        let (mut b, requirements) = Self::unbound(ctx, name, size, usage)?;
        let raw = b.raw;
        let alloc = ctx.allocator().allocate(&AllocationCreateDesc {
            name,
            requirements,
            location,
            linear: true,
            allocation_scheme: AllocationScheme::GpuAllocatorManaged,
        });
        let allocation = match alloc {
            Ok(a) => a,
            Err(e) => {
                // SAFETY: the buffer has no memory bound and is unused.
                unsafe { ctx.device.destroy_buffer(raw, None) };
                return Err(Error::Alloc {
                    name: name.to_string(),
                    bytes: size,
                    reason: e.to_string(),
                });
            }
        };
        // SAFETY: memory and offset come from the allocator for these requirements.
        let bound = unsafe {
            ctx.device
                .bind_buffer_memory(raw, allocation.memory(), allocation.offset())
        };
        if let Err(e) = bound {
            // SAFETY: unused buffer; allocation returned to the allocator.
            unsafe { ctx.device.destroy_buffer(raw, None) };
            let _ = ctx.allocator().free(allocation);
            return Err(map_oom("vkBindBufferMemory")(e));
        }
        ctx.mem.add(raw.as_raw(), name, allocation.size());
        b.allocation = Some(allocation);
        Ok(b)
    }

    /// A labelled buffer of `size` bytes (rounded up to a word) with no
    /// memory bound: the first step of [`RawBuffer::new`], and on its own a
    /// graph transient, which its graph binds into its arena at compile
    /// time. Returns its memory requirements.
    fn unbound(
        ctx: &Context,
        name: &str,
        size: u64,
        usage: vk::BufferUsageFlags,
    ) -> Result<(RawBuffer, vk::MemoryRequirements)> {
        let size = size.max(4).next_multiple_of(4);
        let info = vk::BufferCreateInfo::default()
            .size(size)
            .usage(usage)
            .sharing_mode(vk::SharingMode::EXCLUSIVE);
        // SAFETY: valid device and create info.
        let raw =
            unsafe { ctx.device.create_buffer(&info, None) }.map_err(map_oom("vkCreateBuffer"))?;
        // SAFETY: `raw` was just created on this device.
        let requirements = unsafe { ctx.device.get_buffer_memory_requirements(raw) };
        ctx.name(raw, name);
        let b = RawBuffer {
            raw,
            size,
            allocation: None,
            name: name.to_string(),
        };
        Ok((b, requirements))
    }

    pub fn destroy(mut self, ctx: &Context) {
        // SAFETY: callers guarantee no pending GPU work uses the buffer.
        unsafe { ctx.device.destroy_buffer(self.raw, None) };
        if let Some(a) = self.allocation.take() {
            ctx.mem.sub(self.raw.as_raw(), a.size());
            if let Err(e) = ctx.allocator().free(a) {
                log::error!("freeing `{}`: {e}", self.name);
            }
        }
    }

    fn mapped(&self) -> Result<&[u8]> {
        self.allocation
            .as_ref()
            .and_then(|a| a.mapped_slice())
            .ok_or_else(|| Error::tensor(&self.name, "buffer is not host-visible"))
    }

    pub fn write(&self, offset: usize, data: &[u8]) -> Result<()> {
        let ptr = self
            .allocation
            .as_ref()
            .and_then(|a| a.mapped_ptr())
            .ok_or_else(|| Error::tensor(&self.name, "buffer is not host-visible"))?;
        if offset + data.len() > self.size as usize {
            return Err(Error::tensor(&self.name, "write out of bounds"));
        }
        // SAFETY: the mapping is persistent and at least `size` bytes long
        // (bounds checked above); no Rust reference to the mapped bytes is
        // live during the copy, and callers guarantee the GPU is not using
        // the range (see ParamBuffer::write and Context::upload_raw).
        unsafe {
            std::ptr::copy_nonoverlapping(
                data.as_ptr(),
                (ptr.as_ptr() as *mut u8).add(offset),
                data.len(),
            )
        };
        Ok(())
    }

    pub fn read(&self, offset: usize, out: &mut [u8]) -> Result<()> {
        let slice = self.mapped()?;
        let src = slice
            .get(offset..offset + out.len())
            .ok_or_else(|| Error::tensor(&self.name, "read out of bounds"))?;
        out.copy_from_slice(src);
        Ok(())
    }
}

/// A budget error of a staging buffer names the tensor it was for.
fn staging_for(e: Error, verb: &str, name: &str) -> Error {
    e.budget_note(
        |w| w.contains("cvrecon.staging."),
        &format!(", {verb} {name}"),
    )
}

/// A device buffer owned by the engine. Destroyed on drop.
pub struct Buffer {
    ctx: Arc<Context>,
    inner: Option<RawBuffer>,
    host_visible: bool,
    usage: BufferUsage,
    /// Runs of recorded graphs that use the buffer and have not completed.
    in_flight: AtomicU32,
    /// Set for a graph transient ([`Buffer::transient`]).
    transient: Option<Transient>,
}

/// A graph transient's memory: none until its graph is compiled, then a
/// range of the graph's arena, which buffers whose lifetimes in the graph
/// do not overlap share (`super::graph`, "Transients").
pub(crate) struct Transient {
    /// The graph that owns it ([`super::Graph`]'s id).
    pub owner: u64,
    pub requirements: vk::MemoryRequirements,
    /// The arena and the byte offset in it, once bound.
    pub bound: OnceLock<(Arc<Arena>, u64)>,
}

/// Device memory shared by the transients of one compiled graph; freed
/// when the last of them is dropped.
pub(crate) struct Arena {
    ctx: Arc<Context>,
    allocation: Mutex<Option<Allocation>>,
    /// Its key in the memory ledger and the barrier planner: a value with
    /// the top bit set, so no buffer handle (a user-space address or a
    /// small index) equals it.
    pub key: u64,
}

static NEXT_ARENA: AtomicU64 = AtomicU64::new(1);

impl Arena {
    /// Allocates `bytes` of device memory for `requirements` (their
    /// alignment and memory types), counted under `name`.
    pub(crate) fn new(
        ctx: &Arc<Context>,
        name: &str,
        bytes: u64,
        requirements: vk::MemoryRequirements,
    ) -> Result<Arc<Arena>> {
        ctx.mem.check(name, bytes)?;
        let req = vk::MemoryRequirements {
            size: bytes,
            ..requirements
        };
        let allocation = ctx
            .allocator()
            .allocate(&AllocationCreateDesc {
                name,
                requirements: req,
                location: MemoryLocation::GpuOnly,
                linear: true,
                allocation_scheme: AllocationScheme::GpuAllocatorManaged,
            })
            .map_err(|e| Error::Alloc {
                name: name.to_string(),
                bytes,
                reason: e.to_string(),
            })?;
        let key = (1 << 63) | NEXT_ARENA.fetch_add(1, Ordering::Relaxed);
        ctx.mem.add(key, name, allocation.size());
        Ok(Arc::new(Arena {
            ctx: ctx.clone(),
            allocation: Mutex::new(Some(allocation)),
            key,
        }))
    }

    /// Binds `buffer` (a transient) at byte `offset` of the arena.
    pub(crate) fn bind(self: &Arc<Arena>, buffer: &Buffer, offset: u64) -> Result<()> {
        let t = buffer.transient.as_ref().ok_or_else(|| {
            Error::tensor(
                buffer.name(),
                "is not a graph transient; it has its own memory",
            )
        })?;
        let guard = self
            .allocation
            .lock()
            .map_err(|_| Error::tensor(buffer.name(), "arena lock poisoned"))?;
        let a = guard
            .as_ref()
            .ok_or_else(|| Error::tensor(buffer.name(), "the arena was freed"))?;
        // SAFETY: the buffer has no memory bound yet (`bound` is unset); the
        // range lies in the allocation and meets the buffer's alignment
        // (the graph's packing aligns every offset, the allocation is
        // aligned to the largest requirement).
        unsafe {
            self.ctx
                .device
                .bind_buffer_memory(buffer.raw(), a.memory(), a.offset() + offset)
        }
        .map_err(map_oom("vkBindBufferMemory"))?;
        t.bound
            .set((self.clone(), offset))
            .map_err(|_| Error::tensor(buffer.name(), "a transient is bound only once"))
    }
}

impl Drop for Arena {
    fn drop(&mut self) {
        let taken = self.allocation.get_mut().ok().and_then(|a| a.take());
        if let Some(a) = taken {
            self.ctx.mem.sub(self.key, a.size());
            if let Err(e) = self.ctx.allocator().free(a) {
                log::error!("freeing a graph arena: {e}");
            }
        }
    }
}

impl Buffer {
    /// A device-local storage buffer of `bytes` bytes.
    pub fn new(ctx: &Arc<Context>, name: &str, bytes: u64, usage: BufferUsage) -> Result<Buffer> {
        let inner = RawBuffer::new(ctx, name, bytes, usage.flags(), MemoryLocation::GpuOnly)?;
        Ok(Self::wrap(ctx, inner, false, usage, None))
    }

    /// `inner` as a tracked buffer of `ctx`.
    fn wrap(
        ctx: &Arc<Context>,
        inner: RawBuffer,
        host_visible: bool,
        usage: BufferUsage,
        transient: Option<Transient>,
    ) -> Buffer {
        ctx.track(1);
        Buffer {
            ctx: ctx.clone(),
            inner: Some(inner),
            host_visible,
            usage,
            in_flight: AtomicU32::new(0),
            transient,
        }
    }

    /// A device-local storage buffer with no memory of its own: a graph
    /// transient of graph `owner` ([`super::Graph::transient`]). The host
    /// cannot read or write it.
    pub(crate) fn transient(
        ctx: &Arc<Context>,
        name: &str,
        bytes: u64,
        owner: u64,
    ) -> Result<Buffer> {
        let usage = BufferUsage::STORAGE;
        let (inner, requirements) = RawBuffer::unbound(ctx, name, bytes, usage.flags())?;
        let transient = Transient {
            owner,
            requirements,
            bound: OnceLock::new(),
        };
        Ok(Self::wrap(ctx, inner, false, usage, Some(transient)))
    }

    /// Its transient state, for a graph transient.
    pub(crate) fn transient_state(&self) -> Option<&Transient> {
        self.transient.as_ref()
    }

    /// Where a bound transient's memory is: (arena key, offset).
    pub(crate) fn alias(&self) -> Option<(u64, u64)> {
        let t = self.transient.as_ref()?;
        t.bound.get().map(|(a, off)| (a.key, *off))
    }

    /// A graph transient's memory is shared with others by lifetime: the
    /// host has no access to it.
    fn check_host_access(&self, verb: &str) -> Result<()> {
        match self.transient {
            Some(_) => Err(Error::tensor(
                self.name(),
                format!(
                    "cannot {verb} it: it is a graph transient, whose memory other \
                     transients of its graph reuse outside its lifetime"
                ),
            )),
            None => Ok(()),
        }
    }

    fn host(ctx: &Arc<Context>, name: &str, bytes: u64, usage: BufferUsage) -> Result<Buffer> {
        let inner = RawBuffer::new(ctx, name, bytes, usage.flags(), MemoryLocation::CpuToGpu)?;
        Ok(Self::wrap(ctx, inner, true, usage, None))
    }

    fn inner(&self) -> &RawBuffer {
        // Invariant: `inner` is Some until drop.
        match &self.inner {
            Some(b) => b,
            None => unreachable!("buffer used after drop"),
        }
    }

    pub fn raw(&self) -> vk::Buffer {
        self.inner().raw
    }
    pub fn size(&self) -> u64 {
        self.inner().size
    }
    pub fn name(&self) -> &str {
        &self.inner().name
    }
    /// Whether it can hold indirect dispatch arguments.
    pub fn is_indirect(&self) -> bool {
        self.usage.indirect
    }
    pub fn context(&self) -> &Arc<Context> {
        &self.ctx
    }

    /// Counts a graph run that uses the buffer in or out (`CompiledGraph`).
    pub(crate) fn mark_in_flight(&self, busy: bool) {
        if busy {
            self.in_flight.fetch_add(1, Ordering::AcqRel);
        } else {
            let _ = self
                .in_flight
                .fetch_update(Ordering::AcqRel, Ordering::Acquire, |v| v.checked_sub(1));
        }
    }

    /// Whether a graph run that uses the buffer has not completed.
    pub fn in_flight(&self) -> bool {
        self.in_flight.load(Ordering::Acquire) > 0
    }

    /// Mapped memory is read and written by the host directly: not while a
    /// submission that uses it may still run (after a timed-out wait).
    fn check_idle(&self, verb: &str) -> Result<()> {
        match self.host_visible && self.in_flight() {
            true => Err(Error::tensor(
                self.name(),
                format!(
                    "cannot {verb} it: a submission that uses it has not completed \
                     (an earlier wait failed); run or drop that graph first"
                ),
            )),
            false => Ok(()),
        }
    }

    /// Writes bytes at `offset` (through staging unless host-visible).
    pub fn write_bytes(&self, offset: u64, data: &[u8]) -> Result<()> {
        self.check_host_access("write")?;
        if offset + data.len() as u64 > self.size() {
            return Err(Error::tensor(
                self.name(),
                format!(
                    "write of {} bytes at {offset} exceeds size {}",
                    data.len(),
                    self.size()
                ),
            ));
        }
        if self.host_visible {
            self.check_idle("write")?;
            return self.inner().write(offset as usize, data);
        }
        self.ctx
            .upload_raw(self.raw(), offset, data)
            .map_err(|e| staging_for(e, "uploading", self.name()))
    }

    /// Reads `len` bytes at `offset`.
    pub fn read_bytes(&self, offset: u64, len: usize) -> Result<Vec<u8>> {
        self.check_host_access("read")?;
        if offset + len as u64 > self.size() {
            return Err(Error::tensor(
                self.name(),
                format!(
                    "read of {len} bytes at {offset} exceeds size {}",
                    self.size()
                ),
            ));
        }
        if self.host_visible {
            self.check_idle("read")?;
            let mut out = vec![0u8; len];
            self.inner().read(offset as usize, &mut out)?;
            return Ok(out);
        }
        self.ctx
            .download_raw(self.raw(), offset, len)
            .map_err(|e| staging_for(e, "reading back", self.name()))
    }

    /// Fills the buffer with a 32-bit pattern (through staging).
    pub fn fill_u32(&self, value: u32) -> Result<()> {
        let words = (self.size() / 4) as usize;
        self.write_bytes(0, bytemuck::cast_slice(&vec![value; words]))
    }
}

impl Drop for Buffer {
    fn drop(&mut self) {
        if let Some(b) = self.inner.take() {
            // A staging copy into or out of this buffer may still run after
            // a failed wait (a graph's submissions keep their buffers alive
            // themselves): wait for the device first, or leak the memory.
            if !self.ctx.settle_transfer_before_free() {
                std::mem::forget(b);
                return;
            }
            b.destroy(&self.ctx);
            self.ctx.track(-1);
        }
    }
}

/// Bindings per blocked tensor of the block-aware shader builds
/// (shaders/seg.glsl), narrowest first: `SEGMENTED` takes 4, `SEGMENTED` +
/// `SEG8` takes 8. A dispatch runs the narrowest build that holds its
/// tensors' blocks ([`crate::ops`]`::expand_bindings`): the 8-binding builds
/// need more descriptors per stage (35 for the sparse conv) than the
/// desktop baseline profile guarantees (31), so they are only created where
/// a tensor has more than 4 blocks, which takes a device with a small
/// maxStorageBufferRange (lavapipe: 128 MiB; the 64×7 FP32 fine UNet input
/// of case-a's full grid needs 5 blocks there).
pub const SEG_BUILDS: [usize; 2] = [4, 8];

/// Most column blocks a [`Tensor::rows`] tensor may have: the widest
/// block-aware build's bindings per tensor.
pub const MAX_BLOCKS: usize = SEG_BUILDS[SEG_BUILDS.len() - 1];

/// The column blocks of a `[rows, cols]` tensor that is larger than one
/// storage-buffer descriptor may cover (lavapipe's maxStorageBufferRange is
/// 128 MiB; the case-a fine level needs 230 MB for its UNet input alone).
/// Block `b` holds columns `[b·width, (b+1)·width)` of every row, row-major
/// with row stride `width`, at byte `b·stride_bytes` of the buffer; each block
/// is bound as its own descriptor. Element (r, c) is in block `c / width` at
/// index `r·width + c % width`.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct Blocks {
    /// Columns per block, a multiple of 4 (so no vec4 straddles two blocks).
    pub width: usize,
    pub count: usize,
    /// Bytes from one block to the next (a multiple of 256).
    pub stride_bytes: u64,
    /// The blocked matrix: `[rows, cols]`. A [`Tensor::rows`] tensor is its
    /// own shape; a [`Tensor::views`] store is one row of all its elements.
    pub rows: usize,
    pub cols: usize,
}

impl Blocks {
    /// `count` blocks of `width` columns taking `block_bytes` each, placed
    /// 256 bytes aligned (the largest minStorageBufferOffsetAlignment Vulkan
    /// allows), of a `[rows, cols]` matrix.
    fn new(width: usize, count: usize, block_bytes: u64, rows: usize, cols: usize) -> Blocks {
        Blocks {
            width,
            count,
            stride_bytes: block_bytes.next_multiple_of(256),
            rows,
            cols,
        }
    }
}

/// Integer element types a tensor holds ([`Tensor::from_ints`]).
pub trait IntElement: bytemuck::Pod {
    const DTYPE: DType;
}
impl IntElement for u32 {
    const DTYPE: DType = DType::U32;
}
impl IntElement for i32 {
    const DTYPE: DType = DType::I32;
}

/// A named, shaped, typed view of a device buffer.
#[derive(Clone)]
pub struct Tensor {
    buf: Arc<Buffer>,
    shape: Vec<usize>,
    dtype: DType,
    name: String,
    blocks: Option<Blocks>,
}

impl Tensor {
    /// A new zero-initialised device tensor.
    pub fn new(ctx: &Arc<Context>, name: &str, shape: &[usize], dtype: DType) -> Result<Tensor> {
        Self::with_usage(ctx, name, shape, dtype, BufferUsage::STORAGE)
    }

    pub fn with_usage(
        ctx: &Arc<Context>,
        name: &str,
        shape: &[usize],
        dtype: DType,
        usage: BufferUsage,
    ) -> Result<Tensor> {
        let bytes = plain_bytes(ctx, name, shape, dtype)?;
        let buf = Buffer::new(ctx, name, bytes, usage)?;
        buf.fill_u32(0)?;
        Ok(Self::wrap(buf, shape.to_vec(), dtype, name, None))
    }

    /// `buf` as tensor `name`.
    fn wrap(
        buf: Buffer,
        shape: Vec<usize>,
        dtype: DType,
        name: &str,
        blocks: Option<Blocks>,
    ) -> Tensor {
        Tensor {
            buf: Arc::new(buf),
            shape,
            dtype,
            name: name.to_string(),
            blocks,
        }
    }

    /// A zeroed `[rows, cols]` tensor that may exceed one descriptor's range
    /// ([`Context::binding_limit`]): then it is stored as up to
    /// [`MAX_BLOCKS`] column [`Blocks`], and only the block-aware shader
    /// variants take it. A tensor that fits is an ordinary one.
    pub fn rows(
        ctx: &Arc<Context>,
        name: &str,
        rows: usize,
        cols: usize,
        dtype: DType,
    ) -> Result<Tensor> {
        let rows = rows.max(1);
        match Self::row_blocks(ctx, name, rows, cols, dtype)? {
            None => Self::new(ctx, name, &[rows, cols], dtype),
            Some(blocks) => Self::from_blocks(ctx, name, vec![rows, cols], dtype, blocks),
        }
    }

    /// The column blocks of a `[rows, cols]` tensor ([`Tensor::rows`]);
    /// None when it fits one descriptor.
    fn row_blocks(
        ctx: &Context,
        name: &str,
        rows: usize,
        cols: usize,
        dtype: DType,
    ) -> Result<Option<Blocks>> {
        let elem = dtype.size() as u64;
        let limit = ctx.binding_limit();
        if checked_bytes(name, rows, cols, dtype)? <= limit {
            return Ok(None);
        }
        let per_col = rows as u64 * elem;
        // The fewest blocks of whole vec4 columns that fit a descriptor,
        // then the columns spread evenly over them (the last block pads
        // less than 4 columns instead of up to a block's width).
        let widest = ((limit / per_col) as usize) / 4 * 4;
        let count = if widest == 0 {
            usize::MAX
        } else {
            cols.div_ceil(widest)
        };
        let width = cols.div_ceil(count.max(1)).next_multiple_of(4);
        if count > MAX_BLOCKS {
            return Err(Error::Budget {
                what: format!(
                    "rows of `{name}` ({cols} columns of {}, at most {MAX_BLOCKS} blocks of {limit} bytes)",
                    dtype.name()
                ),
                needed: rows as u64,
                budget: Self::max_rows(ctx, cols, dtype) as u64,
            });
        }
        Ok(Some(Blocks::new(
            width,
            count,
            per_col * width as u64,
            rows,
            cols,
        )))
    }

    /// A graph transient of graph `owner`: a `[rows, cols]` tensor laid
    /// out as [`Tensor::rows`] lays it out (column-blocked past one
    /// descriptor), with no memory until the graph is compiled
    /// ([`super::Graph::transient_rows`]).
    pub(crate) fn transient_rows(
        ctx: &Arc<Context>,
        name: &str,
        rows: usize,
        cols: usize,
        dtype: DType,
        owner: u64,
    ) -> Result<Tensor> {
        let rows = rows.max(1);
        let blocks = Self::row_blocks(ctx, name, rows, cols, dtype)?;
        let bytes = match blocks {
            Some(b) => b.stride_bytes * b.count as u64,
            None => checked_bytes(name, rows, cols, dtype)?,
        };
        let buf = Buffer::transient(ctx, name, bytes, owner)?;
        Ok(Self::wrap(buf, vec![rows, cols], dtype, name, blocks))
    }

    /// A graph transient of graph `owner` of any shape within the device's
    /// maxStorageBufferRange ([`super::Graph::transient`]).
    pub(crate) fn transient(
        ctx: &Arc<Context>,
        name: &str,
        shape: &[usize],
        dtype: DType,
        owner: u64,
    ) -> Result<Tensor> {
        let bytes = plain_bytes(ctx, name, shape, dtype)?;
        let buf = Buffer::transient(ctx, name, bytes, owner)?;
        Ok(Self::wrap(buf, shape.to_vec(), dtype, name, None))
    }

    /// A zeroed blocked tensor: `blocks.count` blocks `blocks.stride_bytes`
    /// apart in one buffer.
    fn from_blocks(
        ctx: &Arc<Context>,
        name: &str,
        shape: Vec<usize>,
        dtype: DType,
        blocks: Blocks,
    ) -> Result<Tensor> {
        let bytes = blocks.stride_bytes * blocks.count as u64;
        let buf = Buffer::new(ctx, name, bytes, BufferUsage::STORAGE)?;
        buf.fill_u32(0)?;
        Ok(Self::wrap(buf, shape, dtype, name, Some(blocks)))
    }

    /// How many views of `view_bytes` one descriptor covers
    /// ([`Context::binding_limit`]); at least 1 (a single view larger than
    /// a descriptor is refused by [`Tensor::views`]).
    pub fn views_per_block(ctx: &Context, view_bytes: u64) -> usize {
        (ctx.binding_limit() / view_bytes.max(1)).clamp(1, u64::from(u32::MAX)) as usize
    }

    /// A zeroed per-view store `[V, ...]` (`shape[0]` = V views, each view
    /// contiguous) kept as blocks of `per_block` whole views, each block its
    /// own descriptor (view v in block v / per_block, at view v % per_block).
    /// With `per_block >= V` it is an ordinary tensor. Block-aware shaders
    /// address it as one row (shaders/seg.glsl); the RCCV stores use it
    /// (docs/design.md, "RCCV stores").
    pub fn views(
        ctx: &Arc<Context>,
        name: &str,
        shape: &[usize],
        dtype: DType,
        per_block: usize,
    ) -> Result<Tensor> {
        let views = shape.first().copied().unwrap_or(0);
        let numel = checked_numel(name, shape)?;
        let per_view = numel / views.max(1);
        let per_block = per_block.max(1);
        if per_block >= views {
            return Self::new(ctx, name, shape, dtype);
        }
        let width = per_block * per_view;
        let view_bytes = (per_view * dtype.size()) as u64;
        let block_bytes = width as u64 * dtype.size() as u64;
        let limit = ctx.binding_limit();
        if block_bytes > limit || width % 4 != 0 {
            return Err(Error::tensor(
                name,
                format!(
                    "{per_block} views of {view_bytes} bytes per block do not fit one descriptor \
                     ({limit} bytes) in whole vec4s"
                ),
            ));
        }
        let count = views.div_ceil(per_block);
        if count > MAX_BLOCKS {
            return Err(Error::Budget {
                what: format!(
                    "views of `{name}` ({view_bytes} bytes each, at most {MAX_BLOCKS} blocks of {limit} bytes)"
                ),
                needed: views as u64,
                budget: (MAX_BLOCKS * Self::views_per_block(ctx, view_bytes)) as u64,
            });
        }
        let blocks = Blocks::new(width, count, block_bytes, 1, numel);
        Self::from_blocks(ctx, name, shape.to_vec(), dtype, blocks)
    }

    /// The most rows a [`Tensor::rows`] tensor of `cols` columns can have:
    /// [`MAX_BLOCKS`] blocks of at least ceil(cols / MAX_BLOCKS) columns
    /// (rounded up to 4), each within one descriptor.
    pub fn max_rows(ctx: &Context, cols: usize, dtype: DType) -> usize {
        Self::max_rows_in(ctx, cols, dtype, MAX_BLOCKS)
    }

    /// [`Tensor::max_rows`] for a shader binding that takes at most
    /// `blocks` column blocks.
    pub fn max_rows_in(ctx: &Context, cols: usize, dtype: DType, blocks: usize) -> usize {
        let width = cols.div_ceil(blocks.max(1)).next_multiple_of(4).max(4) as u64;
        (ctx.binding_limit() / (width * dtype.size() as u64)).min(u64::from(u32::MAX)) as usize
    }

    /// [`Tensor::rows`] in the engine's activation dtype.
    pub fn activation_rows(
        ctx: &Arc<Context>,
        name: &str,
        rows: usize,
        cols: usize,
    ) -> Result<Tensor> {
        Self::rows(ctx, name, rows, cols, ctx.storage().dtype())
    }

    /// The column blocks, or `None` for an ordinary tensor.
    pub fn blocks(&self) -> Option<Blocks> {
        self.blocks
    }

    /// `n` bindings (a [`SEG_BUILDS`] width, at least the block count) for a
    /// block-aware shader: the blocks in order, the last repeated; an
    /// ordinary tensor is bound whole every time.
    pub fn block_bindings(&self, n: usize) -> Vec<super::Binding> {
        match self.blocks {
            None => (0..n).map(|_| self.into()).collect(),
            Some(b) => {
                let len =
                    (b.rows as u64 * b.width as u64 * self.dtype.size() as u64).next_multiple_of(4);
                (0..n)
                    .map(|i| {
                        let i = i.min(b.count - 1) as u64;
                        super::Binding::range(&self.buf, i * b.stride_bytes, len)
                    })
                    .collect()
            }
        }
    }

    /// Each contiguous run of the blocked layout: (byte offset in the
    /// logical row-major layout, byte offset in the buffer, bytes), one per
    /// (row, block).
    fn block_runs(&self, b: Blocks) -> impl Iterator<Item = (usize, usize, usize)> + '_ {
        let elem = self.dtype.size();
        let (rows, cols) = (b.rows, b.cols);
        (0..rows).flat_map(move |r| {
            (0..b.count).map(move |blk| {
                let c0 = blk * b.width;
                let n = b.width.min(cols - c0);
                let raw = blk * b.stride_bytes as usize + r * b.width * elem;
                ((r * cols + c0) * elem, raw, n * elem)
            })
        })
    }

    /// The raw bytes of the logical layout (blocks gathered back into rows).
    fn read_logical(&self) -> Result<Vec<u8>> {
        let raw = self.buf.read_bytes(0, self.raw_bytes() as usize)?;
        let Some(b) = self.blocks else {
            return Ok(raw);
        };
        let mut out = vec![0u8; self.numel() * self.dtype.size()];
        for (lo, ro, n) in self.block_runs(b) {
            out[lo..lo + n].copy_from_slice(&raw[ro..ro + n]);
        }
        Ok(out)
    }

    /// Writes bytes of the logical layout (scattered into blocks).
    fn write_logical(&self, data: &[u8]) -> Result<()> {
        let Some(b) = self.blocks else {
            return self.buf.write_bytes(0, data);
        };
        let mut raw = vec![0u8; self.buf.size() as usize];
        for (lo, ro, n) in self.block_runs(b) {
            raw[ro..ro + n].copy_from_slice(&data[lo..lo + n]);
        }
        self.buf.write_bytes(0, &raw)
    }

    /// Bytes a whole-buffer view covers: the logical size, or every block.
    fn raw_bytes(&self) -> u64 {
        match self.blocks {
            None => self.bytes(),
            Some(_) => self.buf.size(),
        }
    }

    /// A tensor of the engine's activation dtype (F16, or F32 in FP32 mode).
    pub fn activation(ctx: &Arc<Context>, name: &str, shape: &[usize]) -> Result<Tensor> {
        Self::new(ctx, name, shape, ctx.storage().dtype())
    }

    /// Uploads f32 values, converting to the tensor's float dtype.
    pub fn from_f32(
        ctx: &Arc<Context>,
        name: &str,
        shape: &[usize],
        dtype: DType,
        data: &[f32],
    ) -> Result<Tensor> {
        let t = Self::new(ctx, name, shape, dtype)?;
        t.write_f32(data)?;
        Ok(t)
    }

    /// A new tensor of `T`'s dtype holding `data` (u32 or i32 elements).
    pub fn from_ints<T: IntElement>(
        ctx: &Arc<Context>,
        name: &str,
        shape: &[usize],
        data: &[T],
    ) -> Result<Tensor> {
        let t = Self::new(ctx, name, shape, T::DTYPE)?;
        t.write_pod(data)?;
        Ok(t)
    }

    pub fn shape(&self) -> &[usize] {
        &self.shape
    }
    pub fn dtype(&self) -> DType {
        self.dtype
    }
    pub fn name(&self) -> &str {
        &self.name
    }
    pub fn numel(&self) -> usize {
        self.shape.iter().product()
    }
    pub fn bytes(&self) -> u64 {
        (self.numel() * self.dtype.size()) as u64
    }
    pub fn buffer(&self) -> &Arc<Buffer> {
        &self.buf
    }

    fn check_len(&self, n: usize) -> Result<()> {
        if n != self.numel() {
            return Err(Error::tensor(
                &self.name,
                format!(
                    "expected {} elements (shape {:?}), got {n}",
                    self.numel(),
                    self.shape
                ),
            ));
        }
        Ok(())
    }

    /// Writes f32 values, converting to F16 with `half` where needed.
    pub fn write_f32(&self, data: &[f32]) -> Result<()> {
        self.check_len(data.len())?;
        match self.dtype {
            DType::F32 => self.write_logical(bytemuck::cast_slice(data)),
            DType::F16 => {
                let mut h = vec![f16::ZERO; data.len()];
                half::slice::HalfFloatSliceExt::convert_from_f32_slice(&mut h[..], data);
                self.write_logical(bytemuck::cast_slice(&h))
            }
            d => Err(Error::tensor(
                &self.name,
                format!("write_f32 on a {} tensor", d.name()),
            )),
        }
    }

    /// Reads the tensor as f32 (F16 is widened).
    pub fn read_f32(&self) -> Result<Vec<f32>> {
        let bytes = self.read_logical()?;
        match self.dtype {
            DType::F32 => Ok(bytemuck::pod_collect_to_vec(&bytes)),
            DType::F16 => {
                let h: Vec<f16> = bytemuck::pod_collect_to_vec(&bytes);
                let mut out = vec![0f32; h.len()];
                half::slice::HalfFloatSliceExt::convert_to_f32_slice(&h[..], &mut out);
                Ok(out)
            }
            DType::I32 => Ok(bytemuck::pod_collect_to_vec::<u8, i32>(&bytes)
                .into_iter()
                .map(|v| v as f32)
                .collect()),
            DType::U32 => Ok(bytemuck::pod_collect_to_vec::<u8, u32>(&bytes)
                .into_iter()
                .map(|v| v as f32)
                .collect()),
            DType::U8 => Ok(bytes.into_iter().map(f32::from).collect()),
        }
    }

    /// `T` has the size of the tensor's elements.
    fn check_element<T>(&self) -> Result<()> {
        let n = std::mem::size_of::<T>();
        if n != self.dtype.size() {
            let why = format!("element size {n} does not match {}", self.dtype.name());
            return Err(Error::tensor(&self.name, why));
        }
        Ok(())
    }

    /// Writes raw elements of the tensor's own type.
    pub fn write_pod<T: bytemuck::Pod>(&self, data: &[T]) -> Result<()> {
        self.check_element::<T>()?;
        self.check_len(data.len())?;
        self.write_logical(bytemuck::cast_slice(data))
    }

    /// Reads raw elements of the tensor's own type.
    pub fn read_pod<T: bytemuck::Pod>(&self) -> Result<Vec<T>> {
        self.check_element::<T>()?;
        let bytes = self.read_logical()?;
        Ok(bytemuck::pod_collect_to_vec(&bytes))
    }

    /// Same buffer, its first `numel(shape)` elements in another shape (a
    /// scratch tensor shared by ops of different sizes).
    pub fn view(&self, name: &str, shape: &[usize]) -> Result<Tensor> {
        let n = checked_numel(name, shape)?;
        if n > self.numel() || self.blocks.is_some() {
            return Err(Error::tensor(
                &self.name,
                format!(
                    "cannot hold a view {name} {shape:?} ({n} elements; it has {}{})",
                    self.numel(),
                    if self.blocks.is_some() {
                        ", column-blocked"
                    } else {
                        ""
                    }
                ),
            ));
        }
        Ok(Tensor {
            shape: shape.to_vec(),
            name: name.to_string(),
            ..self.clone()
        })
    }

    pub fn is_float(&self) -> bool {
        self.dtype.is_float()
    }
}

/// The bytes of an ordinary (not column-blocked) tensor: within the
/// device's maxStorageBufferRange, else a named error.
fn plain_bytes(ctx: &Context, name: &str, shape: &[usize], dtype: DType) -> Result<u64> {
    let bytes = checked_bytes(name, checked_numel(name, shape)?, 1, dtype)?;
    let max = ctx.info().limits.max_storage_buffer_range as u64;
    if bytes > max {
        return Err(Error::tensor(
            name,
            format!("{bytes} bytes exceed the device's maxStorageBufferRange ({max})"),
        ));
    }
    Ok(bytes)
}

/// The bytes of `rows × cols` elements of `dtype`, or a named error when
/// the size overflows.
fn checked_bytes(name: &str, rows: usize, cols: usize, dtype: DType) -> Result<u64> {
    (rows as u64)
        .checked_mul(cols as u64)
        .and_then(|n| n.checked_mul(dtype.size() as u64))
        .ok_or_else(|| Error::tensor(name, "size overflows"))
}

fn checked_numel(name: &str, shape: &[usize]) -> Result<usize> {
    shape
        .iter()
        .try_fold(1usize, |a, &d| a.checked_mul(d))
        .ok_or_else(|| Error::tensor(name, format!("shape {shape:?} overflows")))
}

/// A host-visible buffer for values that change per submit (poses, counts).
/// Written directly by the host; writes become visible to the next submit.
pub struct ParamBuffer {
    buf: Arc<Buffer>,
}

impl ParamBuffer {
    pub fn new(ctx: &Arc<Context>, name: &str, bytes: u64) -> Result<ParamBuffer> {
        Ok(ParamBuffer {
            buf: Arc::new(Buffer::host(ctx, name, bytes, BufferUsage::STORAGE)?),
        })
    }

    /// Writes a POD value (or slice) at `offset`. A write while a graph run
    /// that uses this buffer has not completed (after a failed wait) is an
    /// error naming the buffer; `CompiledGraph::run` returns only after its
    /// last submission completed.
    pub fn write<T: bytemuck::Pod>(&self, offset: u64, value: &[T]) -> Result<()> {
        self.buf.write_bytes(offset, bytemuck::cast_slice(value))
    }

    pub fn read<T: bytemuck::Pod>(&self, offset: u64, count: usize) -> Result<Vec<T>> {
        let bytes = self
            .buf
            .read_bytes(offset, count * std::mem::size_of::<T>())?;
        Ok(bytemuck::pod_collect_to_vec(&bytes))
    }

    pub fn buffer(&self) -> &Arc<Buffer> {
        &self.buf
    }
}
