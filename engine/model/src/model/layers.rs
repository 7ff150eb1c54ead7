//! The layer table: every parameterised module of the network, computed from a [`ModelConfig`].
//!
//! [`layers`] lists the modules in state-dict order (docs/design.md §8.3); [`expected_tensors`] turns
//! that list into the tensors a model file must hold. The converter walks the same list to map
//! state-dict entries, so the two can never disagree.

use serde::Serialize;

use super::config::{Level, ModelConfig};

/// BatchNorm epsilon of every BN in the network (PyTorch and torchsparse default).
pub const BN_EPS: f64 = 1e-5;

/// Channels of the MnasNet stages that feed the FPN (c0, c1, c2).
const MNAS_STAGE_CHANNELS: [usize; 3] = [24, 40, 80];

/// Hidden width of the cost-volume MLP.
pub const CV_MLP_HIDDEN: usize = 128;

/// Cost-volume resolution (rows, columns): the matching features are 1/8 of 640×480.
pub const CV_SIZE: (usize, usize) = (60, 80);

/// Channels of the view-direction encoding appended to each FPN level.
pub const VIEW_ENCODING_CHANNELS: usize = 27;

/// Child offsets of the 8-way upsampling (docs/design.md §6.7), in order.
pub const UPSAMPLE_OFFSETS: [[i32; 3]; 8] = [
    [0, 0, 0],
    [1, 0, 0],
    [0, 1, 0],
    [0, 0, 1],
    [1, 1, 0],
    [0, 1, 1],
    [1, 0, 1],
    [1, 1, 1],
];

/// The operation of a [`Layer`], with the dimensions of its PyTorch / torchsparse parameters.
#[derive(Clone, Debug, PartialEq, Serialize)]
#[serde(tag = "op", rename_all = "snake_case")]
pub enum LayerOp {
    /// `nn.Conv2d`: weight `[cout, cin/groups, kh, kw]`, optional bias `[cout]`.
    Conv2d {
        cout: usize,
        cin_per_group: usize,
        kh: usize,
        kw: usize,
        groups: usize,
        bias: bool,
    },
    /// `nn.Linear` (or an attention projection): weight `[out, inp]`, optional bias `[out]`.
    /// `weight` and `bias` are the parameter names (`weight`/`bias`, or `in_proj_weight`/...).
    Linear {
        out: usize,
        inp: usize,
        weight: &'static str,
        bias: Option<&'static str>,
    },
    /// torchsparse `Conv3d`: `kernel` `[volume, cin, cout]` (`[cin, cout]` when volume is 1), no bias.
    Sparse {
        volume: usize,
        cin: usize,
        cout: usize,
    },
    /// A BatchNorm that cannot be folded (BN → ReLU → conv): stored as `scale` / `shift`.
    BatchNorm { channels: usize },
    /// `nn.LayerNorm`: `weight` and `bias` `[channels]`.
    LayerNorm { channels: usize },
    /// A buffer the engine recomputes; the converter checks it against its formula.
    Derived(Derived),
}

/// One parameterised module.
#[derive(Clone, Debug, PartialEq, Serialize)]
pub struct Layer {
    /// Module path without the `cvrecon.` prefix, e.g. `cnns3d.coarse.stem.0`.
    /// For [`LayerOp::Derived`] this is the full entry name.
    pub name: String,
    /// What the module computes.
    pub op: LayerOp,
    /// Module path of the BatchNorm folded into this conv / sparse conv, if any.
    pub folded_bn: Option<String>,
}

impl Layer {
    /// Output channels of a conv, linear or sparse layer (the axis a BN folds into).
    pub fn out_channels(&self) -> Option<usize> {
        match self.op {
            LayerOp::Conv2d { cout, .. } | LayerOp::Sparse { cout, .. } => Some(cout),
            LayerOp::Linear { out, .. } => Some(out),
            _ => None,
        }
    }
}

/// A derived buffer of the state dict (docs/design.md §8.3a, §8.4).
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize)]
#[serde(rename_all = "snake_case")]
pub enum Derived {
    /// `upsampler.upsample_offsets` `[1, 8, 4]` int32: [`UPSAMPLE_OFFSETS`] with batch 0.
    UpsampleOffsets,
    /// `upsampler.upsample_mul` `[1, 1, 4]` int32: (2, 2, 2, 1).
    UpsampleMul,
    /// `matching_encoder.net.3.1.filt` `[64, 1, 4, 4]`: BlurPool filter a·aᵀ/64, a = [1, 3, 3, 1].
    BlurFilter,
    /// `cost_volume.linear_ramp_1d11` `[1, D, 1, 1]`: linspace(0, 1, D).
    LinearRamp,
    /// `cost_volume.backprojector.pix_coords_13N` `[1, 3, 4800]`: (x+0.5, y+0.5, 1) at n = 80y + x.
    PixCoords,
    /// `cost_volume.projector.eps` `[1, 1, 1]`: 1e-5.
    ProjectorEps,
}

/// Values of a derived buffer.
#[derive(Clone, Debug, PartialEq)]
pub enum DerivedValues {
    /// An integer buffer.
    Int(Vec<i64>),
    /// A float buffer.
    Float(Vec<f32>),
}

impl Derived {
    /// All derived buffers, in state-dict order.
    pub const ALL: [Derived; 6] = [
        Derived::UpsampleOffsets,
        Derived::UpsampleMul,
        Derived::BlurFilter,
        Derived::LinearRamp,
        Derived::PixCoords,
        Derived::ProjectorEps,
    ];

    /// State-dict entry name (without the `cvrecon.` prefix).
    pub fn name(self) -> &'static str {
        match self {
            Derived::UpsampleOffsets => "upsampler.upsample_offsets",
            Derived::UpsampleMul => "upsampler.upsample_mul",
            Derived::BlurFilter => "matching_encoder.net.3.1.filt",
            Derived::LinearRamp => "cost_volume.linear_ramp_1d11",
            Derived::PixCoords => "cost_volume.backprojector.pix_coords_13N",
            Derived::ProjectorEps => "cost_volume.projector.eps",
        }
    }

    /// State-dict shape.
    pub fn shape(self, config: &ModelConfig) -> Vec<usize> {
        match self {
            Derived::UpsampleOffsets => vec![1, 8, 4],
            Derived::UpsampleMul => vec![1, 1, 4],
            Derived::BlurFilter => vec![64, 1, 4, 4],
            Derived::LinearRamp => vec![1, config.depth_planes, 1, 1],
            Derived::PixCoords => vec![1, 3, CV_SIZE.0 * CV_SIZE.1],
            Derived::ProjectorEps => vec![1, 1, 1],
        }
    }

    /// Whether the buffer holds integers (int32 in the checkpoint).
    pub fn is_int(self) -> bool {
        matches!(self, Derived::UpsampleOffsets | Derived::UpsampleMul)
    }

    /// The formula, row-major in [`Derived::shape`] order.
    pub fn values(self, config: &ModelConfig) -> DerivedValues {
        match self {
            Derived::UpsampleOffsets => DerivedValues::Int(
                UPSAMPLE_OFFSETS
                    .iter()
                    .flat_map(|o| [o[0], o[1], o[2], 0].map(i64::from))
                    .collect(),
            ),
            Derived::UpsampleMul => DerivedValues::Int(vec![2, 2, 2, 1]),
            Derived::BlurFilter => {
                let a = [1.0f32, 3.0, 3.0, 1.0];
                let tap: Vec<f32> = a
                    .iter()
                    .flat_map(|y| a.iter().map(move |x| y * x / 64.0))
                    .collect();
                DerivedValues::Float(tap.repeat(64))
            }
            Derived::LinearRamp => DerivedValues::Float(linspace01(config.depth_planes)),
            Derived::PixCoords => {
                let (h, w) = CV_SIZE;
                let n = h * w;
                let mut v = vec![1.0f32; 3 * n];
                for y in 0..h {
                    for x in 0..w {
                        v[y * w + x] = x as f32 + 0.5;
                        v[n + y * w + x] = y as f32 + 0.5;
                    }
                }
                DerivedValues::Float(v)
            }
            Derived::ProjectorEps => DerivedValues::Float(vec![1e-5]),
        }
    }
}

/// `torch.linspace(0, 1, n)` in float32 (the same halves-from-both-ends evaluation).
fn linspace01(n: usize) -> Vec<f32> {
    if n < 2 {
        return vec![0.0; n];
    }
    let step = 1.0f32 / (n - 1) as f32;
    (0..n)
        .map(|i| {
            if i < n / 2 {
                i as f32 * step
            } else {
                1.0 - (n - 1 - i) as f32 * step
            }
        })
        .collect()
}

/// Role of a stored tensor, with the original (state-dict) dimensions where the layout changed.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize)]
#[serde(tag = "kind", rename_all = "snake_case")]
pub enum TensorKind {
    /// Conv2d weight, stored `[cin_per_group·kh·kw, cout]` = `weight.reshape(cout, -1).T`
    /// (rows in PyTorch's (ci, ky, kx) order). Folded BN scale is already applied.
    Conv2dWeight {
        cout: usize,
        cin_per_group: usize,
        kh: usize,
        kw: usize,
        groups: usize,
    },
    /// Linear weight, stored transposed `[inp, out]` (y = x·W + b).
    LinearWeight { out: usize, inp: usize },
    /// torchsparse kernel, stored unchanged `[volume, cin, cout]` (`[cin, cout]` for volume 1).
    SparseKernel {
        volume: usize,
        cin: usize,
        cout: usize,
    },
    /// Bias `[cout]`; for a folded conv it is `shift + bias·scale`.
    Bias,
    /// Unfolded BN scale γ/√(σ²+ε).
    BnScale,
    /// Unfolded BN shift β − μ·scale.
    BnShift,
    /// LayerNorm γ.
    NormWeight,
    /// LayerNorm β.
    NormBias,
}

impl TensorKind {
    /// The shape of the state-dict entry this tensor is made from (before any transpose).
    pub fn source_shape(&self, stored: &[usize]) -> Vec<usize> {
        match *self {
            TensorKind::Conv2dWeight {
                cout,
                cin_per_group,
                kh,
                kw,
                ..
            } => vec![cout, cin_per_group, kh, kw],
            TensorKind::LinearWeight { out, inp } => vec![out, inp],
            _ => stored.to_vec(),
        }
    }
}

/// One tensor a model file must contain.
#[derive(Clone, Debug, PartialEq, Eq, Serialize)]
pub struct TensorSpec {
    /// Name in the model file (state-dict key without the `cvrecon.` prefix, or a
    /// `<conv>.bias` / `<bn>.scale` / `<bn>.shift` made by the converter).
    pub name: String,
    /// Stored shape.
    pub shape: Vec<usize>,
    /// What the tensor is, with its original dimensions.
    pub kind: TensorKind,
}

impl TensorSpec {
    fn new(name: String, shape: Vec<usize>, kind: TensorKind) -> Self {
        TensorSpec { name, shape, kind }
    }

    /// Number of elements.
    pub fn numel(&self) -> usize {
        self.shape.iter().product()
    }
}

/// The tensors stored for `layer`, in order (weight first).
pub fn layer_tensors(layer: &Layer) -> Vec<TensorSpec> {
    let name = &layer.name;
    let folded = layer.folded_bn.is_some();
    let bias = |has: bool, n: usize| {
        (has || folded).then(|| TensorSpec::new(format!("{name}.bias"), vec![n], TensorKind::Bias))
    };
    match layer.op {
        LayerOp::Conv2d {
            cout,
            cin_per_group,
            kh,
            kw,
            groups,
            bias: has_bias,
        } => std::iter::once(TensorSpec::new(
            format!("{name}.weight"),
            vec![cin_per_group * kh * kw, cout],
            TensorKind::Conv2dWeight {
                cout,
                cin_per_group,
                kh,
                kw,
                groups,
            },
        ))
        .chain(bias(has_bias, cout))
        .collect(),
        LayerOp::Linear {
            out,
            inp,
            weight,
            bias: bias_name,
        } => {
            let mut v = vec![TensorSpec::new(
                format!("{name}.{weight}"),
                vec![inp, out],
                TensorKind::LinearWeight { out, inp },
            )];
            if let Some(b) = bias_name {
                v.push(TensorSpec::new(
                    format!("{name}.{b}"),
                    vec![out],
                    TensorKind::Bias,
                ));
            }
            v
        }
        LayerOp::Sparse { volume, cin, cout } => std::iter::once(TensorSpec::new(
            format!("{name}.kernel"),
            sparse_shape(volume, cin, cout),
            TensorKind::SparseKernel { volume, cin, cout },
        ))
        .chain(bias(false, cout))
        .collect(),
        LayerOp::BatchNorm { channels } => vec![
            TensorSpec::new(format!("{name}.scale"), vec![channels], TensorKind::BnScale),
            TensorSpec::new(format!("{name}.shift"), vec![channels], TensorKind::BnShift),
        ],
        LayerOp::LayerNorm { channels } => vec![
            TensorSpec::new(
                format!("{name}.weight"),
                vec![channels],
                TensorKind::NormWeight,
            ),
            TensorSpec::new(format!("{name}.bias"), vec![channels], TensorKind::NormBias),
        ],
        LayerOp::Derived(_) => Vec::new(),
    }
}

/// Shape of a torchsparse kernel.
pub fn sparse_shape(volume: usize, cin: usize, cout: usize) -> Vec<usize> {
    if volume == 1 {
        vec![cin, cout]
    } else {
        vec![volume, cin, cout]
    }
}

/// Every tensor of a model file for `config`, in layer order. The single source of truth for
/// both the converter and [`HostModel::load`](super::HostModel::load).
pub fn expected_tensors(config: &ModelConfig) -> Vec<TensorSpec> {
    layers(config).iter().flat_map(layer_tensors).collect()
}

/// A Conv2d description for [`Table::conv`].
struct Conv {
    cout: usize,
    cin_per_group: usize,
    k: usize,
    groups: usize,
    bias: bool,
}

impl Conv {
    /// Dense k×k conv without bias.
    fn dense(cout: usize, cin: usize, k: usize) -> Self {
        Conv {
            cout,
            cin_per_group: cin,
            k,
            groups: 1,
            bias: false,
        }
    }

    /// Depthwise k×k conv without bias.
    fn depthwise(channels: usize, k: usize) -> Self {
        Conv {
            cout: channels,
            cin_per_group: 1,
            k,
            groups: channels,
            bias: false,
        }
    }

    fn with_bias(mut self) -> Self {
        self.bias = true;
        self
    }

    fn groups(mut self, groups: usize) -> Self {
        self.groups = groups;
        self
    }
}

/// Collects layers with short constructors.
struct Table(Vec<Layer>);

impl Table {
    fn push(&mut self, name: impl Into<String>, op: LayerOp, bn: Option<String>) {
        self.0.push(Layer {
            name: name.into(),
            op,
            folded_bn: bn,
        });
    }

    fn conv(&mut self, name: String, conv: Conv, bn: Option<String>) {
        let op = LayerOp::Conv2d {
            cout: conv.cout,
            cin_per_group: conv.cin_per_group,
            kh: conv.k,
            kw: conv.k,
            groups: conv.groups,
            bias: conv.bias,
        };
        self.push(name, op, bn);
    }

    /// Conv2d followed by the foldable BN `<bn>`.
    fn conv_bn(&mut self, name: String, bn: String, conv: Conv) {
        self.conv(name, conv, Some(bn));
    }

    fn linear(&mut self, name: String, out: usize, inp: usize) {
        let op = LayerOp::Linear {
            out,
            inp,
            weight: "weight",
            bias: Some("bias"),
        };
        self.push(name, op, None);
    }

    fn layer_norm(&mut self, name: String, channels: usize) {
        self.push(name, LayerOp::LayerNorm { channels }, None);
    }

    fn derived(&mut self, d: Derived) {
        self.push(d.name(), LayerOp::Derived(d), None);
    }

    /// torchsparse conv followed by the foldable BN `<bn>`.
    fn sparse_bn(&mut self, name: String, bn: String, volume: usize, cin: usize, cout: usize) {
        self.push(name, LayerOp::Sparse { volume, cin, cout }, Some(bn));
    }

    /// torchsparse ResBlock(a → b): net.0/1, net.3/4 and, if a ≠ b, downsample.0/1.
    fn res_block(&mut self, p: &str, a: usize, b: usize) {
        self.sparse_bn(format!("{p}.net.0"), format!("{p}.net.1"), 27, a, b);
        self.sparse_bn(format!("{p}.net.3"), format!("{p}.net.4"), 27, b, b);
        if a != b {
            self.sparse_bn(
                format!("{p}.downsample.0"),
                format!("{p}.downsample.1"),
                1,
                a,
                b,
            );
        }
    }

    /// A (transposed) stride-2 conv block `<p>.net.{0,1}` with a 2×2×2 kernel.
    fn stride2(&mut self, p: &str, cin: usize, cout: usize) {
        self.sparse_bn(format!("{p}.net.0"), format!("{p}.net.1"), 8, cin, cout);
    }

    /// One SPVCNN (docs/design.md §6.6).
    fn spvcnn(&mut self, p: &str, cin: usize, b: usize) {
        let cs = [b, 2 * b, 4 * b, 3 * b, 3 * b];
        self.sparse_bn(format!("{p}.stem.0"), format!("{p}.stem.1"), 27, cin, cs[0]);
        self.stride2(&format!("{p}.stage1.0"), cs[0], cs[0]);
        self.res_block(&format!("{p}.stage1.1"), cs[0], cs[1]);
        self.res_block(&format!("{p}.stage1.2"), cs[1], cs[1]);
        self.stride2(&format!("{p}.stage2.0"), cs[1], cs[1]);
        self.res_block(&format!("{p}.stage2.1"), cs[1], cs[2]);
        self.res_block(&format!("{p}.stage2.2"), cs[2], cs[2]);
        self.stride2(&format!("{p}.up1.0"), cs[2], cs[3]);
        self.res_block(&format!("{p}.up1.1.0"), cs[3] + cs[1], cs[3]);
        self.res_block(&format!("{p}.up1.1.1"), cs[3], cs[3]);
        self.stride2(&format!("{p}.up2.0"), cs[3], cs[4]);
        self.res_block(&format!("{p}.up2.1.0"), cs[4] + cs[0], cs[4]);
        self.res_block(&format!("{p}.up2.1.1"), cs[4], cs[4]);
    }

    /// MnasNet inverted-residual block `<p>.layers.{0,1,3,4,6,7}`.
    fn inverted_residual(&mut self, p: &str, inp: usize, mid: usize, out: usize, k: usize) {
        let conv_bn = |t: &mut Self, conv: usize, c: Conv| {
            t.conv_bn(
                format!("{p}.layers.{conv}"),
                format!("{p}.layers.{}", conv + 1),
                c,
            );
        };
        conv_bn(self, 0, Conv::dense(mid, inp, 1));
        conv_bn(self, 3, Conv::depthwise(mid, k));
        conv_bn(self, 6, Conv::dense(out, mid, 1));
    }
}

/// Every parameterised module and derived buffer of the network, in state-dict order.
pub fn layers(config: &ModelConfig) -> Vec<Layer> {
    let mut t = Table(Vec::new());
    let [c0, c1, c2] = MNAS_STAGE_CHANNELS;
    let (d, c) = (config.depth_planes, config.cv_channels);

    // MnasNet-1.0 layers 0..10 (docs/design.md §3.2, §8.3c).
    let stem = [
        (0, Conv::dense(32, 3, 3)),
        (3, Conv::depthwise(32, 3)),
        (6, Conv::dense(16, 32, 1)),
    ];
    for (i, conv) in stem {
        t.conv_bn(
            format!("cnn2d.conv0.{i}"),
            format!("cnn2d.conv0.{}", i + 1),
            conv,
        );
    }
    let stacks = [
        ("cnn2d.conv0.8", 16, c0, 3, 3),
        ("cnn2d.conv1", c0, c1, 5, 3),
        ("cnn2d.conv2", c1, c2, 5, 6),
    ];
    for (stack, inp, out, k, expansion) in stacks {
        for block in 0..3 {
            let block_in = if block == 0 { inp } else { out };
            let mid = block_in * expansion;
            t.inverted_residual(&format!("{stack}.{block}"), block_in, mid, out, k);
        }
    }

    // FPN, pre-activation BN → ReLU → conv (docs/design.md §3.3): these BNs cannot be folded.
    let fpn = [
        ("cnn2d.inner1", c1, c2, 1),
        ("cnn2d.inner2", c0, c2, 1),
        ("cnn2d.out1", c2, config.cha(Level::Coarse), 1),
        ("cnn2d.out2", c2, config.cha(Level::Medium), 3),
        ("cnn2d.out3", c2, config.cha(Level::Fine), 3),
    ];
    for (p, cin, cout, k) in fpn {
        t.push(format!("{p}.0"), LayerOp::BatchNorm { channels: cin }, None);
        t.conv(format!("{p}.2"), Conv::dense(cout, cin, k), None);
    }

    t.derived(Derived::UpsampleOffsets);
    t.derived(Derived::UpsampleMul);

    // Matching encoder (docs/design.md §1).
    let me = "matching_encoder.net";
    t.conv_bn(format!("{me}.0"), format!("{me}.1"), Conv::dense(64, 3, 7));
    t.derived(Derived::BlurFilter);
    for block in 0..2 {
        let p = format!("{me}.4.{block}");
        t.conv_bn(
            format!("{p}.conv1"),
            format!("{p}.bn1"),
            Conv::dense(64, 64, 3),
        );
        t.conv_bn(
            format!("{p}.conv2"),
            format!("{p}.bn2"),
            Conv::dense(64, 64, 3),
        );
    }
    t.conv(format!("{me}.5"), Conv::dense(128, 64, 1).with_bias(), None);
    let f = config.matching_channels;
    t.conv(format!("{me}.8"), Conv::dense(f, 128, 3).with_bias(), None);

    // Cost volume (docs/design.md §2).
    t.derived(Derived::LinearRamp);
    t.derived(Derived::PixCoords);
    t.derived(Derived::ProjectorEps);
    let mlp = "cost_volume.mlp.net";
    t.linear(format!("{mlp}.0"), CV_MLP_HIDDEN, config.mlp_input_width());
    t.linear(format!("{mlp}.2"), CV_MLP_HIDDEN, CV_MLP_HIDDEN);
    t.linear(format!("{mlp}.4"), c, CV_MLP_HIDDEN);

    // Per-level 2D → 3D modules (docs/design.md §3.4, §4, §5).
    for level in Level::ALL {
        let (l, cha) = (level.name(), config.cha(level));
        let conv = Conv::dense(cha, cha + VIEW_ENCODING_CHANNELS, 1);
        t.conv(format!("view_embedders.{l}.conv.0"), conv, None);
    }
    for level in Level::ALL {
        let (l, cha) = (level.name(), config.cha(level));
        let p = format!("cv_global_encoder.{l}");
        t.conv_bn(
            format!("{p}.0"),
            format!("{p}.1"),
            Conv::dense(cha + d, d + cha, 3),
        );
    }
    for level in Level::ALL {
        let (l, cha) = (level.name(), config.cha(level));
        let conv = Conv::dense(c * d, cha + c, 3).groups(d).with_bias();
        t.conv(format!("unshared_conv.{l}"), conv, None);
    }
    for level in Level::ALL {
        let (l, cha) = (level.name(), config.cha(level));
        let p = format!("mv_fusion.{l}");
        t.linear(format!("{p}.depth_mlp"), cha, d + c + 1);
        t.linear(format!("{p}.proj_tsdf_mlp"), 1, cha);
        for i in 0..config.attn_layers {
            let q = format!("{p}.transformer.encoder_layers.{i}");
            t.layer_norm(format!("{q}.norm1"), cha);
            t.layer_norm(format!("{q}.norm2"), cha);
            let in_proj = LayerOp::Linear {
                out: 3 * cha,
                inp: cha,
                weight: "in_proj_weight",
                bias: Some("in_proj_bias"),
            };
            t.push(format!("{q}.attn"), in_proj, None);
            t.linear(format!("{q}.attn.out_proj"), cha, cha);
            t.linear(format!("{q}.mlp.fc1"), 2 * cha, cha);
            t.linear(format!("{q}.mlp.fc2"), cha, 2 * cha);
        }
    }
    for level in Level::ALL {
        t.layer_norm(format!("layer_norms.{level}"), config.cha(level));
    }

    // Sparse 3D UNets and output layers (docs/design.md §6).
    for level in Level::ALL {
        let cin = config.unet_out_channels(level);
        let op = LayerOp::Sparse {
            volume: 1,
            cin,
            cout: 1,
        };
        t.push(format!("output_layers.{level}"), op, None);
    }
    for level in Level::ALL {
        let p = format!("cnns3d.{level}");
        t.spvcnn(&p, config.unet_in_channels(level), config.base(level));
    }
    t.0
}
