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
//! The pool of blocks and the table grow as the map does (the host sizes
//! them before each integration, from the fragment's blocks, and copies the
//! old contents on the GPU); one buffer holds the pool, so a map holds at
//! most `maxStorageBufferRange / 4 KiB` blocks (32768 blocks, 16.7 M voxels,
//! on a 128 MiB device), and block coordinates lie within ±[`KEY_RANGE`]
//! blocks of the origin (±164 m at 4 cm voxels).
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
use crate::vk::{Binding, Context, DType, Dispatch, Graph, Tensor};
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

/// Initial block capacity and hash slots.
const INITIAL_BLOCKS: usize = 64;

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
    pub cap: u32,
    pub weight: f32,
}
const _: () = assert!(std::mem::size_of::<IntegratePush>() == 28);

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
}
const _: () = assert!(std::mem::size_of::<GatherPush>() == 32);

/// The block holding global voxel `g` (floor division).
pub fn block_of(g: [i32; 3]) -> [i32; 3] {
    g.map(|v| v >> 3)
}

/// The region holding block `b`.
pub fn region_of(b: [i32; 3]) -> [i32; 3] {
    b.map(|v| v.div_euclid(REGION_BLOCKS))
}

/// The device buffers of the map at one capacity.
struct Buffers {
    /// 2 words per slot (key, block index).
    table: Tensor,
    slots: usize,
    /// Block index → packed key.
    keys: Tensor,
    /// Block index · 512 + local → (T, W), f32.
    pool: Tensor,
    /// Block capacity of `keys` and `pool`.
    cap: usize,
}

/// The GPU global TSDF (see the module docs).
pub struct GpuTsdf {
    ctx: Arc<Context>,
    origin: [f32; 3],
    voxel_size: f32,
    buf: Buffers,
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

/// A grid of workgroups covering `n` items.
fn cover(n: usize, wg: u32) -> Result<Dispatch> {
    grid((n as u64).div_ceil(u64::from(wg)))
}

impl GpuTsdf {
    /// An empty map on the grid with `origin` (world position of voxel 0)
    /// and `voxel_size`.
    pub fn new(ctx: &Arc<Context>, origin: [f32; 3], voxel_size: f32) -> Result<GpuTsdf> {
        if !(voxel_size.is_finite() && voxel_size > 0.0) || origin.iter().any(|o| !o.is_finite()) {
            return Err(Error::invalid(
                "global TSDF",
                format!("origin {origin:?} / voxel size {voxel_size} must be finite, size > 0"),
            ));
        }
        let buf = Self::buffers(ctx, INITIAL_BLOCKS, 4 * INITIAL_BLOCKS)?;
        let status = Tensor::from_ints(ctx, "global_tsdf.status", &[st::LEN], &[0; st::LEN])?;
        let mut g = Graph::new("global_tsdf.init");
        g.fill("global_tsdf.clear_table", (&buf.table).into(), EMPTY)?;
        g.fill("global_tsdf.clear_pool", (&buf.pool).into(), 0)?;
        g.compile(ctx)?.run()?;
        Ok(GpuTsdf {
            ctx: ctx.clone(),
            origin,
            voxel_size,
            buf,
            status,
            blocks: Vec::new(),
            index: HashMap::new(),
            voxels: 0,
            dirty: BTreeSet::new(),
            regions: BTreeMap::new(),
        })
    }

    /// Most blocks one pool buffer holds on this device.
    pub fn max_blocks(ctx: &Context) -> usize {
        ctx.info().limits.max_storage_buffer_range as usize / (BLOCK_VOXELS * 8)
    }

    fn buffers(ctx: &Arc<Context>, cap: usize, slots: usize) -> Result<Buffers> {
        let max = Self::max_blocks(ctx);
        if cap > max {
            return Err(Error::Budget {
                what: "global TSDF blocks (one pool buffer of the device's \
                       maxStorageBufferRange)"
                    .into(),
                needed: cap as u64,
                budget: max as u64,
            });
        }
        Ok(Buffers {
            table: Tensor::new(ctx, "global_tsdf.table", &[2 * slots], DType::U32)?,
            slots,
            keys: Tensor::new(ctx, "global_tsdf.keys", &[cap], DType::U32)?,
            pool: Tensor::new(
                ctx,
                "global_tsdf.pool",
                &[cap * BLOCK_VOXELS * 2],
                DType::F32,
            )?,
            cap,
        })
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
    /// Device bytes of the map (table, keys, pool, status).
    pub fn device_bytes(&self) -> u64 {
        let b = &self.buf;
        b.table.bytes() + b.keys.bytes() + b.pool.bytes() + self.status.bytes()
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
        let b = &self.buf;
        let (mask, cap) = (to_u32("hash slots", b.slots - 1)?, to_u32("blocks", b.cap)?);
        let n32 = to_u32("fragment voxels", n)?;
        let alloc = pipeline::<AllocPush>(&ctx, &registry::GLOBAL_TSDF_ALLOC, &[])?;
        let fold = pipeline::<IntegratePush>(&ctx, &registry::GLOBAL_TSDF_INTEGRATE, &[])?;
        let mut g = Graph::new("global_tsdf.integrate");
        g.dispatch(
            "global_tsdf.alloc",
            &alloc,
            &[
                ("C", (&ct).into()),
                ("T", (&b.table).into()),
                ("K", (&b.keys).into()),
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
        g.dispatch(
            "global_tsdf.fold",
            &fold,
            &[
                ("C", (&ct).into()),
                ("V", (&vt).into()),
                ("T", (&b.table).into()),
                ("B", (&b.pool).into()),
                ("S", (&self.status).into()),
            ],
            &IntegratePush {
                offset,
                n: n32,
                mask,
                cap,
                weight,
            },
            cover(n, fold.workgroup_size()[0])?,
        )?;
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
                .buf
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

    /// Grows the pool (and the table, keeping it at most half full) to hold
    /// `blocks` blocks, copying the contents on the GPU.
    fn reserve(&mut self, blocks: usize) -> Result<()> {
        let b = &self.buf;
        let grow_pool = blocks > b.cap;
        let grow_table = 2 * blocks > b.slots;
        if !grow_pool && !grow_table {
            return Ok(());
        }
        let max = Self::max_blocks(&self.ctx);
        let cap = if grow_pool {
            blocks.max(2 * b.cap).min(max.max(blocks))
        } else {
            b.cap
        };
        let slots = if grow_table {
            (4 * blocks).next_power_of_two()
        } else {
            b.slots
        };
        let ctx = self.ctx.clone();
        let new = Self::buffers(&ctx, cap, slots)?;
        let mut g = Graph::new("global_tsdf.grow");
        let used = self.blocks.len() as u64;
        g.fill("global_tsdf.clear_pool", (&new.pool).into(), 0)?;
        if used > 0 {
            let pool = (used * BLOCK_VOXELS as u64 * 8).min(b.pool.bytes());
            g.copy(
                "global_tsdf.copy_keys",
                Binding::range(b.keys.buffer(), 0, 4 * used),
                Binding::range(new.keys.buffer(), 0, 4 * used),
            )?;
            g.copy(
                "global_tsdf.copy_pool",
                Binding::range(b.pool.buffer(), 0, pool),
                Binding::range(new.pool.buffer(), 0, pool),
            )?;
        }
        if grow_table {
            let p = pipeline::<RehashPush>(&ctx, &registry::GLOBAL_TSDF_REHASH, &[])?;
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
                (&b.table).into(),
                (&new.table).into(),
            )?;
        }
        g.compile(&ctx)?.run()?;
        self.buf = new;
        Ok(())
    }

    /// All observed voxels in coordinate order (x, then y, then z), with
    /// their weights (downloads the pool).
    pub fn to_sparse(&self) -> Result<SparseTsdf> {
        let n = self.blocks.len();
        let bytes = self.buf.pool.buffer().read_bytes(0, n * BLOCK_VOXELS * 8)?;
        let pool: Vec<[f32; 2]> = bytemuck::pod_collect_to_vec(&bytes);
        let mut rows: Vec<([i32; 3], f32, f32)> = Vec::with_capacity(self.voxels);
        for (i, b) in self.blocks.iter().enumerate() {
            for v in 0..BLOCK_VOXELS {
                let [t, w] = pool[i * BLOCK_VOXELS + v];
                if w > 0.0 {
                    let l = [v >> 6, (v >> 3) & 7, v & 7].map(|x| x as i32);
                    rows.push(([0, 1, 2].map(|a| b[a] * BLOCK + l[a]), t, w));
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
            let lt = Tensor::from_ints(ctx, "global_tsdf.mesh_blocks", &[list.len()], list)?;
            let mut g = Graph::new("global_tsdf.mesh");
            g.fill("global_tsdf.zero_count", (&count).into(), 0)?;
            g.dispatch(
                "global_tsdf.gather",
                &gather,
                &[
                    ("L", (&lt).into()),
                    ("K", (&self.buf.keys).into()),
                    ("B", (&self.buf.pool).into()),
                    ("N", (&count).into()),
                    ("C", (&coords).into()),
                    ("V", (&vals).into()),
                ],
                &GatherPush {
                    lo,
                    dims,
                    n_list: to_u32("region blocks", list.len())?,
                    cap: to_u32("region voxels", rows)?,
                },
                cover(list.len() * BLOCK_VOXELS, gather.workgroup_size()[0])?,
            )?;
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
