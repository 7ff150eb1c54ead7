//! Pruning and 8-child upsampling between levels (docs/design.md §6.7)
//! (shaders/sparse_prune_flags.comp, shaders/sparse_upsample.comp).
//!
//! Survivors are the rows with logit > 0, or (teacher forcing) the rows a
//! caller-supplied mask marks. Their ranks come from an order-preserving GPU
//! prefix sum over the survivor flags, so input order is kept; survivor r
//! writes children `8r + o`, o in the order (0,0,0), (1,0,0), (0,1,0),
//! (0,0,1), (1,1,0), (0,1,1), (1,0,1), (1,1,1) (parent-major), at `2c + o`,
//! each with a copy of the parent's UNet features and logit, into the next
//! level's input columns. The child count `8·S` is written to the next
//! level's voxel-count tensor on the GPU (clamped to the budget; an overrun
//! is reported by [`Pruner::check`]).

use super::scan::{self, ScanLen};
use super::{check_coords, ArgsPool, Coord, Recorder, Rows};
use crate::error::{Error, Result};
use crate::ops::{check_storage, expand_bindings, pipeline, registry, Bind};
use crate::vk::{Context, DType, Graph, Tensor};
use std::sync::Arc;

/// Children of a voxel, in the upsampler's order (the model's derived
/// `upsampler.upsample_offsets`).
pub const CHILDREN: [Coord; 8] = crate::model::UPSAMPLE_OFFSETS;

/// Copies and integer ops: exact.
pub const TOLERANCE: f64 = 0.0;

#[repr(C)]
#[derive(Clone, Copy, Debug, bytemuck::Pod, bytemuck::Zeroable)]
pub struct FlagsPush {
    pub count_index: u32,
    pub l_stride: u32,
    pub l_col: u32,
    pub use_mask: u32,
}
const _: () = assert!(std::mem::size_of::<FlagsPush>() == 16);

#[repr(C)]
#[derive(Clone, Copy, Debug, bytemuck::Pod, bytemuck::Zeroable)]
pub struct UpsamplePush {
    pub count_index: u32,
    pub cap_out: u32,
    pub channels: u32,
    pub f_stride: u32,
    pub f_col: u32,
    pub l_stride: u32,
    pub l_col: u32,
    pub o_stride: u32,
    pub o_fcol: u32,
    pub o_lcol: u32,
}
const _: () = assert!(std::mem::size_of::<UpsamplePush>() == 40);

// Status words.
const ST_IN: u32 = 0; // raw input count
const ST_OUT: u32 = 1; // raw child count 8·S
const ST_SURVIVORS: u32 = 2;

/// The level being pruned (all GPU tensors of the producing [`super::SparseUnet`]).
pub struct PruneSource<'a> {
    pub coords: &'a Tensor,
    pub n_voxels: &'a Tensor,
    /// `[≥ cap_in, channels]`.
    pub features: &'a Tensor,
    /// `[≥ cap_in]` or `[≥ cap_in, 1]`.
    pub logits: &'a Tensor,
}

/// Where the children go: the next level's coordinates, count and input.
pub struct UpsampleDest<'a> {
    pub coords: &'a Tensor,
    pub n_voxels: &'a Tensor,
    /// `[≥ cap_out, C]` (the next level's UNet input).
    pub features: &'a Tensor,
    /// First column of the copied features.
    pub feature_col: usize,
    /// Column of the copied logit.
    pub logit_col: usize,
}

/// Which voxels survive.
#[derive(Clone, Copy)]
pub enum Survivors<'a> {
    /// logit > 0 (the model's own decision).
    Logits,
    /// Teacher forcing: u32 `[≥ cap_in]`, nonzero = keep.
    Mask(&'a Tensor),
}

/// Logical row widths of the tensors one [`Pruner::record`] reads and writes.
struct RowWidths {
    /// Of the source features.
    features: usize,
    /// Of the source logits.
    logits: usize,
    /// Of the destination features.
    dest: usize,
}

/// Pruning + upsampling scratch for one level transition.
pub struct Pruner {
    ctx: Arc<Context>,
    channels: usize,
    cap_in: usize,
    cap_out: usize,
    counts: Tensor,
    flags: Tensor,
    rank: Tensor,
    sums: Tensor,
    totals: Tensor,
    status: Tensor,
    args: ArgsPool,
}

impl Pruner {
    /// For `channels` feature columns, at most `cap_in` parents and `cap_out` children.
    pub fn new(
        ctx: &Arc<Context>,
        channels: usize,
        cap_in: usize,
        cap_out: usize,
    ) -> Result<Pruner> {
        let u = |name: &str, n: usize| {
            Tensor::new(ctx, &format!("prune.{name}"), &[n.max(1)], DType::U32)
        };
        Ok(Pruner {
            ctx: ctx.clone(),
            channels,
            cap_in,
            cap_out,
            counts: u("counts", 4)?,
            flags: u("flags", cap_in)?,
            rank: u("rank", cap_in)?,
            sums: u("sums", scan::sums_len(cap_in))?,
            totals: u("totals", 4)?,
            status: u("status", 4)?,
            args: ArgsPool::new(ctx, "prune.indirect", 8)?,
        })
    }

    /// Records pruning and upsampling (`label` prefixes the node labels).
    pub fn record(
        &self,
        g: &mut Graph,
        label: &str,
        src: &PruneSource<'_>,
        survivors: Survivors<'_>,
        dst: &UpsampleDest<'_>,
    ) -> Result<()> {
        let widths = self.check_operands(label, src, dst, self.cap_out)?;
        let mut r = Recorder::new(g, &self.ctx, &self.args, label);
        self.record_survivors(&mut r, src, survivors, widths.logits, dst.n_voxels)?;
        self.record_upsample(&mut r, src, dst, &widths, self.cap_out)
    }

    /// Records only the selection half of [`Pruner::record`]: the survivors
    /// and the next level's child count `8·S` into `child_count` (clamped to
    /// `cap_out`). Once it has run, [`Pruner::check`] holds and
    /// `child_count` gives the size of the next level's tensors, which
    /// [`Pruner::record_upsample_into`] then fills (in a later graph).
    pub fn record_select(
        &self,
        g: &mut Graph,
        label: &str,
        src: &PruneSource<'_>,
        survivors: Survivors<'_>,
        child_count: &Tensor,
    ) -> Result<()> {
        crate::ops::check_count(child_count, 0)?;
        let ls = self.check_source(label, src)?;
        let mut r = Recorder::new(g, &self.ctx, &self.args, label);
        self.record_survivors(&mut r, src, survivors, ls, child_count)
    }

    /// Records the upsampling half of [`Pruner::record`] into `dst`, which
    /// holds `cap_out ≤` the pruner's capacity rows, after the
    /// [`Pruner::record_select`] of the same `src` has run (the flags,
    /// ranks and counts it left are read here).
    pub fn record_upsample_into(
        &self,
        g: &mut Graph,
        label: &str,
        src: &PruneSource<'_>,
        dst: &UpsampleDest<'_>,
        cap_out: usize,
    ) -> Result<()> {
        if cap_out > self.cap_out {
            return Err(Error::invalid(
                label,
                format!("{cap_out} children exceed the pruner's {}", self.cap_out),
            ));
        }
        let widths = self.check_operands(label, src, dst, cap_out)?;
        let mut r = Recorder::new(g, &self.ctx, &self.args, label);
        self.record_upsample(&mut r, src, dst, &widths, cap_out)
    }

    /// Records the status reset, the clamped input count, the survivor
    /// flags and ranks and the child count.
    fn record_survivors(
        &self,
        r: &mut Recorder<'_>,
        src: &PruneSource<'_>,
        survivors: Survivors<'_>,
        l_stride: usize,
        child_count: &Tensor,
    ) -> Result<()> {
        let (mask, use_mask) = self.survivor_mask(survivors)?;
        r.fill("status.clear", &self.status, 0)?;
        r.clamp(
            "count",
            src.n_voxels,
            0,
            &self.counts,
            0,
            1,
            self.cap_in as u32,
            &self.status,
            ST_IN,
        )?;
        self.record_flags(r, src.logits, l_stride, mask, use_mask)?;
        self.record_rank(r, child_count)
    }

    /// Checks the source tensors against the input capacity; returns the
    /// logits' logical row width.
    fn check_source(&self, label: &str, src: &PruneSource<'_>) -> Result<usize> {
        check_coords(src.coords, self.cap_in)?;
        crate::ops::check_count(src.n_voxels, 0)?;
        for t in [src.features, src.logits] {
            check_storage(&self.ctx, t)?;
        }
        let ls = src.logits.shape().get(1).copied().unwrap_or(1);
        if src.logits.numel() < self.cap_in * ls {
            return Err(Error::invalid(
                label,
                format!(
                    "logits {:?} do not fit the capacity {}",
                    src.logits.shape(),
                    self.cap_in
                ),
            ));
        }
        Ok(ls)
    }

    /// Checks the source and destination tensors against the capacities
    /// (`cap_out` children); returns their logical row widths.
    fn check_operands(
        &self,
        label: &str,
        src: &PruneSource<'_>,
        dst: &UpsampleDest<'_>,
        cap_out: usize,
    ) -> Result<RowWidths> {
        let ls = self.check_source(label, src)?;
        check_coords(dst.coords, cap_out)?;
        crate::ops::check_count(dst.n_voxels, 0)?;
        check_storage(&self.ctx, dst.features)?;
        let fs = src.features.shape().get(1).copied().unwrap_or(1);
        let os = dst.features.shape().get(1).copied().unwrap_or(1);
        if fs < self.channels
            || src.features.numel() < self.cap_in * fs
            || dst.feature_col + self.channels > os
            || dst.logit_col >= os
            || dst.features.numel() < cap_out * os
        {
            return Err(Error::invalid(
                label,
                format!(
                    "features {:?} / logits {:?} / destination {:?} (cols {}+{}, {}) do not fit capacities {} → {}",
                    src.features.shape(),
                    src.logits.shape(),
                    dst.features.shape(),
                    dst.feature_col,
                    self.channels,
                    dst.logit_col,
                    self.cap_in,
                    cap_out
                ),
            ));
        }
        Ok(RowWidths {
            features: fs,
            logits: ls,
            dest: os,
        })
    }

    /// The flags shader's mask binding and its `use_mask` push value (for
    /// [`Survivors::Logits`] the binding is a stand-in that is never read).
    fn survivor_mask<'a>(&'a self, survivors: Survivors<'a>) -> Result<(&'a Tensor, u32)> {
        match survivors {
            Survivors::Logits => Ok((&self.rank, 0)),
            Survivors::Mask(m) => {
                if m.dtype() != DType::U32 || m.numel() < self.cap_in {
                    return Err(Error::tensor(
                        m.name(),
                        format!("a survivor mask is u32 [≥ {}]", self.cap_in),
                    ));
                }
                Ok((m, 1))
            }
        }
    }

    /// Records the survivor flags of the clamped input rows.
    fn record_flags(
        &self,
        r: &mut Recorder<'_>,
        logits: &Tensor,
        l_stride: usize,
        mask: &Tensor,
        use_mask: u32,
    ) -> Result<()> {
        let ci = self.cap_in as u32;
        let fp = pipeline::<FlagsPush>(&self.ctx, &registry::SPARSE_PRUNE_FLAGS, &[])?;
        r.dispatch_rows(
            "flags",
            &fp,
            Rows::new(&self.counts, 0, ci),
            &[
                ("C", (&self.counts).into()),
                ("L", logits.into()),
                ("M", mask.into()),
                ("F", (&self.flags).into()),
            ],
            &FlagsPush {
                count_index: 0,
                l_stride: l_stride as u32,
                l_col: 0,
                use_mask,
            },
        )?;
        Ok(())
    }

    /// Records the survivor ranks (prefix sum of the flags), the clamped
    /// survivor count and the next level's clamped child count `8·S`.
    fn record_rank(&self, r: &mut Recorder<'_>, child_count: &Tensor) -> Result<()> {
        let ci = self.cap_in as u32;
        scan::record(
            r,
            "rank",
            &self.flags,
            ScanLen::Gpu {
                count: &self.counts,
                index: 0,
                cap: ci,
            },
            false,
            &self.sums,
            &self.rank,
            &self.totals,
            0,
        )?;
        r.clamp(
            "survivors",
            &self.totals,
            0,
            &self.counts,
            1,
            1,
            ci,
            &self.status,
            ST_SURVIVORS,
        )?;
        r.clamp(
            "children",
            &self.totals,
            0,
            child_count,
            0,
            8,
            self.cap_out as u32,
            &self.status,
            ST_OUT,
        )
    }

    /// Records the 8-child upsampling of the survivors into `dst`.
    fn record_upsample(
        &self,
        r: &mut Recorder<'_>,
        src: &PruneSource<'_>,
        dst: &UpsampleDest<'_>,
        widths: &RowWidths,
        cap_out: usize,
    ) -> Result<()> {
        let (shader, bindings) = expand_bindings(
            registry::SPARSE_UPSAMPLE_BUILDS,
            &[
                ("C", Bind::One(&self.counts)),
                ("F", Bind::One(&self.flags)),
                ("K", Bind::One(&self.rank)),
                ("P", Bind::One(src.coords)),
                ("f_in", Bind::Blocks(src.features)),
                ("LI", Bind::One(src.logits)),
                ("PO", Bind::One(dst.coords)),
                ("f_out", Bind::Blocks(dst.features)),
            ],
        )?;
        let phys = |t: &Tensor, logical: usize| t.blocks().map_or(logical, |b| b.width) as u32;
        let up = pipeline::<UpsamplePush>(&self.ctx, shader, &[])?;
        r.dispatch_rows(
            "upsample",
            &up,
            Rows::new(&self.counts, 0, self.cap_in as u32).per_row(8),
            &bindings,
            &UpsamplePush {
                count_index: 0,
                cap_out: cap_out as u32,
                channels: self.channels as u32,
                f_stride: phys(src.features, widths.features),
                f_col: 0,
                l_stride: widths.logits as u32,
                l_col: 0,
                o_stride: phys(dst.features, widths.dest),
                o_fcol: dst.feature_col as u32,
                o_lcol: dst.logit_col as u32,
            },
        )?;
        Ok(())
    }

    /// Survivors of the last completed submit.
    pub fn survivors(&self) -> Result<u32> {
        Ok(self.status.read_pod::<u32>()?[ST_SURVIVORS as usize])
    }

    /// After the submit: a parent count over `cap_in` or a child count over
    /// `cap_out` is [`Error::Budget`]; no survivor at all is
    /// [`Error::Invalid`] (the reference stops there, docs/design.md §6.7).
    pub fn check(&self) -> Result<()> {
        let st: Vec<u32> = self.status.read_pod()?;
        if st[ST_IN as usize] as usize > self.cap_in {
            return Err(Error::Budget {
                what: "pruner input voxels".into(),
                needed: u64::from(st[ST_IN as usize]),
                budget: self.cap_in as u64,
            });
        }
        if st[ST_OUT as usize] as usize > self.cap_out {
            return Err(Error::Budget {
                what: "upsampled voxels (8 per survivor) of the next level".into(),
                needed: u64::from(st[ST_OUT as usize]),
                budget: self.cap_out as u64,
            });
        }
        if st[ST_SURVIVORS as usize] == 0 && st[ST_IN as usize] > 0 {
            return Err(Error::invalid(
                "pruning",
                "no voxel survived (logit > 0 nowhere)",
            ));
        }
        Ok(())
    }
}

/// CPU twin: (child coordinates, child features `[8S, channels]`, child logits).
pub fn reference(
    coords: &[Coord],
    features: &[f32],
    channels: usize,
    logits: &[f32],
    keep: Option<&[bool]>,
) -> (Vec<Coord>, Vec<f32>, Vec<f32>) {
    let mut c = Vec::new();
    let mut f = Vec::new();
    let mut l = Vec::new();
    for (i, p) in coords.iter().enumerate() {
        let k = match keep {
            Some(m) => m[i],
            None => logits[i] > 0.0,
        };
        if !k {
            continue;
        }
        for o in CHILDREN {
            c.push([2 * p[0] + o[0], 2 * p[1] + o[1], 2 * p[2] + o[2]]);
            f.extend_from_slice(&features[i * channels..(i + 1) * channels]);
            l.push(logits[i]);
        }
    }
    (c, f, l)
}
