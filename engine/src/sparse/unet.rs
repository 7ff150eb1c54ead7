//! The SPVCNN UNet of one level (docs/design.md §6.6) and its 1×1 output layer
//! (§6.7), recorded into a graph with every count on the GPU.
//!
//! Per level: three tensor strides (1, 2, 4), one hash table and one k3 map
//! per stride, one k2 map (+ its transposed mirror) per stride step; all
//! built once per record and shared by every conv that uses them.
//! `torchsparse.cat` is by columns: the stem writes x0 into columns
//! `[cs4, cs4 + cs0)` of the ts-1 concat buffer and `up2.0` writes y4 into
//! columns `[0, cs4)`; likewise x1 / y3 at ts 2.

use super::conv::{self, Cols, ConvWeights, HostMap, HostSlice, MapRef};
use super::hash::{HashTable, InsertStatus};
use super::kmap::{self, DownOutput, Downsample};
use super::planes;
use super::{check_coords, check_rows, ArgsPool, Coord, Recorder, Rows, SparseBudget, STRIDES};
use crate::error::{Error, Result};
use crate::model::{HostModel, Level};
use crate::vk::{Context, DType, Graph, Tensor};
use std::collections::HashMap;
use std::sync::Arc;

// Status words (u32) written by the GPU, read by `check`.
const ST_COUNT: u32 = 0; // raw voxel count at stride s: ST_COUNT + s
const ST_OVERFLOW: u32 = 3; // failed hash inserts at stride s: ST_OVERFLOW + s
const ST_INVALID: u32 = 6; // coordinates outside the grid or with batch != 0
const ST_DUPLICATE: u32 = 7; // repeated coordinates
const STATUS_LEN: usize = 8;

/// Channel widths cs = [b, 2b, 4b, 3b, 3b].
pub fn widths(base: usize) -> [usize; 5] {
    [base, 2 * base, 4 * base, 3 * base, 3 * base]
}

/// The useful multiply-adds of one level's UNet and output layer on the
/// voxels `coords` (`cvrecon bench`, `sparse_bench`): every conv over the
/// map pairs that exist (k3: the neighbours present; k2 down: one pair per
/// input row; transposed: one per output row; 1×1 shortcuts: one per row),
/// without padding columns or the offsets a kernel tile computes for
/// nothing. CPU work: the reference kernel maps of the three strides.
pub fn useful_macs(cfg: &crate::model::ModelConfig, level: Level, coords: &[Coord]) -> f64 {
    let cs = widths(cfg.base(level)).map(|v| v as f64);
    let cin = cfg.unet_in_channels(level) as f64;
    let pairs3 = |c: &[Coord], ts: i32| {
        kmap::reference_kmap3(c, ts)
            .iter()
            .filter(|v| **v != super::NONE)
            .count() as f64
    };
    let d1 = kmap::reference_down(coords, 1);
    let d2 = kmap::reference_down(&d1.coords, 2);
    let (n1, n2, n4) = (
        coords.len() as f64,
        d1.coords.len() as f64,
        d2.coords.len() as f64,
    );
    let (p1, p2, p4) = (
        pairs3(coords, 1),
        pairs3(&d1.coords, 2),
        pairs3(&d2.coords, 4),
    );
    // A residual block a → b over p pairs of n rows: two k3 convs and, when
    // the width changes, a 1×1 shortcut.
    let block = |p: f64, n: f64, a: f64, b: f64| {
        p * a * b + p * b * b + if a != b { n * a * b } else { 0.0 }
    };
    p1 * cin * cs[0]
        + n1 * cs[0] * cs[0]
        + block(p2, n2, cs[0], cs[1])
        + block(p2, n2, cs[1], cs[1])
        + n2 * cs[1] * cs[1]
        + block(p4, 0.0, cs[1], cs[2])
        + n4 * cs[1] * cs[2]
        + block(p4, 0.0, cs[2], cs[2])
        + n2 * cs[2] * cs[3]
        + block(p2, n2, cs[3] + cs[1], cs[3])
        + block(p2, n2, cs[3], cs[3])
        + n1 * cs[3] * cs[4]
        + block(p1, n1, cs[4] + cs[0], cs[4])
        + block(p1, n1, cs[4], cs[4])
        + n1 * cs[4]
}

/// The row width to allocate for a UNet input of `cin` channels: a multiple
/// of 4, so the stem reads it as vec4s (the pad columns stay zero).
pub fn padded_width(cin: usize) -> usize {
    cin.next_multiple_of(4)
}

/// Per-stride scratch features.
struct Scratch {
    /// Block-internal (after net.0), shortcut (downsample.0) and two block outputs.
    h: Tensor,
    ds: Tensor,
    ra: Tensor,
    rb: Option<Tensor>,
    /// Output of the stride-2 conv that enters this stride (ts 2, 4).
    a: Option<Tensor>,
    /// Width of h, ds, ra, rb.
    width: usize,
}

/// The stem's input: the input rows at their width and the stem conv that
/// reads them.
struct StemInput<'a> {
    x: Cols<'a>,
    conv: &'static str,
}

/// The UNet of one level on the device (weights, maps and scratch sized by
/// a [`SparseBudget`]). Record it once into a graph and resubmit.
pub struct SparseUnet {
    ctx: Arc<Context>,
    level: Level,
    budget: SparseBudget,
    cin: usize,
    cs: [usize; 5],
    tile: u32,
    /// Every conv by its module path below `cnns3d.<level>`, plus
    /// `stem.0.padded`: the stem with zero rows up to [`padded_width`] (when
    /// cin % 4 ≠ 0).
    convs: HashMap<String, ConvWeights>,
    logit_w: Tensor,
    counts: Tensor,
    totals: Tensor,
    status: Tensor,
    args: ArgsPool,
    tables: [HashTable; 3],
    down: [Downsample; 2],
}

/// What one recording's convs write between the input and the output:
/// graph transients ([`Graph::transient_rows`]), so tensors of strides
/// and stages that do not live at once share memory (the ts-1 scratch of
/// the last stage reuses the ts-2 and ts-4 scratch).
struct Work {
    cat0: Tensor,
    cat1: Tensor,
    scratch: [Scratch; 3],
    /// The k3 maps at strides 1, 2, 4.
    nbr: [Tensor; 3],
    /// Their plane orders where the k3 convs at that stride run as z-plane
    /// passes ([`super::planes`]), and the f32 sums between the passes.
    perm: [Option<Tensor>; 3],
    acc: Option<Tensor>,
    /// The voxels at strides 2 and 4.
    coords2: Tensor,
    coords4: Tensor,
    /// The k2 maps and the parents of the stride steps 1 → 2 and 2 → 4.
    dmap: [Tensor; 2],
    parent: [Tensor; 2],
}

impl Work {
    /// The k3 map at stride index `s`, with its plane orders where it has them.
    fn k3(&self, s: usize) -> MapRef<'_> {
        match (&self.perm[s], &self.acc) {
            (Some(perm), Some(acc)) => MapRef::Planes(planes::Planes {
                map: &self.nbr[s],
                perm,
                acc,
            }),
            _ => MapRef::Table {
                map: &self.nbr[s],
                kvol: kmap::K3_VOL,
            },
        }
    }
}

impl SparseUnet {
    /// Uploads `cnns3d.<level>.*` and `output_layers.<level>.kernel` and
    /// allocates everything for `budget`.
    pub fn new(
        ctx: &Arc<Context>,
        model: &HostModel,
        level: Level,
        budget: &SparseBudget,
    ) -> Result<SparseUnet> {
        Self::with_tile(ctx, model, level, budget, conv::DEFAULT_TILE)
    }

    /// As [`SparseUnet::new`] with `tile` output rows per conv workgroup.
    pub fn with_tile(
        ctx: &Arc<Context>,
        model: &HostModel,
        level: Level,
        budget: &SparseBudget,
        tile: u32,
    ) -> Result<SparseUnet> {
        budget.validate()?;
        let cfg = model.config();
        let cin = cfg.unet_in_channels(level);
        let cs = widths(cfg.base(level));
        let lv = level.name();
        let convs = upload_convs(ctx, model, level, cin, cs)?;
        let logit_w = crate::weights::upload(
            ctx,
            model,
            &format!("output_layers.{lv}.kernel"),
            &[cs[4], 1],
            ctx.storage().dtype(),
        )?;

        let u32t = |name: &str, n: usize| {
            Tensor::new(ctx, &format!("{lv}.{name}"), &[n.max(1)], DType::U32)
        };
        let tables = [0, 1, 2].map(|s| {
            HashTable::new(
                ctx,
                &format!("{lv}.hash.ts{}", STRIDES[s]),
                budget.hash_slots[s],
                budget.grid_dims,
            )
        });
        let [t0, t1, t2] = tables;
        Ok(SparseUnet {
            ctx: ctx.clone(),
            level,
            budget: budget.clone(),
            cin,
            cs,
            tile,
            convs,
            logit_w,
            counts: u32t("counts", 4)?,
            totals: u32t("totals", 4)?,
            status: u32t("status", STATUS_LEN)?,
            args: ArgsPool::new(ctx, &format!("{lv}.indirect"), 48)?,
            tables: [t0?, t1?, t2?],
            down: [
                Downsample::new(ctx, &format!("{lv}.down.ts1"), budget.grid_dims, 1)?,
                Downsample::new(ctx, &format!("{lv}.down.ts2"), budget.grid_dims, 2)?,
            ],
        })
    }

    pub fn level(&self) -> Level {
        self.level
    }
    pub fn in_channels(&self) -> usize {
        self.cin
    }
    /// 3b: the UNet's output width.
    pub fn out_channels(&self) -> usize {
        self.cs[4]
    }
    pub fn budget(&self) -> &SparseBudget {
        &self.budget
    }

    fn w(&self, name: &str) -> Result<&ConvWeights> {
        self.convs.get(name).ok_or_else(|| {
            Error::invalid(
                format!("cnns3d.{}", self.level.name()),
                format!("no conv `{name}`"),
            )
        })
    }

    /// Records the UNet and the output layer for the `n_voxels[0]` rows of
    /// `coords` (`[≥ cap, 4]` i32) and `input` (`[≥ cap, in_channels]`):
    /// `output` (`[≥ cap, 3b]`) and `logits` (`[≥ cap]` or `[≥ cap, 1]`),
    /// in input row order. `n_voxels` (u32) may be written by an earlier node
    /// of the same graph. Call [`SparseUnet::check`] after the submit.
    pub fn record(
        &self,
        g: &mut Graph,
        coords: &Tensor,
        n_voxels: &Tensor,
        input: &Tensor,
        output: &Tensor,
        logits: &Tensor,
    ) -> Result<()> {
        let stem = self.check_operands(coords, n_voxels, input, output, logits)?;
        let w = &self.work(g)?;
        let mut r = Recorder::new(g, &self.ctx, &self.args, self.level.name());
        let r = &mut r;
        self.record_ts1_maps(r, w, coords, n_voxels)?;
        let x0 = self.record_stem(r, w, stem)?;
        let x1 = self.record_stage1(r, w, coords, x0)?;
        let x2 = self.record_stage2(r, w, x1)?;
        let y3 = self.record_up1(r, w, x2)?;
        let out = self.record_up2(r, w, y3, output)?;
        self.record_logit(r, out, logits)
    }

    /// The recording's transients: the skip-connection concatenations and
    /// the per-stride scratch (row tensors, column-blocked past one
    /// descriptor at the fine level, see `Tensor::rows`).
    fn work(&self, g: &mut Graph) -> Result<Work> {
        let (ctx, cs, caps) = (&self.ctx, self.cs, self.budget.max_voxels);
        let lv = self.level.name();
        let act = ctx.storage().dtype();
        let mut scr = |name: &str, rows: usize, cols: usize| {
            g.transient_rows(ctx, &format!("{lv}.{name}"), rows, cols, act)
        };
        let mut scratch = |s: usize, width: usize, rb: bool, a: Option<usize>| -> Result<Scratch> {
            let ts = STRIDES[s];
            Ok(Scratch {
                h: scr(&format!("h.ts{ts}"), caps[s], width)?,
                ds: scr(&format!("ds.ts{ts}"), caps[s], width)?,
                ra: scr(&format!("ra.ts{ts}"), caps[s], width)?,
                rb: match rb {
                    true => Some(scr(&format!("rb.ts{ts}"), caps[s], width)?),
                    false => None,
                },
                a: match a {
                    Some(c) => Some(scr(&format!("a.ts{ts}"), caps[s], c)?),
                    None => None,
                },
                width,
            })
        };
        let sc = [
            scratch(0, cs[4], false, None)?,
            scratch(1, cs[1].max(cs[3]), true, Some(cs[0]))?,
            scratch(2, cs[2], true, Some(cs[1]))?,
        ];
        let (u32, i32) = (DType::U32, DType::I32);
        let mut one =
            |name: &str, n: usize| g.transient(ctx, &format!("{lv}.{name}"), &[n.max(1)], u32);
        let dmap = [one("k2.ts1", caps[1] * 8)?, one("k2.ts2", caps[2] * 8)?];
        let parent = [
            one("parent.ts1", caps[0] * 2)?,
            one("parent.ts2", caps[1] * 2)?,
        ];
        let mut rows = |name: &str, rows: usize, cols: usize, d: DType| {
            g.transient_rows(ctx, &format!("{lv}.{name}"), rows, cols, d)
        };
        let nbr = [
            rows("k3.ts1", caps[0], kmap::K3_VOL, u32)?,
            rows("k3.ts2", caps[1], kmap::K3_VOL, u32)?,
            rows("k3.ts4", caps[2], kmap::K3_VOL, u32)?,
        ];
        let cat0 = rows("cat.ts1", caps[0], cs[4] + cs[0], act)?;
        let cat1 = rows("cat.ts2", caps[1], cs[3] + cs[1], act)?;
        let (perm, acc) = self.plane_work(g, &nbr)?;
        Ok(Work {
            perm,
            acc,
            cat0,
            cat1,
            scratch: sc,
            nbr,
            coords2: g.transient(ctx, &format!("{lv}.coords.ts2"), &[caps[1], 4], i32)?,
            coords4: g.transient(ctx, &format!("{lv}.coords.ts4"), &[caps[2], 4], i32)?,
            dmap,
            parent,
        })
    }

    /// The plane orders per stride and the sums scratch: strides whose map
    /// is plain and whose scratch fits one descriptor get them where the
    /// plan has plane passes (the rest run their table in one pass).
    #[allow(clippy::type_complexity)]
    fn plane_work(
        &self,
        g: &mut Graph,
        nbr: &[Tensor; 3],
    ) -> Result<([Option<Tensor>; 3], Option<Tensor>)> {
        let ctx = &self.ctx;
        let caps = self.budget.max_voxels;
        let widest = self.cs.iter().copied().max().unwrap_or(0);
        let range = ctx.info().limits.max_storage_buffer_range as usize;
        let mut perm: [Option<Tensor>; 3] = [None, None, None];
        let mut acc_len = 0;
        for s in 0..STRIDES.len() {
            let fits = caps[s] * widest.max(planes::PLANES) * 4 <= range;
            if ctx.policy().sparse_planes.on && nbr[s].blocks().is_none() && fits {
                let name = format!("{}.k3.ts{}.planes", self.level.name(), STRIDES[s]);
                perm[s] = Some(g.transient(ctx, &name, &[planes::PLANES * caps[s]], DType::U32)?);
                acc_len = acc_len.max(caps[s] * widest);
            }
        }
        let acc = match acc_len {
            0 => None,
            n => Some(g.transient(
                ctx,
                &format!("{}.planes.sums", self.level.name()),
                &[n],
                DType::F32,
            )?),
        };
        Ok((perm, acc))
    }

    /// The voxel capacities at tensor strides 1, 2, 4 as shader counts.
    fn caps(&self) -> [u32; 3] {
        self.budget.max_voxels.map(|c| c as u32)
    }

    /// Checks the operands of [`SparseUnet::record`]; returns how the stem
    /// reads `input`.
    fn check_operands<'a>(
        &self,
        coords: &Tensor,
        n_voxels: &Tensor,
        input: &'a Tensor,
        output: &Tensor,
        logits: &Tensor,
    ) -> Result<StemInput<'a>> {
        let ctx = &self.ctx;
        let caps = self.caps();
        let cs = self.cs;
        check_coords(coords, caps[0] as usize)?;
        crate::ops::check_count(n_voxels, 0)?;
        // `[cap, cin]`, or `[cap, padded_width(cin)]` with zero pad columns.
        let in_width = input.shape().get(1).copied().unwrap_or(1);
        let padded = in_width != self.cin && in_width == padded_width(self.cin);
        check_rows(
            ctx,
            input,
            caps[0] as usize,
            if padded { in_width } else { self.cin },
        )?;
        check_rows(ctx, output, caps[0] as usize, cs[4])?;
        check_rows(ctx, logits, caps[0] as usize, 1)?;
        Ok(StemInput {
            x: Cols {
                t: input,
                stride: in_width,
                col: 0,
            },
            conv: if padded { "stem.0.padded" } else { "stem.0" },
        })
    }

    /// Records the ts-1 maps: the clamped voxel count, the hash table of
    /// `coords` and its k3 map (after clearing the status words).
    fn record_ts1_maps(
        &self,
        r: &mut Recorder<'_>,
        w: &Work,
        coords: &Tensor,
        n_voxels: &Tensor,
    ) -> Result<()> {
        let caps = self.caps();
        let counts = &self.counts;
        r.fill("map.status.clear", &self.status, 0)?;
        r.clamp(
            "map.ts1.count",
            n_voxels,
            0,
            counts,
            0,
            1,
            caps[0],
            &self.status,
            ST_COUNT,
        )?;
        self.tables[0].record_clear(r, "map.ts1.hash.clear")?;
        self.tables[0].record_insert(
            r,
            "map.ts1.hash.insert",
            coords,
            Rows::new(counts, 0, caps[0]),
            &self.status,
            InsertStatus {
                overflow: ST_OVERFLOW,
                invalid: ST_INVALID,
                duplicate: ST_DUPLICATE,
            },
        )?;
        self.record_k3(r, w, 0, coords)
    }

    /// Records the k3 map at stride index `s` of `coords` (the voxels at
    /// that stride).
    fn record_k3(&self, r: &mut Recorder<'_>, w: &Work, s: usize, coords: &Tensor) -> Result<()> {
        let rows = Rows::new(&self.counts, s as u32, self.caps()[s]);
        kmap::record_kmap3(
            r,
            &format!("map.ts{}.k3", STRIDES[s]),
            coords,
            &self.counts,
            s as u32,
            self.caps()[s],
            STRIDES[s],
            &self.tables[s],
            &w.nbr[s],
        )?;
        match &w.perm[s] {
            Some(perm) => planes::record_perm(
                r,
                &format!("map.ts{}.planes", STRIDES[s]),
                rows,
                &w.nbr[s],
                perm,
            ),
            None => Ok(()),
        }
    }

    /// Records the stride step from index `s` to `s + 1`: the downsampled
    /// voxels of `coords` (those at `s`), their count, hash table, k2 map and
    /// parents, then their k3 map.
    fn record_down(&self, r: &mut Recorder<'_>, w: &Work, s: usize, coords: &Tensor) -> Result<()> {
        let caps = self.caps();
        let next = [&w.coords2, &w.coords4][s];
        let si = s as u32;
        self.down[s].record(
            r,
            &format!("map.ts{}to{}", STRIDES[s], STRIDES[s + 1]),
            coords,
            Rows::new(&self.counts, si, caps[s]),
            &DownOutput {
                coords: next,
                count: &self.counts,
                count_index: si + 1,
                cap: caps[s + 1],
                table: &self.tables[s + 1],
                dmap: &w.dmap[s],
                parent: &w.parent[s],
                totals: &self.totals,
                total_index: si,
                status: &self.status,
                st_count: ST_COUNT + si + 1,
                st_overflow: ST_OVERFLOW + si + 1,
            },
        )?;
        self.record_k3(r, w, s + 1, next)
    }

    /// Records the stem: x0 in cat0[:, cs4..].
    fn record_stem<'a>(
        &self,
        r: &mut Recorder<'_>,
        w: &'a Work,
        stem: StemInput<'_>,
    ) -> Result<Cols<'a>> {
        let cs = self.cs;
        let x0 = Cols {
            t: &w.cat0,
            stride: cs[4] + cs[0],
            col: cs[4],
        };
        let k3 = w.k3(0);
        self.conv(r, stem.conv, 0, k3, stem.x, None, true, x0)?;
        Ok(x0)
    }

    /// Records stage 1 (ts 1 → 2: the maps, a k2 s2 conv and two blocks)
    /// from `x0`: x1 in cat1[:, cs3..].
    fn record_stage1<'a>(
        &self,
        r: &mut Recorder<'_>,
        w: &'a Work,
        coords: &Tensor,
        x0: Cols<'_>,
    ) -> Result<Cols<'a>> {
        let cs = self.cs;
        self.record_down(r, w, 0, coords)?;
        let s2 = &w.scratch[1];
        let a2 =
            s2.a.as_ref()
                .map(Cols::whole)
                .ok_or_else(|| Error::invalid("sparse", "scratch"))?;
        self.conv(
            r,
            "stage1.0.net.0",
            1,
            MapRef::Table {
                map: &w.dmap[0],
                kvol: 8,
            },
            x0,
            None,
            true,
            a2,
        )?;
        let ra2 = Cols {
            t: &s2.ra,
            stride: s2.width,
            col: 0,
        };
        self.block(r, w, "stage1.1", 1, a2, cs[0], cs[1], ra2)?;
        let x1 = Cols {
            t: &w.cat1,
            stride: cs[3] + cs[1],
            col: cs[3],
        };
        self.block(r, w, "stage1.2", 1, ra2, cs[1], cs[1], x1)?;
        Ok(x1)
    }

    /// Records stage 2 (ts 2 → 4: the maps, a k2 s2 conv and two blocks)
    /// from `x1`: x2 in the ts-4 scratch.
    fn record_stage2<'a>(
        &self,
        r: &mut Recorder<'_>,
        w: &'a Work,
        x1: Cols<'_>,
    ) -> Result<Cols<'a>> {
        let cs = self.cs;
        self.record_down(r, w, 1, &w.coords2)?;
        let s4 = &w.scratch[2];
        let a4 =
            s4.a.as_ref()
                .map(Cols::whole)
                .ok_or_else(|| Error::invalid("sparse", "scratch"))?;
        self.conv(
            r,
            "stage2.0.net.0",
            2,
            MapRef::Table {
                map: &w.dmap[1],
                kvol: 8,
            },
            x1,
            None,
            true,
            a4,
        )?;
        let ra4 = Cols::whole(&s4.ra);
        let rb4 = s4
            .rb
            .as_ref()
            .map(Cols::whole)
            .ok_or_else(|| Error::invalid("sparse", "scratch"))?;
        self.block(r, w, "stage2.1", 2, a4, cs[1], cs[2], ra4)?;
        self.block(r, w, "stage2.2", 2, ra4, cs[2], cs[2], rb4)?;
        Ok(rb4)
    }

    /// Records up1 from `x2`: transposed ts 4 → 2 into cat1[:, ..cs3], then
    /// two blocks into the ts-2 scratch.
    fn record_up1<'a>(&self, r: &mut Recorder<'_>, w: &'a Work, x2: Cols<'_>) -> Result<Cols<'a>> {
        let cs = self.cs;
        let s2 = &w.scratch[1];
        let y3 = Cols {
            t: &w.cat1,
            stride: cs[3] + cs[1],
            col: 0,
        };
        self.conv(
            r,
            "up1.0.net.0",
            1,
            MapRef::Single(&w.parent[1]),
            x2,
            None,
            true,
            y3,
        )?;
        let cat1 = Cols {
            t: &w.cat1,
            stride: cs[3] + cs[1],
            col: 0,
        };
        let ra2 = Cols {
            t: &s2.ra,
            stride: s2.width,
            col: 0,
        };
        let rb2 = s2
            .rb
            .as_ref()
            .map(|t| Cols {
                t,
                stride: s2.width,
                col: 0,
            })
            .ok_or_else(|| Error::invalid("sparse", "scratch"))?;
        self.block(r, w, "up1.1.0", 1, cat1, cs[3] + cs[1], cs[3], ra2)?;
        self.block(r, w, "up1.1.1", 1, ra2, cs[3], cs[3], rb2)?;
        Ok(rb2)
    }

    /// Records up2 from the up1 output `y`: transposed ts 2 → 1 into
    /// cat0[:, ..cs4], then two blocks, the last into `output`.
    fn record_up2<'a>(
        &self,
        r: &mut Recorder<'_>,
        w: &'a Work,
        y: Cols<'_>,
        output: &'a Tensor,
    ) -> Result<Cols<'a>> {
        let cs = self.cs;
        let y4 = Cols {
            t: &w.cat0,
            stride: cs[4] + cs[0],
            col: 0,
        };
        self.conv(
            r,
            "up2.0.net.0",
            0,
            MapRef::Single(&w.parent[0]),
            y,
            None,
            true,
            y4,
        )?;
        let cat0 = Cols {
            t: &w.cat0,
            stride: cs[4] + cs[0],
            col: 0,
        };
        let ra1 = Cols::whole(&w.scratch[0].ra);
        self.block(r, w, "up2.1.0", 0, cat0, cs[4] + cs[0], cs[4], ra1)?;
        let out = Cols {
            t: output,
            stride: cs[4],
            col: 0,
        };
        self.block(r, w, "up2.1.1", 0, ra1, cs[4], cs[4], out)?;
        Ok(out)
    }

    /// Records the output layer: `logits` from the UNet output `out`.
    fn record_logit(&self, r: &mut Recorder<'_>, out: Cols<'_>, logits: &Tensor) -> Result<()> {
        let lstride = logits.shape().get(1).copied().unwrap_or(1);
        conv::record_logit(
            r,
            "logit",
            Rows::new(&self.counts, 0, self.caps()[0]),
            out,
            self.cs[4],
            &self.logit_w,
            Cols {
                t: logits,
                stride: lstride,
                col: 0,
            },
        )
    }

    #[allow(clippy::too_many_arguments)]
    fn conv(
        &self,
        r: &mut Recorder<'_>,
        name: &str,
        s: usize,
        map: MapRef<'_>,
        x: Cols<'_>,
        res: Option<Cols<'_>>,
        relu: bool,
        out: Cols<'_>,
    ) -> Result<()> {
        let w = self.w(name)?;
        let cap = self.budget.max_voxels[s] as u32;
        conv::record(
            r,
            &format!("conv.{name}"),
            Rows::new(&self.counts, s as u32, cap),
            map,
            x,
            w,
            res,
            relu,
            out,
            self.tile,
        )
    }

    /// ResBlock(a → b) at stride index s: ReLU(BN(conv3(ReLU(BN(conv3(x))))) + shortcut).
    #[allow(clippy::too_many_arguments)]
    fn block(
        &self,
        r: &mut Recorder<'_>,
        w: &Work,
        name: &str,
        s: usize,
        x: Cols<'_>,
        a: usize,
        b: usize,
        out: Cols<'_>,
    ) -> Result<()> {
        let sc = &w.scratch[s];
        if b > sc.width {
            return Err(Error::invalid(name, "scratch too narrow"));
        }
        let k3 = w.k3(s);
        // Scratch rows are `width` wide; this block uses the first b columns.
        let h = Cols {
            t: &sc.h,
            stride: sc.width,
            col: 0,
        };
        self.conv(r, &format!("{name}.net.0"), s, k3, x, None, true, h)?;
        let shortcut = if a != b {
            let ds = Cols {
                t: &sc.ds,
                stride: sc.width,
                col: 0,
            };
            self.conv(
                r,
                &format!("{name}.downsample.0"),
                s,
                MapRef::Identity,
                x,
                None,
                false,
                ds,
            )?;
            ds
        } else {
            x
        };
        self.conv(
            r,
            &format!("{name}.net.3"),
            s,
            k3,
            h,
            Some(shortcut),
            true,
            out,
        )
    }

    /// Reads the GPU status of the last completed submit: voxel counts over
    /// the budget and hash-table overflows are [`Error::Budget`]; coordinates
    /// outside the grid (or with batch ≠ 0) and repeated coordinates are
    /// [`Error::Invalid`].
    pub fn check(&self) -> Result<()> {
        let st: Vec<u32> = self.status.read_pod()?;
        let lv = self.level.name();
        if st[ST_INVALID as usize] > 0 {
            return Err(Error::invalid(
                format!("sparse {lv} coordinates"),
                format!(
                    "{} rows lie outside the grid {:?} or have batch ≠ 0",
                    st[ST_INVALID as usize], self.budget.grid_dims
                ),
            ));
        }
        for s in 0..3 {
            let raw = st[ST_COUNT as usize + s];
            let cap = self.budget.max_voxels[s];
            if raw as usize > cap {
                return Err(Error::Budget {
                    what: format!("sparse {lv} voxels at tensor stride {}", STRIDES[s]),
                    needed: u64::from(raw),
                    budget: cap as u64,
                });
            }
        }
        for s in 0..3 {
            let failed = st[ST_OVERFLOW as usize + s];
            if failed > 0 {
                let keys = st[ST_COUNT as usize + s] as usize;
                return Err(Error::Budget {
                    what: format!(
                        "sparse {lv} hash slots at tensor stride {} ({failed} of {keys} inserts failed)",
                        STRIDES[s]
                    ),
                    needed: SparseBudget::slots_for(keys) as u64,
                    budget: self.budget.hash_slots[s] as u64,
                });
            }
        }
        if st[ST_DUPLICATE as usize] > 0 {
            return Err(Error::invalid(
                format!("sparse {lv} coordinates"),
                format!(
                    "{} rows repeat an earlier coordinate",
                    st[ST_DUPLICATE as usize]
                ),
            ));
        }
        Ok(())
    }

    /// Voxel counts at tensor strides 1, 2, 4 of the last completed submit
    /// (unclamped; a readback for tests and reports).
    pub fn counts(&self) -> Result<[u32; 3]> {
        let st: Vec<u32> = self.status.read_pod()?;
        Ok([st[0], st[1], st[2]])
    }
}

/// Uploads every conv of `cnns3d.<level>` by its module path, plus
/// `stem.0.padded` when cin % 4 ≠ 0 (the keys of `SparseUnet::convs`).
fn upload_convs(
    ctx: &Arc<Context>,
    model: &HostModel,
    level: Level,
    cin: usize,
    cs: [usize; 5],
) -> Result<HashMap<String, ConvWeights>> {
    let mut convs = HashMap::new();
    let p = format!("cnns3d.{}", level.name());
    let mut add = |name: String, kvol: usize, a: usize, b: usize| -> Result<()> {
        let w = ConvWeights::upload(ctx, model, &format!("{p}.{name}"), kvol, a, b, true)?;
        convs.insert(name, w);
        Ok(())
    };
    add("stem.0".into(), 27, cin, cs[0])?;
    // The stem again for inputs padded to a multiple of 4 columns (zero
    // weight rows for the pad), so it takes the vec4 path instead of
    // reading 137 or 73 channels one at a time (17 % / 13 % of the
    // medium / fine UNet time on sparse-a in the scalar path).
    let stem_padded = if cin % 4 != 0 {
        Some(upload_padded_stem(
            ctx,
            model,
            &format!("{p}.stem.0"),
            cin,
            cs[0],
        )?)
    } else {
        None
    };
    let block = |add: &mut dyn FnMut(String, usize, usize, usize) -> Result<()>,
                 name: &str,
                 a: usize,
                 b: usize|
     -> Result<()> {
        add(format!("{name}.net.0"), 27, a, b)?;
        add(format!("{name}.net.3"), 27, b, b)?;
        if a != b {
            add(format!("{name}.downsample.0"), 1, a, b)?;
        }
        Ok(())
    };
    add("stage1.0.net.0".into(), 8, cs[0], cs[0])?;
    block(&mut add, "stage1.1", cs[0], cs[1])?;
    block(&mut add, "stage1.2", cs[1], cs[1])?;
    add("stage2.0.net.0".into(), 8, cs[1], cs[1])?;
    block(&mut add, "stage2.1", cs[1], cs[2])?;
    block(&mut add, "stage2.2", cs[2], cs[2])?;
    add("up1.0.net.0".into(), 8, cs[2], cs[3])?;
    block(&mut add, "up1.1.0", cs[3] + cs[1], cs[3])?;
    block(&mut add, "up1.1.1", cs[3], cs[3])?;
    add("up2.0.net.0".into(), 8, cs[3], cs[4])?;
    block(&mut add, "up2.1.0", cs[4] + cs[0], cs[4])?;
    block(&mut add, "up2.1.1", cs[4], cs[4])?;
    if let Some(w) = stem_padded {
        convs.insert("stem.0.padded".to_string(), w);
    }
    Ok(convs)
}

/// Uploads the stem `name` (k3, `cin` → `cout`) as `<name>.padded`: its
/// weight rows padded with zeros to [`padded_width`]`(cin)` per offset.
fn upload_padded_stem(
    ctx: &Arc<Context>,
    model: &HostModel,
    name: &str,
    cin: usize,
    cout: usize,
) -> Result<ConvWeights> {
    let w = model.get(
        &format!("{name}.kernel"),
        &crate::model::sparse_shape(27, cin, cout),
    )?;
    let b = model.get(&format!("{name}.bias"), &[cout])?;
    let cp = padded_width(cin);
    let mut wp = vec![0f32; 27 * cp * cout];
    for k in 0..27 {
        let src = &w.data[k * cin * cout..(k + 1) * cin * cout];
        wp[k * cp * cout..k * cp * cout + cin * cout].copy_from_slice(src);
    }
    ConvWeights::from_host(
        ctx,
        &format!("{name}.padded"),
        &wp,
        Some(&b.data),
        27,
        cp,
        cout,
    )
}

/// Output of the CPU twin.
pub struct Reference {
    /// `[n, 3b]`.
    pub features: Vec<f32>,
    /// `[n]`.
    pub logits: Vec<f32>,
    /// Voxels at tensor strides 1, 2, 4.
    pub counts: [usize; 3],
}

/// The weights of one level's CPU twin and its storage rounding.
struct Twin<'a> {
    model: &'a HostModel,
    lv: &'a str,
    round: Option<fn(f32) -> f32>,
}

/// One conv of the CPU twin: `kvol` offsets of `map` over `x`, `cin` →
/// `cout` channels, an optional residual and ReLU.
struct TwinConv<'a> {
    map: HostMap<'a>,
    x: HostSlice<'a>,
    kvol: usize,
    cin: usize,
    cout: usize,
    res: Option<HostSlice<'a>>,
    relu: bool,
}

impl Twin<'_> {
    /// `v` with every value rounded by `round` (if any).
    fn rnd(&self, mut v: Vec<f32>) -> Vec<f32> {
        if let Some(f) = self.round {
            v.iter_mut().for_each(|x| *x = f(*x));
        }
        v
    }

    /// The kernel (rounded) and bias of conv `cnns3d.<level>.<name>`.
    fn weights(
        &self,
        name: &str,
        kvol: usize,
        cin: usize,
        cout: usize,
    ) -> Result<(Vec<f32>, Vec<f32>)> {
        let p = format!("cnns3d.{}.{name}", self.lv);
        let w = self.model.get(
            &format!("{p}.kernel"),
            &crate::model::sparse_shape(kvol, cin, cout),
        )?;
        let bias = self.model.get(&format!("{p}.bias"), &[cout])?;
        let w = self.rnd(w.data.clone());
        Ok((w, bias.data.clone()))
    }

    /// Conv `name` for `n_out` output rows, output rounded.
    fn conv(&self, name: &str, n_out: usize, c: TwinConv<'_>) -> Result<Vec<f32>> {
        let (w, bias) = self.weights(name, c.kvol, c.cin, c.cout)?;
        Ok(self.rnd(conv::reference(
            n_out,
            c.map,
            c.x,
            &w,
            c.kvol,
            c.cin,
            c.cout,
            Some(&bias),
            c.res,
            c.relu,
        )))
    }

    /// ResBlock(a → b) `name` over the k3 map `nbr` of `n_out` rows (see
    /// [`SparseUnet`]'s blocks).
    fn block(
        &self,
        name: &str,
        n_out: usize,
        nbr: &[u32],
        x: &[f32],
        a: usize,
        b: usize,
    ) -> Result<Vec<f32>> {
        let k3 = HostMap::Table { map: nbr, kvol: 27 };
        let xs = HostSlice::whole(x, a);
        let h = self.conv(
            &format!("{name}.net.0"),
            n_out,
            TwinConv {
                map: k3,
                x: xs,
                kvol: 27,
                cin: a,
                cout: b,
                res: None,
                relu: true,
            },
        )?;
        let ds;
        let shortcut = if a != b {
            ds = self.conv(
                &format!("{name}.downsample.0"),
                n_out,
                TwinConv {
                    map: HostMap::Identity,
                    x: xs,
                    kvol: 1,
                    cin: a,
                    cout: b,
                    res: None,
                    relu: false,
                },
            )?;
            HostSlice::whole(&ds, b)
        } else {
            xs
        };
        self.conv(
            &format!("{name}.net.3"),
            n_out,
            TwinConv {
                map: k3,
                x: HostSlice::whole(&h, b),
                kvol: 27,
                cin: b,
                cout: b,
                res: Some(shortcut),
                relu: true,
            },
        )
    }

    /// The output layer over `n` rows of `features` (`[n, channels]`),
    /// weights and logits rounded.
    fn logits(&self, features: &[f32], n: usize, channels: usize) -> Result<Vec<f32>> {
        let lw = self.rnd(
            self.model
                .get(&format!("output_layers.{}.kernel", self.lv), &[channels, 1])?
                .data
                .clone(),
        );
        Ok(self.rnd(conv::reference_logit(
            HostSlice::whole(features, channels),
            n,
            channels,
            &lw,
        )))
    }
}

/// Rows of `a` (`ca` wide) followed by rows of `b` (`cb` wide): the column
/// concat of `rows` rows (`torchsparse.cat`).
fn cat(a: &[f32], ca: usize, b: &[f32], cb: usize, rows: usize) -> Vec<f32> {
    let mut v = Vec::with_capacity(rows * (ca + cb));
    for r in 0..rows {
        v.extend_from_slice(&a[r * ca..(r + 1) * ca]);
        v.extend_from_slice(&b[r * cb..(r + 1) * cb]);
    }
    v
}

/// CPU twin of [`SparseUnet`] (f32, torchsparse 1.4 CPU semantics). With
/// `round`, every stored activation is rounded like FP16 storage.
pub fn reference(
    model: &HostModel,
    level: Level,
    coords: &[Coord],
    input: &[f32],
    round: Option<fn(f32) -> f32>,
) -> Result<Reference> {
    let cfg = model.config();
    let cin = cfg.unet_in_channels(level);
    let cs = widths(cfg.base(level));
    let n = coords.len();
    if input.len() != n * cin {
        return Err(Error::invalid(
            "sparse reference",
            format!("input has {} values, expected {n}·{cin}", input.len()),
        ));
    }
    let t = Twin {
        model,
        lv: level.name(),
        round,
    };
    let input = t.rnd(input.to_vec());
    let nbr1 = kmap::reference_kmap3(coords, 1);
    let x0 = t.conv(
        "stem.0",
        n,
        TwinConv {
            map: HostMap::Table {
                map: &nbr1,
                kvol: 27,
            },
            x: HostSlice::whole(&input, cin),
            kvol: 27,
            cin,
            cout: cs[0],
            res: None,
            relu: true,
        },
    )?;
    let d1 = kmap::reference_down(coords, 1);
    let n2 = d1.coords.len();
    let nbr2 = kmap::reference_kmap3(&d1.coords, 2);
    let a2 = t.conv(
        "stage1.0.net.0",
        n2,
        TwinConv {
            map: HostMap::Table {
                map: &d1.dmap,
                kvol: 8,
            },
            x: HostSlice::whole(&x0, cs[0]),
            kvol: 8,
            cin: cs[0],
            cout: cs[0],
            res: None,
            relu: true,
        },
    )?;
    let b11 = t.block("stage1.1", n2, &nbr2, &a2, cs[0], cs[1])?;
    let x1 = t.block("stage1.2", n2, &nbr2, &b11, cs[1], cs[1])?;
    let d2 = kmap::reference_down(&d1.coords, 2);
    let n4 = d2.coords.len();
    let nbr4 = kmap::reference_kmap3(&d2.coords, 4);
    let a4 = t.conv(
        "stage2.0.net.0",
        n4,
        TwinConv {
            map: HostMap::Table {
                map: &d2.dmap,
                kvol: 8,
            },
            x: HostSlice::whole(&x1, cs[1]),
            kvol: 8,
            cin: cs[1],
            cout: cs[1],
            res: None,
            relu: true,
        },
    )?;
    let b21 = t.block("stage2.1", n4, &nbr4, &a4, cs[1], cs[2])?;
    let x2 = t.block("stage2.2", n4, &nbr4, &b21, cs[2], cs[2])?;
    let y3 = t.conv(
        "up1.0.net.0",
        n2,
        TwinConv {
            map: HostMap::Single(&d2.parent),
            x: HostSlice::whole(&x2, cs[2]),
            kvol: 8,
            cin: cs[2],
            cout: cs[3],
            res: None,
            relu: true,
        },
    )?;
    let c1 = cat(&y3, cs[3], &x1, cs[1], n2);
    let u10 = t.block("up1.1.0", n2, &nbr2, &c1, cs[3] + cs[1], cs[3])?;
    let u11 = t.block("up1.1.1", n2, &nbr2, &u10, cs[3], cs[3])?;
    let y4 = t.conv(
        "up2.0.net.0",
        n,
        TwinConv {
            map: HostMap::Single(&d1.parent),
            x: HostSlice::whole(&u11, cs[3]),
            kvol: 8,
            cin: cs[3],
            cout: cs[4],
            res: None,
            relu: true,
        },
    )?;
    let c0 = cat(&y4, cs[4], &x0, cs[0], n);
    let u20 = t.block("up2.1.0", n, &nbr1, &c0, cs[4] + cs[0], cs[4])?;
    let features = t.block("up2.1.1", n, &nbr1, &u20, cs[4], cs[4])?;
    let logits = t.logits(&features, n, cs[4])?;
    Ok(Reference {
        features,
        logits,
        counts: [n, n2, n4],
    })
}
