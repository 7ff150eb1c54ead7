//! 2D convolution: dense, grouped and depthwise (shaders/conv2d.comp,
//! shaders/dwconv2d.comp), with padding zero/replicate/reflect (asymmetric
//! allowed), optional bias, a fused prologue (per-input-channel affine then
//! activation, for pre-activation BN → ReLU → conv and for InstanceNorm →
//! LeakyReLU → conv) and a fused epilogue `act(conv + bias + residual)`.
//! Folded-BN scale lives in the weights and its shift in the bias (the
//! converter folds them), so BN never takes a pass of its own.
//!
//! Inputs, outputs and residuals are `[C, H, W]` channel slices of possibly
//! larger tensors ([`Slice`]), so a concatenation is written in place by its
//! producers.
//!
//! # Kernels
//!
//! Dense and grouped convolutions have two kernels ([`Kernel`]):
//! conv2d.comp (generic: 4 pixels × 8 channels per invocation, weights
//! staged in shared memory) and conv2d_fast.comp (the fast path, any kernel
//! size, stride, padding mode, groups, prologue / epilogue and slices; needs
//! shaderInt64 and subgroups of ≥ 8). [`Kernel::Auto`] takes the fast path
//! from [`FAST_MIN_COUT`] output channels per group unless
//! `CVRECON_NO_FAST_CONV=1`. It covers a group's channels with 64-channel
//! tiles, a remainder of 17–32 with one 32-channel tile (`-DCO4`) and a
//! remainder of ≤ 16 with the generic kernel (`co_base` in the push block),
//! since the fast kernel's cost per tile hardly shrinks with its channels.
//!
//! Why this design (lavapipe: Mesa llvmpipe, 8-lane AVX2 subgroups): every
//! buffer or shared-memory load is a per-lane loop per component, and once
//! loads were cut the limit was the FMAs: a 64-vec4 register tile does not
//! fit the 16 AVX registers, so every FMA also loaded and stored its
//! accumulator. The fast kernel therefore (1) chains 4 K elements into each
//! accumulator per loop iteration (4 FMAs per spill), (2) has each lane load
//! only data no other lane loads (the input of 4 of the workgroup's 32
//! pixels, its own 8 weights as two 64-bit words) and hands the inputs
//! around with 8 subgroup broadcasts, and (3) uses no shared memory and no
//! barriers. It runs the RCCV and matching-encoder shapes 2.2–3.3× faster
//! than the generic kernel; below 24 channels per group the generic kernel
//! is faster and stays. Measurements, and the designs tried and dropped
//! (shared-memory im2col, 32-channel tiles): docs/perf-log.md, "Dense
//! convolution kernels".
//!
//! Pixel quads (`QUAD` specialisation, `CVRECON_NO_CONV_QUADS=1` turns it
//! off): where `hout·wout % 4 == 0` the epilogue writes (and reads the
//! residual) 4 pixels of a channel per 64-bit access, and a 1×1 stride-1
//! conv reads a lane's 4 pixels with one; the epilogue's bias / residual /
//! activation choice is specialised too (`EPI`), since llvmpipe pays for
//! branches on push-constant values (both measured faster, same log).
//! The subgroup broadcasts are the kernel's largest remaining cost.

use super::registry::{self, OpShader};
use super::{check_storage_in, pipeline_in};
use crate::error::{Error, Result};
use crate::vk::StorageMode;
use crate::vk::{Binding, Bound, Context, DType, Dispatch, Graph, Named, SpecValue, Tensor};
use std::sync::Arc;

#[derive(Clone, Copy, Debug, PartialEq)]
pub enum Padding {
    Zeros,
    Replicate,
    Reflect,
}

#[derive(Clone, Copy, Debug, PartialEq)]
pub enum Act {
    None,
    Relu,
    Leaky(f32),
}

impl Act {
    pub(crate) fn code(self) -> (u32, f32) {
        match self {
            Act::None => (0, 0.0),
            Act::Relu => (1, 0.0),
            Act::Leaky(s) => (2, s),
        }
    }
    pub fn apply(self, v: f32) -> f32 {
        match self {
            Act::None => v,
            Act::Relu => v.max(0.0),
            Act::Leaky(s) => {
                if v >= 0.0 {
                    v
                } else {
                    v * s
                }
            }
        }
    }
}

/// Shape of a convolution.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Conv2dShape {
    pub cin: usize,
    pub cout: usize,
    pub kh: usize,
    pub kw: usize,
    pub stride: usize,
    /// (top, left, bottom, right)
    pub pad: [usize; 4],
    pub groups: usize,
    pub padding: Padding,
    pub act: Act,
}

impl Conv2dShape {
    /// A k×k conv with symmetric padding k/2 (PyTorch `padding=k//2`).
    pub fn same(cin: usize, cout: usize, k: usize, stride: usize) -> Conv2dShape {
        Conv2dShape {
            cin,
            cout,
            kh: k,
            kw: k,
            stride,
            pad: [k / 2; 4],
            groups: 1,
            padding: Padding::Zeros,
            act: Act::None,
        }
    }
    pub fn groups(mut self, g: usize) -> Self {
        self.groups = g;
        self
    }
    pub fn act(mut self, a: Act) -> Self {
        self.act = a;
        self
    }
    pub fn padding(mut self, p: Padding) -> Self {
        self.padding = p;
        self
    }
    pub fn pad(mut self, pad: [usize; 4]) -> Self {
        self.pad = pad;
        self
    }
    /// Output (H, W) for an input of (H, W).
    pub fn out_size(&self, h: usize, w: usize) -> (usize, usize) {
        let oh = (h + self.pad[0] + self.pad[2]).saturating_sub(self.kh) / self.stride + 1;
        let ow = (w + self.pad[1] + self.pad[3]).saturating_sub(self.kw) / self.stride + 1;
        (oh, ow)
    }
    /// Rows of the stored weight matrix `[K, cout]`.
    pub fn k_rows(&self) -> usize {
        self.cin / self.groups * self.kh * self.kw
    }
    /// Multiply-adds ×2 for an input of (H, W) (BASELINES.md's FLOP rule).
    pub fn flops(&self, h: usize, w: usize) -> u64 {
        let (oh, ow) = self.out_size(h, w);
        2 * (self.cout * self.k_rows() * oh * ow) as u64
    }
    fn depthwise(&self) -> bool {
        self.groups == self.cin && self.groups == self.cout && self.groups > 1
    }
}

/// A channel slice `[offset, offset + channels)` of a `[C_total, H, W]` tensor.
#[derive(Clone, Copy)]
pub struct Slice<'a> {
    pub tensor: &'a Tensor,
    pub offset: usize,
    pub channels: usize,
    pub h: usize,
    pub w: usize,
}

impl<'a> Slice<'a> {
    /// The whole `[C, H, W]` tensor.
    pub fn all(t: &'a Tensor) -> Result<Slice<'a>> {
        let (c, h, w) = super::chw(t)?;
        Ok(Slice {
            tensor: t,
            offset: 0,
            channels: c,
            h,
            w,
        })
    }
    /// Channels `[offset, offset + channels)` of a `[C, H, W]` tensor.
    pub fn channels(t: &'a Tensor, offset: usize, channels: usize) -> Result<Slice<'a>> {
        let s = Self::all(t)?;
        if offset + channels > s.channels {
            return Err(Error::tensor(
                t.name(),
                format!(
                    "channel slice {offset}..{} outside {} channels",
                    offset + channels,
                    s.channels
                ),
            ));
        }
        Ok(Slice {
            offset,
            channels,
            ..s
        })
    }
}

/// Weights on the device: `[K, cout]` in storage dtype, optional f32 bias,
/// and optionally the same weights again as uniform-buffer blocks for the
/// fast kernel ([`UniformWeights`]).
pub struct Conv2dWeights {
    pub weight: Tensor,
    pub bias: Option<Tensor>,
    pub blocks: Option<UniformWeights>,
}

/// Groups of one conv2d_fast.comp dispatch with uniform-buffer weights
/// (`UBO_GROUPS` in the shader: a stage has at most 15 uniform buffers).
const UBO_GROUPS: usize = 12;

/// The weights of a grouped convolution as uniform-buffer blocks for
/// conv2d_fast.comp's WEIGHTS_UBO build: each fast part of the fast plan
/// split into runs of channel tiles, and for each run and group the
/// `[K][cols]` block of its columns (zero past `cout_g`), at most
/// maxUniformBufferRange bytes, so one uniform descriptor covers what a
/// workgroup reads. llvmpipe gathers lane-varying uniform loads
/// branch-free, where a storage-buffer load loops over the lanes (measured
/// in the shader's notes).
pub struct UniformWeights {
    tensor: Tensor,
    /// Per part of the fast plan, its runs (none for a generic part).
    runs: Vec<Vec<BlockRun>>,
    /// What the blocks were built for: (K, cout, groups, kernel taps).
    built_for: (usize, usize, usize, usize),
}

/// `tiles` channel tiles from channel `co_base` of every group; group g's
/// block is `bytes` long at byte `base + g · stride` of the tensor.
#[derive(Clone, Debug, PartialEq)]
struct BlockRun {
    co_base: usize,
    tiles: usize,
    base: u64,
    stride: u64,
    bytes: u64,
}

impl UniformWeights {
    /// Blocks of `weight` (`[K][cout]` f32, the converter's layout) for the
    /// fast plan of `s`, in `dtype`: each fast part split into runs of tiles
    /// whose block fits maxUniformBufferRange. `None` where uniform weights
    /// are off (`CVRECON_NO_UNIFORM_WEIGHTS=1`, a device without the fast
    /// path), the weight columns are not whole quads (`cout`, `cout_g`
    /// multiples of 4, which the kernel's quad weight loads need) or one
    /// channel tile's block alone exceeds the range.
    ///
    /// Measured on the 64×7 RCCV Winograd GEMMs (`cvrecon bench --seeded
    /// 64x7 --stage rccv`, 5 alternating runs, the fastest of each, 2-core
    /// llvmpipe): all six GEMMs 162.3 → 150.6 ms (fine encoder, K = 88:
    /// 34.4 → 30.6; fine unshared, K = 24: 63.0 → 60.5).
    pub fn build(
        ctx: &Arc<Context>,
        name: &str,
        s: &Conv2dShape,
        weight: &[f32],
        dtype: DType,
    ) -> Result<Option<UniformWeights>> {
        if !ctx.policy().uniform_weights.on || s.groups == 0 {
            return Ok(None);
        }
        let (k, cout) = (s.k_rows(), s.cout);
        if weight.len() != k * cout {
            return Err(Error::tensor(
                name,
                format!("weight has {} values, expected [{k}, {cout}]", weight.len()),
            ));
        }
        let cout_g = cout / s.groups;
        if cout % 4 != 0 || cout_g % 4 != 0 {
            return Ok(None);
        }
        let info = ctx.info();
        let range = info.limits.max_uniform_buffer_range.min(65536) as u64;
        let align = info.limits.min_uniform_buffer_offset_alignment.max(16);
        let esize = dtype.size();
        let block_bytes = |cols: usize| ((k * cols * esize) as u64).next_multiple_of(16);
        let plan = fast_plan(cout_g, generic_ok(s));
        let mut runs = Vec::new();
        let mut next = 0u64;
        for part in &plan {
            let mut part_runs = Vec::new();
            if let Part::Fast(_) = part.kind {
                let tile = part.kind.channels();
                let per = (range / block_bytes(tile)) as usize;
                if per == 0 {
                    return Ok(None);
                }
                for t0 in (0..part.tiles).step_by(per) {
                    let tiles = per.min(part.tiles - t0);
                    let bytes = block_bytes(tiles * tile);
                    let stride = bytes.next_multiple_of(align);
                    part_runs.push(BlockRun {
                        co_base: part.co_base + t0 * tile,
                        tiles,
                        base: next,
                        stride,
                        bytes,
                    });
                    next += stride * s.groups as u64;
                }
            }
            runs.push(part_runs);
        }
        let mut data = vec![0f32; next as usize / esize];
        for (part, part_runs) in plan.iter().zip(&runs) {
            let tile = part.kind.channels();
            for r in part_runs {
                let cols = r.tiles * tile;
                for gi in 0..s.groups {
                    let base = (r.base + gi as u64 * r.stride) as usize / esize;
                    for row in 0..k {
                        for c in 0..cols.min(cout_g.saturating_sub(r.co_base)) {
                            data[base + row * cols + c] =
                                weight[row * cout + gi * cout_g + r.co_base + c];
                        }
                    }
                }
            }
        }
        if data.is_empty() {
            return Ok(None);
        }
        let tensor = Tensor::from_f32(
            ctx,
            &format!("{name}.uniform_blocks"),
            &[data.len()],
            dtype,
            &data,
        )?;
        Ok(Some(UniformWeights {
            tensor,
            runs,
            built_for: (k, cout, s.groups, s.kh * s.kw),
        }))
    }

    /// Device bytes of the blocks.
    pub fn bytes(&self) -> u64 {
        self.tensor.bytes()
    }

    /// Dispatches [`record`] runs for these blocks (runs of tiles ×
    /// chunks of groups).
    pub fn dispatch_count(&self) -> usize {
        let groups = self.built_for.2;
        self.runs.iter().map(Vec::len).sum::<usize>() * groups.div_ceil(UBO_GROUPS)
    }

    /// An error unless these blocks were built for `s`.
    fn check(&self, label: &str, s: &Conv2dShape) -> Result<()> {
        let (k, cout, groups, taps) = self.built_for;
        let want = (s.k_rows(), s.cout, s.groups);
        if (k, cout, groups) != want || taps != s.kh * s.kw {
            return Err(Error::Graph {
                graph: "conv2d".into(),
                node: format!("{label} (weight)"),
                reason: format!(
                    "uniform weight blocks built for (K, cout, groups) = {:?} and {taps} taps, \
                     the conv has {want:?} and {} taps",
                    (k, cout, groups),
                    s.kh * s.kw
                ),
            });
        }
        Ok(())
    }
}

/// Per-input-channel affine `[scale(cin) | shift(cin)]` (f32) then `act`.
pub struct Prologue {
    pub affine: Tensor,
    pub act: Act,
}

#[repr(C)]
#[derive(Clone, Copy, Debug, Default, bytemuck::Pod, bytemuck::Zeroable)]
pub struct ConvPush {
    pub cin_g: u32,
    pub hin: u32,
    pub win: u32,
    pub in_coff: u32,
    pub cout_g: u32,
    pub hout: u32,
    pub wout: u32,
    pub out_coff: u32,
    pub res_coff: u32,
    pub kh: u32,
    pub kw: u32,
    pub stride: u32,
    pub pad_t: u32,
    pub pad_l: u32,
    pub pad_mode: u32,
    pub act: u32,
    pub pro_act: u32,
    pub flags: u32,
    pub groups: u32,
    pub cout_total_w: u32,
    pub slope: f32,
    pub pro_slope: f32,
    /// Input channels per shared-memory stage of conv2d.comp.
    pub cb: u32,
    /// First output channel (in the group) of a conv2d_fast.comp dispatch.
    pub co_base: u32,
    /// First group of a conv2d_fast.comp dispatch.
    pub g0: u32,
    /// conv2d_fast.comp with uniform weights: columns of a weight block.
    pub blk_cols: u32,
}
const _: () = assert!(std::mem::size_of::<ConvPush>() == 104);

/// FP16 storage rounds inputs, weights and the output (f32 accumulation):
/// relative to the output RMS the error stays below ~4e-3 max / 1e-3 mean
/// for K up to a few thousand; FP32 storage is ~1e-6.
pub const TOLERANCE_F16: (f64, f64) = (1e-2, 2e-3);
pub const TOLERANCE_F32: (f64, f64) = (1e-4, 1e-5);

const F_BIAS: u32 = 1;
const F_RESIDUAL: u32 = 2;
const F_PROLOGUE: u32 = 4;
/// Floats of conv2d.comp's shared weight tile (`WS_MAX`).
const WS_MAX: u32 = 6144;
/// Output pixels per invocation of conv2d.comp (pix + 64·j, j < 4).
const PIXELS_PER_INVOCATION: u64 = 4;

/// Output channels per workgroup (spec constant 0), unless the policy
/// forces a value (`CVRECON_CONV_TC`, tuning).
fn tile_channels(ctx: &Context, default: u32) -> u32 {
    ctx.policy().conv_tile_channels.unwrap_or(default)
}

/// Which kernel runs a dense or grouped (not depthwise) convolution.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Kernel {
    /// conv2d_fast.comp where it pays ([`Kernel::Fast`]'s conditions and at
    /// least [`FAST_MIN_COUT`] output channels per group), unless
    /// `CVRECON_NO_FAST_CONV=1`; conv2d.comp otherwise.
    Auto,
    /// conv2d.comp, the generic kernel.
    Generic,
    /// conv2d_fast.comp (any kernel size, stride, padding, groups; needs
    /// shaderInt64, else [`record`] fails).
    Fast,
}

/// Output channels per group below which [`Kernel::Auto`] keeps the generic
/// kernel (measured: 1×1 32→16 ran slower on the fast path, 72→24 faster).
pub const FAST_MIN_COUT: usize = 24;
/// Output pixels per workgroup of conv2d_fast.comp.
const FAST_PIXELS: u64 = 32;

/// Which kernel runs one channel range of a fast-path convolution.
#[derive(Clone, Copy, Debug, PartialEq)]
enum Part {
    /// conv2d_fast.comp with `nh` (1–3) channel quads per lane: tiles of
    /// 32·nh channels (CONV2D_FAST_N32, CONV2D_FAST, CONV2D_FAST_N96).
    Fast(usize),
    /// conv2d.comp, 8-channel tiles.
    Generic,
}

impl Part {
    fn channels(self) -> usize {
        match self {
            Part::Fast(nh) => 32 * nh,
            Part::Generic => 8,
        }
    }
    /// Relative cost of one tile (a 32-pixel workgroup), measured on the
    /// 64×7 RCCV Winograd GEMMs (`cvrecon bench --seeded 64x7`, 2-core
    /// llvmpipe): an nh = 1 tile takes 0.76 of an nh = 2 tile (the fine
    /// encoder's 24-channel remainder next to its first 64), nh = 3 1.43
    /// (the whole 88-channel encoder: 33 ms instead of 23 + 17.5); an nh = 4
    /// build measured 1.93 (fine unshared conv, K = 24), no better per
    /// channel than nh = 2, so there is none. A generic 8-channel tile is
    /// cheap (72 = 64 + 8 runs 64 fast + 8 generic, not 96 fast).
    fn cost(self) -> f64 {
        match self {
            Part::Fast(1) => 0.76,
            Part::Fast(2) => 1.0,
            Part::Fast(_) => 1.43,
            Part::Generic => 0.2,
        }
    }
}

/// One dispatch of a fast-path convolution: `tiles` channel tiles of `kind`
/// from channel `co_base` of the group.
#[derive(Clone, Copy, Debug, PartialEq)]
struct FastPart {
    kind: Part,
    co_base: usize,
    tiles: usize,
}

/// The cheapest dispatches (by [`Part::cost`]) covering `cout_g` channels:
/// fast tiles of 32–96 channels, the generic kernel's 8-channel tiles
/// only for a last remainder of at most 16 (and only when `generic_ok`).
fn fast_plan(cout_g: usize, generic_ok: bool) -> Vec<FastPart> {
    // best[r]: the cheapest tiles covering r channels (the first tile chosen).
    let mut best: Vec<(f64, Option<Part>)> = vec![(0.0, None); cout_g + 1];
    for r in 1..=cout_g {
        let mut pick = (f64::INFINITY, None);
        if generic_ok && r <= 16 {
            pick = (
                Part::Generic.cost() * r.div_ceil(8) as f64,
                Some(Part::Generic),
            );
        }
        for nh in 1..=3 {
            let part = Part::Fast(nh);
            let c = part.cost() + best[r.saturating_sub(part.channels())].0;
            if c < pick.0 - 1e-9 {
                pick = (c, Some(part));
            }
        }
        best[r] = pick;
    }
    let mut parts: Vec<FastPart> = Vec::new();
    let (mut r, mut co) = (cout_g, 0);
    while let Some(kind) = best[r].1 {
        let tiles = match kind {
            Part::Generic => r.div_ceil(8),
            Part::Fast(_) => 1,
        };
        match parts.last_mut() {
            Some(last) if last.kind == kind => last.tiles += tiles,
            _ => parts.push(FastPart {
                kind,
                co_base: co,
                tiles,
            }),
        }
        co += tiles * kind.channels();
        r = r.saturating_sub(tiles * kind.channels());
    }
    parts
}

/// Whether the device can run conv2d_fast.comp (the policy's
/// `fast_conv_supported`: 8-lane subgroups with ballot; its words are
/// 64-bit or 32-bit pairs by the policy's `conv_words64`). [`Kernel::Auto`]
/// also follows the policy's `fast_conv` switch.
pub fn fast_available(ctx: &Context) -> bool {
    ctx.policy().fast_conv_supported
}

/// A convolution's tensors: `output = act(conv(prologue(input)) + bias + residual)`.
#[derive(Clone, Copy)]
pub struct Io<'a> {
    pub input: Slice<'a>,
    pub prologue: Option<&'a Prologue>,
    pub residual: Option<Slice<'a>>,
    pub output: Slice<'a>,
    /// The storage mode whose dtype every tensor must have; None: the
    /// engine's ([`Context::storage`]). An FP16 engine runs f32
    /// intermediates with `Some(StorageMode::F32)` ([`Io::in_storage`]).
    storage: Option<StorageMode>,
}

impl<'a> Io<'a> {
    /// `input` → `output`, no prologue, no residual.
    pub fn new(input: Slice<'a>, output: Slice<'a>) -> Io<'a> {
        Io {
            input,
            prologue: None,
            residual: None,
            output,
            storage: None,
        }
    }
    /// The tensors in storage mode `mode` instead of the engine's.
    pub(crate) fn in_storage(mut self, mode: StorageMode) -> Self {
        self.storage = Some(mode);
        self
    }
    pub fn prologue(mut self, p: Option<&'a Prologue>) -> Self {
        self.prologue = p;
        self
    }
    pub fn residual(mut self, r: Option<Slice<'a>>) -> Self {
        self.residual = r;
        self
    }
    /// The residual's tensor, or the input where there is none.
    fn residual_tensor(&self) -> &'a Tensor {
        self.residual.map(|r| r.tensor).unwrap_or(self.input.tensor)
    }
    /// The bindings of conv2d.comp and dwconv2d.comp (shaders/conv_common.glsl).
    /// Unused optional bindings alias the input (read-only, never read).
    fn bindings(&self, weights: &Conv2dWeights) -> [(&'static str, Bound); 6] {
        let bias = weights.bias.as_ref().unwrap_or(self.input.tensor);
        let pro = self
            .prologue
            .map(|p| &p.affine)
            .unwrap_or(self.input.tensor);
        [
            ("In", self.input.tensor.into()),
            ("Wt", (&weights.weight).into()),
            ("Bias", bias.into()),
            ("Pro", pro.into()),
            ("Res", self.residual_tensor().into()),
            ("Out", self.output.tensor.into()),
        ]
    }
}

/// Records the convolution `output = act(conv(prologue(input)) + bias + residual)`
/// with `kernel` ([`Kernel::Auto`]: the device policy's choice), on the
/// kernels of the tensors' storage mode ([`Io::in_storage`]).
pub fn record(
    g: &mut Graph,
    ctx: &Arc<Context>,
    label: &str,
    s: &Conv2dShape,
    weights: &Conv2dWeights,
    io: Io<'_>,
    kernel: Kernel,
) -> Result<()> {
    let mode = io.storage.unwrap_or(ctx.storage());
    let out = check_io(mode, label, s, weights, &io)?;
    let rec = Recording {
        ctx,
        mode,
        label,
        s,
        weights,
        io,
        push: conv_push(s, weights, &io, out),
        bindings: io.bindings(weights),
        pixels: (out.0 * out.1) as u64,
    };
    if s.depthwise() {
        rec.record_depthwise(g)
    } else if use_fast(ctx, s, kernel).map_err(|r| node_error(label, "kernel", r))? {
        rec.record_fast(g)
    } else {
        rec.record_generic_from(g, label, rec.push, 0)
    }
}

/// The error of convolution `label` about its `what` (shape, input, ...).
fn node_error(label: &str, what: &str, reason: String) -> Error {
    Error::Graph {
        graph: "conv2d".into(),
        node: format!("{label} ({what})"),
        reason,
    }
}

/// Checks the tensors of `io` and `weights` against `s` and storage mode
/// `mode`; returns the output size (H, W).
fn check_io(
    mode: StorageMode,
    label: &str,
    s: &Conv2dShape,
    weights: &Conv2dWeights,
    io: &Io<'_>,
) -> Result<(usize, usize)> {
    let (input, output) = (io.input, io.output);
    let bad = |what: &str, reason: String| node_error(label, what, reason);
    check_storage_in(mode, input.tensor)?;
    check_storage_in(mode, output.tensor)?;
    check_storage_in(mode, &weights.weight)?;
    if s.groups == 0 || s.cin % s.groups != 0 || s.cout % s.groups != 0 || s.stride == 0 {
        return Err(bad(
            "shape",
            format!("{s:?}: channels must divide by groups"),
        ));
    }
    if input.channels != s.cin {
        return Err(bad(
            "input",
            format!("{} channels, conv expects {}", input.channels, s.cin),
        ));
    }
    let (oh, ow) = s.out_size(input.h, input.w);
    if output.channels != s.cout || output.h != oh || output.w != ow {
        return Err(bad(
            "output",
            format!(
                "[{}, {}, {}] given, conv produces [{}, {oh}, {ow}]",
                output.channels, output.h, output.w, s.cout
            ),
        ));
    }
    if weights.weight.shape() != [s.k_rows(), s.cout] {
        return Err(bad(
            "weight",
            format!(
                "shape {:?}, expected [{}, {}]",
                weights.weight.shape(),
                s.k_rows(),
                s.cout
            ),
        ));
    }
    if let Some(b) = &weights.bias {
        if b.dtype() != DType::F32 || b.numel() != s.cout {
            return Err(bad("bias", format!("needs {} f32 values", s.cout)));
        }
    }
    if let Some(pr) = io.prologue {
        if pr.affine.dtype() != DType::F32 || pr.affine.numel() != 2 * s.cin {
            return Err(bad("prologue", format!("needs 2×{} f32 values", s.cin)));
        }
    }
    if let Some(r) = &io.residual {
        check_storage_in(mode, r.tensor)?;
        if r.channels != s.cout || r.h != oh || r.w != ow {
            return Err(bad("residual", "must match the output shape".into()));
        }
    }
    Ok((oh, ow))
}

/// The push constants of convolution `s` over `io` with output size
/// `(oh, ow)`; the per-dispatch fields (`cb`, `co_base`, `g0`, `blk_cols`)
/// start at 0.
fn conv_push(
    s: &Conv2dShape,
    weights: &Conv2dWeights,
    io: &Io<'_>,
    (oh, ow): (usize, usize),
) -> ConvPush {
    let (input, output, prologue, residual) = (io.input, io.output, io.prologue, io.residual);
    let (act, slope) = s.act.code();
    let (pro_act, pro_slope) = prologue.map(|p| p.act.code()).unwrap_or((0, 0.0));
    let mut flags = 0;
    if weights.bias.is_some() {
        flags |= F_BIAS;
    }
    if residual.is_some() {
        flags |= F_RESIDUAL;
    }
    if prologue.is_some() {
        flags |= F_PROLOGUE;
    }
    ConvPush {
        cin_g: (s.cin / s.groups) as u32,
        hin: input.h as u32,
        win: input.w as u32,
        in_coff: input.offset as u32,
        cout_g: (s.cout / s.groups) as u32,
        hout: oh as u32,
        wout: ow as u32,
        out_coff: output.offset as u32,
        res_coff: residual.map(|r| r.offset as u32).unwrap_or(0),
        kh: s.kh as u32,
        kw: s.kw as u32,
        stride: s.stride as u32,
        pad_t: s.pad[0] as u32,
        pad_l: s.pad[1] as u32,
        pad_mode: match s.padding {
            Padding::Zeros => 0,
            Padding::Replicate => 1,
            Padding::Reflect => 2,
        },
        act,
        pro_act,
        flags,
        groups: s.groups as u32,
        cout_total_w: s.cout as u32,
        slope,
        pro_slope,
        cb: 0,
        co_base: 0,
        g0: 0,
        blk_cols: 0,
    }
}

/// One checked convolution being recorded: what the dispatches of every
/// kernel share.
struct Recording<'a> {
    ctx: &'a Arc<Context>,
    mode: StorageMode,
    label: &'a str,
    s: &'a Conv2dShape,
    weights: &'a Conv2dWeights,
    io: Io<'a>,
    /// The push constants with the per-dispatch fields at 0.
    push: ConvPush,
    /// [`Io::bindings`].
    bindings: [(&'static str, Bound); 6],
    /// Output pixels (hout · wout).
    pixels: u64,
}

impl Recording<'_> {
    /// Output channels per group.
    fn cout_g(&self) -> usize {
        self.s.cout / self.s.groups
    }

    /// Spec constant 1: the padding mode.
    fn pad_spec(&self) -> SpecValue {
        SpecValue::U32(self.push.pad_mode)
    }

    /// Spec constant 2: 1 + the prologue's activation, 0 without a prologue.
    fn pro_spec(&self) -> SpecValue {
        SpecValue::U32(if self.io.prologue.is_some() {
            1 + self.push.pro_act
        } else {
            0
        })
    }

    /// dwconv2d.comp (kernels up to 7×7).
    fn record_depthwise(&self, g: &mut Graph) -> Result<()> {
        let s = self.s;
        if s.kh * s.kw > 49 {
            return Err(node_error(
                self.label,
                "shape",
                "depthwise kernels are limited to 7×7".into(),
            ));
        }
        let tc = tile_channels(self.ctx, 8);
        let spec = [
            (0, SpecValue::U32(tc)),
            (1, self.pad_spec()),
            (2, self.pro_spec()),
        ];
        let p = pipeline_in::<ConvPush>(self.ctx, self.mode, &registry::DWCONV2D, &spec)?;
        let wg = u64::from(p.workgroup_size()[0]);
        let gx = self.pixels.div_ceil(wg) as u32;
        let gy = s.cout.div_ceil(tc as usize) as u32;
        g.dispatch(
            self.label,
            &p,
            &self.bindings,
            &self.push,
            Dispatch::Fixed([gx, gy, 1]),
        )?;
        Ok(())
    }

    /// conv2d.comp as node `name` over output channels `[co_base, cout_g)`
    /// of every group (`push.co_base` must be `co_base`).
    fn record_generic_from(
        &self,
        g: &mut Graph,
        name: &str,
        push: ConvPush,
        co_base: usize,
    ) -> Result<()> {
        let range = GenericRange {
            channels: self.cout_g() - co_base,
            pixels: self.pixels,
        };
        let gspec = [(1, self.pad_spec()), (2, self.pro_spec())];
        record_generic(
            g,
            self.ctx,
            self.mode,
            name,
            self.s,
            &self.bindings,
            push,
            range,
            gspec,
        )
    }

    /// conv2d_fast.comp over the fast plan of each group's channels (fast
    /// tiles with storage-buffer or uniform-block weights, the generic
    /// kernel for a last remainder).
    fn record_fast(&self, g: &mut Graph) -> Result<()> {
        let mut pass = FastPass {
            rec: self,
            spec: self.fast_spec(),
            gx: self.pixels.div_ceil(FAST_PIXELS) as u32,
            push: self.push,
            names: NodeNames {
                label: self.label,
                n: 0,
            },
        };
        if let Some(blocks) = &self.weights.blocks {
            blocks.check(self.label, self.s)?;
        }
        for (i, part) in fast_plan(self.cout_g(), generic_ok(self.s))
            .into_iter()
            .enumerate()
        {
            pass.record_part(g, i, part)?;
        }
        Ok(())
    }

    /// Spec constants 1–5 of conv2d_fast.comp: padding, prologue, quad
    /// weight columns, quad pixel accesses and the epilogue.
    fn fast_spec(&self) -> [(u32, SpecValue); 5] {
        let s = self.s;
        // Weight columns aligned to quads: conv2d_fast.comp reads them
        // through binding `Wq` (the same tensor), a quad per access (64-bit in
        // FP16, u64vec2 in FP32).
        let wvec = s.cout % 4 == 0 && self.cout_g() % 4 == 0;
        // Quad accesses of 4 consecutive pixels (conv2d_fast.comp QUAD):
        // bit 0 the input of a 1x1 stride-1 unpadded conv, bit 1 the epilogue.
        let quads = self.ctx.policy().conv_quads && self.pixels % 4 == 0;
        let pointwise = s.kh == 1 && s.kw == 1 && s.stride == 1 && s.pad == [0; 4];
        let quad = u32::from(quads && pointwise) | (u32::from(quads) << 1);
        [
            (1, self.pad_spec()),
            (2, self.pro_spec()),
            (3, SpecValue::U32(u32::from(wvec))),
            (4, SpecValue::U32(quad)),
            (
                5,
                SpecValue::U32((self.push.flags & (F_BIAS | F_RESIDUAL)) | (self.push.act << 2)),
            ),
        ]
    }

    /// The bindings of conv2d_fast.comp: [`Io::bindings`], the weights
    /// as quads `wq` (the weight tensor, or its uniform blocks), then the
    /// input, residual and output again.
    fn fast_bindings(&self, wq: Bound) -> Vec<(&'static str, Bound)> {
        let mut b = self.bindings.to_vec();
        b.push(("Wq", wq));
        b.push(("Xq", self.io.input.tensor.into()));
        b.push(("ResQ", self.io.residual_tensor().into()));
        b.push(("Yq", self.io.output.tensor.into()));
        b
    }
}

/// Node names of a convolution's dispatches: the first dispatch `label`,
/// then `label.tail`, `label.tail2`, ...
struct NodeNames<'a> {
    label: &'a str,
    /// Names handed out so far.
    n: usize,
}

impl NodeNames<'_> {
    /// The name of the next dispatch.
    fn next_name(&mut self) -> String {
        let label = self.label;
        self.n += 1;
        match self.n {
            1 => label.to_string(),
            2 => format!("{label}.tail"),
            _ => format!("{label}.tail{}", self.n - 1),
        }
    }
}

/// A fast-path recording in progress: what its parts share, and the push
/// constants whose per-dispatch fields carry over from one dispatch to the
/// next.
struct FastPass<'r, 'a> {
    rec: &'r Recording<'a>,
    /// [`Recording::fast_spec`].
    spec: [(u32, SpecValue); 5],
    /// Workgroups along x (FAST_PIXELS pixels each).
    gx: u32,
    push: ConvPush,
    names: NodeNames<'a>,
}

impl FastPass<'_, '_> {
    /// The pipeline of [`fast_shader`]'s build for the device's word width.
    fn pipeline(&self, nh: usize, uniform: bool) -> Result<Arc<crate::vk::Pipeline>> {
        let rec = self.rec;
        let shader = fast_shader(nh, uniform, rec.ctx.policy().conv_words64.on);
        pipeline_in::<ConvPush>(rec.ctx, rec.mode, shader, &self.spec)
    }

    /// Part `i` of the fast plan.
    fn record_part(&mut self, g: &mut Graph, i: usize, part: FastPart) -> Result<()> {
        self.push.co_base = part.co_base as u32;
        let nh = match part.kind {
            Part::Fast(nh) => nh,
            Part::Generic => {
                let name = self.names.next_name();
                return self
                    .rec
                    .record_generic_from(g, &name, self.push, part.co_base);
            }
        };
        let weights = self.rec.weights;
        match &weights.blocks {
            None => self.record_storage_weights(g, part, nh),
            Some(blocks) => self.record_uniform_weights(g, i, part, nh, blocks),
        }
    }

    /// A fast part in one dispatch, the weights read from storage buffers.
    fn record_storage_weights(&mut self, g: &mut Graph, part: FastPart, nh: usize) -> Result<()> {
        let rec = self.rec;
        let p = self.pipeline(nh, false)?;
        g.dispatch(
            &self.names.next_name(),
            &p,
            &rec.fast_bindings((&rec.weights.weight).into()),
            &self.push,
            Dispatch::Fixed([self.gx, part.tiles as u32, rec.s.groups as u32]),
        )?;
        Ok(())
    }

    /// Fast part `i` with uniform weights: per run of tiles, groups in chunks
    /// of UBO_GROUPS (unused descriptors of a last chunk repeat its first
    /// block); binding `Wq` takes the chunk's blocks.
    fn record_uniform_weights(
        &mut self,
        g: &mut Graph,
        i: usize,
        part: FastPart,
        nh: usize,
        blocks: &UniformWeights,
    ) -> Result<()> {
        let rec = self.rec;
        let s = rec.s;
        let p = self.pipeline(nh, true)?;
        let buffer = blocks.tensor.buffer();
        let runs = blocks.runs.get(i).ok_or_else(|| Error::Graph {
            graph: "conv2d".into(),
            node: format!("{} (weight)", rec.label),
            reason: format!("uniform weight blocks have no part {i} of the fast plan"),
        })?;
        for r in runs {
            self.push.co_base = r.co_base as u32;
            self.push.blk_cols = (r.tiles * part.kind.channels()) as u32;
            for g0 in (0..s.groups).step_by(UBO_GROUPS) {
                let chunk = UBO_GROUPS.min(s.groups - g0);
                self.push.g0 = g0 as u32;
                let wq = (0..UBO_GROUPS).map(|j| {
                    let gi = g0 + if j < chunk { j } else { 0 };
                    Binding::range(buffer, r.base + gi as u64 * r.stride, r.bytes)
                });
                let b = rec.fast_bindings(Bound::Each(wq.collect()));
                g.dispatch(
                    &self.names.next_name(),
                    &p,
                    &b,
                    &self.push,
                    Dispatch::Fixed([self.gx, r.tiles as u32, chunk as u32]),
                )?;
            }
        }
        Ok(())
    }
}

/// conv2d_fast.comp's build for `nh` channel quads per lane, with the
/// weights in storage buffers or (`uniform`) in uniform-buffer blocks, in
/// 64-bit words or (`words64` off) 32-bit pairs.
fn fast_shader(nh: usize, uniform: bool, words64: bool) -> &'static OpShader {
    match (nh, uniform, words64) {
        (1, false, true) => &registry::CONV2D_FAST_N32,
        (3, false, true) => &registry::CONV2D_FAST_N96,
        (_, false, true) => &registry::CONV2D_FAST,
        (1, true, true) => &registry::CONV2D_FAST_N32_U,
        (3, true, true) => &registry::CONV2D_FAST_N96_U,
        (_, true, true) => &registry::CONV2D_FAST_U,
        (1, false, false) => &registry::CONV2D_FAST_N32_NO64,
        (3, false, false) => &registry::CONV2D_FAST_N96_NO64,
        (_, false, false) => &registry::CONV2D_FAST_NO64,
        (1, true, false) => &registry::CONV2D_FAST_N32_U_NO64,
        (3, true, false) => &registry::CONV2D_FAST_N96_U_NO64,
        (_, true, false) => &registry::CONV2D_FAST_U_NO64,
    }
}

/// Whether the fast plan of `s` may end in the generic kernel's 8-channel
/// tiles (their weight tile must fit conv2d.comp's shared memory).
fn generic_ok(s: &Conv2dShape) -> bool {
    s.kh * s.kw * 8 <= WS_MAX as usize
}

/// Output channels `[push.co_base, push.co_base + channels)` of every group
/// and the pixel count, for [`record_generic`].
struct GenericRange {
    channels: usize,
    pixels: u64,
}

/// conv2d.comp over a channel range (8 output channels per workgroup).
#[allow(clippy::too_many_arguments)]
fn record_generic(
    g: &mut Graph,
    ctx: &Arc<Context>,
    mode: StorageMode,
    label: &str,
    s: &Conv2dShape,
    bindings: &Named<'_>,
    mut push: ConvPush,
    range: GenericRange,
    spec: [(u32, SpecValue); 2],
) -> Result<()> {
    let tc = 8u32;
    let taps = (s.kh * s.kw) as u32;
    // Input channels per stage: the weight tile (cb·taps·8 floats) must fit WS_MAX.
    if taps * tc > WS_MAX {
        return Err(Error::Graph {
            graph: "conv2d".into(),
            node: format!("{label} (shape)"),
            reason: format!(
                "kernel {}x{} too large for the shared weight tile",
                s.kh, s.kw
            ),
        });
    }
    push.cb = (WS_MAX / (taps * tc)).clamp(1, push.cin_g.max(1));
    let p = pipeline_in::<ConvPush>(ctx, mode, &registry::CONV2D, &spec)?;
    // Each invocation computes PIXELS_PER_INVOCATION pixels.
    let wg = u64::from(p.workgroup_size()[0]) * PIXELS_PER_INVOCATION;
    let gx = range.pixels.div_ceil(wg) as u32;
    let gy = range.channels.div_ceil(tc as usize) as u32;
    g.dispatch(
        label,
        &p,
        bindings,
        &push,
        Dispatch::Fixed([gx, gy, s.groups as u32]),
    )?;
    Ok(())
}

/// Whether a dense / grouped convolution runs conv2d_fast.comp.
fn use_fast(ctx: &Context, s: &Conv2dShape, kernel: Kernel) -> std::result::Result<bool, String> {
    let able = fast_available(ctx);
    match kernel {
        Kernel::Generic => Ok(false),
        Kernel::Fast if !able => Err(format!(
            "the fast conv kernel cannot run on this device: {}",
            ctx.policy().fast_conv.why
        )),
        Kernel::Fast => Ok(true),
        Kernel::Auto => Ok(ctx.policy().fast_conv.on && s.cout / s.groups >= FAST_MIN_COUT),
    }
}

/// Host-side weights for the CPU twin.
pub struct HostConv<'a> {
    /// `[K, cout]`
    pub weight: &'a [f32],
    pub bias: Option<&'a [f32]>,
    /// `[scale(cin) | shift(cin)]` and activation.
    pub prologue: Option<(&'a [f32], Act)>,
}

/// CPU f32 twin. `input` is `[cin, h, w]`, `residual` `[cout, oh, ow]`.
pub fn reference(
    s: &Conv2dShape,
    wts: &HostConv<'_>,
    input: &[f32],
    h: usize,
    w: usize,
    residual: Option<&[f32]>,
) -> Vec<f32> {
    let (oh, ow) = s.out_size(h, w);
    let cin_g = s.cin / s.groups;
    let cout_g = s.cout / s.groups;
    let pad_idx = |i: isize, n: usize| -> Option<usize> {
        if i >= 0 && (i as usize) < n {
            return Some(i as usize);
        }
        match s.padding {
            Padding::Zeros => None,
            Padding::Replicate => Some(i.clamp(0, n as isize - 1) as usize),
            Padding::Reflect => {
                let r = if i < 0 { -i } else { 2 * n as isize - 2 - i };
                Some(r.clamp(0, n as isize - 1) as usize)
            }
        }
    };
    let pre: Vec<f32> = match wts.prologue {
        None => input.to_vec(),
        Some((aff, act)) => input
            .iter()
            .enumerate()
            .map(|(i, v)| {
                let c = i / (h * w);
                act.apply(v * aff[c] + aff[s.cin + c])
            })
            .collect(),
    };
    let mut out = vec![0f32; s.cout * oh * ow];
    for co in 0..s.cout {
        let g = co / cout_g;
        for oy in 0..oh {
            for ox in 0..ow {
                let mut acc = 0f64;
                for ci in 0..cin_g {
                    let c = g * cin_g + ci;
                    for ky in 0..s.kh {
                        let iy = (oy * s.stride + ky) as isize - s.pad[0] as isize;
                        let Some(y) = pad_idx(iy, h) else { continue };
                        for kx in 0..s.kw {
                            let ix = (ox * s.stride + kx) as isize - s.pad[1] as isize;
                            let Some(x) = pad_idx(ix, w) else { continue };
                            let k = (ci * s.kh + ky) * s.kw + kx;
                            acc += f64::from(pre[(c * h + y) * w + x])
                                * f64::from(wts.weight[k * s.cout + co]);
                        }
                    }
                }
                let mut v = acc as f32;
                if let Some(b) = wts.bias {
                    v += b[co];
                }
                let o = (co * oh + oy) * ow + ox;
                if let Some(r) = residual {
                    v += r[o];
                }
                out[o] = s.act.apply(v);
            }
        }
    }
    out
}

impl Conv2dWeights {
    /// Loads `<prefix>.weight` (`[K, cout]`) and, if present, `<prefix>.bias`
    /// from a converted model; the weight in storage dtype, the bias in f32.
    pub fn load(
        ctx: &Arc<Context>,
        model: &crate::model::HostModel,
        prefix: &str,
        s: &Conv2dShape,
    ) -> Result<Conv2dWeights> {
        let weight = crate::weights::upload(
            ctx,
            model,
            &format!("{prefix}.weight"),
            &[s.k_rows(), s.cout],
            ctx.storage().dtype(),
        )?;
        let bias_name = format!("{prefix}.bias");
        let bias = match model.tensor(&bias_name) {
            Some(_) => Some(crate::weights::upload(
                ctx,
                model,
                &bias_name,
                &[s.cout],
                crate::vk::DType::F32,
            )?),
            None => None,
        };
        Ok(Conv2dWeights {
            weight,
            bias,
            blocks: None,
        })
    }
}

impl Prologue {
    /// `[scale | shift]` of the unfolded BatchNorm `<bn>.scale` / `<bn>.shift`, then `act`.
    pub fn from_bn(
        ctx: &Arc<Context>,
        model: &crate::model::HostModel,
        bn: &str,
        channels: usize,
        act: Act,
    ) -> Result<Prologue> {
        let scale = model.get(&format!("{bn}.scale"), &[channels])?;
        let shift = model.get(&format!("{bn}.shift"), &[channels])?;
        let mut v = scale.data.clone();
        v.extend_from_slice(&shift.data);
        Ok(Prologue {
            affine: Tensor::from_f32(
                ctx,
                &format!("{bn}.affine"),
                &[2 * channels],
                DType::F32,
                &v,
            )?,
            act,
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn fast_plan_covers_every_channel_once() {
        for generic_ok in [false, true] {
            for cout_g in 1..300 {
                let plan = fast_plan(cout_g, generic_ok);
                let mut next = 0;
                for part in &plan {
                    assert_eq!(part.co_base, next, "{cout_g}: {plan:?}");
                    assert!(generic_ok || part.kind != Part::Generic);
                    next += part.tiles * part.kind.channels();
                }
                assert!(next >= cout_g && next < cout_g + 64, "{cout_g}: {plan:?}");
            }
        }
        let kinds = |c, g| {
            fast_plan(c, g)
                .iter()
                .map(|p| (p.kind, p.tiles))
                .collect::<Vec<_>>()
        };
        assert_eq!(kinds(72, true), [(Part::Fast(2), 1), (Part::Generic, 1)]);
        assert_eq!(kinds(72, false), [(Part::Fast(3), 1)]);
        assert_eq!(kinds(56, true), [(Part::Fast(2), 1)]);
        assert_eq!(kinds(32, true), [(Part::Fast(1), 1)]);
        assert_eq!(kinds(88, true), [(Part::Fast(3), 1)]);
        assert_eq!(kinds(448, true), [(Part::Fast(2), 1), (Part::Fast(3), 4)]);
    }
}
