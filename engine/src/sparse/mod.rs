//! The sparse 3D engine: the SPVCNN UNet of docs/design.md §6 (torchsparse v1.4
//! semantics), its 1×1 output layer and the logit > 0 pruning with 8-child
//! upsampling of §6.7, entirely on the GPU.
//!
//! # Data
//!
//! * Coordinates: an `I32` (or `U32`) tensor `[cap, 4]` of rows (x, y, z, batch)
//!   in level voxel units at stride 1, batch 0, inside the caller's grid
//!   `[0, grid_dims)` ([`SparseBudget::grid_dims`]). Rows must be distinct.
//!   Their order is kept: the UNet's outputs are in input row order.
//! * Voxel count: a `U32` tensor whose element 0 is N. It is written by the
//!   GPU (fusion, or the previous level's [`Pruner`]); the host never needs
//!   to know it. Rows `>= N` of every tensor are ignored.
//! * Features: activation tensors (storage dtype, F16 by default) `[cap, C]`,
//!   row-major. Channel concatenation is by column offsets: a producer writes
//!   into columns `[col, col + C)` of a wider row ([`conv::Cols`]).
//!
//! # Pieces (each with a CPU twin in its module)
//!
//! * [`hash`]: an open-addressing (linear probing) GPU hash table from the
//!   stride-1 linear index of a coordinate (one u32 key, so no 64-bit
//!   integers are needed) to its row; capacity from the budget, overflow is
//!   flagged on the GPU and reported by the host ([`Error::Budget`]).
//! * [`kmap`]: kernel maps. k3 stride 1 (submanifold, output = input coords,
//!   27 offsets, x fastest) by hash queries; k2 stride 2 by an occupancy
//!   bitmap over the coarser grid plus an order-preserving prefix sum
//!   ([`scan`]), which yields deduplicated coordinates sorted by (x, y, z)
//!   exactly like `torch.unique` without a sort; the transposed k2 conv reuses
//!   the down conv's map through `parent[i] = (j, k)`; k1 needs none. Maps are
//!   built once per (tensor stride, kernel) and shared by every conv using them.
//! * [`conv`]: sparse convolution as an implicit GEMM over a map, FP16 (or
//!   FP32) storage, f32 accumulation, fused folded-BN bias, residual and ReLU.
//! * [`unet`]: [`SparseUnet`], the layer list of §6.6 plus the output layer.
//! * [`prune`]: [`Pruner`], survivors (logit > 0, or a caller-supplied mask
//!   for teacher forcing) compacted in order by a GPU prefix sum, then 8
//!   children per survivor (parent-major, child order of §6.7) with copies of
//!   the features and logit, written into the next level's input columns.
//!
//! # One recorded command buffer, no readback
//!
//! Every count (voxels at tensor strides 1, 2, 4, survivors) lives on the GPU.
//! Every dispatch whose size depends on one is indirect, with arguments
//! written by the GPU ([`Recorder::indirect`]); only grid-sized passes (the
//! occupancy bitmap) have host-known sizes. So fusion → UNet → prune/upsample
//! for all three levels records into one [`Graph`]. Buffers are sized by a
//! [`SparseBudget`]; counts are clamped to it on the GPU, so an overrun never
//! writes out of bounds; the raw counts and hash overflows land in a status
//! buffer that [`SparseUnet::check`] / [`Pruner::check`] read after the submit
//! and turn into [`Error::Budget`] (or [`Error::Invalid`] for bad coordinates).
//!
//! ```ignore
//! let budget = SparseBudget::new(max_voxels, grid_dims);
//! let coarse = SparseUnet::new(&ctx, &model, Level::Coarse, &budget_c)?;
//! let medium = SparseUnet::new(&ctx, &model, Level::Medium, &budget_m)?;
//! let prune = Pruner::new(&ctx, coarse.out_channels(), budget_c.max_voxels[0], budget_m.max_voxels[0])?;
//! let mut g = Graph::new("levels");
//! coarse.record(&mut g, &coords_c, &n_c, &input_c, &feat_c, &logit_c)?;
//! prune.record(&mut g, "coarse.prune",
//!     &PruneSource { coords: &coords_c, n_voxels: &n_c, features: &feat_c, logits: &logit_c },
//!     Survivors::Logits,
//!     &UpsampleDest { coords: &coords_m, n_voxels: &n_m, features: &input_m,
//!                     feature_col: 0, logit_col: medium.in_channels() - 1 })?;
//! // ... fusion writes input_m columns [96, 136) here ...
//! medium.record(&mut g, &coords_m, &n_m, &input_m, &feat_m, &logit_m)?;
//! let mut cg = g.compile(&ctx)?;
//! cg.run()?;
//! coarse.check()?; prune.check()?; medium.check()?;
//! ```
//!
//! Node labels start with the level name; kernel-map work is labelled
//! `<level>.map.*`, convolutions `<level>.conv.*` (see [`timing_split`]).

pub mod conv;
pub mod hash;
pub mod kmap;
pub mod planes;
pub mod prune;
pub mod scan;
pub mod unet;

pub use conv::Cols;
pub use prune::{PruneSource, Pruner, Survivors, UpsampleDest};
pub use unet::SparseUnet;

use crate::error::{Error, Result};
pub use crate::ops::indirect::ArgsPool;
use crate::ops::indirect::{IndirectArgs, Request};
use crate::ops::{pipeline, registry};
use crate::vk::{Binding, Context, DType, Dispatch, Graph, Named, NodeTiming, Pipeline, Tensor};
use std::sync::Arc;

/// "No row" in kernel maps and lookups.
pub const NONE: u32 = u32::MAX;

/// A voxel coordinate (x, y, z) at stride 1 (batch 0 implied).
pub type Coord = [i32; 3];

/// Tensor strides of the three UNet scales, indexed by scale (0, 1, 2).
pub const STRIDES: [u32; 3] = [1, 2, 4];

/// Capacities of one level's sparse tensors. Exceeding them is reported by
/// `check()` after the submit as [`Error::Budget`].
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct SparseBudget {
    /// Maximum voxels at tensor stride 1, 2, 4 (the stride-1 value also
    /// bounds the caller's tensors' rows).
    pub max_voxels: [usize; 3],
    /// Grid extent at stride 1: every coordinate lies in `[0, grid_dims)`.
    /// Its volume must be below 2³² − 1 (keys are u32 linear indices).
    pub grid_dims: [u32; 3],
    /// Hash-table slots per tensor stride (powers of two).
    pub hash_slots: [usize; 3],
}

impl SparseBudget {
    /// `max_voxels` at every stride (the worst case: no two voxels share a
    /// coarser cell) and hash tables at load factor ≤ 0.5.
    pub fn new(max_voxels: usize, grid_dims: [u32; 3]) -> SparseBudget {
        let m = max_voxels.max(1);
        SparseBudget {
            max_voxels: [m; 3],
            grid_dims,
            hash_slots: [Self::slots_for(m); 3],
        }
    }

    /// As [`SparseBudget::new`] with explicit capacities at strides 2 and 4.
    pub fn with_strides(max_voxels: [usize; 3], grid_dims: [u32; 3]) -> SparseBudget {
        let m = max_voxels.map(|v| v.max(1));
        SparseBudget {
            max_voxels: m,
            grid_dims,
            hash_slots: m.map(Self::slots_for),
        }
    }

    /// Hash slots for `keys` keys: load factor at most 0.5, a power of two.
    pub fn slots_for(keys: usize) -> usize {
        (2 * keys.max(1)).next_power_of_two().max(64)
    }

    /// Checks the budget (also done by the constructors that take one).
    pub fn validate(&self) -> Result<()> {
        let vol = self
            .grid_dims
            .iter()
            .try_fold(1u64, |a, &d| a.checked_mul(u64::from(d)));
        match vol {
            Some(v) if v > 0 && v < u64::from(u32::MAX) => {}
            _ => {
                return Err(Error::Budget {
                    what: format!(
                        "sparse grid {:?} volume (u32 linear hash keys)",
                        self.grid_dims
                    ),
                    needed: vol.unwrap_or(u64::MAX),
                    budget: u64::from(u32::MAX) - 1,
                })
            }
        }
        for (s, &slots) in self.hash_slots.iter().enumerate() {
            if !slots.is_power_of_two() || !(2..=(1 << 30)).contains(&slots) {
                return Err(Error::invalid(
                    "SparseBudget::hash_slots",
                    format!(
                        "stride {}: {slots} is not a power of two in [2, 2^30]",
                        STRIDES[s]
                    ),
                ));
            }
        }
        if self.max_voxels.iter().any(|&m| m == 0 || m > (1 << 28)) {
            return Err(Error::invalid(
                "SparseBudget::max_voxels",
                format!("{:?}: each must be in [1, 2^28]", self.max_voxels),
            ));
        }
        Ok(())
    }
}

#[repr(C)]
#[derive(Clone, Copy, Debug, bytemuck::Pod, bytemuck::Zeroable)]
pub struct ClampPush {
    pub src_index: u32,
    pub dst_index: u32,
    pub mul: u32,
    pub cap: u32,
    pub status_index: u32,
}
const _: () = assert!(std::mem::size_of::<ClampPush>() == 20);

/// The rows a dispatch covers: `min(count[index], cap)`, with `per_row`
/// invocations each ([`Recorder::dispatch_rows`]).
#[derive(Clone, Copy)]
pub struct Rows<'a> {
    pub count: &'a Tensor,
    pub index: u32,
    pub cap: u32,
    pub per_row: u32,
}

impl<'a> Rows<'a> {
    /// One invocation per row.
    pub fn new(count: &'a Tensor, index: u32, cap: u32) -> Rows<'a> {
        Rows {
            count,
            index,
            cap,
            per_row: 1,
        }
    }
    /// `n` invocations per row.
    pub fn per_row(self, n: u32) -> Rows<'a> {
        Rows { per_row: n, ..self }
    }
}

/// Records sparse nodes into a [`Graph`]: labels get a prefix, and indirect
/// arguments are written once per (count, shape) and reused
/// ([`IndirectArgs`]).
pub struct Recorder<'g> {
    pub g: &'g mut Graph,
    pub ctx: Arc<Context>,
    args: IndirectArgs<'g>,
    prefix: String,
}

impl<'g> Recorder<'g> {
    pub fn new(
        g: &'g mut Graph,
        ctx: &Arc<Context>,
        pool: &'g ArgsPool,
        prefix: &str,
    ) -> Recorder<'g> {
        Recorder {
            g,
            ctx: ctx.clone(),
            args: IndirectArgs::new(pool),
            prefix: prefix.to_string(),
        }
    }

    /// `<prefix>.<name>`.
    pub fn label(&self, name: &str) -> String {
        if self.prefix.is_empty() {
            name.to_string()
        } else {
            format!("{}.{name}", self.prefix)
        }
    }

    /// An indirect dispatch of `ceil(ceil(n / div) * mul / per_group)`
    /// workgroups, `n = min(count[index], cap)` and `mul = per_row` of
    /// `rows`, with its arguments written by a GPU node recorded here (once
    /// per distinct request). The count must not change between this call
    /// and the dispatch that uses it.
    pub fn indirect(&mut self, rows: Rows<'_>, div: u32, per_group: u32) -> Result<Dispatch> {
        let (count, index) = (rows.count, rows.index);
        let req = Request::new(index, per_group)
            .cap(rows.cap)
            .items(div, rows.per_row);
        let label = self.label(&format!(
            "args.{}[{index}]/{}x{}/{}x{}",
            count.name(),
            req.div,
            req.mul,
            req.per_group,
            req.groups_z
        ));
        self.args.dispatch(self.g, &self.ctx, &label, count, req)
    }

    /// Dispatches `p` labelled `<prefix>.<name>` over the rows counted in
    /// `rows` (one invocation per row, or `rows.per_row`), with its
    /// arguments from [`Recorder::indirect`].
    pub fn dispatch_rows<P: bytemuck::Pod>(
        &mut self,
        name: &str,
        p: &Arc<Pipeline>,
        rows: Rows<'_>,
        bindings: &Named<'_>,
        push: &P,
    ) -> Result<()> {
        let d = self.indirect(rows, 1, p.workgroup_size()[0])?;
        let label = self.label(name);
        self.g.dispatch(&label, p, bindings, push, d)?;
        Ok(())
    }

    /// As [`Recorder::indirect`] for `div` = rows per workgroup and
    /// `groups_z` workgroups along z, split into row chunks of `chunk_len`
    /// rows ([`IndirectArgs::chunked`]).
    pub fn chunked_z(
        &mut self,
        rows: Rows<'_>,
        div: u32,
        chunk_len: u32,
        groups_z: u32,
    ) -> Result<Vec<(Dispatch, std::ops::Range<u32>)>> {
        let (count, index) = (rows.count, rows.index);
        let req = Request::new(index, 1)
            .cap(rows.cap)
            .items(div, 1)
            .z(groups_z);
        let label = self.label(&format!(
            "args.{}[{index}]/{}/chunks of {chunk_len}x{}",
            count.name(),
            req.div,
            req.groups_z
        ));
        self.args
            .chunked(self.g, &self.ctx, &label, count, req, chunk_len)
    }

    /// Fills a whole tensor with a 32-bit value.
    pub fn fill(&mut self, name: &str, t: &Tensor, value: u32) -> Result<()> {
        let label = self.label(name);
        let bytes = t.bytes().max(4).next_multiple_of(4);
        self.g
            .fill(&label, Binding::range(t.buffer(), 0, bytes), value)?;
        Ok(())
    }

    /// `dst[dst_index] = min(src[src_index] * mul, cap)` and
    /// `status[status_index] = src[src_index] * mul` (one GPU node).
    #[allow(clippy::too_many_arguments)]
    pub fn clamp(
        &mut self,
        name: &str,
        src: &Tensor,
        src_index: u32,
        dst: &Tensor,
        dst_index: u32,
        mul: u32,
        cap: u32,
        status: &Tensor,
        status_index: u32,
    ) -> Result<()> {
        for (t, i) in [(src, src_index), (dst, dst_index), (status, status_index)] {
            if t.dtype() != DType::U32 || t.numel() <= i as usize {
                return Err(Error::tensor(t.name(), format!("needs a u32 at index {i}")));
            }
        }
        let p = pipeline::<ClampPush>(&self.ctx, &registry::SPARSE_CLAMP, &[])?;
        let label = self.label(name);
        self.g.dispatch(
            &label,
            &p,
            &[
                ("Src", src.into()),
                ("Dst", dst.into()),
                ("Status", status.into()),
            ],
            &ClampPush {
                src_index,
                dst_index,
                mul,
                cap,
                status_index,
            },
            Dispatch::Fixed([1, 1, 1]),
        )?;
        Ok(())
    }
}

/// Checks that `t` is a u32/i32 coordinate tensor `[≥ rows, 4]`.
pub(crate) fn check_coords(t: &Tensor, rows: usize) -> Result<()> {
    let s = t.shape();
    if !matches!(t.dtype(), DType::I32 | DType::U32) || s.len() != 2 || s[1] != 4 || s[0] < rows {
        return Err(Error::tensor(
            t.name(),
            format!(
                "coordinates must be i32 [≥ {rows}, 4] (x, y, z, batch); got {} {:?}",
                t.dtype().name(),
                s
            ),
        ));
    }
    Ok(())
}

/// Checks an activation tensor of `rows ≥ min_rows` rows of exactly `cols`.
pub(crate) fn check_rows(ctx: &Context, t: &Tensor, min_rows: usize, cols: usize) -> Result<()> {
    crate::ops::check_storage(ctx, t)?;
    let s = t.shape();
    let ok = match s {
        [r, c] => *r >= min_rows && *c == cols,
        [r] => cols == 1 && *r >= min_rows,
        _ => false,
    };
    if !ok {
        return Err(Error::tensor(
            t.name(),
            format!("expected [≥ {min_rows}, {cols}], got {s:?}"),
        ));
    }
    Ok(())
}

/// Sums the per-node GPU times of one sparse level by kind:
/// (kernel maps and counts `*.map.*`, convolutions `*.conv.*`, everything
/// else), in milliseconds.
pub fn timing_split(timings: &[NodeTiming], level_prefix: &str) -> (f64, f64, f64) {
    let mut map = 0.0;
    let mut conv = 0.0;
    let mut other = 0.0;
    for t in timings.iter().filter(|t| t.label.starts_with(level_prefix)) {
        let ms = t.nanos * 1e-6;
        if t.label.contains(".map.") {
            map += ms;
        } else if t.label.contains(".conv.") {
            conv += ms;
        } else {
            other += ms;
        }
    }
    (map, conv, other)
}
