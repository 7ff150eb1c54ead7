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

/// What a conv node reads besides its input, and where it writes.
#[derive(Default)]
struct Extra {
    /// A fused pre-activation BN → ReLU.
    prologue: Option<Prologue>,
    /// A tensor added to the conv's output.
    residual: Option<Tensor>,
    /// A concat tensor the output is written into at a channel offset,
    /// instead of a tensor of its own.
    out: Option<(Tensor, usize)>,
}

/// Collects the pyramid's conv nodes in recording order.
struct Builder<'a> {
    ctx: &'a Arc<Context>,
    model: &'a HostModel,
    convs: Vec<ConvNode>,
}

impl Builder<'_> {
    /// The activation tensor `pyramid.{name}`.
    fn act(&self, name: &str, shape: &[usize]) -> Result<Tensor> {
        Tensor::activation(self.ctx, &format!("pyramid.{name}"), shape)
    }

    /// The pre-activation BN `{CNN}.{name}.0` of `c` channels, then ReLU, as
    /// a conv prologue.
    fn bn(&self, name: &str, c: usize) -> Result<Prologue> {
        Prologue::from_bn(
            self.ctx,
            self.model,
            &format!("{CNN}.{name}.0"),
            c,
            Act::Relu,
        )
    }

    /// Appends conv `pyramid.{label}` with the weights at `prefix` over
    /// `input`; returns its output.
    fn add(
        &mut self,
        label: String,
        shape: Conv2dShape,
        prefix: &str,
        input: &Tensor,
        extra: Extra,
    ) -> Result<Tensor> {
        let (_, h, w) = crate::ops::chw(input)?;
        let (oh, ow) = shape.out_size(h, w);
        let (output, out_slice) = match extra.out {
            Some((t, off)) => (t, Some(off)),
            None => (self.act(&label, &[shape.cout, oh, ow])?, None),
        };
        self.convs.push(ConvNode {
            label: format!("pyramid.{label}"),
            layer: ConvLayer::load(self.ctx, self.model, prefix, &shape, (h, w), None)?,
            prologue: extra.prologue,
            input: input.clone(),
            residual: extra.residual,
            output: output.clone(),
            out_slice,
            hw_in: (h, w),
        });
        Ok(output)
    }

    /// Stem: conv3×3 s2 + BN + ReLU, depthwise 3×3 + BN + ReLU, 1×1 + BN.
    fn stem(&mut self, img: &Tensor) -> Result<Tensor> {
        let x = self.add(
            "conv0.0".into(),
            Conv2dShape::same(3, 32, 3, 2).act(Act::Relu),
            &format!("{CNN}.conv0.0"),
            img,
            Extra::default(),
        )?;
        let x = self.add(
            "conv0.3".into(),
            Conv2dShape::same(32, 32, 3, 1).groups(32).act(Act::Relu),
            &format!("{CNN}.conv0.3"),
            &x,
            Extra::default(),
        )?;
        self.add(
            "conv0.6".into(),
            Conv2dShape::same(32, 16, 1, 1),
            &format!("{CNN}.conv0.6"),
            &x,
            Extra::default(),
        )
    }

    /// The three stacks of inverted residual blocks (1×1 expand + ReLU,
    /// depthwise k×k + ReLU, 1×1 project, a residual where the shape
    /// allows); returns each stack's output (1/4, 1/8, 1/16).
    fn inverted_residuals(&mut self, mut x: Tensor) -> Result<[Tensor; 3]> {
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
                let m1 = self.add(
                    format!("{l}.expand"),
                    Conv2dShape::same(cin, mid, 1, 1).act(Act::Relu),
                    &format!("{p}.0"),
                    &x,
                    Extra::default(),
                )?;
                let m2 = self.add(
                    format!("{l}.dw"),
                    Conv2dShape::same(mid, mid, k, stride)
                        .groups(mid)
                        .act(Act::Relu),
                    &format!("{p}.3"),
                    &m1,
                    Extra::default(),
                )?;
                let res = (cin == out && stride == 1).then(|| x.clone());
                x = self.add(
                    format!("{l}.project"),
                    Conv2dShape::same(mid, out, 1, 1),
                    &format!("{p}.6"),
                    &m2,
                    Extra {
                        residual: res,
                        ..Extra::default()
                    },
                )?;
            }
            stage_out.push(x.clone());
        }
        Ok([
            stage_out[0].clone(),
            stage_out[1].clone(),
            stage_out[2].clone(),
        ])
    }

    /// FPN (pre-activation BN → ReLU → conv, the BN applied in the prologue)
    /// over the stack outputs `[c0, c1, c2]`, writing level i's `cha[i]`
    /// channels into `cats[i]` (level sizes `sizes`); returns the upsampling
    /// pairs (up2(c2) → u1, up2(t1) → u2).
    fn fpn(
        &mut self,
        [c0, c1, c2]: [Tensor; 3],
        cats: &[Tensor; 3],
        cha: [usize; 3],
        sizes: &[(usize, usize); 3],
    ) -> Result<[(Tensor, Tensor); 2]> {
        self.add(
            "out1".into(),
            Conv2dShape::same(80, cha[0], 1, 1),
            &format!("{CNN}.out1.2"),
            &c2,
            Extra {
                prologue: Some(self.bn("out1", 80)?),
                out: Some((cats[0].clone(), 0)),
                ..Extra::default()
            },
        )?;
        let u1 = self.act("up1", &[80, sizes[1].0, sizes[1].1])?;
        let t1 = self.add(
            "inner1".into(),
            Conv2dShape::same(40, 80, 1, 1),
            &format!("{CNN}.inner1.2"),
            &c1,
            Extra {
                prologue: Some(self.bn("inner1", 40)?),
                residual: Some(u1.clone()),
                ..Extra::default()
            },
        )?;
        self.add(
            "out2".into(),
            Conv2dShape::same(80, cha[1], 3, 1),
            &format!("{CNN}.out2.2"),
            &t1,
            Extra {
                prologue: Some(self.bn("out2", 80)?),
                out: Some((cats[1].clone(), 0)),
                ..Extra::default()
            },
        )?;
        let u2 = self.act("up2", &[80, sizes[2].0, sizes[2].1])?;
        let t2 = self.add(
            "inner2".into(),
            Conv2dShape::same(24, 80, 1, 1),
            &format!("{CNN}.inner2.2"),
            &c0,
            Extra {
                prologue: Some(self.bn("inner2", 24)?),
                residual: Some(u2.clone()),
                ..Extra::default()
            },
        )?;
        self.add(
            "out3".into(),
            Conv2dShape::same(80, cha[2], 3, 1),
            &format!("{CNN}.out3.2"),
            &t2,
            Extra {
                prologue: Some(self.bn("out3", 80)?),
                out: Some((cats[2].clone(), 0)),
                ..Extra::default()
            },
        )?;
        Ok([(c2, u1), (t1, u2)])
    }

    /// View embedders: 1×1 over [FPN feature, encoding] (no bias) per level;
    /// returns the features F_ℓ, coarse to fine.
    fn view_embedders(
        &mut self,
        levels: &[Level; 3],
        cats: &[Tensor; 3],
        cha: [usize; 3],
    ) -> Result<[Tensor; 3]> {
        let enc = view_encoding::CHANNELS;
        let mut features = Vec::new();
        for (i, l) in levels.iter().enumerate() {
            let name = l.name();
            let f = self.add(
                format!("view_embedder.{name}"),
                Conv2dShape::same(cha[i] + enc, cha[i], 1, 1),
                &format!("view_embedders.{name}.conv.0"),
                &cats[i],
                Extra::default(),
            )?;
            features.push(f);
        }
        features
            .try_into()
            .map_err(|_| crate::Error::invalid("pyramid", "three levels"))
    }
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
        let mut b = Builder {
            ctx,
            model,
            convs: Vec::new(),
        };
        let img = b.act("image", &[3, height, width])?;
        let x = b.stem(&img)?;
        let stage_out = b.inverted_residuals(x)?;
        let levels = [Level::Coarse, Level::Medium, Level::Fine];
        let cha = levels.map(|l| cfg.cha(l));
        let sizes = Level::feature_sizes(height, width);
        let enc = view_encoding::CHANNELS;
        let cats = [
            b.act("cat.coarse", &[cha[0] + enc, sizes[0].0, sizes[0].1])?,
            b.act("cat.medium", &[cha[1] + enc, sizes[1].0, sizes[1].1])?,
            b.act("cat.fine", &[cha[2] + enc, sizes[2].0, sizes[2].1])?,
        ];
        let ups = b.fpn(stage_out, &cats, cha, &sizes)?;
        let features = b.view_embedders(&levels, &cats, cha)?;
        Ok(FeaturePyramid {
            ctx: ctx.clone(),
            height,
            width,
            rgba: Tensor::new(ctx, "pyramid.rgba", &[height * width], DType::U32)?,
            norm: PixelNorm::of(cfg),
            img,
            convs: b.convs,
            ups,
            cats,
            mats: ParamBuffer::new(ctx, "pyramid.view_rays", 3 * 48)?,
            features,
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
                    resize::UP2.record(g, ctx, &format!("{}.up2", c.label), src, dst)?;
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
        self.set_image(rgb)?;
        self.set_pose(pose_c2w, k)?;
        let graph = match self.graph.take() {
            Some(g) => g,
            None => Graph::recorded(&self.ctx, "feature_pyramid", |g| self.record(g))?,
        };
        self.graph.insert(graph).run()
    }

    pub fn timings(&self) -> Result<Option<Vec<crate::vk::NodeTiming>>> {
        self.graph.as_ref().map_or(Ok(None), |g| g.timings())
    }
}
