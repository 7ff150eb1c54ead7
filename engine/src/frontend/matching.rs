//! Matching encoder (docs/design.md §1): antialiased ResNet-18 stem → `[16, H/8, W/8]`.

use crate::error::Result;
use crate::model::HostModel;
use crate::ops::conv2d::{
    self, Act, Conv2dShape, Conv2dWeights, Io, Kernel, Padding, Prologue, Slice,
};
use crate::ops::conv2d_winograd::{self, ConvLayer, WinogradScratch};
use crate::ops::image::{self, PixelNorm};
use crate::ops::{norm, pool};
use crate::scene::poses::CV_STRIDE;
use crate::vk::{CompiledGraph, Context, DType, Graph, ParamBuffer, Tensor};
use std::sync::Arc;

const P: &str = "matching_encoder.net";

/// The encoder for one image size. Its output is a scene-wide cache of
/// `slots` feature maps `[slots, 16, H/8, W/8]`: each frame is encoded once,
/// into the slot chosen per submit, and every keyframe that uses it as a
/// source reads it from there.
pub struct MatchingEncoder {
    ctx: Arc<Context>,
    height: usize,
    width: usize,
    rgba: Tensor,
    norm: PixelNorm,
    slot: ParamBuffer,
    output: Tensor,
    t: Tensors,
    w: Weights,
    graph: Option<CompiledGraph>,
}

struct Tensors {
    img: Tensor,
    c0: Tensor,
    mp: Tensor,
    blur: Tensor,
    b: [Tensor; 4],
    c5: Tensor,
    in1: Tensor,
    c8: Tensor,
    in2: Tensor,
}

struct Weights {
    conv0: (Conv2dShape, Conv2dWeights),
    blur: (Conv2dShape, Conv2dWeights),
    /// The BasicBlocks' 3×3 convs (Winograd where it pays, sharing one scratch).
    blocks: Vec<ConvLayer>,
    conv5: (Conv2dShape, Conv2dWeights),
    conv8: (Conv2dShape, Conv2dWeights),
}

impl MatchingEncoder {
    pub fn new(
        ctx: &Arc<Context>,
        model: &HostModel,
        height: usize,
        width: usize,
        slots: usize,
    ) -> Result<MatchingEncoder> {
        super::check_size(height, width)?;
        let f = model.config().matching_channels;
        let act = |name: &str, shape: &[usize]| {
            Tensor::activation(ctx, &format!("matching.{name}"), shape)
        };
        let (h2, w2) = (height / 2, width / 2);
        let (h4, w4) = (height / 4, width / 4);
        let s0 = Conv2dShape::same(3, 64, 7, 2).act(Act::Relu);
        // BlurPool: reflect pad (1 before, 2 after), depthwise 4×4 stride 2.
        let sb = Conv2dShape::same(64, 64, 4, 2)
            .groups(64)
            .padding(Padding::Reflect)
            .pad([1, 1, 2, 2]);
        let s3 = Conv2dShape::same(64, 64, 3, 1).act(Act::Relu);
        let s5 = Conv2dShape::same(64, 128, 1, 1);
        let s8 = Conv2dShape::same(128, f, 3, 2).padding(Padding::Replicate);
        let blur_w = blur_filter(64);
        let scratch = match conv2d_winograd::use_for(ctx, &s3) {
            true => Some(WinogradScratch::for_convs(
                ctx,
                "matching.blocks",
                &[(s3, h4, w4)],
            )?),
            false => None,
        };
        let mut blocks = Vec::new();
        for b in 0..2 {
            for conv in ["conv1", "conv2"] {
                let prefix = format!("{P}.4.{b}.{conv}");
                blocks.push(ConvLayer::load(
                    ctx,
                    model,
                    &prefix,
                    &s3,
                    (h4, w4),
                    scratch.as_ref(),
                )?);
            }
        }
        let w = Weights {
            conv0: (s0, Conv2dWeights::load(ctx, model, &format!("{P}.0"), &s0)?),
            blur: (
                sb,
                Conv2dWeights {
                    weight: Tensor::from_f32(
                        ctx,
                        "matching.blur_filter",
                        &[16, 64],
                        ctx.storage().dtype(),
                        &blur_w,
                    )?,
                    bias: None,
                    blocks: None,
                },
            ),
            blocks,
            conv5: (s5, Conv2dWeights::load(ctx, model, &format!("{P}.5"), &s5)?),
            conv8: (s8, Conv2dWeights::load(ctx, model, &format!("{P}.8"), &s8)?),
        };
        let t = Tensors {
            img: act("image", &[3, height, width])?,
            c0: act("conv0", &[64, h2, w2])?,
            mp: act("maxpool", &[64, h2 - 1, w2 - 1])?,
            blur: act("blurpool", &[64, h4, w4])?,
            b: [
                act("block0.a", &[64, h4, w4])?,
                act("block0.b", &[64, h4, w4])?,
                act("block1.a", &[64, h4, w4])?,
                act("block1.b", &[64, h4, w4])?,
            ],
            c5: act("conv5", &[128, h4, w4])?,
            in1: Tensor::new(ctx, "matching.instnorm1", &[256], DType::F32)?,
            c8: act("conv8", &[f, height / CV_STRIDE, width / CV_STRIDE])?,
            in2: Tensor::new(ctx, "matching.instnorm2", &[2 * f], DType::F32)?,
        };
        let enc = MatchingEncoder {
            ctx: ctx.clone(),
            height,
            width,
            rgba: Tensor::new(ctx, "matching.rgba", &[height * width], DType::U32)?,
            norm: PixelNorm::of(model.config()),
            slot: ParamBuffer::new(ctx, "matching.slot", 16)?,
            output: act(
                "features",
                &[slots.max(1), f, height / CV_STRIDE, width / CV_STRIDE],
            )?,
            t,
            w,
            graph: None,
        };
        Ok(enc)
    }

    /// The feature cache `[slots, 16, H/8, W/8]`.
    pub fn output(&self) -> &Tensor {
        &self.output
    }

    /// FLOPs per frame (BASELINES.md rule: 2·MACs of every conv).
    pub fn flops(&self) -> u64 {
        let (h, w) = (self.height, self.width);
        let w_ = &self.w;
        let (h2, w2, h4, w4) = (h / 2, w / 2, h / 4, w / 4);
        w_.conv0.0.flops(h, w)
            + w_.blur.0.flops(h2 - 1, w2 - 1)
            + w_.blocks
                .iter()
                .map(|l| l.shape().flops(h4, w4))
                .sum::<u64>()
            + w_.conv5.0.flops(h4, w4)
            + w_.conv8.0.flops(h4, w4)
    }

    /// Appends the encoder to `g`: reads the image uploaded with
    /// [`MatchingEncoder::set_image`], writes slot [`MatchingEncoder::set_slot`].
    pub fn record(&self, g: &mut Graph) -> Result<()> {
        let ctx = &self.ctx;
        let t = &self.t;
        let w = &self.w;
        let sl = Slice::all;
        image::record(g, ctx, "matching.normalize", &self.rgba, &t.img, &self.norm)?;
        conv2d::record(
            g,
            ctx,
            "matching.conv0",
            &w.conv0.0,
            &w.conv0.1,
            Io::new(sl(&t.img)?, sl(&t.c0)?),
            Kernel::Auto,
        )?;
        pool::MAX2.record(g, ctx, "matching.maxpool", &t.c0, &t.mp)?;
        conv2d::record(
            g,
            ctx,
            "matching.blurpool",
            &w.blur.0,
            &w.blur.1,
            Io::new(sl(&t.mp)?, sl(&t.blur)?),
            Kernel::Auto,
        )?;
        // BasicBlock ×2: y = ReLU(x + BN2(conv(ReLU(BN1(conv(x)))))), BN folded
        // (both convs are 3×3 64→64 + ReLU; the second adds the residual).
        let ins = [&t.blur, &t.b[1]];
        for (b, x) in ins.into_iter().enumerate() {
            let (mid, out) = (&t.b[2 * b], &t.b[2 * b + 1]);
            let (conv1, conv2) = (
                format!("matching.block{b}.conv1"),
                format!("matching.block{b}.conv2"),
            );
            w.blocks[2 * b].record(g, ctx, &conv1, Io::new(sl(x)?, sl(mid)?))?;
            let io = Io::new(sl(mid)?, sl(out)?).residual(Some(sl(x)?));
            w.blocks[2 * b + 1].record(g, ctx, &conv2, io)?;
        }
        conv2d::record(
            g,
            ctx,
            "matching.conv5",
            &w.conv5.0,
            &w.conv5.1,
            Io::new(sl(&t.b[3])?, sl(&t.c5)?),
            Kernel::Auto,
        )?;
        norm::record_stats(g, ctx, "matching.instnorm1", &t.c5, &t.in1)?;
        // InstanceNorm + LeakyReLU(0.2) fused into conv8's prologue.
        let pro = Prologue {
            affine: t.in1.clone(),
            act: Act::Leaky(0.2),
        };
        conv2d::record(
            g,
            ctx,
            "matching.conv8",
            &w.conv8.0,
            &w.conv8.1,
            Io::new(sl(&t.c5)?, sl(&t.c8)?).prologue(Some(&pro)),
            Kernel::Auto,
        )?;
        norm::record_stats(g, ctx, "matching.instnorm2", &t.c8, &t.in2)?;
        norm::record_affine(
            g,
            ctx,
            "matching.out",
            &t.c8,
            &t.in2,
            Act::None,
            self.slot.buffer(),
            0,
            &self.output,
        )?;
        Ok(())
    }

    /// Uploads an RGB8 image (H·W·3 bytes).
    pub fn set_image(&self, rgb: &[u8]) -> Result<()> {
        super::upload_rgb(
            &self.rgba,
            self.height,
            self.width,
            rgb,
            "matching encoder image",
        )
    }

    /// Chooses the output slot of the next submit.
    pub fn set_slot(&self, slot: u32) -> Result<()> {
        let n = self.output.shape()[0] as u32;
        if slot >= n {
            return Err(crate::Error::invalid(
                "matching encoder slot",
                format!("{slot} >= {n} slots"),
            ));
        }
        self.slot.write(0, &[slot])
    }

    /// Encodes one image into `slot` with the encoder's own recorded graph.
    pub fn encode(&mut self, rgb: &[u8], slot: u32) -> Result<()> {
        self.set_image(rgb)?;
        self.set_slot(slot)?;
        let graph = match self.graph.take() {
            Some(g) => g,
            None => Graph::recorded(&self.ctx, "matching_encoder", |g| self.record(g))?,
        };
        self.graph.insert(graph).run()
    }

    /// Per-node GPU times of the last `encode`.
    pub fn timings(&self) -> Result<Option<Vec<crate::vk::NodeTiming>>> {
        self.graph.as_ref().map_or(Ok(None), |g| g.timings())
    }
}

/// BlurPool filter a·aᵀ/64, a = [1, 3, 3, 1], for every channel, as `[16, C]`.
pub(crate) fn blur_filter(channels: usize) -> Vec<f32> {
    let a = [1.0f32, 3.0, 3.0, 1.0];
    let mut w = Vec::with_capacity(16 * channels);
    for ky in 0..4 {
        for kx in 0..4 {
            w.extend(std::iter::repeat_n(a[ky] * a[kx] / 64.0, channels));
        }
    }
    w
}
