//! Voxel sampling and multi-view fusion (docs/design.md §5): joins the per-keyframe
//! RCCVs to the sparse UNet.
//!
//! Split like `cost_volume/`: this file is the stage (checks and recording),
//! [`params`] the per-submit parameters, geometry and push constants,
//! [`weights`] the weights as stored and as packed for the kernel, and
//! [`reference`] the CPU twins only.
//!
//! # Data
//!
//! * Voxels: an `I32` coordinate tensor `[cap, 3]` or `[cap, 4]` (x, y, z[,
//!   batch]) in level voxel units, and a `U32` count tensor whose element
//!   `count_index` is N (written by the GPU; rows ≥ N are ignored). Voxel
//!   centre = index·voxel size + origin, in f32 (§5.1; coarse positions of the
//!   reference use a float64 formula per tile, up to 1 ulp apart: it flips no
//!   visibility on case-a).
//! * Views: a [`ViewParams`] parameter buffer, written per submit: origin,
//!   voxel size, view count and one row-major 4×4 P = K4_s·T_w2c per
//!   keyframe slot ([`view_matrix`] builds it exactly like the reference).
//!   At most [`MAX_VIEWS`] keyframes per scene.
//! * RCCVs ([`Rccv`]): the engine's compact FP16 layout of
//!   [`crate::layout`]: ray `[V][h][w][D]`, ctx `[V][D][h][w][C]`, read
//!   directly; no dense 5D volume is ever built. φ\[0:D\] =
//!   bilinear(F_cr)·W_z (§5.5, last paragraph).
//! * Output ([`UnetSlot`]): the fused feature (after the level LayerNorm) is
//!   written into columns `[col_offset, col_offset + cha)` of row `i` of the
//!   UNet input (`dst[i·row_stride + col_offset + c]`, storage dtype), next to
//!   the upsampled previous-level features and logit (§5.11). No concat pass.
//!
//! # Kernels
//!
//! * [`Fusion::record`] records four dispatches, all sized on the GPU:
//!   1. `fusion_count.comp`: per voxel the number of views that see it; a
//!      voxel no view sees is finished here (its fused feature is the
//!      LayerNorm bias β, §5.9); per 256-voxel block the row and voxel sums.
//!   2. `fusion_scan.comp` (one workgroup): block offsets, totals, the tile
//!      count and the tiles' indirect dispatch arguments.
//!   3. `fusion_place.comp`: the list of seen voxels in order, with the
//!      first row of each (exclusive prefix sums of the counts).
//!   4. `fusion_tile.comp`: the whole of §5.1–5.9, one tile per workgroup.
//!      Tile t takes the seen voxels whose first row lies in
//!      `[t·T, (t+1)·T)`, T = 8·RB − max_views, so it never exceeds 8·RB rows.
//!
//!   A tile workgroup is 8 lanes, one subgroup where the device has
//!   subgroups of ≥ 8 with basic, ballot and arithmetic operations (else the
//!   `NO_SUBGROUPS` build exchanges through shared memory). It packs
//!   the *visible* (voxel, view) rows of whole voxels into up to 8·RB rows
//!   held in registers: invisible views can attend only to themselves and get
//!   pooling weight e^(−9000) = 0, so neither the output nor any visible row
//!   depends on them, and skipping them is exact. The n × cha sequence never
//!   goes to memory. The LayerNorms in front of the attention and MLP
//!   blocks are folded into the following linear layers, 1/√(head dim) into
//!   Q, and fc2's 2·cha input runs as two cha halves. Linear layers are a
//!   register-blocked microkernel: 8 row slots × 1 output column per lane,
//!   the input loop unrolled (compile-time widths D+C+1 padded to 8, and
//!   cha); per 8 inputs each lane loads one weight and the subgroup
//!   broadcasts it, so every load feeds 8 slots (or, with uniform-buffer
//!   weights, every lane reads the same 8 weights at once). Attention runs per voxel
//!   across lanes with subgroup broadcasts; pooling uses subgroup sums.
//!
//! # Lavapipe (Mesa 22.3) notes
//!
//! * gallivm ends *all* loops of an invocation once they have run 65535
//!   iterations together, silently (the results are then garbage). Hence
//!   one bounded tile per workgroup (planned on the GPU) and inner loops
//!   unrolled by 4 or 8; the worst case stays near 55k iterations.
//! * Every SSBO or shared-memory load is a per-lane loop (even at a uniform
//!   address) and a subgroup broadcast is a loop too, both far dearer than
//!   an FMA, so the linear layers of the storage build are load-bound
//!   (docs/perf-log.md, "Fusion"). The `WEIGHTS_UBO` build
//!   ([`crate::vk::KernelPolicy::uniform_windows`]) reads the
//!   weights from up to [`crate::vk::UNIFORM_WINDOWS`] uniform-buffer windows
//!   at offsets uniform across the lanes, a scalar load in gallivm, with no
//!   broadcasts; a level whose weights need more windows keeps the storage
//!   build ([`Fusion::weights_in`] says which).
//! * The JIT of `fusion_tile` runs once per (storage mode, RB, D+C, cha).
//! * maxStorageBufferRange is 128 MiB: the ctx RCCV of D=64, C=7 at the
//!   fine level is 18.8 MiB per keyframe, so one binding holds at most 7.

//! * `fusion_sample.comp` ([`record_sample`]): the projection / visibility /
//!   sampling pieces on their own, per voxel over all views: visible-view
//!   counts, and optionally every pair's (g, z, visible) and φ. For tests,
//!   parity and debugging.
//!
//! CPU twins: [`mod@reference`] (every piece, and the full fusion over all views
//! with masks, from the unmodified weights).
//!
//! The masked-mean fusion of attention-free models (§5.10) is omitted:
//! [`Fusion::new`] returns [`Error::Invalid`] for `attn_heads = 0` (the
//! released code cannot run it with the RCCV either).
//!
//! ```ignore
//! let fusion = Fusion::new(&ctx, &model, Level::Medium, n_keyframes)?;
//! let views = ViewParams::new(&ctx, "medium.views", n_keyframes)?;
//! views.write(origin, 0.08, &mats)?;            // per submit
//! fusion.record(&mut g, "medium.fusion",
//!     &Voxels { coords: &coords_m, count: &n_m, count_index: 0 },
//!     &views, &Rccv { ray: &ray_m, ctx: &ctx_m },
//!     &UnetSlot { dst: &input_m, row_stride: 137, col_offset: 96 })?;
//! ```

pub mod params;
pub mod reference;
pub mod weights;

use crate::error::{Error, Result};
use crate::model::{HostModel, Level};
use crate::ops::{check_storage, expand_bindings, indirect, pipeline, registry, view_store, Bind};
use crate::vk::{Binding, Context, DType, Dispatch, Graph, SpecValue, Tensor};
use std::sync::Arc;

use params::check_views;
pub use params::{
    level_scale, view_matrix, CountPush, LogDepth, PlacePush, RccvDims, SamplePush, ScanPush,
    TilePush, ViewParams,
};
pub use reference::Projection;
use weights::pack;
pub use weights::FusionWeights;

/// Most keyframes a scene may use (tile rows hold a whole voxel).
pub const MAX_VIEWS: usize = 64;
/// Largest supported 2D feature width cha (register sections of the kernel).
pub const MAX_CHA: usize = 96;
/// Largest supported D + C + 1 (depth-MLP input).
pub const MAX_MLP_INPUT: usize = 96;
/// Default row slots per tile (8·RB rows).
pub const DEFAULT_SLOTS: u32 = 16;

/// Fused output against [`reference::fuse`] in FP16 storage, relative to the
/// twin's RMS (max, mean): weights, RCCVs and the output are rounded to FP16
/// (measured: 3.8e-3 / 3.8e-4 at cha 24, 2.8e-3 / 3.5e-4 at cha 80).
pub const TOLERANCE_F16: (f64, f64) = (5e-2, 5e-3);
/// The same in FP32 storage, where only summation order and the folding
/// differ (measured: up to 8.7e-6 / 7.3e-7).
pub const TOLERANCE_F32: (f64, f64) = (2e-3, 2e-4);
/// Sampled φ against [`reference::sample`] on the same (rounded) RCCV values.
pub const SAMPLE_TOLERANCE: f64 = 1e-4;

/// The voxels of a level: coordinates and their GPU-side count.
pub struct Voxels<'a> {
    /// `I32 [cap, 3]` or `[cap, 4]`.
    pub coords: &'a Tensor,
    /// `U32`; element `count_index` is the voxel count.
    pub count: &'a Tensor,
    pub count_index: u32,
}

/// One level's RCCVs of all keyframe slots (engine/model/src/layout.rs).
pub struct Rccv<'a> {
    /// `[V, h, w, D]`, storage dtype.
    pub ray: &'a Tensor,
    /// `[V, D, h, w, C]`, storage dtype.
    pub ctx: &'a Tensor,
}

/// Where the fused features go: columns `[col_offset, col_offset + cha)` of
/// the UNet input rows.
pub struct UnetSlot<'a> {
    pub dst: &'a Tensor,
    pub row_stride: u32,
    pub col_offset: u32,
}

/// Optional per-pair outputs of [`record_sample`]: `geo` `F32 [cap, V, 5]`
/// = (g_x, g_y, g_z, z, visible), `phi` `F32 [cap, V, D + C]`.
pub struct SamplePairs<'a> {
    pub geo: &'a Tensor,
    pub phi: &'a Tensor,
}

/// Voxels per workgroup of the planning passes (fusion_count / fusion_place).
const PLAN_BLOCK: u32 = 256;

/// Checks coordinates and count; returns (cap, coordinate row stride).
fn check_voxels(v: &Voxels<'_>) -> Result<(u32, u32)> {
    let s = v.coords.shape();
    if v.coords.dtype() != DType::I32 || s.len() != 2 || !(s[1] == 3 || s[1] == 4) {
        return Err(Error::tensor(
            v.coords.name(),
            format!(
                "voxel coordinates must be I32 [cap, 3|4], got {:?} {}",
                s,
                v.coords.dtype().name()
            ),
        ));
    }
    crate::ops::check_count(v.count, v.count_index)?;
    Ok((s[0] as u32, s[1] as u32))
}

/// Checks the RCCV tensors; returns their sizes and view slot count.
fn check_rccv(ctx: &Context, r: &Rccv<'_>) -> Result<(RccvDims, usize)> {
    check_storage(ctx, r.ray)?;
    check_storage(ctx, r.ctx)?;
    let (rs, cs) = (r.ray.shape(), r.ctx.shape());
    if rs.len() != 4 || cs.len() != 5 {
        return Err(Error::tensor(
            r.ray.name(),
            format!("RCCV ray must be [V, h, w, D] and ctx [V, D, h, w, C]; got {rs:?} and {cs:?}"),
        ));
    }
    let dims = RccvDims {
        h: rs[1],
        w: rs[2],
        depth: rs[3],
        cv_channels: cs[4],
    };
    if cs[0] != rs[0] || cs[1] != dims.depth || cs[2] != dims.h || cs[3] != dims.w {
        return Err(Error::tensor(
            r.ctx.name(),
            format!("RCCV ctx {cs:?} does not match ray {rs:?} ([V, D, h, w, C] vs [V, h, w, D])"),
        ));
    }
    if dims.h < 2 || dims.w < 2 || dims.depth < 2 {
        return Err(Error::tensor(r.ray.name(), "RCCV needs h, w, D >= 2"));
    }
    Ok((dims, rs[0]))
}

/// A view reads any RCCV slot below the ViewParams' `max_views`
/// ([`ViewParams::write_slots`]): the stores must hold that many.
fn check_view_slots(views: &ViewParams, slots: usize) -> Result<()> {
    if views.max_views() > slots {
        return Err(Error::invalid(
            "fusion views",
            format!(
                "parameters for {} views, but the RCCV stores hold {slots} slots",
                views.max_views()
            ),
        ));
    }
    Ok(())
}

/// Views per block of a level's RCCV stores (`Tensor::views`): ray and ctx
/// must agree, since the kernel addresses a view of both by one block index.
fn views_per_block(r: &Rccv<'_>) -> Result<u32> {
    let (a, b) = (
        view_store::views_per_block(r.ray),
        view_store::views_per_block(r.ctx),
    );
    let blocked = r.ray.blocks().is_some() || r.ctx.blocks().is_some();
    if blocked && a != b {
        return Err(Error::tensor(
            r.ctx.name(),
            format!(
                "RCCV stores in blocks of {b} views, but `{}` in blocks of {a}",
                r.ray.name()
            ),
        ));
    }
    Ok(b.min(a) as u32)
}

/// Records the projection / visibility / sampling pieces (`fusion_sample.comp`):
/// `vis_count` (`U32 [cap]`) receives each voxel's visible-view count and, with
/// `pairs`, every (voxel, view)'s projection and φ (g_z with `log_depth`). Views
/// beyond the RCCV slot count are not read.
#[allow(clippy::too_many_arguments)]
pub fn record_sample(
    g: &mut Graph,
    ctx: &Arc<Context>,
    label: &str,
    voxels: &Voxels<'_>,
    views: &ViewParams,
    rccv: &Rccv<'_>,
    log_depth: LogDepth,
    vis_count: &Tensor,
    pairs: Option<&SamplePairs<'_>>,
) -> Result<()> {
    let (cap, coord_stride) = check_voxels(voxels)?;
    let (dims, slots) = check_rccv(ctx, rccv)?;
    check_view_slots(views, slots)?;
    if let Some(t) = [rccv.ray, rccv.ctx]
        .into_iter()
        .find(|t| t.blocks().is_some())
    {
        return Err(Error::tensor(
            t.name(),
            "the per-pair sampler takes RCCV stores of one block only (the fused kernel takes blocked ones)",
        ));
    }
    let view_stride = views.max_views().min(slots) as u32;
    if vis_count.dtype() != DType::U32 || vis_count.numel() < cap as usize {
        return Err(Error::tensor(
            vis_count.name(),
            format!("must be U32 [>= {cap}]"),
        ));
    }
    let nc = dims.depth + dims.cv_channels;
    let (geo, phi) = match pairs {
        Some(pp) => {
            let pairs_n = cap as usize * view_stride as usize;
            if pp.geo.dtype() != DType::F32 || pp.geo.numel() < pairs_n * 5 {
                return Err(Error::tensor(
                    pp.geo.name(),
                    format!("must be F32 [{cap}, {view_stride}, 5]"),
                ));
            }
            if pp.phi.dtype() != DType::F32 || pp.phi.numel() < pairs_n * nc {
                return Err(Error::tensor(
                    pp.phi.name(),
                    format!("must be F32 [{cap}, {view_stride}, {nc}]"),
                ));
            }
            (Binding::from(pp.geo), Binding::from(pp.phi))
        }
        // Never written when want_pairs = 0, but every binding needs a buffer.
        None => (Binding::from(vis_count), Binding::from(vis_count)),
    };
    let p = pipeline::<SamplePush>(ctx, &registry::FUSION_SAMPLE, &[])?;
    let wg = p.workgroup_size()[0];
    let args = indirect::args_buffer(ctx, &format!("{label}.args"))?;
    let req = indirect::Request::new(voxels.count_index, wg).cap(cap);
    let d = indirect::record(g, ctx, &format!("{label}.args"), voxels.count, req, &args)?;
    let push = SamplePush {
        count_index: voxels.count_index,
        coord_stride,
        cap,
        grid: dims.push(),
        want_pairs: u32::from(pairs.is_some()),
        view_stride,
        ln_near: log_depth.ln_near,
        ln_range: log_depth.ln_range,
    };
    let bindings = [
        ("Count", voxels.count.into()),
        ("Coords", voxels.coords.into()),
        ("Params", Binding::whole(views.buffer().buffer()).into()),
        ("Ray", rccv.ray.into()),
        ("Ctx", rccv.ctx.into()),
        ("VisCount", vis_count.into()),
        ("Geo", geo.into()),
        ("Phi", phi.into()),
    ];
    g.dispatch(label, &p, &bindings, &push, d)?;
    Ok(())
}

/// The fusion stage of one level: weights on the device and the fused kernel.
pub struct Fusion {
    ctx: Arc<Context>,
    level: Level,
    cha: usize,
    heads: usize,
    depth: usize,
    cv_channels: usize,
    max_views: usize,
    log_depth: LogDepth,
    slots: u32,
    nin: u32,
    n_steps: u32,
    ln: u32,
    attn_layers: usize,
    weights: Tensor,
    /// Where the linear weights are read from.
    layout: WeightLayout,
    biases: Tensor,
    program: Tensor,
}

/// Where fusion_tile.comp reads the linear weights: uniform-buffer windows
/// (their byte ranges in the weight tensor) or the storage buffer (why not
/// uniform windows).
enum WeightLayout {
    Uniform(Vec<(u64, u64)>),
    Storage(String),
}

/// The weights of `pk` as uniform windows where the policy has them on and
/// they fit the kernel's windows; why not otherwise.
fn uniform_windows(
    ctx: &Context,
    pk: &weights::Packed,
    esize: usize,
) -> std::result::Result<weights::Windows, String> {
    let choice = &ctx.policy().uniform_windows;
    if !choice.on {
        return Err(choice.why.clone());
    }
    let info = ctx.info();
    pk.windows(
        esize,
        u64::from(info.limits.max_uniform_buffer_range),
        info.limits.min_uniform_buffer_offset_alignment,
        crate::vk::UNIFORM_WINDOWS as usize,
    )
}

impl Fusion {
    /// Uploads `mv_fusion.{level}.*` and `layer_norms.{level}.*` for scenes of
    /// up to `max_views` keyframes (≤ [`MAX_VIEWS`]).
    pub fn new(
        ctx: &Arc<Context>,
        model: &HostModel,
        level: Level,
        max_views: usize,
    ) -> Result<Fusion> {
        Self::with_slots(ctx, model, level, max_views, DEFAULT_SLOTS)
    }

    /// As [`Fusion::new`] with `slots` row slots per tile (tiles of 8·slots
    /// rows; 8 or 16, and 8·slots > max_views). Smaller tiles waste
    /// less on sparse scenes and planning granularity, larger ones less on
    /// per-tile overheads.
    pub fn with_slots(
        ctx: &Arc<Context>,
        model: &HostModel,
        level: Level,
        max_views: usize,
        slots: u32,
    ) -> Result<Fusion> {
        check_views(max_views)?;
        let cfg = model.config();
        if cfg.attn_heads == 0 {
            return Err(weights::mean_mode_error());
        }
        let wts = FusionWeights::from_model(model, level)?;
        let (cha, d, c) = (wts.cha, cfg.depth_planes, cfg.cv_channels);
        let bad = |reason: String| Err(Error::invalid(format!("fusion ({level})"), reason));
        if cha > MAX_CHA || cha % 8 != 0 {
            return bad(format!(
                "cha = {cha}: the kernel supports multiples of 8 up to {MAX_CHA}"
            ));
        }
        if d + c + 1 > MAX_MLP_INPUT || d % 4 != 0 {
            return bad(format!(
                "D = {d}, C = {c}: the kernel needs D a multiple of 4 and D + C + 1 <= {MAX_MLP_INPUT}"
            ));
        }
        if cha % cfg.attn_heads != 0 || (cha / cfg.attn_heads) % 4 != 0 {
            return bad(format!(
                "{} heads on cha = {cha}: the kernel needs a head width that is a multiple of 4",
                cfg.attn_heads
            ));
        }
        if !(slots == 8 || slots == 16) || (8 * slots as usize) <= max_views {
            return bad(format!(
                "{slots} row slots per tile: need 8 or 16, and 8·slots > {max_views} keyframes"
            ));
        }
        let pk = pack(&wts);
        let storage = match ctx.storage() {
            crate::vk::StorageMode::F16 => DType::F16,
            crate::vk::StorageMode::F32 => DType::F32,
        };
        let windows = uniform_windows(ctx, &pk, storage.size());
        let (data, program, n_steps) = match &windows {
            Ok(w) => (&w.data, &w.program, w.n_steps),
            Err(_) => (&pk.weights, &pk.program, pk.n_steps),
        };
        let weights = Tensor::from_f32(
            ctx,
            &format!("fusion.{level}.weights"),
            &[data.len()],
            storage,
            data,
        )?;
        let biases = Tensor::from_f32(
            ctx,
            &format!("fusion.{level}.biases"),
            &[pk.biases.len()],
            DType::F32,
            &pk.biases,
        )?;
        let program = Tensor::from_ints(
            ctx,
            &format!("fusion.{level}.program"),
            &[program.len()],
            program,
        )?;
        let f = Fusion {
            ctx: ctx.clone(),
            level,
            cha,
            heads: cfg.attn_heads,
            depth: d,
            cv_channels: c,
            max_views,
            log_depth: LogDepth::of(cfg),
            slots,
            nin: pk.nin as u32,
            n_steps,
            ln: pk.ln,
            attn_layers: cfg.attn_layers,
            weights,
            layout: match windows {
                Ok(w) => WeightLayout::Uniform(w.ranges),
                Err(why) => WeightLayout::Storage(why),
            },
            biases,
            program,
        };
        // Create (and check) the pipeline now, not at the first record.
        f.pipeline(f.tile_builds()[0])?;
        Ok(f)
    }

    fn pipeline(
        &self,
        shader: &crate::ops::registry::OpShader,
    ) -> Result<Arc<crate::vk::Pipeline>> {
        pipeline::<TilePush>(
            &self.ctx,
            shader,
            &[
                (0, SpecValue::U32(self.slots)),
                (1, SpecValue::U32(self.nin)),
                (2, SpecValue::U32(self.cha as u32)),
            ],
        )
    }

    pub fn level(&self) -> Level {
        self.level
    }
    /// Width of the fused feature (cha).
    pub fn channels(&self) -> usize {
        self.cha
    }
    pub fn max_views(&self) -> usize {
        self.max_views
    }
    /// Where the tile kernel reads the linear weights, and why.
    pub fn weights_in(&self) -> String {
        match &self.layout {
            WeightLayout::Uniform(r) => format!("{} uniform-buffer windows", r.len()),
            WeightLayout::Storage(why) => format!("storage buffer ({why})"),
        }
    }

    /// The builds of fusion_tile.comp for this level on the device
    /// ([`crate::ops::Builds`]): subgroup lane exchange, or shared memory
    /// where the policy says so ([`crate::vk::KernelPolicy::fusion_subgroups`]);
    /// weights from uniform windows or the storage buffer.
    fn tile_builds(&self) -> crate::ops::Builds {
        let uniform = matches!(self.layout, WeightLayout::Uniform(_));
        match (self.ctx.policy().fusion_subgroups.on, uniform) {
            (true, false) => registry::FUSION_TILE_BUILDS,
            (false, false) => registry::FUSION_TILE_NS_BUILDS,
            (true, true) => registry::FUSION_TILE_U_BUILDS,
            (false, true) => registry::FUSION_TILE_NS_U_BUILDS,
        }
    }

    /// What binding `Weights` takes: the tensor, or its uniform windows
    /// (the first again for the descriptors no window needs).
    fn weight_binding(&self) -> Bind<'_> {
        match &self.layout {
            WeightLayout::Storage(_) => Bind::One(&self.weights),
            WeightLayout::Uniform(r) => {
                let buffer = self.weights.buffer();
                let at = |&(offset, bytes): &(u64, u64)| Binding::range(buffer, offset, bytes);
                let first = r.first().map(at);
                let each = (0..crate::vk::UNIFORM_WINDOWS as usize)
                    .filter_map(|i| r.get(i).map(at).or_else(|| first.clone()))
                    .collect();
                Bind::Each(each)
            }
        }
    }

    /// Estimated FLOPs of one (voxel, view) row through the tile kernel:
    /// the depth MLP and, per attention layer, the Q/K/V/out projections and
    /// the 2·cha MLP (8·cha² multiply-adds). Only sizes dispatch chunks.
    fn flops_per_row(&self) -> f64 {
        2.0 * linear_macs_per_row(self.cha, self.attn_layers, f64::from(self.nin))
    }

    /// Tiles per fusion_tile dispatch and the number of dispatches for
    /// `cap` voxels (the policy's dispatch budget; at most 65535 tiles).
    fn tile_chunks(&self, cap: u32, tile_rows: u32) -> (u32, u32) {
        let max_tiles = (u64::from(cap) * self.max_views as u64)
            .div_ceil(u64::from(tile_rows.max(1)))
            .max(1);
        let per = self
            .ctx
            .policy()
            .rows_per_dispatch(self.flops_per_row() * f64::from(tile_rows), 1)
            .min(65535);
        let chunks = max_tiles.div_ceil(u64::from(per)).min(u64::from(u32::MAX));
        (per, chunks as u32)
    }

    /// Records the fusion of the voxels into `out`. `views` must have been
    /// made for at most `max_views` keyframes; `rccv` holds at least as many
    /// keyframe slots as `views` will announce. Returns the visible-view
    /// count of each voxel (`U32 [cap]`, rows ≥ N unwritten), which the
    /// graph writes: read it after the graph has run.
    pub fn record(
        &self,
        g: &mut Graph,
        label: &str,
        voxels: &Voxels<'_>,
        views: &ViewParams,
        rccv: &Rccv<'_>,
        out: &UnetSlot<'_>,
    ) -> Result<Tensor> {
        let job = self.check_record(label, voxels, views, rccv, out)?;
        let bufs = self.plan_buffers(g, &job)?;
        let plan = self.record_count(g, &job, &bufs)?;
        self.record_scan(g, &job, &bufs)?;
        self.record_place(g, &job, &bufs, plan)?;
        self.record_tiles(g, &job, &bufs)?;
        Ok(bufs.cnt)
    }

    /// Checks the inputs of [`Fusion::record`] against the model and each
    /// other; returns them with their sizes.
    fn check_record<'a>(
        &self,
        label: &'a str,
        voxels: &'a Voxels<'a>,
        views: &'a ViewParams,
        rccv: &'a Rccv<'a>,
        out: &'a UnetSlot<'a>,
    ) -> Result<Job<'a>> {
        let ctx = &self.ctx;
        let (cap, coord_stride) = check_voxels(voxels)?;
        let (dims, slots) = check_rccv(ctx, rccv)?;
        check_view_slots(views, slots)?;
        if dims.depth != self.depth || dims.cv_channels != self.cv_channels {
            return Err(Error::tensor(
                rccv.ray.name(),
                format!(
                    "RCCV has D = {}, C = {}; the model has D = {}, C = {}",
                    dims.depth, dims.cv_channels, self.depth, self.cv_channels
                ),
            ));
        }
        if views.max_views() > self.max_views || views.max_views() > slots {
            return Err(Error::invalid(
                label.to_string(),
                format!(
                    "ViewParams for {} keyframes, but the fusion was built for {} and the RCCVs hold {slots}",
                    views.max_views(),
                    self.max_views
                ),
            ));
        }
        let dst_stride = self.check_slot(out, cap)?;
        Ok(Job {
            label,
            voxels,
            views,
            rccv,
            out,
            cap,
            coord_stride,
            dims,
            dst_stride,
        })
    }

    /// Checks that the UNet input slot holds `cap` rows of the fused
    /// features; returns the row stride the kernels address it by.
    fn check_slot(&self, out: &UnetSlot<'_>, cap: u32) -> Result<u32> {
        check_storage(&self.ctx, out.dst)?;
        let stride = out.row_stride as usize;
        // A column-blocked input is addressed by block width (shaders/seg.glsl).
        let dst_stride = match out.dst.blocks() {
            Some(b) if out.dst.shape()[1] == stride => b.width as u32,
            Some(_) => {
                return Err(Error::tensor(
                    out.dst.name(),
                    format!(
                        "a column-blocked UNet input {:?} needs row_stride {}",
                        out.dst.shape(),
                        out.dst.shape()[1]
                    ),
                ))
            }
            None => out.row_stride,
        };
        if out.col_offset as usize + self.cha > stride || out.dst.numel() < cap as usize * stride {
            return Err(Error::tensor(
                out.dst.name(),
                format!(
                    "UNet input slot [{}, {}) of rows of {stride} for {cap} voxels does not fit {} elements",
                    out.col_offset,
                    out.col_offset as usize + self.cha,
                    out.dst.numel()
                ),
            ));
        }
        Ok(dst_stride)
    }

    /// Creates the planning buffers of one recording and sizes its tiles;
    /// the per-voxel row list and starts are transients of `g` (they die
    /// with the fusion, before the UNet's transients are born).
    fn plan_buffers(&self, g: &mut Graph, job: &Job<'_>) -> Result<PlanBuffers> {
        let (ctx, label, cap) = (&self.ctx, job.label, job.cap);
        let nb = cap.div_ceil(PLAN_BLOCK).max(1);
        let u32t = |name: &str, n: usize| {
            Tensor::new(ctx, &format!("{label}.{name}"), &[n.max(1)], DType::U32)
        };
        let cnt = u32t("visible", cap as usize)?;
        let blocks = u32t("blocks", 2 * nb as usize)?;
        let offsets = u32t("offsets", 2 * nb as usize)?;
        let meta = u32t("meta", 4)?;
        let mut plan_t = |name: &str, n: usize| {
            g.transient(ctx, &format!("{label}.{name}"), &[n.max(1)], DType::U32)
        };
        let list = plan_t("list", cap as usize)?;
        let starts = plan_t("starts", cap as usize + 1)?;
        let plan_args = indirect::args_buffer(ctx, &format!("{label}.plan_args"))?;
        let max_views = job.views.max_views() as u32;
        let tile_rows = 8 * self.slots - max_views;
        let (chunk_tiles, chunks) = self.tile_chunks(cap, tile_rows);
        let tile_args = Arc::new(crate::vk::Buffer::new(
            ctx,
            &format!("{label}.tile_args"),
            12 * u64::from(chunks),
            crate::vk::BufferUsage::INDIRECT,
        )?);
        Ok(PlanBuffers {
            nb,
            cnt,
            blocks,
            offsets,
            meta,
            list,
            starts,
            plan_args,
            tile_args,
            max_views,
            tile_rows,
            chunk_tiles,
            chunks,
        })
    }

    /// Records the planning passes' indirect arguments and `fusion_count`
    /// (step 1 of the module docs); returns the planning passes' dispatch.
    fn record_count(&self, g: &mut Graph, job: &Job<'_>, bufs: &PlanBuffers) -> Result<Dispatch> {
        let (ctx, label, voxels, out) = (&self.ctx, job.label, job.voxels, job.out);
        let req = indirect::Request::new(voxels.count_index, PLAN_BLOCK).cap(job.cap);
        let plan = indirect::record(
            g,
            ctx,
            &format!("{label}.plan_args"),
            voxels.count,
            req,
            &bufs.plan_args,
        )?;
        let (count_shader, count_bindings) = expand_bindings(
            registry::FUSION_COUNT_BUILDS,
            &[
                ("Count", Bind::One(voxels.count)),
                ("Coords", Bind::One(voxels.coords)),
                ("Params", Bind::Raw(job.params())),
                ("Bias", Bind::One(&self.biases)),
                ("Cnt", Bind::One(&bufs.cnt)),
                ("Blocks", Bind::One(&bufs.blocks)),
                ("dst", Bind::Blocks(out.dst)),
            ],
        )?;
        let pc = pipeline::<CountPush>(ctx, count_shader, &[])?;
        g.dispatch(
            &format!("{label}.count"),
            &pc,
            &count_bindings,
            &CountPush {
                count_index: voxels.count_index,
                coord_stride: job.coord_stride,
                cap: job.cap,
                grid: job.dims.push(),
                max_views: bufs.max_views,
                cha: self.cha as u32,
                beta: self.ln + self.cha as u32,
                dst_stride: job.dst_stride,
                dst_col: out.col_offset,
                nb: bufs.nb,
                ln_near: self.log_depth.ln_near,
                ln_range: self.log_depth.ln_range,
            },
            plan.clone(),
        )?;
        Ok(plan)
    }

    /// Records `fusion_scan` (step 2): block offsets, totals and the tiles'
    /// indirect arguments.
    fn record_scan(&self, g: &mut Graph, job: &Job<'_>, bufs: &PlanBuffers) -> Result<()> {
        let ps = pipeline::<ScanPush>(&self.ctx, &registry::FUSION_SCAN, &[])?;
        g.dispatch(
            &format!("{}.scan", job.label),
            &ps,
            &[
                ("Count", job.voxels.count.into()),
                ("Blocks", (&bufs.blocks).into()),
                ("Offsets", (&bufs.offsets).into()),
                ("Meta", (&bufs.meta).into()),
                ("Args", Binding::whole(&bufs.tile_args).into()),
                ("Starts", (&bufs.starts).into()),
            ],
            &ScanPush {
                count_index: job.voxels.count_index,
                cap: job.cap,
                nb: bufs.nb,
                tile_rows: bufs.tile_rows,
                chunk_tiles: bufs.chunk_tiles,
                chunks: bufs.chunks,
            },
            Dispatch::Fixed([1, 1, 1]),
        )?;
        Ok(())
    }

    /// Records `fusion_place` (step 3) with the planning passes' dispatch:
    /// the seen voxels in order and their first rows.
    fn record_place(
        &self,
        g: &mut Graph,
        job: &Job<'_>,
        bufs: &PlanBuffers,
        plan: Dispatch,
    ) -> Result<()> {
        let pp = pipeline::<PlacePush>(&self.ctx, &registry::FUSION_PLACE, &[])?;
        g.dispatch(
            &format!("{}.place", job.label),
            &pp,
            &[
                ("Count", job.voxels.count.into()),
                ("Cnt", (&bufs.cnt).into()),
                ("Offsets", (&bufs.offsets).into()),
                ("List", (&bufs.list).into()),
                ("Starts", (&bufs.starts).into()),
            ],
            &PlacePush {
                count_index: job.voxels.count_index,
                cap: job.cap,
                nb: bufs.nb,
            },
            plan,
        )?;
        Ok(())
    }

    /// Records `fusion_tile` (step 4), one dispatch per chunk of the tiles.
    fn record_tiles(&self, g: &mut Graph, job: &Job<'_>, bufs: &PlanBuffers) -> Result<()> {
        let (label, rccv, out) = (job.label, job.rccv, job.out);
        let (tile_shader, tile_bindings) = expand_bindings(
            self.tile_builds(),
            &[
                ("Meta", Bind::One(&bufs.meta)),
                ("List", Bind::One(&bufs.list)),
                ("Starts", Bind::One(&bufs.starts)),
                ("Coords", Bind::One(job.voxels.coords)),
                ("Params", Bind::Raw(job.params())),
                ("ray4", Bind::Blocks(rccv.ray)),
                ("cvx", Bind::Blocks(rccv.ctx)),
                ("Weights", self.weight_binding()),
                ("Bias", Bind::One(&self.biases)),
                ("Prog", Bind::One(&self.program)),
                ("dst", Bind::Blocks(out.dst)),
            ],
        )?;
        let p = self.pipeline(tile_shader)?;
        let push = TilePush {
            coord_stride: job.coord_stride,
            grid: job.dims.push(),
            cha: self.cha as u32,
            heads: self.heads as u32,
            n_steps: self.n_steps,
            dst_stride: job.dst_stride,
            dst_col: out.col_offset,
            ln: self.ln,
            max_views: bufs.max_views,
            tile_rows: bufs.tile_rows,
            ln_near: self.log_depth.ln_near,
            ln_range: self.log_depth.ln_range,
            tile0: 0,
            views_per_block: views_per_block(rccv)?,
        };
        let (chunk_tiles, chunks) = (bufs.chunk_tiles, bufs.chunks);
        for c in 0..chunks {
            let label = match chunks {
                1 => format!("{label}.tiles"),
                _ => format!("{label}.tiles[{c}/{chunks}]"),
            };
            let push = TilePush {
                tile0: c * chunk_tiles,
                ..push
            };
            let d = Dispatch::Indirect {
                buffer: bufs.tile_args.clone(),
                offset: 12 * u64::from(c),
            };
            g.dispatch(&label, &p, &tile_bindings, &push, d)?;
        }
        Ok(())
    }
}

/// Multiply-adds of one row's linear layers for a depth-MLP input of `nin`:
/// the depth MLP, then per attention layer Q/K/V (3·cha²), the output
/// projection (cha²) and the 2·cha MLP (4·cha²).
fn linear_macs_per_row(cha: usize, layers: usize, nin: f64) -> f64 {
    let cha = cha as f64;
    nin * cha + layers as f64 * 8.0 * cha * cha
}

/// The useful multiply-adds of fusing a level's voxels seen by
/// `visible[i]` views each (unpadded layer widths; invisible views cost
/// nothing): per visible row the linear layers, the pooling logit and the
/// pooled sum (2·cha), and per attention layer each row's scores and
/// weighted sum over its voxel's k rows (2·cha·k).
pub fn useful_macs(cfg: &crate::model::ModelConfig, level: Level, visible: &[u32]) -> f64 {
    let cha = cfg.cha(level);
    let nin = (cfg.depth_planes + cfg.cv_channels + 1) as f64;
    let row = linear_macs_per_row(cha, cfg.attn_layers, nin) + 2.0 * cha as f64;
    let attn = cfg.attn_layers as f64 * 2.0 * cha as f64;
    visible
        .iter()
        .map(|&k| {
            let k = f64::from(k);
            k * row + k * k * attn
        })
        .sum()
}

/// The checked inputs of one [`Fusion::record`] and their sizes.
struct Job<'a> {
    label: &'a str,
    voxels: &'a Voxels<'a>,
    views: &'a ViewParams,
    rccv: &'a Rccv<'a>,
    out: &'a UnetSlot<'a>,
    cap: u32,
    coord_stride: u32,
    dims: RccvDims,
    /// Row stride of `out` as the kernels address it.
    dst_stride: u32,
}

impl Job<'_> {
    /// The views' parameter buffer, bound whole.
    fn params(&self) -> Binding {
        Binding::whole(self.views.buffer().buffer())
    }
}

/// The planning buffers of one [`Fusion::record`] (steps 1–3 of the module
/// docs write them, the tiles read them) and the tile sizes.
struct PlanBuffers {
    /// Planning blocks of [`PLAN_BLOCK`] voxels.
    nb: u32,
    /// Visible views per voxel.
    cnt: Tensor,
    blocks: Tensor,
    offsets: Tensor,
    meta: Tensor,
    list: Tensor,
    starts: Tensor,
    plan_args: Arc<crate::vk::Buffer>,
    /// One `VkDispatchIndirectCommand` per chunk of the tiles.
    tile_args: Arc<crate::vk::Buffer>,
    max_views: u32,
    tile_rows: u32,
    chunk_tiles: u32,
    chunks: u32,
}
