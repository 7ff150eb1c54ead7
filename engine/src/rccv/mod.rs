//! Ray-contextual compensated cost volume (docs/design.md §4) per level, written
//! into the scene-wide compact layout of [`crate::layout`].
//!
//! Per level ℓ (h, w, cha) and keyframe slot v:
//!
//! 1. `rccv_cat` (shaders/rccv_cat.comp): the CV's C·D planes,
//!    nearest-resized (§4.1), into channels `[0, C·D)` of `cat`
//!    `[C·D + cha, h, w]`; the 2D feature F_ℓ is copied into
//!    `[C·D, C·D + cha)`. Channels `[(C−1)·D, C·D + cha)` are the global
//!    encoder's input (the last CV channel, then F_ℓ).
//! 2. Ray compensation: `cv_global_encoder[ℓ]` = conv2d 3×3 (BN folded) +
//!    LeakyReLU 0.2 → `G` `[D + cha, h, w]`: F_cr = G[0:D], F'_ℓ = G[D:].
//! 3. Contextual compensation, the D-group conv of §4.3, split by linearity:
//!    its F'_ℓ part is the same for every group, so it is one dense conv2d
//!    `cha → D·C` over `G[D:]` (the first `cha·9` rows of the grouped weight,
//!    which are exactly a dense conv's weight in the converter's layout);
//!    the CV part (C inputs per group, a depthwise 3×3 over the resized
//!    planes) and the bias are added in the epilogue.
//!
//! # Kernels
//!
//! Both convs run as Winograd F(4×4, 3×3), or F(6×6, 3×3) where the level
//! is large enough ([`crate::ops::conv2d_winograd`]: input transform, 36 or
//! 64 GEMMs on the conv2d fast path, in bands of tile rows where M is
//! large) with RCCV epilogues (shaders/rccv_wino_ray.comp,
//! shaders/rccv_wino_ctx.comp): the encoder's writes F_cr straight into
//! the compact `ray` layout and F'_ℓ into `genc`; the unshared conv's adds
//! the bias and the per-group CV taps and writes `ctx`, one invocation per
//! (group, 4 tiles) with all C ≤ 8 channels of the group, so that each CV
//! patch is read once per group and C = 7 stores whole 64-bit quads of the
//! layout (C > 8 runs the direct convs). Nothing else touches memory.
//!
//! At a level that is the CV's exact 2× nearest upsampling (fine) the CV
//! taps are 2×2 taps on the CV itself with merged weights (4 instead of 9
//! multiply-adds), and `rccv_cat` resizes only the last channel (the
//! encoder's); elsewhere it resizes every CV channel.
//! `CVRECON_NO_WINOGRAD=1` (or a device without the fast conv path) runs
//! the direct convs and `rccv_pack` (shaders/rccv_pack.comp) instead, which
//! adds the CV part and writes both layouts.
//!
//! One recording serves every keyframe: only the slot, the CV and the 2D
//! features change between submits; the slot is read from a parameter
//! buffer.
//!
//! Split like `cost_volume/`: this file is the stage (checks and
//! recording), `params` the push constants, `weights` the weight upload and
//! the convs and stores built on it, and [`reference`] the CPU twin only.

mod params;
pub mod reference;
mod weights;

pub use params::RccvPush;
use params::WINO_MAX_C;
pub use reference::reference;
use weights::{Convs, LevelSpec, StageBuild};

use crate::error::{Error, Result};
use crate::layout;
use crate::model::{HostModel, Level};
use crate::ops::conv2d::{self, Act, Conv2dShape, Conv2dWeights, Io, Kernel, Slice};
use crate::ops::conv2d_winograd::{self, WinoPush, WinogradConv, WinogradScratch};
use crate::ops::{check_storage, pipeline, registry, view_store};
use crate::vk::{
    Binding, Context, Dispatch, Graph, ParamBuffer, Pipeline, SpecValue, StorageMode, Tensor,
};
use std::sync::Arc;

/// Tolerance vs the golden (the issue's): max abs ≤ 5e-2·RMS, mean ≤ 5e-3·RMS.
pub const TOLERANCE: (f64, f64) = (5e-2, 5e-3);

/// Tolerance vs the CPU twin ([`reference`]) on the same inputs, as (max
/// abs, mean abs) ÷ the twin's RMS: f32 rounding only in FP32 storage; in
/// FP16 storage the stored intermediates' rounding.
pub fn twin_tolerance(storage: StorageMode) -> (f64, f64) {
    match storage {
        StorageMode::F32 => (1e-4, 1e-5),
        StorageMode::F16 => (2e-2, 3e-3),
    }
}

struct LevelStage {
    level: Level,
    h: usize,
    w: usize,
    cha: usize,
    cat: Tensor,
    genc: Tensor,
    convs: Convs,
    wcv: Tensor,
    bias: Tensor,
    /// The stores of all keyframe slots, in blocks of whole views when one
    /// descriptor cannot cover them ([`Tensor::views`]).
    ray: Tensor,
    ctx_out: Tensor,
    /// Blocked stores only: the keyframe's (ray, ctx), written at slot 0 and
    /// then copied into its slot (crate::ops::view_store).
    scratch: Option<(Tensor, Tensor)>,
}

/// The RCCV of all three levels, for up to `views` keyframe slots.
pub struct RccvStage {
    ctx: Arc<Context>,
    d: usize,
    c: usize,
    cv_h: usize,
    cv_w: usize,
    views: usize,
    slot: ParamBuffer,
    /// Always 0: the slot of the one-view scratch of blocked stores.
    slot0: ParamBuffer,
    levels: Vec<LevelStage>,
}

impl RccvStage {
    /// `sizes[l]` = (h, w) of level l's 2D features (30×40, 60×80, 120×160
    /// at 640×480); `(cv_h, cv_w)` the cost volume's size (60×80).
    pub fn new(
        ctx: &Arc<Context>,
        model: &HostModel,
        views: usize,
        cv_size: (usize, usize),
        sizes: [(usize, usize); 3],
    ) -> Result<RccvStage> {
        Self::with_band_rows(ctx, model, views, cv_size, sizes, None)
    }

    /// [`Self::new`] with the Winograd convs in bands of `band_rows` tile
    /// rows (at most their default; see `conv2d_winograd::BAND_M_BYTES`).
    pub fn with_band_rows(
        ctx: &Arc<Context>,
        model: &HostModel,
        views: usize,
        cv_size: (usize, usize),
        sizes: [(usize, usize); 3],
        band_rows: Option<usize>,
    ) -> Result<RccvStage> {
        let cfg = model.config();
        let (d, c) = (cfg.depth_planes, cfg.cv_channels);
        // The contextual epilogue holds a group's C ≤ 8 channels at once.
        let winograd = conv2d_winograd::available(ctx) && c <= WINO_MAX_C;
        // Per level: the global encoder's and the unshared conv's F' part.
        let shapes = Level::ALL.map(|level| {
            let cha = cfg.cha(level);
            (
                Conv2dShape::same(d + cha, d + cha, 3, 1).act(Act::Leaky(0.2)),
                Conv2dShape::same(cha, d * c, 3, 1),
            )
        });
        // One V / M scratch for all six Winograd convs (they run in sequence).
        let plan: Vec<_> = shapes
            .iter()
            .zip(sizes)
            .flat_map(|(&(e, f), (h, w))| [(e, h, w), (f, h, w)])
            .collect();
        let scratch = match winograd {
            true => Some(WinogradScratch::for_convs(ctx, "rccv", &plan)?),
            false => None,
        };
        let build = StageBuild {
            ctx,
            model,
            views,
            d,
            c,
            storage: ctx.storage().dtype(),
            winograd,
            scratch: scratch.as_ref(),
            band_rows,
        };
        let mut levels = Vec::new();
        for (li, level) in Level::ALL.into_iter().enumerate() {
            let (h, w) = sizes[li];
            let (enc_shape, f_shape) = shapes[li];
            levels.push(build.level(&LevelSpec {
                level,
                h,
                w,
                cha: cfg.cha(level),
                enc_shape,
                f_shape,
            })?);
        }
        let slot0 = ParamBuffer::new(ctx, "rccv.slot0", 16)?;
        slot0.write(0, &[0u32])?;
        Ok(RccvStage {
            ctx: ctx.clone(),
            d,
            c,
            cv_h: cv_size.0,
            cv_w: cv_size.1,
            views,
            slot: ParamBuffer::new(ctx, "rccv.slot", 16)?,
            slot0,
            levels,
        })
    }

    /// Keyframe slots.
    pub fn views(&self) -> usize {
        self.views
    }

    /// Scene-wide ray feature `[V][h][w][D]` of a level.
    pub fn ray(&self, level: Level) -> &Tensor {
        &self.levels[level.index()].ray
    }
    /// Scene-wide contextual part `[V][D][h][w][C]` of a level.
    pub fn ctx(&self, level: Level) -> &Tensor {
        &self.levels[level.index()].ctx_out
    }
    /// Device bytes per keyframe of a level: (ray, ctx).
    pub fn bytes_per_keyframe(&self, level: Level) -> (usize, usize) {
        let l = &self.levels[level.index()];
        layout::rccv_bytes(l.h, l.w, self.d, self.c, l.ray.dtype().size())
    }

    /// FLOPs per keyframe, all levels (BASELINES.md §4 rule).
    pub fn flops(&self) -> u64 {
        self.levels
            .iter()
            .map(|l| {
                let hw = (l.h * l.w) as u64;
                let (d, c, cha) = (self.d as u64, self.c as u64, l.cha as u64);
                2 * hw * 9 * ((d + cha) * (d + cha) + c * d * (cha + c))
            })
            .sum()
    }

    /// Whether a level is the CV nearest-upsampled exactly 2× (§4.1 at the
    /// fine level): its contextual taps then read the CV directly
    /// (shaders/rccv_wino_ctx.comp, UP2).
    fn up2(&self, l: &LevelStage) -> bool {
        (l.h, l.w) == (2 * self.cv_h, 2 * self.cv_w)
    }

    /// Chooses the keyframe slot written by the next submit.
    pub fn set_slot(&self, v: u32) -> Result<()> {
        if v as usize >= self.views {
            return Err(Error::invalid(
                "RCCV slot",
                format!("{v} >= {} keyframe slots", self.views),
            ));
        }
        self.slot.write(0, &[v])
    }

    /// Appends the three levels: `cv` is the keyframe's cost volume
    /// `[C, D, cv_h, cv_w]`, `features[l]` its 2D feature F_ℓ `[cha, h, w]`.
    pub fn record(&self, g: &mut Graph, cv: &Tensor, features: [&Tensor; 3]) -> Result<()> {
        let ctx = &self.ctx;
        check_storage(ctx, cv)?;
        if cv.numel() != self.c * self.d * self.cv_h * self.cv_w {
            return Err(Error::tensor(
                cv.name(),
                format!(
                    "expected [{}, {}, {}, {}]",
                    self.c, self.d, self.cv_h, self.cv_w
                ),
            ));
        }
        let pack_p = pipeline::<RccvPush>(ctx, &registry::RCCV_PACK, &[])?;
        for (l, f) in self.levels.iter().zip(features) {
            self.record_level(g, &pack_p, l, cv, f)?;
        }
        Ok(())
    }

    /// C·D: the CV's planes, the first channels of a level's `cat`.
    fn cv_planes(&self) -> usize {
        self.c * self.d
    }

    /// Appends one level (`pack_p`: the `rccv_pack` pipeline of the direct
    /// convs): `cat`, the two convs, and for blocked stores the copies of
    /// the keyframe into its slot.
    fn record_level(
        &self,
        g: &mut Graph,
        pack_p: &Arc<Pipeline>,
        l: &LevelStage,
        cv: &Tensor,
        f: &Tensor,
    ) -> Result<()> {
        let ctx = &self.ctx;
        check_storage(ctx, f)?;
        if f.shape() != [l.cha, l.h, l.w] {
            return Err(Error::tensor(
                f.name(),
                format!("expected [{}, {}, {}]", l.cha, l.h, l.w),
            ));
        }
        let name = l.level.name();
        let push = self.record_cat(g, l, cv, f)?;
        let enc_in = Slice::channels(&l.cat, self.cv_planes() - self.d, self.d + l.cha)?;
        let fconv_in = Slice::channels(&l.genc, self.d, l.cha)?;
        let slot = Binding::range(self.slot.buffer(), 0, 4);
        // A blocked store is written through the one-view scratch.
        let (ray_t, ctx_t, wslot) = match &l.scratch {
            Some((r, c)) => (r, c, Binding::range(self.slot0.buffer(), 0, 4)),
            None => (&l.ray, &l.ctx_out, slot.clone()),
        };
        let r = LevelRecord {
            l,
            name,
            cv,
            push,
            enc_in,
            fconv_in,
            ray: ray_t,
            ctx: ctx_t,
            slot: wslot,
        };
        match &l.convs {
            Convs::Winograd {
                enc,
                enc_bias,
                fconv,
            } => {
                self.record_wino_ray(g, &r, enc, enc_bias)?;
                self.record_wino_ctx(g, &r, fconv)?;
            }
            Convs::Direct { enc, fconv, yf } => {
                self.record_direct(g, &r, pack_p, enc, fconv, yf)?
            }
        }
        if l.scratch.is_some() {
            for (n, src, store) in [("ray", ray_t, &l.ray), ("ctx", ctx_t, &l.ctx_out)] {
                let label = format!("rccv.{name}.{n}.store");
                view_store::record(g, ctx, &label, slot.clone(), src, store)?;
            }
        }
        Ok(())
    }

    /// Fills a level's `cat` (step 1 of the module docs): the resized CV
    /// planes the convs read, then F_ℓ. Returns the push constants of
    /// `rccv_cat`, which `rccv_pack` takes too.
    fn record_cat(
        &self,
        g: &mut Graph,
        l: &LevelStage,
        cv: &Tensor,
        f: &Tensor,
    ) -> Result<RccvPush> {
        let ctx = &self.ctx;
        let name = l.level.name();
        let hw = l.h * l.w;
        let elem = f.dtype().size() as u64;
        let cd = self.cv_planes();
        let winograd = matches!(l.convs, Convs::Winograd { .. });
        // Only the Winograd contextual epilogue of a level that is not an
        // exact 2x upsampling of the CV reads the resized planes of every
        // CV channel; the encoder reads the last channel's.
        let up2 = self.up2(l);
        let plane0 = match winograd && !up2 {
            true => 0,
            false => cd - self.d,
        };
        let push = RccvPush {
            d: self.d as u32,
            c: self.c as u32,
            h: l.h as u32,
            w: l.w as u32,
            cv_h: self.cv_h as u32,
            cv_w: self.cv_w as u32,
            plane0: plane0 as u32,
            planes: (cd - plane0) as u32,
        };
        let planes = Binding::range(l.cat.buffer(), 0, (cd * hw) as u64 * elem);
        if (l.h, l.w) == (self.cv_h, self.cv_w) {
            // §4.1 is the identity at the CV's own size.
            let src = Binding::range(cv.buffer(), 0, (cd * hw) as u64 * elem);
            g.copy(&format!("rccv.{name}.cat"), src, planes)?;
        } else {
            // A 2x level of a CV with whole quads: one CV quad per invocation.
            let up2_quads = up2 && self.cv_w % 4 == 0;
            let spec = [(0, SpecValue::U32(u32::from(up2_quads)))];
            let cat_shader = match ctx.policy().int64 {
                true => &registry::RCCV_CAT,
                false => &registry::RCCV_CAT_NO64,
            };
            let cat_p = pipeline::<RccvPush>(ctx, cat_shader, &spec)?;
            let items = match up2_quads {
                true => (cd - plane0) * self.cv_h * (self.cv_w / 4),
                false => (cd - plane0) * l.h * l.w.div_ceil(4),
            };
            g.dispatch(
                &format!("rccv.{name}.cat"),
                &cat_p,
                &[
                    ("Cv", cv.into()),
                    ("Cat", planes.clone().into()),
                    ("CatQ", planes.into()),
                    ("CvQ", cv.into()),
                ],
                &push,
                Dispatch::cover(items as u64, cat_p.workgroup_size()[0]),
            )?;
        }
        let feat_dst = Binding::range(
            l.cat.buffer(),
            (cd * hw) as u64 * elem,
            (l.cha * hw) as u64 * elem,
        );
        g.copy(
            &format!("rccv.{name}.feature"),
            Binding::range(f.buffer(), 0, (l.cha * hw) as u64 * elem),
            feat_dst,
        )?;
        Ok(push)
    }

    /// The Winograd global encoder (step 2), per band: its products and the
    /// `rccv_wino_ray` epilogue, which writes F_cr to the ray store and F'_ℓ
    /// to `genc`.
    fn record_wino_ray(
        &self,
        g: &mut Graph,
        r: &LevelRecord<'_>,
        enc: &WinogradConv,
        enc_bias: &Tensor,
    ) -> Result<()> {
        let (ctx, l) = (&self.ctx, r.l);
        let label = format!("rccv.{}.global_encoder", r.name);
        let ray_shader = enc.tile().pick(ctx, &registry::RCCV_WINO_RAY_BUILDS);
        let ray_p = pipeline::<WinoPush>(ctx, ray_shader, &enc.spec())?;
        for (b, band) in enc.bands().iter().enumerate() {
            enc.record_products(g, ctx, &label, b, r.enc_in, None)?;
            let mut wp: WinoPush = enc.push(band, self.d + l.cha);
            (wp.act, wp.slope) = enc.shape().act.code();
            wp.d = self.d as u32;
            g.dispatch(
                &format!("{}.epilogue", enc.band_label(&label, b)),
                &ray_p,
                &[
                    ("Mq", band.products().into()),
                    ("Bias", enc_bias.into()),
                    ("Slot", r.slot.clone().into()),
                    ("Ray", r.ray.into()),
                    ("Genc", (&l.genc).into()),
                    ("GencQ", (&l.genc).into()),
                ],
                &wp,
                enc.dispatch(band, self.d + l.cha, ray_p.workgroup_size()[0]),
            )?;
        }
        Ok(())
    }

    /// The Winograd unshared conv (step 3), per band: its products and the
    /// `rccv_wino_ctx` epilogue, which adds the bias and the CV taps and
    /// writes the ctx store.
    fn record_wino_ctx(
        &self,
        g: &mut Graph,
        r: &LevelRecord<'_>,
        fconv: &WinogradConv,
    ) -> Result<()> {
        let (ctx, l, cv) = (&self.ctx, r.l, r.cv);
        let label = format!("rccv.{}.unshared_conv", r.name);
        let [vec_x] = fconv.spec();
        let up2_mode = match (self.up2(l), self.cv_w % 4 == 0) {
            (false, _) => 0,
            (true, false) => 1,
            (true, true) => 2,
        };
        let spec = [
            vec_x,
            (1, SpecValue::U32(self.c as u32)),
            (2, SpecValue::U32(up2_mode)),
        ];
        let ctx_shader = fconv.tile().pick(ctx, &registry::RCCV_WINO_CTX_BUILDS);
        let ctx_p = pipeline::<WinoPush>(ctx, ctx_shader, &spec)?;
        for (b, band) in fconv.bands().iter().enumerate() {
            fconv.record_products(g, ctx, &label, b, r.fconv_in, None)?;
            let mut wp: WinoPush = fconv.push(band, self.d * self.c);
            wp.d = self.d as u32;
            wp.cvc = self.c as u32;
            g.dispatch(
                &format!("{}.epilogue", fconv.band_label(&label, b)),
                &ctx_p,
                &[
                    ("Mq", band.products().into()),
                    ("Bias", (&l.bias).into()),
                    ("Slot", r.slot.clone().into()),
                    ("Ctx", r.ctx.into()),
                    ("CtxQ", r.ctx.into()),
                    ("Cvr", (&l.cat).into()),
                    ("CvrQ", (&l.cat).into()),
                    ("Wcv", (&l.wcv).into()),
                    ("Cv", cv.into()),
                    ("CvQ", cv.into()),
                ],
                &wp,
                // x: tile quads, y: groups (one per workgroup row).
                Dispatch::Fixed([
                    (wp.th * wp.tq).div_ceil(ctx_p.workgroup_size()[0]),
                    self.d as u32,
                    1,
                ]),
            )?;
        }
        Ok(())
    }

    /// The direct convs: the global encoder into `genc`, the unshared conv's
    /// F' part into `yf`, then `rccv_pack` (`pack_p`), which adds the CV part
    /// and writes both stores.
    fn record_direct(
        &self,
        g: &mut Graph,
        r: &LevelRecord<'_>,
        pack_p: &Arc<Pipeline>,
        enc: &(Conv2dShape, Conv2dWeights),
        fconv: &(Conv2dShape, Conv2dWeights),
        yf: &Tensor,
    ) -> Result<()> {
        let (ctx, l, name) = (&self.ctx, r.l, r.name);
        conv2d::record(
            g,
            ctx,
            &format!("rccv.{name}.global_encoder"),
            &enc.0,
            &enc.1,
            Io::new(r.enc_in, Slice::all(&l.genc)?),
            Kernel::Auto,
        )?;
        conv2d::record(
            g,
            ctx,
            &format!("rccv.{name}.unshared_conv"),
            &fconv.0,
            &fconv.1,
            Io::new(r.fconv_in, Slice::all(yf)?),
            Kernel::Auto,
        )?;
        g.dispatch(
            &format!("rccv.{name}.pack"),
            pack_p,
            &[
                ("G", (&l.genc).into()),
                ("Yf", yf.into()),
                ("Cv", r.cv.into()),
                ("Wcv", (&l.wcv).into()),
                ("Bias", (&l.bias).into()),
                ("Slot", r.slot.clone().into()),
                ("Ray", r.ray.into()),
                ("Ctx", r.ctx.into()),
            ],
            &r.push,
            Dispatch::cover((l.h * l.w) as u64, pack_p.workgroup_size()[0]),
        )?;
        Ok(())
    }
}

/// One level's recording in [`RccvStage::record`] once its `cat` is filled:
/// the stage, the keyframe's CV, the convs' inputs and where they write.
struct LevelRecord<'a> {
    l: &'a LevelStage,
    name: &'a str,
    cv: &'a Tensor,
    /// The push constants of `rccv_cat` and `rccv_pack`.
    push: RccvPush,
    /// The global encoder's input (the last CV channel's planes, then F_ℓ).
    enc_in: Slice<'a>,
    /// The unshared conv's F' input (F'_ℓ of `genc`).
    fconv_in: Slice<'a>,
    /// The stores the convs write and the slot they write at: for blocked
    /// stores, the one-view scratch at slot 0.
    ray: &'a Tensor,
    ctx: &'a Tensor,
    slot: Binding,
}
