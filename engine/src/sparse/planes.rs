//! Z-plane passes of the k3 convs (docs/design.md §6.4, "Plane passes").
//!
//! A subgroup conv kernel skips an offset only when no row of its tile has
//! it, so a tile of rows in the caller's order computes every (row, offset)
//! pair any of its rows needs. Split the 27 offsets into their three z
//! planes (offsets `9P .. 9P + 8`, [`super::kmap`]'s order) and give each
//! plane its own row order, the rows of each window of
//! `KernelPolicy::plane_window` rows sorted by their 9-bit mask of present offsets: the rows of a tile
//! then share their offsets, and the skip does the rest.
//!
//! * [`record_perm`] builds the three orders of a map once per tensor
//!   stride (shaders/sparse_plane_perm.comp, one workgroup per window and
//!   plane, a counting sort in shared memory); every k3 conv at that stride
//!   reuses them.
//! * A conv then runs as three dispatches ([`super::conv`], the `PLANES`
//!   builds): passes 0 and 1 leave their f32 sums in a scratch [`Planes::acc`],
//!   passes 1 and 2 start from them and pass 2 runs the epilogue. Outputs
//!   stay in the caller's row order, and each row's sum is the one-pass sum
//!   in the same order (offsets in index order, f32), so the result does not
//!   depend on the permutation.
//!
//! Executed / useful (row, offset) pairs on sparse-a at stride 1 with 32-row
//! tiles: 1.273 / 1.324 / 1.469 (coarse / medium / fine) in the caller's
//! order, 1.089 / 1.093 / 1.103 with plane orders over windows of 4096 rows.
//! The plan runs the passes on GPUs only (`KernelPolicy::sparse_planes`):
//! on lavapipe they measured no gain (docs/perf-log.md, "Plane passes").

use super::{Recorder, Rows, NONE};
use crate::error::Result;
use crate::ops::{check_plain, pipeline, registry};
use crate::vk::{DType, SpecValue, Tensor};

/// The z planes of a 3×3×3 kernel: one pass each.
pub const PLANES: usize = 3;
/// Offsets per plane (a 3×3 square of x, y).
pub const PLANE_OFFSETS: usize = 9;

#[repr(C)]
#[derive(Clone, Copy, Debug, bytemuck::Pod, bytemuck::Zeroable)]
pub struct PlanePermPush {
    pub count_index: u32,
    pub cap: u32,
    pub map_stride: u32,
}
const _: () = assert!(std::mem::size_of::<PlanePermPush>() == 12);

/// What a k3 conv runs its plane passes with: the stride's map, its
/// orders (`perm[3t + P]`, u32 `[≥ 3·rows]`) and an f32 scratch for the
/// sums between passes (`[≥ rows·cout]`).
#[derive(Clone, Copy)]
pub struct Planes<'a> {
    pub map: &'a Tensor,
    pub perm: &'a Tensor,
    pub acc: &'a Tensor,
}

/// Records the plane orders of the k3 map `nbr` (plain `[≥ cap, 27]` u32)
/// for the rows counted in `rows` into `perm`.
pub fn record_perm(
    r: &mut Recorder<'_>,
    name: &str,
    rows: Rows<'_>,
    nbr: &Tensor,
    perm: &Tensor,
) -> Result<()> {
    let cap = rows.cap as usize;
    let kvol = PLANES * PLANE_OFFSETS;
    check_plain(nbr, DType::U32, cap * kvol, "the k3 map of plane orders")?;
    check_plain(perm, DType::U32, PLANES * cap, "plane orders")?;
    let window = r.ctx.policy().plane_window;
    let p = pipeline::<PlanePermPush>(
        &r.ctx,
        &registry::SPARSE_PLANE_PERM,
        &[(0, SpecValue::U32(window))],
    )?;
    // One workgroup per (window, plane).
    let d = r.indirect(rows.per_row(PLANES as u32), window, 1)?;
    let label = r.label(name);
    r.g.dispatch(
        &label,
        &p,
        &[
            ("C", rows.count.into()),
            ("M", nbr.into()),
            ("Perm", perm.into()),
        ],
        &PlanePermPush {
            count_index: rows.index,
            cap: rows.cap,
            map_stride: kvol as u32,
        },
        d,
    )?;
    Ok(())
}

/// The mask of plane `plane` of row `j` (bit i: offset `9·plane + i` has a source).
pub fn mask(nbr: &[u32], j: usize, plane: usize) -> u32 {
    let b = j * PLANES * PLANE_OFFSETS + plane * PLANE_OFFSETS;
    (0..PLANE_OFFSETS).fold(0, |m, i| m | (u32::from(nbr[b + i] != NONE) << i))
}

/// CPU twin of [`record_perm`]: `perm[3t + P]` for `n` rows, each window of
/// `window` rows stably sorted by mask (the GPU's order of equal masks may
/// differ).
pub fn reference_perm(nbr: &[u32], n: usize, window: u32) -> Vec<u32> {
    let mut perm = vec![0u32; PLANES * n];
    let w = window.max(1) as usize;
    for base in (0..n).step_by(w) {
        let end = n.min(base + w);
        for plane in 0..PLANES {
            let mut rows: Vec<usize> = (base..end).collect();
            rows.sort_by_key(|&j| mask(nbr, j, plane));
            for (i, j) in rows.into_iter().enumerate() {
                perm[PLANES * (base + i) + plane] = j as u32;
            }
        }
    }
    perm
}

/// Multiply-adds a tile of `tile` positions executes per input and output
/// channel pair, summed over `n` rows: per plane, per tile, the offsets any
/// of its rows has (`perm: None`, one pass in the caller's order over the
/// 27 offsets). Against [`useful_pairs`] this is the waste the plane passes
/// remove.
pub fn executed_pairs(nbr: &[u32], n: usize, perm: Option<&[u32]>, tile: usize) -> u64 {
    let mut total = 0u64;
    for plane in 0..PLANES {
        for t0 in (0..n).step_by(tile.max(1)) {
            let any = (t0..n.min(t0 + tile)).fold(0u32, |m, t| {
                let j = perm.map_or(t, |p| p[PLANES * t + plane] as usize);
                m | mask(nbr, j, plane)
            });
            total += u64::from(any.count_ones()) * tile as u64;
        }
    }
    total
}

/// The (row, offset) pairs with a source among the first `n` rows.
pub fn useful_pairs(nbr: &[u32], n: usize) -> u64 {
    nbr[..n * PLANES * PLANE_OFFSETS]
        .iter()
        .filter(|&&s| s != NONE)
        .count() as u64
}
