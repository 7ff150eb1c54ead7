//! Kernel maps (docs/design.md §6.2, §6.3) and stride-2 down-sampling.
//!
//! * k3, stride 1 at tensor stride ts (submanifold): `nbr[j·27 + k]` = row
//!   of `coord_j + ts·(dx, dy, dz)`, k = 9(dz+1) + 3(dy+1) + (dx+1), or
//!   [`NONE`] (shaders/sparse_kmap3.comp, hash queries).
//! * k2, stride 2 (ts → 2ts): output coordinates `⌊c/2ts⌋·2ts`, deduplicated
//!   and sorted by (x, y, z) like `torch.unique`: an occupancy bitmap over the
//!   coarser grid (x-major, z fastest, so bit order = sorted order,
//!   shaders/sparse_down_mark.comp), an exclusive popcount prefix sum over its
//!   words ([`super::scan`]), then one thread per word emits the coordinates of
//!   its set bits at their ranks and inserts them in the coarser hash table
//!   (shaders/sparse_down_coords.comp). No sort is needed. The map
//!   `dmap[j·8 + k]` (k = 4bx + 2by + bz, z fastest) comes from each input
//!   voxel's rank (shaders/sparse_down_map.comp), which also writes
//!   `parent[i] = (j, k)`: the map of the transposed conv (2ts → ts) that
//!   mirrors this one.
//! * k1: the identity (no map).

use super::hash::HashTable;
use super::scan::{self, ScanLen};
use super::{check_coords, Coord, Recorder, Rows, NONE};
use crate::error::{Error, Result};
use crate::ops::indirect::grid;
use crate::ops::{expand_bindings, pipeline, registry, Bind};
use crate::vk::{Context, DType, Tensor};
use std::collections::HashMap;
use std::sync::Arc;

/// Integer maps: exact.
pub const TOLERANCE: f64 = 0.0;

/// Offsets of a 3×3×3 kernel: the columns of a k3 map.
pub const K3_VOL: usize = 27;

#[repr(C)]
#[derive(Clone, Copy, Debug, bytemuck::Pod, bytemuck::Zeroable)]
pub struct Kmap3Push {
    pub count_index: u32,
    pub ts: u32,
    pub dims: [u32; 3],
    pub mask: u32,
    /// Row stride of `nbr` (27, or its block width when column-blocked).
    pub nbr_stride: u32,
}
const _: () = assert!(std::mem::size_of::<Kmap3Push>() == 28);

#[repr(C)]
#[derive(Clone, Copy, Debug, bytemuck::Pod, bytemuck::Zeroable)]
pub struct MarkPush {
    pub count_index: u32,
    pub ts: u32,
    pub cdims: [u32; 3],
}
const _: () = assert!(std::mem::size_of::<MarkPush>() == 20);

#[repr(C)]
#[derive(Clone, Copy, Debug, bytemuck::Pod, bytemuck::Zeroable)]
pub struct CoordsPush {
    pub n_words: u32,
    pub cdims: [u32; 3],
    pub stride2: u32,
    pub cap: u32,
    pub dims: [u32; 3],
    pub mask: u32,
    pub st_overflow: u32,
}
const _: () = assert!(std::mem::size_of::<CoordsPush>() == 44);

#[repr(C)]
#[derive(Clone, Copy, Debug, bytemuck::Pod, bytemuck::Zeroable)]
pub struct DownMapPush {
    pub count_index: u32,
    pub ts: u32,
    pub cdims: [u32; 3],
    pub cap2: u32,
}
const _: () = assert!(std::mem::size_of::<DownMapPush>() == 24);

/// Records the k3 map of rows `j < min(count[count_index], cap)` of
/// `coords` at tensor stride `ts` into `nbr` (`[≥ cap·27]` u32).
#[allow(clippy::too_many_arguments)]
pub fn record_kmap3(
    r: &mut Recorder<'_>,
    name: &str,
    coords: &Tensor,
    count: &Tensor,
    count_index: u32,
    cap: u32,
    ts: u32,
    table: &HashTable,
    nbr: &Tensor,
) -> Result<()> {
    check_coords(coords, cap as usize)?;
    if nbr.dtype() != DType::U32 || nbr.numel() < cap as usize * K3_VOL {
        return Err(Error::tensor(
            nbr.name(),
            format!("needs ≥ {} u32", cap as usize * K3_VOL),
        ));
    }
    let nbr_stride = match nbr.blocks() {
        Some(b) if nbr.shape()[1] == K3_VOL => b.width,
        Some(_) => {
            return Err(Error::tensor(
                nbr.name(),
                format!("a column-blocked kernel map must be [rows, {K3_VOL}]"),
            ))
        }
        None => K3_VOL,
    };
    let (shader, bindings) = expand_bindings(
        registry::SPARSE_KMAP3_BUILDS,
        &[
            ("C", Bind::One(count)),
            ("P", Bind::One(coords)),
            ("T", Bind::One(&table.table)),
            ("nbr", Bind::Blocks(nbr)),
        ],
    )?;
    let p = pipeline::<Kmap3Push>(&r.ctx, shader, &[])?;
    r.dispatch_rows(
        name,
        &p,
        Rows::new(count, count_index, cap).per_row(K3_VOL as u32),
        &bindings,
        &Kmap3Push {
            count_index,
            ts,
            dims: table.dims,
            mask: table.mask(),
            nbr_stride: nbr_stride as u32,
        },
    )?;
    Ok(())
}

/// Scratch of one down-sampling step ts → 2ts over a fixed grid.
pub struct Downsample {
    pub ts: u32,
    /// Coarser grid in cells of 2ts voxels.
    pub cdims: [u32; 3],
    pub words: u32,
    pub bitmap: Tensor,
    pub prefix: Tensor,
    pub sums: Tensor,
}

/// Where a down-sampling step writes.
pub struct DownOutput<'a> {
    /// Coarser coordinates `[≥ cap, 4]`.
    pub coords: &'a Tensor,
    /// Receives the coarser count at `count_index` (clamped to `cap`).
    pub count: &'a Tensor,
    pub count_index: u32,
    pub cap: u32,
    /// The coarser stride's hash table (cleared and filled here).
    pub table: &'a HashTable,
    /// `[≥ cap·8]` u32: `dmap[j·8 + k]`.
    pub dmap: &'a Tensor,
    /// `[≥ cap_in·2]` u32: `parent[i] = (j, k)`.
    pub parent: &'a Tensor,
    /// Scratch u32 for the raw scan total (`totals[total_index]`).
    pub totals: &'a Tensor,
    pub total_index: u32,
    /// Status tensor: raw coarser count at `st_count`, hash overflows at `st_overflow`.
    pub status: &'a Tensor,
    pub st_count: u32,
    pub st_overflow: u32,
}

impl Downsample {
    /// For a stride-1 grid `grid_dims` and input tensor stride `ts`.
    pub fn new(ctx: &Arc<Context>, name: &str, grid_dims: [u32; 3], ts: u32) -> Result<Downsample> {
        let cdims = grid_dims.map(|d| d.div_ceil(2 * ts));
        let cells: u64 = cdims.iter().map(|&d| u64::from(d)).product();
        let words = cells.div_ceil(32);
        let words = u32::try_from(words).map_err(|_| Error::invalid(name, "grid too large"))?;
        Ok(Downsample {
            ts,
            cdims,
            words,
            bitmap: Tensor::new(
                ctx,
                &format!("{name}.bitmap"),
                &[words as usize],
                DType::U32,
            )?,
            prefix: Tensor::new(
                ctx,
                &format!("{name}.prefix"),
                &[words as usize],
                DType::U32,
            )?,
            sums: Tensor::new(
                ctx,
                &format!("{name}.sums"),
                &[scan::sums_len(words as usize)],
                DType::U32,
            )?,
        })
    }

    /// Records the step for `rows` of `coords`.
    pub fn record(
        &self,
        r: &mut Recorder<'_>,
        name: &str,
        coords: &Tensor,
        rows: Rows<'_>,
        out: &DownOutput<'_>,
    ) -> Result<()> {
        let (count, count_index, cap_in) = (rows.count, rows.index, rows.cap);
        check_coords(coords, cap_in as usize)?;
        check_coords(out.coords, out.cap as usize)?;
        for (t, n) in [
            (out.dmap, out.cap as usize * 8),
            (out.parent, cap_in as usize * 2),
        ] {
            if t.dtype() != DType::U32 || t.numel() < n {
                return Err(Error::tensor(t.name(), format!("needs ≥ {n} u32")));
            }
        }
        let ctx = r.ctx.clone();
        r.fill(&format!("{name}.clear"), &self.bitmap, 0)?;
        let mark = pipeline::<MarkPush>(&ctx, &registry::SPARSE_DOWN_MARK, &[])?;
        r.dispatch_rows(
            &format!("{name}.mark"),
            &mark,
            rows,
            &[
                ("C", count.into()),
                ("P", coords.into()),
                ("B", (&self.bitmap).into()),
            ],
            &MarkPush {
                count_index,
                ts: self.ts,
                cdims: self.cdims,
            },
        )?;
        scan::record(
            r,
            &format!("{name}.rank"),
            &self.bitmap,
            ScanLen::Fixed(self.words),
            true,
            &self.sums,
            &self.prefix,
            out.totals,
            out.total_index,
        )?;
        r.clamp(
            &format!("{name}.count"),
            out.totals,
            out.total_index,
            out.count,
            out.count_index,
            1,
            out.cap,
            out.status,
            out.st_count,
        )?;
        out.table.record_clear(r, &format!("{name}.table.clear"))?;
        let emit = pipeline::<CoordsPush>(&ctx, &registry::SPARSE_DOWN_COORDS, &[])?;
        let groups = u64::from(self.words).div_ceil(u64::from(emit.workgroup_size()[0]));
        let label = r.label(&format!("{name}.coords"));
        r.g.dispatch(
            &label,
            &emit,
            &[
                ("B", (&self.bitmap).into()),
                ("X", (&self.prefix).into()),
                ("P", out.coords.into()),
                ("T", (&out.table.table).into()),
                ("S", out.status.into()),
            ],
            &CoordsPush {
                n_words: self.words,
                cdims: self.cdims,
                stride2: 2 * self.ts,
                cap: out.cap,
                dims: out.table.dims,
                mask: out.table.mask(),
                st_overflow: out.st_overflow,
            },
            grid(groups)?,
        )?;
        r.fill(&format!("{name}.dmap.clear"), out.dmap, NONE)?;
        let map = pipeline::<DownMapPush>(&ctx, &registry::SPARSE_DOWN_MAP, &[])?;
        r.dispatch_rows(
            &format!("{name}.dmap"),
            &map,
            rows,
            &[
                ("C", count.into()),
                ("P", coords.into()),
                ("B", (&self.bitmap).into()),
                ("X", (&self.prefix).into()),
                ("D", out.dmap.into()),
                ("U", out.parent.into()),
            ],
            &DownMapPush {
                count_index,
                ts: self.ts,
                cdims: self.cdims,
                cap2: out.cap,
            },
        )?;
        Ok(())
    }
}

/// The k=3 offset of index k (x fastest), unscaled.
pub fn offset3(k: usize) -> Coord {
    [
        (k % 3) as i32 - 1,
        ((k / 3) % 3) as i32 - 1,
        (k / 9) as i32 - 1,
    ]
}

/// The k=2 offset of index k (z fastest), unscaled.
pub fn offset2(k: usize) -> Coord {
    [((k >> 2) & 1) as i32, ((k >> 1) & 1) as i32, (k & 1) as i32]
}

/// CPU twin of the k3 map at tensor stride `ts`: `[n·27]`.
pub fn reference_kmap3(coords: &[Coord], ts: i32) -> Vec<u32> {
    let index: HashMap<Coord, u32> = coords
        .iter()
        .enumerate()
        .map(|(i, c)| (*c, i as u32))
        .collect();
    let mut nbr = Vec::with_capacity(coords.len() * K3_VOL);
    for c in coords {
        for k in 0..K3_VOL {
            let d = offset3(k);
            let q = [c[0] + ts * d[0], c[1] + ts * d[1], c[2] + ts * d[2]];
            nbr.push(index.get(&q).copied().unwrap_or(NONE));
        }
    }
    nbr
}

/// CPU twin of a down-sampling step.
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct Down {
    /// Coarser coordinates, sorted by (x, y, z).
    pub coords: Vec<Coord>,
    /// `[coords.len()·8]`.
    pub dmap: Vec<u32>,
    /// Per input row: (coarser row, offset k).
    pub parent: Vec<[u32; 2]>,
}

/// CPU twin of ts → 2ts down-sampling (torchsparse 1.4 `spdownsample` +
/// the k2 s2 kernel map).
pub fn reference_down(coords: &[Coord], ts: i32) -> Down {
    let s2 = 2 * ts;
    let q = |c: &Coord| c.map(|v| v.div_euclid(s2) * s2);
    let mut out: Vec<Coord> = coords.iter().map(q).collect();
    out.sort();
    out.dedup();
    let index: HashMap<Coord, u32> = out
        .iter()
        .enumerate()
        .map(|(j, c)| (*c, j as u32))
        .collect();
    let mut dmap = vec![NONE; out.len() * 8];
    let mut parent = Vec::with_capacity(coords.len());
    for (i, c) in coords.iter().enumerate() {
        let j = index[&q(c)];
        let b = c.map(|v| (v.div_euclid(ts) & 1) as u32);
        let k = 4 * b[0] + 2 * b[1] + b[2];
        dmap[j as usize * 8 + k as usize] = i as u32;
        parent.push([j, k]);
    }
    Down {
        coords: out,
        dmap,
        parent,
    }
}
