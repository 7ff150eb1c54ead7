//! The RCCV weights of a level: uploaded from the model, split into the
//! parts the kernels take (the unshared conv's F' rows and CV taps), and the
//! convs built on them (Winograd or direct), with the level's stores.

use super::LevelStage;
use crate::error::{Error, Result};
use crate::layout;
use crate::model::{HostModel, Level};
use crate::ops::conv2d::{Conv2dShape, Conv2dWeights};
use crate::ops::conv2d_winograd::{WinogradConv, WinogradScratch};
use crate::vk::{Context, DType, Tensor};
use std::sync::Arc;

/// How a level's two convs run (see the module docs). Three per stage,
/// built once: the variants' size difference costs nothing worth a box.
#[allow(clippy::large_enum_variant)]
pub(super) enum Convs {
    /// Winograd (F(4×4) or F(6×6), by the level's size) with the RCCV
    /// epilogues.
    Winograd {
        enc: WinogradConv,
        /// The encoder's folded-BN bias (checked present at construction).
        enc_bias: Tensor,
        fconv: WinogradConv,
    },
    /// Direct convs, then `rccv_pack`; `yf` holds the F'_ℓ part.
    Direct {
        enc: (Conv2dShape, Conv2dWeights),
        fconv: (Conv2dShape, Conv2dWeights),
        yf: Tensor,
    },
}

/// What [`super::RccvStage::with_band_rows`] builds every level from.
pub(super) struct StageBuild<'a> {
    pub(super) ctx: &'a Arc<Context>,
    pub(super) model: &'a HostModel,
    /// Keyframe slots of the stores.
    pub(super) views: usize,
    pub(super) d: usize,
    pub(super) c: usize,
    /// The device's storage dtype.
    pub(super) storage: DType,
    /// Whether the convs run as Winograd (with `scratch`) or direct.
    pub(super) winograd: bool,
    pub(super) scratch: Option<&'a WinogradScratch>,
    pub(super) band_rows: Option<usize>,
}

/// One level's sizes and conv shapes while its [`LevelStage`] is built.
pub(super) struct LevelSpec {
    pub(super) level: Level,
    pub(super) h: usize,
    pub(super) w: usize,
    pub(super) cha: usize,
    /// The global encoder's shape.
    pub(super) enc_shape: Conv2dShape,
    /// The unshared conv's F' part.
    pub(super) f_shape: Conv2dShape,
}

impl StageBuild<'_> {
    /// Uploads one level's weights and creates its tensors and stores.
    pub(super) fn level(&self, l: &LevelSpec) -> Result<LevelStage> {
        let (ctx, d, c, storage) = (self.ctx, self.d, self.c, self.storage);
        let (h, w, cha) = (l.h, l.w, l.cha);
        let name = l.level.name();
        // Split the grouped weight [(cha + C)·9, D·C] into its F' rows and CV rows.
        let wname = format!("unshared_conv.{name}.weight");
        let wt = self.model.get(&wname, &[(cha + c) * 9, d * c])?;
        let split = cha * 9 * d * c;
        let convs = self.convs(l, &wname, &wt.data[..split])?;
        let wcv = Tensor::from_f32(
            ctx,
            &format!("{wname}[CV]"),
            &[c * 9, d * c],
            DType::F32,
            &wt.data[split..],
        )?;
        let bias = crate::weights::upload(
            ctx,
            self.model,
            &format!("unshared_conv.{name}.bias"),
            &[d * c],
            crate::vk::DType::F32,
        )?;
        // One views-per-block for both stores: the reader addresses a
        // view's ray and ctx through the same block index.
        let (ray_b, ctx_b) = layout::rccv_bytes(h, w, d, c, storage.size());
        let per_block = Tensor::views_per_block(ctx, ray_b.max(ctx_b) as u64);
        let store = |n: &str, shape: &[usize]| {
            Tensor::views(ctx, &format!("rccv.{name}.{n}"), shape, storage, per_block)
        };
        let ray = store("ray", &[self.views, h, w, d])?;
        let ctx_out = store("ctx", &[self.views, d, h, w, c])?;
        let scratch = match ray.blocks().is_some() || ctx_out.blocks().is_some() {
            true => Some((
                self.activation(name, "ray.keyframe", &[h, w, d])?,
                self.activation(name, "ctx.keyframe", &[d, h, w, c])?,
            )),
            false => None,
        };
        Ok(LevelStage {
            level: l.level,
            h,
            w,
            cha,
            cat: self.activation(name, "cat", &[c * d + cha, h, w])?,
            genc: self.activation(name, "global", &[d + cha, h, w])?,
            convs,
            wcv,
            bias,
            ray,
            ctx_out,
            scratch,
        })
    }

    /// Builds a level's global encoder and the F' part of its unshared conv
    /// (weights `wf` of `wname`), Winograd or direct.
    fn convs(&self, l: &LevelSpec, wname: &str, wf: &[f32]) -> Result<Convs> {
        let (ctx, d, c, hw) = (self.ctx, self.d, self.c, (l.h, l.w));
        let name = l.level.name();
        let enc_prefix = format!("cv_global_encoder.{name}.0");
        if self.winograd {
            let enc = WinogradConv::load(
                ctx,
                self.model,
                &enc_prefix,
                &l.enc_shape,
                hw,
                self.scratch,
                self.band_rows,
            )?;
            let enc_bias = enc.bias().cloned().ok_or_else(|| {
                Error::invalid(
                    &enc_prefix,
                    "the global encoder needs its folded BN bias".to_string(),
                )
            })?;
            let fconv = WinogradConv::new_banded(
                ctx,
                &format!("{wname}[F']"),
                &l.f_shape,
                wf,
                None,
                hw,
                self.scratch,
                self.band_rows,
            )?;
            Ok(Convs::Winograd {
                enc,
                enc_bias,
                fconv,
            })
        } else {
            let enc = Conv2dWeights::load(ctx, self.model, &enc_prefix, &l.enc_shape)?;
            let fconv = Conv2dWeights {
                weight: Tensor::from_f32(
                    ctx,
                    &format!("{wname}[F']"),
                    &[l.cha * 9, d * c],
                    self.storage,
                    wf,
                )?,
                bias: None,
                blocks: None,
            };
            Ok(Convs::Direct {
                enc: (l.enc_shape, enc),
                fconv: (l.f_shape, fconv),
                yf: self.activation(name, "ctx_feature_part", &[d * c, l.h, l.w])?,
            })
        }
    }

    /// An activation tensor `rccv.{level}.{n}` of level `name`.
    fn activation(&self, name: &str, n: &str, shape: &[usize]) -> Result<Tensor> {
        Tensor::activation(self.ctx, &format!("rccv.{name}.{n}"), shape)
    }
}
