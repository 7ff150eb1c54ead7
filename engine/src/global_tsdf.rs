//! The GPU-resident global TSDF of a streaming session (docs/design.md,
//! "Global TSDF"):
//! fine voxels in blocks of [`BLOCK`]³, allocated on first touch and found
//! through a GPU hash keyed by the packed block coordinate
//! (shaders/global_tsdf_*.comp, the sparse module's hash table). Each
//! voxel holds the running average T and the weight W in f32:
//!
//! `W' = W + w`, `T' = T + w·(t − T) / W'`
//!
//! the weighted running average of [`crate::fragment::GlobalTsdf`], its CPU
//! twin (which keeps f64 sums). Integration is two passes over a
//! fragment's voxels: allocate the missing blocks, then fold the values in.
//! The pool of blocks is paged: pages of at most [`GpuTsdf::page_blocks`]
//! blocks (one descriptor's range, at most [`MAX_PAGE_BYTES`]), each its own
//! buffer; block `b` lives in page `b / page_blocks`. Only the last page
//! grows (×2, copied on the GPU) until it is full, then a new page starts,
//! so growth never copies more than one page, and the pool is bounded by
//! device memory (the session's budget), not by one buffer. The block keys
//! (4 B per block) and the hash table (kept at most half full, 8 B per slot)
//! are one buffer each, so a map holds at most [`GpuTsdf::max_blocks`]
//! blocks (8 M blocks, 4.3 G voxels, on a 128 MiB device). Block coordinates
//! lie within ±[`KEY_RANGE`] blocks of the origin (±164 m at 4 cm voxels).
//!
//! Meshing is incremental: space is cut into regions of [`REGION_BLOCKS`]³
//! blocks, each meshed on its own (its voxels plus one voxel of its upper
//! neighbours, gathered on the GPU, through the GPU marching cubes with the
//! region's index base, so a vertex on a seam is computed bit for bit alike
//! on both sides). [`GpuTsdf::mesh`] re-meshes only the regions whose cells
//! changed since the last call and welds the regions' meshes (by vertex
//! position) into a whole mesh, the same surface a single marching cubes
//! over the whole map gives.
//!
//! The host keeps a mirror of the block index (4 B per 512 voxels) for the
//! regions' block lists, the map's bounds and the sizes.

use crate::error::{Error, Result};
use crate::fragment::check_fragment;
use crate::mesh::mc::grid;
use crate::mesh::{MarchingCubes, Mesh, MeshBudget};
use crate::ops::{pipeline, registry};
use crate::sparse::hash::EMPTY;
use crate::sparse_tsdf::SparseTsdf;
use crate::vk::{Binding, Context, DType, Dispatch, Graph, Pipeline, Tensor};
use std::collections::{BTreeMap, BTreeSet, HashMap, HashSet};
use std::sync::Arc;

/// Voxels per block side (mirrors the shaders' `>> 3`, `& 7`).
pub const BLOCK: i32 = 8;
/// Voxels per block (mirrors `GT_VOXELS`).
pub const BLOCK_VOXELS: usize = 512;
/// Block coordinates lie in `[-KEY_RANGE, KEY_RANGE)` (mirrors `GT_BIAS`).
pub const KEY_RANGE: i32 = 512;
/// Blocks per region side of the incremental meshing.
pub const REGION_BLOCKS: i32 = 8;

/// GPU vs the f64 CPU twin: |T_gpu − T_cpu| after a few f32 running-average
/// updates, relative to the RMS of T; weights are exact.
pub const TOLERANCE: f64 = 1e-5;

/// Status words (mirrors `GT_ST_*` in shaders/global_tsdf_common.glsl).
mod st {
    pub const BLOCKS: usize = 0;
    pub const VOXELS: usize = 1;
    pub const OVERFLOW: usize = 2;
    pub const FULL: usize = 3;
    pub const RANGE: usize = 4;
    pub const LEN: usize = 5;
}

/// Initial block capacity (of the first page and of the keys) and hash
/// slots.
const INITIAL_BLOCKS: usize = 64;

/// Most bytes of one pool page (also bounded by one descriptor's range):
/// 128 MiB, 32768 blocks.
pub const MAX_PAGE_BYTES: u64 = 128 << 20;

/// Bytes of one block in the pool: 512 voxels of (T, W) in f32.
const BLOCK_BYTES: usize = BLOCK_VOXELS * 8;

#[repr(C)]
#[derive(Clone, Copy, Debug, bytemuck::Pod, bytemuck::Zeroable)]
pub struct AllocPush {
    pub offset: [i32; 3],
    pub n: u32,
    pub mask: u32,
    pub cap: u32,
}
const _: () = assert!(std::mem::size_of::<AllocPush>() == 24);

#[repr(C)]
#[derive(Clone, Copy, Debug, bytemuck::Pod, bytemuck::Zeroable)]
pub struct IntegratePush {
    pub offset: [i32; 3],
    pub n: u32,
    pub mask: u32,
    /// The page holds blocks `[lo, lo + cap)`.
    pub lo: u32,
    pub cap: u32,
    pub weight: f32,
}
const _: () = assert!(std::mem::size_of::<IntegratePush>() == 32);

#[repr(C)]
#[derive(Clone, Copy, Debug, bytemuck::Pod, bytemuck::Zeroable)]
pub struct RehashPush {
    pub n: u32,
    pub mask: u32,
}
const _: () = assert!(std::mem::size_of::<RehashPush>() == 8);

#[repr(C)]
#[derive(Clone, Copy, Debug, bytemuck::Pod, bytemuck::Zeroable)]
pub struct GatherPush {
    pub lo: [i32; 3],
    pub dims: [u32; 3],
    pub n_list: u32,
    pub cap: u32,
    /// First block of the page the listed blocks are in.
    pub page_lo: u32,
    /// First list entry of this pass.
    pub list_lo: u32,
}
const _: () = assert!(std::mem::size_of::<GatherPush>() == 40);

/// Where a region's gathered voxels go.
struct Gathered<'a> {
    coords: &'a Tensor,
    vals: &'a Tensor,
    count: &'a Tensor,
}

/// The block holding global voxel `g` (floor division).
pub fn block_of(g: [i32; 3]) -> [i32; 3] {
    g.map(|v| v >> 3)
}

/// The region holding block `b`.
pub fn region_of(b: [i32; 3]) -> [i32; 3] {
    b.map(|v| v.div_euclid(REGION_BLOCKS))
}

/// The hash table and the block keys at one capacity.
struct Index {
    /// 2 words per slot (key, block index).
    table: Tensor,
    slots: usize,
    /// Block index → packed key.
    keys: Tensor,
    /// Block capacity of `keys`.
    cap: usize,
}

/// One page of the pool: blocks `[lo, lo + cap)`, voxel `(b − lo)·512 +
/// local` → (T, W), f32.
struct Page {
    pool: Tensor,
    lo: usize,
    cap: usize,
}

/// The GPU global TSDF (see the module docs).
pub struct GpuTsdf {
    ctx: Arc<Context>,
    origin: [f32; 3],
    voxel_size: f32,
    idx: Index,
    pages: Vec<Page>,
    /// Blocks per full page.
    page_blocks: usize,
    status: Tensor,
    /// Host mirror: block index → block coordinate, and back.
    blocks: Vec<[i32; 3]>,
    index: HashMap<[i32; 3], u32>,
    voxels: usize,
    /// Regions whose mesh is out of date, and each region's mesh.
    dirty: BTreeSet<[i32; 3]>,
    regions: BTreeMap<[i32; 3], Mesh>,
}

fn to_u32(what: &str, v: usize) -> Result<u32> {
    u32::try_from(v).map_err(|_| Error::invalid(what, format!("{v} does not fit in 32 bits")))
}

/// Most slots of the hash table (8 B each, a power of two) in one
/// descriptor's range.
fn max_slots(ctx: &Context) -> usize {
    1usize << (ctx.binding_limit() as usize / 8).max(1).ilog2()
}

/// A grid of workgroups covering `n` items.
fn cover(n: usize, wg: u32) -> Result<Dispatch> {
    grid((n as u64).div_ceil(u64::from(wg)))
}

impl GpuTsdf {
    /// An empty map on the grid with `origin` (world position of voxel 0)
    /// and `voxel_size`, with pool pages as large as the device allows.
    pub fn new(ctx: &Arc<Context>, origin: [f32; 3], voxel_size: f32) -> Result<GpuTsdf> {
        Self::with_page_blocks(ctx, origin, voxel_size, Self::max_page_blocks(ctx))
    }

    /// As [`GpuTsdf::new`] with pages of `page_blocks` blocks (≥ 1, at most
    /// [`GpuTsdf::max_page_blocks`]); small pages exercise the paging.
    pub fn with_page_blocks(
        ctx: &Arc<Context>,
        origin: [f32; 3],
        voxel_size: f32,
        page_blocks: usize,
    ) -> Result<GpuTsdf> {
        if !(voxel_size.is_finite() && voxel_size > 0.0) || origin.iter().any(|o| !o.is_finite()) {
            return Err(Error::invalid(
                "global TSDF",
                format!("origin {origin:?} / voxel size {voxel_size} must be finite, size > 0"),
            ));
        }
        let most = Self::max_page_blocks(ctx);
        if page_blocks == 0 || page_blocks > most {
            return Err(Error::invalid(
                "global TSDF page",
                format!("{page_blocks} blocks per page is not in 1..={most} (this device)"),
            ));
        }
        let idx = Self::index(ctx, INITIAL_BLOCKS, 4 * INITIAL_BLOCKS)?;
        let first = Self::page(ctx, 0, INITIAL_BLOCKS.min(page_blocks))?;
        let status = Tensor::from_ints(ctx, "global_tsdf.status", &[st::LEN], &[0; st::LEN])?;
        let mut g = Graph::new("global_tsdf.init");
        g.fill("global_tsdf.clear_table", (&idx.table).into(), EMPTY)?;
        g.compile(ctx)?.run()?;
        Ok(GpuTsdf {
            ctx: ctx.clone(),
            origin,
            voxel_size,
            idx,
            pages: vec![first],
            page_blocks,
            status,
            blocks: Vec::new(),
            index: HashMap::new(),
            voxels: 0,
            dirty: BTreeSet::new(),
            regions: BTreeMap::new(),
        })
    }

    /// Most blocks one pool page holds on this device: one descriptor's
    /// range, at most [`MAX_PAGE_BYTES`].
    pub fn max_page_blocks(ctx: &Context) -> usize {
        (ctx.binding_limit().min(MAX_PAGE_BYTES) as usize / BLOCK_BYTES).max(1)
    }

    /// Most blocks a map holds on this device: its block keys (4 B each)
    /// and its hash table (8 B per slot, 2 slots per block, a power of two)
    /// are one buffer each. The pool's pages are bounded by memory alone.
    pub fn max_blocks(ctx: &Context) -> usize {
        (ctx.binding_limit() as usize / 4).min(max_slots(ctx) / 2)
    }

    /// Blocks per full pool page of this map.
    pub fn page_blocks(&self) -> usize {
        self.page_blocks
    }

    /// Pool pages allocated so far.
    pub fn page_count(&self) -> usize {
        self.pages.len()
    }

    /// Keys for `cap` blocks and a table of `slots` slots (at most
    /// [`max_slots`]).
    fn index(ctx: &Arc<Context>, cap: usize, slots: usize) -> Result<Index> {
        let max = Self::max_blocks(ctx);
        if cap > max {
            return Err(Error::Budget {
                what: "global TSDF blocks (its block keys and hash table are one buffer each, \
                       within the device's maxStorageBufferRange)"
                    .into(),
                needed: cap as u64,
                budget: max as u64,
            });
        }
        Ok(Index {
            table: Tensor::new(ctx, "global_tsdf.table", &[2 * slots], DType::U32)?,
            slots,
            keys: Tensor::new(ctx, "global_tsdf.keys", &[cap], DType::U32)?,
            cap,
        })
    }

    /// A zeroed page for blocks `[lo, lo + cap)`.
    fn page(ctx: &Arc<Context>, lo: usize, cap: usize) -> Result<Page> {
        let name = format!("global_tsdf.pool.{}", lo);
        let pool = Tensor::new(ctx, &name, &[cap * BLOCK_VOXELS * 2], DType::F32)?;
        Ok(Page { pool, lo, cap })
    }

    /// The page holding block `b`.
    fn page_of(&self, b: usize) -> usize {
        b / self.page_blocks
    }

    /// Blocks the pool holds without growing.
    fn pool_cap(&self) -> usize {
        self.pages.last().map_or(0, |p| p.lo + p.cap)
    }
    pub fn origin(&self) -> [f32; 3] {
        self.origin
    }
    pub fn voxel_size(&self) -> f32 {
        self.voxel_size
    }
    /// Voxels observed so far.
    pub fn len(&self) -> usize {
        self.voxels
    }
    pub fn is_empty(&self) -> bool {
        self.voxels == 0
    }
    /// Blocks allocated so far.
    pub fn block_count(&self) -> usize {
        self.blocks.len()
    }
    /// Device bytes of the map (table, keys, pool pages, status).
    pub fn device_bytes(&self) -> u64 {
        let pool: u64 = self.pages.iter().map(|p| p.pool.bytes()).sum();
        self.idx.table.bytes() + self.idx.keys.bytes() + pool + self.status.bytes()
    }
    /// Regions whose mesh [`GpuTsdf::mesh`] will redo.
    pub fn dirty_regions(&self) -> usize {
        self.dirty.len()
    }

    /// Every check of [`GpuTsdf::integrate`]; returns the offset and the
    /// fragment's blocks.
    fn check_fragment(
        &self,
        coords: &[[i32; 3]],
        tsdf: &[f32],
        origin: [f32; 3],
        weight: f32,
    ) -> Result<([i32; 3], HashSet<[i32; 3]>)> {
        let what = "fragment TSDF";
        let lattice = (self.origin, self.voxel_size);
        let offset = check_fragment(lattice, coords, tsdf, origin, weight)?;
        let mut seen = HashSet::with_capacity(coords.len());
        let mut blocks = HashSet::new();
        for c in coords {
            let g = [0, 1, 2].map(|a| i64::from(c[a]) + i64::from(offset[a]));
            let lim = i64::from(KEY_RANGE * BLOCK);
            if g.iter().any(|&v| v < -lim || v >= lim) {
                return Err(Error::invalid(
                    what,
                    format!(
                        "voxel {c:?} lies {g:?} voxels from the global TSDF's origin; the map \
                         spans ±{lim} voxels per axis"
                    ),
                ));
            }
            if !seen.insert(*c) {
                return Err(Error::invalid(what, format!("voxel {c:?} appears twice")));
            }
            blocks.insert(block_of(g.map(|v| v as i32)));
        }
        Ok((offset, blocks))
    }

    /// Integrates one fragment (its voxels, distinct, on the grid with
    /// `origin`, whole voxels from the map's origin) with weight `weight`
    /// per voxel. Fails, changing nothing, on mismatched lengths, an origin
    /// off the lattice, a non-finite value, a repeated voxel, a voxel out of
    /// the key range, a non-positive weight or a full device.
    pub fn integrate(
        &mut self,
        coords: &[[i32; 3]],
        tsdf: &[f32],
        origin: [f32; 3],
        weight: f32,
    ) -> Result<()> {
        let (offset, touched) = self.check_fragment(coords, tsdf, origin, weight)?;
        if coords.is_empty() {
            return Ok(());
        }
        let fresh = touched
            .iter()
            .filter(|b| !self.index.contains_key(*b))
            .count();
        self.reserve(self.blocks.len() + fresh)?;
        let ctx = self.ctx.clone();
        let n = coords.len();
        let rows: Vec<i32> = coords.iter().flatten().copied().collect();
        let ct = Tensor::from_ints(&ctx, "global_tsdf.fragment_coords", &[n, 3], &rows)?;
        let vt = Tensor::from_f32(&ctx, "global_tsdf.fragment_tsdf", &[n], DType::F32, tsdf)?;
        let ix = &self.idx;
        let (mask, cap) = (
            to_u32("hash slots", ix.slots - 1)?,
            to_u32("blocks", ix.cap)?,
        );
        let n32 = to_u32("fragment voxels", n)?;
        let alloc = pipeline::<AllocPush>(&ctx, &registry::GLOBAL_TSDF_ALLOC, &[])?;
        let fold = pipeline::<IntegratePush>(&ctx, &registry::GLOBAL_TSDF_INTEGRATE, &[])?;
        let mut g = Graph::new("global_tsdf.integrate");
        g.dispatch(
            "global_tsdf.alloc",
            &alloc,
            &[
                ("C", (&ct).into()),
                ("T", (&ix.table).into()),
                ("K", (&ix.keys).into()),
                ("S", (&self.status).into()),
            ],
            &AllocPush {
                offset,
                n: n32,
                mask,
                cap,
            },
            cover(n, alloc.workgroup_size()[0])?,
        )?;
        // One pass per page: the GPU decides which page a new block lands
        // in, so every page is visited; a pass skips the voxels of other
        // pages after one hash lookup (pages are few: 128 MiB each).
        for page in &self.pages {
            g.dispatch(
                &format!("global_tsdf.fold.{}", page.lo),
                &fold,
                &[
                    ("C", (&ct).into()),
                    ("V", (&vt).into()),
                    ("T", (&ix.table).into()),
                    ("B", (&page.pool).into()),
                    ("S", (&self.status).into()),
                ],
                &IntegratePush {
                    offset,
                    n: n32,
                    mask,
                    lo: to_u32("page", page.lo)?,
                    cap: to_u32("page blocks", page.cap)?,
                    weight,
                },
                cover(n, fold.workgroup_size()[0])?,
            )?;
        }
        g.compile(&ctx)?.run()?;
        self.after_integrate(&touched)
    }

    /// Reads the status back, checks it, extends the host mirror with the
    /// new blocks and marks the regions whose cells changed.
    fn after_integrate(&mut self, touched: &HashSet<[i32; 3]>) -> Result<()> {
        let s: Vec<u32> = self.status.read_pod()?;
        for (w, what) in [
            (st::OVERFLOW, "hash inserts found no slot"),
            (st::FULL, "blocks did not fit the pool"),
            (st::RANGE, "voxels were out of the key range"),
        ] {
            if s[w] != 0 {
                return Err(Error::invalid(
                    "global TSDF",
                    format!("{} {what} (the host sized it for none)", s[w]),
                ));
            }
        }
        let (old, new) = (self.blocks.len(), s[st::BLOCKS] as usize);
        if new > old {
            let bytes = self
                .idx
                .keys
                .buffer()
                .read_bytes(4 * old as u64, 4 * (new - old))?;
            let keys: Vec<u32> = bytemuck::pod_collect_to_vec(&bytes);
            for (i, k) in keys.into_iter().enumerate() {
                let b = [k >> 20, (k >> 10) & 1023, k & 1023].map(|v| v as i32 - KEY_RANGE);
                self.index.insert(b, (old + i) as u32);
                self.blocks.push(b);
            }
        }
        self.voxels = s[st::VOXELS] as usize;
        // A voxel is a corner of the cells at it and at it − 1 per axis.
        for b in touched {
            for d in 0..8 {
                let n = [0, 1, 2].map(|a| b[a] - ((d >> a) & 1));
                self.dirty.insert(region_of(n));
            }
        }
        Ok(())
    }

    /// Grows the keys, the hash table (kept at most half full) and the pool
    /// to hold `blocks` blocks, copying on the GPU. Everything new is
    /// allocated before anything is replaced, so a failure (the device's
    /// limits, the memory budget) leaves the map as it was.
    fn reserve(&mut self, blocks: usize) -> Result<()> {
        let ctx = self.ctx.clone();
        let mut g = Graph::new("global_tsdf.grow");
        let idx = self.grow_index(&mut g, blocks)?;
        let (last, extra) = self.grow_pages(&mut g, blocks)?;
        if idx.is_none() && last.is_none() && extra.is_empty() {
            return Ok(());
        }
        g.compile(&ctx)?.run()?;
        if let Some(idx) = idx {
            self.idx = idx;
        }
        if let (Some(page), Some(old)) = (last, self.pages.last_mut()) {
            *old = page;
        }
        self.pages.extend(extra);
        Ok(())
    }

    /// New keys and table for `blocks` blocks (None when they fit), their
    /// copy and rehash recorded into `g`.
    fn grow_index(&self, g: &mut Graph, blocks: usize) -> Result<Option<Index>> {
        let ix = &self.idx;
        let grow_keys = blocks > ix.cap;
        let grow_table = 2 * blocks > ix.slots;
        if !grow_keys && !grow_table {
            return Ok(None);
        }
        let ctx = &self.ctx;
        let cap = match grow_keys {
            true => blocks
                .max(2 * ix.cap)
                .min(Self::max_blocks(ctx).max(blocks)),
            false => ix.cap,
        };
        let slots = match grow_table {
            true => (4 * blocks).next_power_of_two().min(max_slots(ctx)),
            false => ix.slots,
        };
        if 2 * blocks > slots {
            return Err(Error::Budget {
                what: "global TSDF blocks (its hash table is one buffer within the device's \
                       maxStorageBufferRange)"
                    .into(),
                needed: blocks as u64,
                budget: (slots / 2) as u64,
            });
        }
        let new = Self::index(ctx, cap, slots)?;
        let used = self.blocks.len() as u64;
        if used > 0 {
            g.copy(
                "global_tsdf.copy_keys",
                Binding::range(ix.keys.buffer(), 0, 4 * used),
                Binding::range(new.keys.buffer(), 0, 4 * used),
            )?;
        }
        if grow_table {
            let p = pipeline::<RehashPush>(ctx, &registry::GLOBAL_TSDF_REHASH, &[])?;
            g.fill("global_tsdf.clear_table", (&new.table).into(), EMPTY)?;
            g.dispatch(
                "global_tsdf.rehash",
                &p,
                &[
                    ("K", (&new.keys).into()),
                    ("T", (&new.table).into()),
                    ("S", (&self.status).into()),
                ],
                &RehashPush {
                    n: to_u32("blocks", self.blocks.len())?,
                    mask: to_u32("hash slots", slots - 1)?,
                },
                cover(self.blocks.len(), p.workgroup_size()[0])?,
            )?;
        } else {
            g.copy(
                "global_tsdf.copy_table",
                (&ix.table).into(),
                (&new.table).into(),
            )?;
        }
        Ok(Some(new))
    }

    /// The pool pages that make room for `blocks` blocks: a larger last
    /// page (its used blocks copied in `g`) while it is not full, then new
    /// pages, each full but the last.
    fn grow_pages(&self, g: &mut Graph, blocks: usize) -> Result<(Option<Page>, Vec<Page>)> {
        let (ctx, per) = (&self.ctx, self.page_blocks);
        let mut have = self.pool_cap();
        let mut last = None;
        if blocks <= have {
            return Ok((None, Vec::new()));
        }
        if let Some(old) = self.pages.last().filter(|p| p.cap < per) {
            let cap = (blocks - old.lo).max(2 * old.cap).min(per);
            let page = Self::page(ctx, old.lo, cap)?;
            let used = self.blocks.len().saturating_sub(old.lo).min(old.cap) as u64;
            if used > 0 {
                let bytes = used * BLOCK_BYTES as u64;
                g.copy(
                    "global_tsdf.copy_page",
                    Binding::range(old.pool.buffer(), 0, bytes),
                    Binding::range(page.pool.buffer(), 0, bytes),
                )?;
            }
            have = old.lo + cap;
            last = Some(page);
        }
        let mut extra = Vec::new();
        while have < blocks {
            let cap = (blocks - have)
                .max(INITIAL_BLOCKS)
                .next_power_of_two()
                .min(per);
            extra.push(Self::page(ctx, have, cap)?);
            have += cap;
        }
        Ok((last, extra))
    }

    /// All observed voxels in coordinate order (x, then y, then z), with
    /// their weights (downloads the pool).
    pub fn to_sparse(&self) -> Result<SparseTsdf> {
        let mut rows: Vec<([i32; 3], f32, f32)> = Vec::with_capacity(self.voxels);
        for page in &self.pages {
            let n = self.blocks.len().saturating_sub(page.lo).min(page.cap);
            let bytes = page.pool.buffer().read_bytes(0, n * BLOCK_BYTES)?;
            let pool: Vec<[f32; 2]> = bytemuck::pod_collect_to_vec(&bytes);
            for (i, b) in self.blocks[page.lo..page.lo + n].iter().enumerate() {
                for v in 0..BLOCK_VOXELS {
                    let [t, w] = pool[i * BLOCK_VOXELS + v];
                    if w > 0.0 {
                        let l = [v >> 6, (v >> 3) & 7, v & 7].map(|x| x as i32);
                        rows.push(([0, 1, 2].map(|a| b[a] * BLOCK + l[a]), t, w));
                    }
                }
            }
        }
        rows.sort_unstable_by_key(|r| r.0);
        Ok(SparseTsdf {
            coords: rows.iter().map(|r| r.0).collect(),
            tsdf: rows.iter().map(|r| r.1).collect(),
            weight: Some(rows.iter().map(|r| r.2).collect()),
            origin: self.origin,
            voxel_size: self.voxel_size,
        })
    }

    /// The blocks a region's meshing reads: its own and the first voxel
    /// layer of its upper neighbours; None when the region has no block.
    fn region_blocks(&self, r: [i32; 3]) -> Option<Vec<u32>> {
        let lo = r.map(|v| v * REGION_BLOCKS);
        let mut list = Vec::new();
        let mut own = false;
        for x in 0..=REGION_BLOCKS {
            for y in 0..=REGION_BLOCKS {
                for z in 0..=REGION_BLOCKS {
                    let b = [lo[0] + x, lo[1] + y, lo[2] + z];
                    if let Some(&i) = self.index.get(&b) {
                        own |= x < REGION_BLOCKS && y < REGION_BLOCKS && z < REGION_BLOCKS;
                        list.push(i);
                    }
                }
            }
        }
        own.then_some(list)
    }

    /// The mesh of the whole map: the regions changed since the last call
    /// are meshed again on the GPU, the others kept; the regions' meshes
    /// are welded (vertices at the same position are one) into one mesh in
    /// world units. An empty map gives an empty mesh. On error the map's
    /// meshes stay as they were.
    pub fn mesh(&mut self) -> Result<Mesh> {
        if !self.dirty.is_empty() {
            let jobs: Vec<([i32; 3], Option<Vec<u32>>)> = self
                .dirty
                .iter()
                .map(|&r| (r, self.region_blocks(r)))
                .collect();
            let meshed = self.mesh_regions(&jobs)?;
            for (r, m) in meshed {
                match m {
                    Some(m) if !m.faces.is_empty() => self.regions.insert(r, m),
                    _ => self.regions.remove(&r),
                };
            }
            self.dirty.clear();
        }
        Ok(weld(self.regions.values()))
    }

    /// Records the gather of a region's voxels (box `lo`, `dims`) from its
    /// blocks `list` (sorted, so each page's blocks are one run; uploaded
    /// as `lt`): one pass per page the blocks are in.
    #[allow(clippy::too_many_arguments)]
    fn record_gather(
        &self,
        g: &mut Graph,
        gather: &Arc<Pipeline>,
        list: &[u32],
        lt: &Tensor,
        lo: [i32; 3],
        dims: [u32; 3],
        out: &Gathered<'_>,
    ) -> Result<()> {
        let cap = to_u32("region voxels", out.coords.shape()[0])?;
        let mut first = 0;
        while first < list.len() {
            let page = &self.pages[self.page_of(list[first] as usize)];
            let end = (page.lo + page.cap) as u32;
            let n = list[first..].iter().take_while(|&&b| b < end).count();
            g.dispatch(
                &format!("global_tsdf.gather.{}", page.lo),
                gather,
                &[
                    ("L", lt.into()),
                    ("K", (&self.idx.keys).into()),
                    ("B", (&page.pool).into()),
                    ("N", out.count.into()),
                    ("C", out.coords.into()),
                    ("V", out.vals.into()),
                ],
                &GatherPush {
                    lo,
                    dims,
                    n_list: to_u32("region blocks", n)?,
                    cap,
                    page_lo: to_u32("page", page.lo)?,
                    list_lo: to_u32("region blocks", first)?,
                },
                cover(n * BLOCK_VOXELS, gather.workgroup_size()[0])?,
            )?;
            first += n;
        }
        Ok(())
    }

    /// Meshes each listed region (None: it has no block) with one marching
    /// cubes sized for the largest.
    fn mesh_regions(
        &self,
        jobs: &[([i32; 3], Option<Vec<u32>>)],
    ) -> Result<Vec<([i32; 3], Option<Mesh>)>> {
        let side = (REGION_BLOCKS * BLOCK) as u32 + 1;
        let dims = [side; 3];
        let points = (side as usize).pow(3);
        let rows = jobs
            .iter()
            .filter_map(|j| j.1.as_ref())
            .map(|l| (l.len() * BLOCK_VOXELS).min(points))
            .max();
        let Some(rows) = rows else {
            return Ok(jobs.iter().map(|j| (j.0, None)).collect());
        };
        let ctx = &self.ctx;
        let mut mc = MarchingCubes::new(ctx, MeshBudget::for_dims(dims, 3 * rows, 5 * rows))?;
        let coords = Tensor::new(ctx, "global_tsdf.mesh_coords", &[rows, 3], DType::I32)?;
        let vals = Tensor::activation(ctx, "global_tsdf.mesh_tsdf", &[rows])?;
        let count = Tensor::new(ctx, "global_tsdf.mesh_count", &[1], DType::U32)?;
        let gather = pipeline::<GatherPush>(ctx, &registry::GLOBAL_TSDF_GATHER, &[])?;
        let mut out = Vec::with_capacity(jobs.len());
        for (r, list) in jobs {
            let Some(list) = list else {
                out.push((*r, None));
                continue;
            };
            let lo = r.map(|v| v * REGION_BLOCKS * BLOCK);
            let mut list = list.clone();
            list.sort_unstable();
            let lt = Tensor::from_ints(ctx, "global_tsdf.mesh_blocks", &[list.len()], &list)?;
            let mut g = Graph::new("global_tsdf.mesh");
            g.fill("global_tsdf.zero_count", (&count).into(), 0)?;
            let gathered = Gathered {
                coords: &coords,
                vals: &vals,
                count: &count,
            };
            self.record_gather(&mut g, &gather, &list, &lt, lo, dims, &gathered)?;
            mc.set_index_base(lo);
            mc.record(
                &mut g,
                &coords,
                &vals,
                &count,
                dims,
                self.origin,
                self.voxel_size,
            )?;
            g.compile(ctx)?.run()?;
            out.push((*r, Some(mc.read_mesh()?)));
        }
        Ok(out)
    }
}

/// Joins meshes into one, merging vertices at the same position (bit for
/// bit) and dropping vertices no face uses; faces keep their order.
pub fn weld<'a>(meshes: impl IntoIterator<Item = &'a Mesh>) -> Mesh {
    let mut out = Mesh::default();
    let mut at: HashMap<[u32; 3], u32> = HashMap::new();
    for m in meshes {
        let mut local = vec![u32::MAX; m.vertices.len()];
        for f in &m.faces {
            let mut face = [0u32; 3];
            for (k, &v) in f.iter().enumerate() {
                let v = v as usize;
                if local[v] == u32::MAX {
                    let p = m.vertices[v];
                    local[v] = *at.entry(p.map(f32::to_bits)).or_insert_with(|| {
                        out.vertices.push(p);
                        (out.vertices.len() - 1) as u32
                    });
                }
                face[k] = local[v];
            }
            out.faces.push(face);
        }
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn blocks_and_regions_floor() {
        assert_eq!(block_of([0, 7, 8]), [0, 0, 1]);
        assert_eq!(block_of([-1, -8, -9]), [-1, -1, -2]);
        assert_eq!(region_of([7, 8, -1]), [0, 1, -1]);
        assert_eq!(region_of([-8, -9, 15]), [-1, -2, 1]);
    }

    #[test]
    fn weld_merges_shared_positions_and_drops_unused() {
        let a = Mesh {
            vertices: vec![[0.0, 0.0, 0.0], [1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [9.0; 3]],
            faces: vec![[0, 1, 2]],
        };
        let b = Mesh {
            vertices: vec![[1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [1.0, 1.0, 0.0]],
            faces: vec![[0, 2, 1]],
        };
        let m = weld([&a, &b]);
        assert_eq!(m.vertices.len(), 4);
        assert_eq!(m.faces, vec![[0, 1, 2], [1, 3, 2]]);
        assert!(weld([]).faces.is_empty());
    }
}
