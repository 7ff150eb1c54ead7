//! MnasNet-1.0 layers 0..10 + FPN + view-direction encoding (docs/design.md §3):
//! per keyframe the 2D features F_ℓ `[cha_ℓ, h_ℓ, w_ℓ]` at 1/16, 1/8, 1/4.

use crate::error::Result;
use crate::model::{HostModel, Level};
use crate::ops::conv2d::{Act, Conv2dShape, Io, Prologue, Slice};
use crate::ops::conv2d_winograd::ConvLayer;
use crate::ops::image::{self, PixelNorm};
use crate::ops::{resize, view_encoding};
use crate::vk::{CompiledGraph, Context, DType, Graph, ParamBuffer, Tensor};
use std::sync::Arc;

const CNN: &str = "cnn2d";

/// One conv node: shape, weights, input, optional residual, output.
struct ConvNode {
    label: String,
    /// Winograd where it pays (the 3×3 FPN output convs), direct otherwise.
    layer: ConvLayer,
    prologue: Option<Prologue>,
    input: Tensor,
    residual: Option<Tensor>,
    output: Tensor,
    /// (total channels, offset) when the output is a slice of a concat tensor.
    out_slice: Option<usize>,
    hw_in: (usize, usize),
}

/// The feature pyramid for one image size.
pub struct FeaturePyramid {
    ctx: Arc<Context>,
    height: usize,
    width: usize,
    rgba: Tensor,
    norm: PixelNorm,
    img: Tensor,
    convs: Vec<ConvNode>,
    /// up2(c2) → u1 and up2(t1) → u2, recorded before the convs that read them.
    ups: [(Tensor, Tensor); 2],
    /// Concat tensors [cha + 27, h, w] per level (FPN output | view encoding).
    cats: [Tensor; 3],
    mats: ParamBuffer,
    features: [Tensor; 3],
    graph: Option<CompiledGraph>,
}

impl FeaturePyramid {
    pub fn new(
        ctx: &Arc<Context>,
        model: &HostModel,
        height: usize,
        width: usize,
    ) -> Result<FeaturePyramid> {
        super::check_size(height, width)?;
        let cfg = model.config();
        let act = |name: &str, shape: &[usize]| {
            Tensor::activation(ctx, &format!("pyramid.{name}"), shape)
        };
        let mut convs: Vec<ConvNode> = Vec::new();
        let mut add = |label: String,
                       shape: Conv2dShape,
                       prefix: &str,
                       prologue: Option<Prologue>,
                       input: &Tensor,
                       residual: Option<Tensor>,
                       out: Option<(Tensor, usize)>|
         -> Result<Tensor> {
            let (_, h, w) = crate::ops::chw(input)?;
            let (oh, ow) = shape.out_size(h, w);
            let (output, out_slice) = match out {
                Some((t, off)) => (t, Some(off)),
                None => (act(&label, &[shape.cout, oh, ow])?, None),
            };
            convs.push(ConvNode {
                label: format!("pyramid.{label}"),
                layer: ConvLayer::load(ctx, model, prefix, &shape, (h, w), None)?,
                prologue,
                input: input.clone(),
                residual,
                output: output.clone(),
                out_slice,
                hw_in: (h, w),
            });
            Ok(output)
        };
        let img = act("image", &[3, height, width])?;
        // Stem: conv3×3 s2 + BN + ReLU, depthwise 3×3 + BN + ReLU, 1×1 + BN.
        let x = add(
            "conv0.0".into(),
            Conv2dShape::same(3, 32, 3, 2).act(Act::Relu),
            &format!("{CNN}.conv0.0"),
            None,
            &img,
            None,
            None,
        )?;
        let x = add(
            "conv0.3".into(),
            Conv2dShape::same(32, 32, 3, 1).groups(32).act(Act::Relu),
            &format!("{CNN}.conv0.3"),
            None,
            &x,
            None,
            None,
        )?;
        let mut x = add(
            "conv0.6".into(),
            Conv2dShape::same(32, 16, 1, 1),
            &format!("{CNN}.conv0.6"),
            None,
            &x,
            None,
            None,
        )?;
        let stacks = [
            ("conv0.8", 16usize, 24usize, 3usize, 3usize),
            ("conv1", 24, 40, 5, 3),
            ("conv2", 40, 80, 5, 6),
        ];
        let mut stage_out = Vec::new();
        for (stack, inp, out, k, e) in stacks {
            for b in 0..3 {
                let cin = if b == 0 { inp } else { out };
                let stride = if b == 0 { 2 } else { 1 };
                let mid = cin * e;
                let p = format!("{CNN}.{stack}.{b}.layers");
                let l = format!("{stack}.{b}");
                let m1 = add(
                    format!("{l}.expand"),
                    Conv2dShape::same(cin, mid, 1, 1).act(Act::Relu),
                    &format!("{p}.0"),
                    None,
                    &x,
                    None,
                    None,
                )?;
                let m2 = add(
                    format!("{l}.dw"),
                    Conv2dShape::same(mid, mid, k, stride)
                        .groups(mid)
                        .act(Act::Relu),
                    &format!("{p}.3"),
                    None,
                    &m1,
                    None,
                    None,
                )?;
                let res = (cin == out && stride == 1).then(|| x.clone());
                x = add(
                    format!("{l}.project"),
                    Conv2dShape::same(mid, out, 1, 1),
                    &format!("{p}.6"),
                    None,
                    &m2,
                    res,
                    None,
                )?;
            }
            stage_out.push(x.clone());
        }
        let (c0, c1, c2) = (
            stage_out[0].clone(),
            stage_out[1].clone(),
            stage_out[2].clone(),
        );
        let levels = [Level::Coarse, Level::Medium, Level::Fine];
        let cha = levels.map(|l| cfg.cha(l));
        let sizes = [
            (height / 16, width / 16),
            (height / 8, width / 8),
            (height / 4, width / 4),
        ];
        let enc = view_encoding::CHANNELS;
        let cats = [
            act("cat.coarse", &[cha[0] + enc, sizes[0].0, sizes[0].1])?,
            act("cat.medium", &[cha[1] + enc, sizes[1].0, sizes[1].1])?,
            act("cat.fine", &[cha[2] + enc, sizes[2].0, sizes[2].1])?,
        ];
        let bn = |name: &str, c: usize| {
            Prologue::from_bn(ctx, model, &format!("{CNN}.{name}.0"), c, Act::Relu)
        };
        // FPN (pre-activation BN → ReLU → conv, the BN applied in the prologue).
        add(
            "out1".into(),
            Conv2dShape::same(80, cha[0], 1, 1),
            &format!("{CNN}.out1.2"),
            Some(bn("out1", 80)?),
            &c2,
            None,
            Some((cats[0].clone(), 0)),
        )?;
        let u1 = act("up1", &[80, sizes[1].0, sizes[1].1])?;
        let t1 = add(
            "inner1".into(),
            Conv2dShape::same(40, 80, 1, 1),
            &format!("{CNN}.inner1.2"),
            Some(bn("inner1", 40)?),
            &c1,
            Some(u1.clone()),
            None,
        )?;
        add(
            "out2".into(),
            Conv2dShape::same(80, cha[1], 3, 1),
            &format!("{CNN}.out2.2"),
            Some(bn("out2", 80)?),
            &t1,
            None,
            Some((cats[1].clone(), 0)),
        )?;
        let u2 = act("up2", &[80, sizes[2].0, sizes[2].1])?;
        let t2 = add(
            "inner2".into(),
            Conv2dShape::same(24, 80, 1, 1),
            &format!("{CNN}.inner2.2"),
            Some(bn("inner2", 24)?),
            &c0,
            Some(u2.clone()),
            None,
        )?;
        add(
            "out3".into(),
            Conv2dShape::same(80, cha[2], 3, 1),
            &format!("{CNN}.out3.2"),
            Some(bn("out3", 80)?),
            &t2,
            None,
            Some((cats[2].clone(), 0)),
        )?;
        // View embedders: 1×1 over [FPN feature, encoding] (no bias).
        let mut features = Vec::new();
        for (i, l) in levels.iter().enumerate() {
            let name = l.name();
            let f = add(
                format!("view_embedder.{name}"),
                Conv2dShape::same(cha[i] + enc, cha[i], 1, 1),
                &format!("view_embedders.{name}.conv.0"),
                None,
                &cats[i],
                None,
                None,
            )?;
            features.push(f);
        }
        let [fc, fm, ff]: [Tensor; 3] = features
            .try_into()
            .map_err(|_| crate::Error::invalid("pyramid", "three levels"))?;
        Ok(FeaturePyramid {
            ctx: ctx.clone(),
            height,
            width,
            rgba: Tensor::new(ctx, "pyramid.rgba", &[height * width], DType::U32)?,
            norm: PixelNorm::of(cfg),
            img,
            convs,
            ups: [(c2, u1), (t1, u2)],
            cats,
            mats: ParamBuffer::new(ctx, "pyramid.view_rays", 3 * 48)?,
            features: [fc, fm, ff],
            graph: None,
        })
    }

    /// F_ℓ `[cha, h, w]` of the last run.
    pub fn features(&self, level: Level) -> &Tensor {
        &self.features[level.index()]
    }

    /// The three levels' features, coarse to fine (the RCCV stage's input).
    pub fn all_features(&self) -> [&Tensor; 3] {
        Level::ALL.map(|l| self.features(l))
    }

    /// FLOPs per keyframe (2·MACs of every conv, BASELINES.md's rule).
    pub fn flops(&self) -> u64 {
        self.convs
            .iter()
            .map(|c| c.layer.shape().flops(c.hw_in.0, c.hw_in.1))
            .sum()
    }

    /// Appends the pyramid to `g` (image from [`FeaturePyramid::set_image`],
    /// view rays from [`FeaturePyramid::set_pose`]).
    pub fn record(&self, g: &mut Graph) -> Result<()> {
        let ctx = &self.ctx;
        image::record(
            g,
            ctx,
            "pyramid.normalize",
            &self.rgba,
            &self.img,
            &self.norm,
        )?;
        for c in &self.convs {
            // The upsampled tensor a conv adds must exist before it.
            for (src, dst) in &self.ups {
                if c.residual
                    .as_ref()
                    .is_some_and(|r| r.buffer().raw() == dst.buffer().raw())
                {
                    resize::record_up2(g, ctx, &format!("{}.up2", c.label), src, dst)?;
                }
            }
            let out = match c.out_slice {
                Some(off) => Slice::channels(&c.output, off, c.layer.shape().cout)?,
                None => Slice::all(&c.output)?,
            };
            if c.label.starts_with("pyramid.view_embedder") {
                let i = self
                    .cats
                    .iter()
                    .position(|t| t.buffer().raw() == c.input.buffer().raw())
                    .unwrap_or(0);
                let cha = c.layer.shape().cout;
                view_encoding::record(
                    g,
                    ctx,
                    &format!("pyramid.view_encoding.{i}"),
                    self.mats.buffer(),
                    i as u32,
                    &self.cats[i],
                    cha,
                )?;
            }
            let io = Io::new(Slice::all(&c.input)?, out)
                .prologue(c.prologue.as_ref())
                .residual(c.residual.as_ref().map(Slice::all).transpose()?);
            c.layer.record(g, ctx, &c.label, io)?;
        }
        Ok(())
    }

    /// Uploads an RGB8 image (H·W·3 bytes).
    pub fn set_image(&self, rgb: &[u8]) -> Result<()> {
        super::upload_rgb(&self.rgba, self.height, self.width, rgb, "pyramid image")
    }

    /// Writes the view-ray matrices of a keyframe (cam-to-world pose, full-res K).
    pub fn set_pose(&self, pose_c2w: &[[f64; 4]; 4], k: &[[f64; 3]; 3]) -> Result<()> {
        for (i, s) in [1.0 / 16.0, 1.0 / 8.0, 1.0 / 4.0].into_iter().enumerate() {
            self.mats
                .write((i * 48) as u64, &view_encoding::ray_matrix(pose_c2w, k, s))?;
        }
        Ok(())
    }

    /// Runs the pyramid once with its own recorded graph.
    pub fn run(&mut self, rgb: &[u8], pose_c2w: &[[f64; 4]; 4], k: &[[f64; 3]; 3]) -> Result<()> {
        if self.graph.is_none() {
            let mut g = Graph::new("feature_pyramid");
            self.record(&mut g)?;
            self.graph = Some(g.compile(&self.ctx)?);
        }
        self.set_image(rgb)?;
        self.set_pose(pose_c2w, k)?;
        match &mut self.graph {
            Some(g) => g.run(),
            None => Ok(()),
        }
    }

    pub fn timings(&self) -> Result<Option<Vec<crate::vk::NodeTiming>>> {
        match &self.graph {
            Some(g) => g.timings(),
            None => Ok(None),
        }
    }
}
