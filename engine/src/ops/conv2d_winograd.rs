//! Winograd F(4×4, 3×3) and F(6×6, 3×3) convolution (shaders/conv_wino_in.comp,
//! shaders/conv_wino_out.comp, shaders/wino.glsl; F(6×6) is their `WINO6`
//! build, chosen per image size by [`WinoTile::for_image`]) for dense 3×3,
//! stride-1, pad-1, zero-padded convolutions, with the same fused prologue
//! and epilogue as [`super::conv2d`]. The text below is written for
//! F(4×4); F(6×6) has 8×8 transformed tiles (64 GEMMs) of 6×6 outputs.
//!
//! A 3×3 conv costs 9 multiply-adds per (output pixel, input channel,
//! output channel); F(4×4, 3×3) does a 4×4 output tile with 36, i.e. 2.25
//! per pixel: 4× fewer. The work is three dispatches:
//!
//! 1. input transform `V[p][c][t] = (Bᵀ d B)[p]` of every 6×6 input patch
//!    (tile t, channel c, position p of 36), with the prologue;
//! 2. 36 GEMMs `M[p][o][t] = Σ_c U[c][p·cout + o] · V[p][c][t]`, run by the
//!    conv2d fast path as one grouped 1×1 convolution (groups = 36) over
//!    the "image" V `[36·cin][th][4·tq]`, so every GEMM improvement there
//!    lands here too; `U = G g Gᵀ` is transformed on the host in f32;
//! 3. output transform `Aᵀ M A` of every tile, with bias, residual and
//!    activation.
//!
//! V, M and U are f32 in both storage modes (the GEMM runs the fast
//! kernel's FP32 build): the F(4×4) transforms scale values by up to ~100
//! and ~400, so FP16 intermediates would lose 2–3 digits. Accumulation is
//! f32 everywhere. On llvmpipe every buffer access is a per-lane loop, so
//! the transforms handle 4 tiles per invocation with the tiles in vec4
//! components, tile rows are padded to whole quads of tiles, and image rows
//! are read / written 4 elements per 64-bit access where `w % 4 == 0`
//! (other widths take scalar accesses in the same kernels).
//!
//! Why F(4×4) and not F(2×2): the GEMM's inner loop already runs near the
//! FMA peak, so only fewer FLOPs and fewer GEMM rows help; F(4×4) with f32
//! intermediates beat both the direct fast kernel and F(2×2) with FP16
//! intermediates at every RCCV level, and FP16 M would lose ~4.7e-2 of the
//! RMS, which is why M stays f32 although its traffic bounds the 64×7
//! unshared conv. A conv whose M exceeds [`BAND_M_BYTES`] runs in bands of
//! tile rows (each band's three steps in turn, over one band-sized V and M),
//! so M is read back from the cache and the scratch shrinks. f32 quads go
//! through `u64vec2` views: llvmpipe pays per access, not per byte.
//! F(6×6) is used only where it wins by GEMM rows ([`WinoTile::for_image`]:
//! the fine level); a fused GEMM + output-transform kernel and F(6×6)
//! everywhere were measured slower. Numbers: docs/perf-log.md, "Winograd
//! convolutions" and "Tried and dropped".
//!
//! The GEMM's weights also go to conv2d_fast.comp as uniform-buffer blocks
//! ([`conv2d::UniformWeights`]), which llvmpipe reads without a per-lane
//! loop.
//!
//! `CVRECON_NO_WINOGRAD=1` (or `CVRECON_NO_FAST_CONV=1`) turns this path
//! off ([`available`]); callers then run the direct convolution.
//!

use super::conv2d::{self, Act, Conv2dShape, Conv2dWeights, Io, Padding, Prologue, Slice};
use super::registry::{self, OpShader};
use super::{check_storage, pipeline};
use crate::error::{Error, Result};
use crate::vk::{Context, DType, Dispatch, Graph, SpecValue, StorageMode, Tensor};
use std::sync::Arc;

/// Push block of the Winograd kernels (shaders/wino.glsl).
#[repr(C)]
#[derive(Clone, Copy, Debug, Default, bytemuck::Pod, bytemuck::Zeroable)]
pub struct WinoPush {
    pub c: u32,
    pub h: u32,
    pub w: u32,
    pub in_coff: u32,
    pub th: u32,
    pub tw: u32,
    pub tq: u32,
    pub out_coff: u32,
    pub res_coff: u32,
    pub flags: u32,
    pub act: u32,
    pub slope: f32,
    pub pro_act: u32,
    pub pro_slope: f32,
    pub d: u32,
    pub cvc: u32,
    /// First tile row of the band (V and M hold `th` tile rows from it).
    pub ty0: u32,
}
const _: () = assert!(std::mem::size_of::<WinoPush>() == 68);

const WF_BIAS: u32 = 1;
const WF_RESIDUAL: u32 = 2;
const WF_PROLOGUE: u32 = 4;

/// Tiles per transform invocation (the vec4 components).
const TILES_PER_INVOCATION: usize = 4;

/// Output tiles of a GEMM workgroup (conv2d_fast.comp's 32 pixels).
const GEMM_TILES: usize = 32;

/// The Winograd tile: F(4×4, 3×3) (6×6 transformed tiles, 36 GEMMs) or
/// F(6×6, 3×3) (8×8, 64 GEMMs; points 0, ±1, ±2, ±1/2, ∞; the `WINO6`
/// builds of the shaders). F(6×6) needs 64/36 = 1.78 GEMM rows per output
/// pixel instead of 2.25, but its tiles pad an image more.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum WinoTile {
    F4,
    F6,
}

impl WinoTile {
    /// Output pixels per tile side.
    pub fn tile(self) -> usize {
        match self {
            WinoTile::F4 => 4,
            WinoTile::F6 => 6,
        }
    }
    /// Transformed positions per tile (36 or 64).
    pub fn positions(self) -> usize {
        (self.tile() + 2) * (self.tile() + 2)
    }
    /// The build of a kernel for this tile, with 64-bit words where the
    /// plan's `conv_words64` allows them, else its `NO_INT64` build.
    pub fn pick(self, ctx: &Context, builds: &registry::WinoBuilds) -> &'static OpShader {
        let pairs = if ctx.policy().conv_words64.on { 0 } else { 2 };
        match self {
            WinoTile::F4 => builds[pairs],
            WinoTile::F6 => builds[pairs + 1],
        }
    }
    /// The filter transform G ((tile + 2) × 3).
    fn g(self) -> &'static [[f64; 3]] {
        match self {
            WinoTile::F4 => &G4,
            WinoTile::F6 => &G6,
        }
    }

    /// The tile for a conv over `h × w`: F(6×6) where its GEMM rows, with
    /// the tiles of each band padded to whole 32-tile GEMM workgroups, are
    /// at most [`F6_RATIO`] of F(4×4)'s, unless the policy forces one
    /// (`CVRECON_WINOGRAD_TILE=4|6`).
    pub fn for_image(ctx: &Context, h: usize, w: usize) -> WinoTile {
        match ctx.policy().winograd_tile {
            Some(4) => WinoTile::F4,
            Some(6) => WinoTile::F6,
            _ => Self::by_size(h, w),
        }
    }

    /// [`WinoTile::for_image`] without the policy's forced tile.
    pub fn by_size(h: usize, w: usize) -> WinoTile {
        let rows = |t: WinoTile| {
            let (th, tws) = tile_grid(h, w, t);
            (t.positions() * (th * tws).div_ceil(GEMM_TILES) * GEMM_TILES) as f64
        };
        if rows(WinoTile::F6) <= F6_RATIO * rows(WinoTile::F4) {
            WinoTile::F6
        } else {
            WinoTile::F4
        }
    }
}

/// [`WinoTile::for_image`]'s threshold. The RCCV levels at 640×480 input
/// have 0.84 (fine 120×160), 0.89 (medium 60×80) and 1.19 (coarse 30×40).
/// Measured (`cvrecon bench --seeded 64x7 --stage rccv`, 2-core llvmpipe,
/// alternating runs): F(6×6) at the fine level only 228–233 ms against
/// 242–248 with F(4×4) everywhere; F(6×6) at the medium level too 234–239.
const F6_RATIO: f64 = 0.87;

/// Tolerance vs the direct CPU twin (`conv2d::reference`), relative to its
/// RMS (the intermediates are f32, so FP16 is the direct kernel's bound).
pub const TOLERANCE_F16: (f64, f64) = (1e-2, 2e-3);
pub const TOLERANCE_F32: (f64, f64) = (1e-4, 1e-5);

/// Whether the Winograd path runs on this device: the policy's `winograd`
/// (its GEMM needs the fast conv kernel; `CVRECON_NO_WINOGRAD=1` and
/// `CVRECON_NO_FAST_CONV=1` switch it off).
pub fn available(ctx: &Context) -> bool {
    ctx.policy().winograd.on
}

/// Whether `s` is a convolution this path computes: dense 3×3, stride 1,
/// pad 1 on every side, zero padding.
pub fn supports(s: &Conv2dShape) -> bool {
    s.kh == 3
        && s.kw == 3
        && s.stride == 1
        && s.pad == [1, 1, 1, 1]
        && s.groups == 1
        && s.padding == Padding::Zeros
}

/// F(4×4, 3×3) filter transform G (6×3), points 0, ±1, ±2, ∞.
const G4: [[f64; 3]; 6] = [
    [0.25, 0.0, 0.0],
    [-1.0 / 6.0, -1.0 / 6.0, -1.0 / 6.0],
    [-1.0 / 6.0, 1.0 / 6.0, -1.0 / 6.0],
    [1.0 / 24.0, 1.0 / 12.0, 1.0 / 6.0],
    [1.0 / 24.0, -1.0 / 12.0, 1.0 / 6.0],
    [0.0, 0.0, 1.0],
];

/// F(6×6, 3×3) filter transform G (8×3), points 0, ±1, ±2, ±1/2, ∞ (the
/// shaders' Bᵀ and Aᵀ in wino.glsl use the same points).
const G6: [[f64; 3]; 8] = [
    [1.0, 0.0, 0.0],
    [-2.0 / 9.0, -2.0 / 9.0, -2.0 / 9.0],
    [-2.0 / 9.0, 2.0 / 9.0, -2.0 / 9.0],
    [1.0 / 90.0, 1.0 / 45.0, 2.0 / 45.0],
    [1.0 / 90.0, -1.0 / 45.0, 2.0 / 45.0],
    [32.0 / 45.0, 16.0 / 45.0, 8.0 / 45.0],
    [32.0 / 45.0, -16.0 / 45.0, 8.0 / 45.0],
    [0.0, 0.0, 1.0],
];

/// `U = G g Gᵀ` for every (input, output) channel (in f64): the weight
/// `[cin·9][cout]` (PyTorch (ci, ky, kx) row order, the converter's layout)
/// becomes `[cin][P·cout]` (P = 36 or 64 positions), column `p·cout + o`
/// for position `p = (tile + 2)·a + b`.
pub fn transform_weights(weight: &[f32], cin: usize, cout: usize, t: WinoTile) -> Vec<f32> {
    let (gm, np) = (t.g(), t.positions());
    let pts = gm.len();
    let mut u = vec![0f32; cin * np * cout];
    for ci in 0..cin {
        for co in 0..cout {
            let g = |ky: usize, kx: usize| f64::from(weight[(ci * 9 + ky * 3 + kx) * cout + co]);
            let gg: Vec<[f64; 3]> = gm
                .iter()
                .map(|ga| std::array::from_fn(|kx| (0..3).map(|ky| ga[ky] * g(ky, kx)).sum()))
                .collect();
            for (a, gga) in gg.iter().enumerate() {
                for (b, gb) in gm.iter().enumerate() {
                    let v: f64 = (0..3).map(|kx| gga[kx] * gb[kx]).sum();
                    u[ci * np * cout + (pts * a + b) * cout + co] = v as f32;
                }
            }
        }
    }
    u
}

/// Tile rows and the padded tile-row stride (whole quads of tiles) of an
/// `h × w` image.
fn tile_grid(h: usize, w: usize, t: WinoTile) -> (usize, usize) {
    let tws = w.div_ceil(t.tile()).div_ceil(TILES_PER_INVOCATION) * TILES_PER_INVOCATION;
    (h.div_ceil(t.tile()), tws)
}

/// M bytes per band: a conv whose M is larger runs in bands of tile rows,
/// each band's input transform, GEMM and output transform in turn over a
/// V and M of one band, so that M is read back from the cache. Measured
/// (`cvrecon bench --seeded 64x7 --stage rccv`, RCCV fine unshared conv,
/// 448 channels at 120×160, M = 77 MB in one piece): the epilogue's M loads
/// cost 19 ms from DRAM and the GEMM's M stores 25 ms, while the medium
/// level's 19 MB M costs no measurable load time.
const BAND_M_BYTES: usize = 16 << 20;

/// Tile rows per band and the number of bands for `s` over `h × w` in
/// tiles `t` (`rows`: a band height instead of the [`BAND_M_BYTES`] rule,
/// clamped to the default, so a shared scratch sized by the rule still
/// holds it).
fn band_rows(
    s: &Conv2dShape,
    (h, w): (usize, usize),
    t: WinoTile,
    rows: Option<usize>,
) -> (usize, usize) {
    let (th, tws) = tile_grid(h, w, t);
    let m_bytes = t.positions() * s.cout * th * tws * 4;
    let bands = m_bytes.div_ceil(BAND_M_BYTES).clamp(1, th);
    let mut default = th.div_ceil(bands);
    // Whole GEMM blocks of 32 tiles per band where the band allows it (up
    // to r0 rows, over the byte rule: F(6×6) at 120×160 has 28-tile rows,
    // and 5-row bands would pad 140 tiles to 160).
    let r0 = GEMM_TILES / gcd(tws, GEMM_TILES);
    if bands > 1 && default >= r0 {
        default -= default % r0;
    } else if bands > 1 && r0 < th {
        default = r0;
    }
    let rows = rows.map_or(default, |r| r.clamp(1, default));
    (rows, th.div_ceil(rows))
}

fn gcd(a: usize, b: usize) -> usize {
    match b {
        0 => a,
        _ => gcd(b, a % b),
    }
}

/// One band of tile rows `[ty0, ty0 + th)` of a Winograd conv with its V and
/// M (views of the conv's scratch sized for the largest band).
pub struct Band {
    ty0: usize,
    th: usize,
    v: Tensor,
    m: Tensor,
}

impl Band {
    /// The transformed products M `[P·cout][th][4·tq]` of this band (P = 36
    /// or 64 positions), f32 (for fused epilogues).
    pub fn products(&self) -> &Tensor {
        &self.m
    }
}

/// f32 scratch for V and M shared by Winograd convs that run one after
/// another in a graph.
#[derive(Clone)]
pub struct WinogradScratch {
    v: Tensor,
    m: Tensor,
}

impl WinogradScratch {
    /// Large enough for every `(shape, h, w)` listed.
    pub fn for_convs(
        ctx: &Arc<Context>,
        name: &str,
        convs: &[(Conv2dShape, usize, usize)],
    ) -> Result<WinogradScratch> {
        let (mut v, mut m) = (1, 1);
        for (s, h, w) in convs {
            let t = WinoTile::for_image(ctx, *h, *w);
            let (rows, _) = band_rows(s, (*h, *w), t, None);
            let (_, tws) = tile_grid(*h, *w, t);
            v = v.max(t.positions() * s.cin * rows * tws);
            m = m.max(t.positions() * s.cout * rows * tws);
        }
        Ok(WinogradScratch {
            v: Tensor::new(ctx, &format!("{name}.winograd_v"), &[v], DType::F32)?,
            m: Tensor::new(ctx, &format!("{name}.winograd_m"), &[m], DType::F32)?,
        })
    }
}

/// Whether [`ConvLayer`] runs `s` as Winograd on this device: a supported
/// shape with at least 16 input and output channels (below that the
/// transforms cost more than the FLOPs saved), where [`available`].
pub fn use_for(ctx: &Context, s: &Conv2dShape) -> bool {
    supports(s) && s.cin >= 16 && s.cout >= 16 && available(ctx)
}

/// A convolution layer of a network: Winograd where [`use_for`] says so,
/// the direct kernels otherwise.
pub enum ConvLayer {
    Direct {
        shape: Conv2dShape,
        weights: Conv2dWeights,
    },
    Winograd(WinogradConv),
}

impl ConvLayer {
    /// `<prefix>.weight` / `<prefix>.bias` of a model for `hw` inputs.
    pub fn load(
        ctx: &Arc<Context>,
        model: &crate::model::HostModel,
        prefix: &str,
        s: &Conv2dShape,
        hw: (usize, usize),
        scratch: Option<&WinogradScratch>,
    ) -> Result<ConvLayer> {
        if use_for(ctx, s) {
            return Ok(ConvLayer::Winograd(WinogradConv::load(
                ctx, model, prefix, s, hw, scratch, None,
            )?));
        }
        Ok(ConvLayer::Direct {
            shape: *s,
            weights: Conv2dWeights::load(ctx, model, prefix, s)?,
        })
    }

    pub fn shape(&self) -> &Conv2dShape {
        match self {
            ConvLayer::Direct { shape, .. } => shape,
            ConvLayer::Winograd(w) => w.shape(),
        }
    }

    /// Records the convolution over `io`.
    pub fn record(&self, g: &mut Graph, ctx: &Arc<Context>, label: &str, io: Io<'_>) -> Result<()> {
        match self {
            ConvLayer::Direct { shape, weights } => {
                conv2d::record(g, ctx, label, shape, weights, io, conv2d::Kernel::Auto)
            }
            ConvLayer::Winograd(w) => w.record(g, ctx, label, io),
        }
    }
}

/// A Winograd convolution for one input size: transformed weights and the
/// scratch V and M (its own, or views of a [`WinogradScratch`]).
pub struct WinogradConv {
    shape: Conv2dShape,
    tile: WinoTile,
    h: usize,
    w: usize,
    u: Conv2dWeights,
    bias: Option<Tensor>,
    bands: Vec<Band>,
}

impl WinogradConv {
    /// The 36 (64) GEMMs as one grouped 1×1 convolution over V (groups =
    /// positions).
    fn gemm_shape(s: &Conv2dShape, t: WinoTile) -> Conv2dShape {
        Conv2dShape {
            cin: t.positions() * s.cin,
            cout: t.positions() * s.cout,
            kh: 1,
            kw: 1,
            stride: 1,
            pad: [0; 4],
            groups: t.positions(),
            padding: Padding::Zeros,
            act: Act::None,
        }
    }

    /// From a `[cin·9][cout]` weight and an optional bias, for `h × w` inputs,
    /// with scratch of its own.
    #[allow(clippy::too_many_arguments)]
    pub fn new(
        ctx: &Arc<Context>,
        name: &str,
        s: &Conv2dShape,
        weight: &[f32],
        bias: Option<&[f32]>,
        h: usize,
        w: usize,
    ) -> Result<WinogradConv> {
        Self::new_banded(ctx, name, s, weight, bias, (h, w), None, None)
    }

    /// [`Self::new`], with V and M in `scratch` when given (convs that run
    /// one after another in a graph can share it: the graph orders the
    /// reuse), and in bands of `band_rows` tile rows (at most the default of
    /// the [`BAND_M_BYTES`] rule) instead of the default when given.
    #[allow(clippy::too_many_arguments)]
    pub fn new_banded(
        ctx: &Arc<Context>,
        name: &str,
        s: &Conv2dShape,
        weight: &[f32],
        bias: Option<&[f32]>,
        (h, w): (usize, usize),
        scratch: Option<&WinogradScratch>,
        band_rows: Option<usize>,
    ) -> Result<WinogradConv> {
        if !supports(s) {
            return Err(Error::Graph {
                graph: "conv2d_winograd".into(),
                node: format!("{name} (shape)"),
                reason: format!("{s:?}: needs a dense 3x3, stride 1, pad 1, zero-padded conv"),
            });
        }
        if weight.len() != s.cin * 9 * s.cout {
            return Err(Error::tensor(
                name,
                format!(
                    "weight has {} values, expected [{}, {}]",
                    weight.len(),
                    s.cin * 9,
                    s.cout
                ),
            ));
        }
        if h == 0 || w == 0 {
            return Err(Error::invalid(name, format!("empty input {h}x{w}")));
        }
        let tile = WinoTile::for_image(ctx, h, w);
        let np = tile.positions();
        let u = transform_weights(weight, s.cin, s.cout, tile);
        let u = Conv2dWeights {
            weight: Tensor::from_f32(
                ctx,
                &format!("{name}.winograd_u"),
                &[s.cin, np * s.cout],
                DType::F32,
                &u,
            )?,
            bias: None,
            // The GEMM's weights again as per-position uniform blocks.
            blocks: conv2d::UniformWeights::build(
                ctx,
                &format!("{name}.winograd_u"),
                &Self::gemm_shape(s, tile),
                &u,
                DType::F32,
            )?,
        };
        let bias = match bias {
            Some(b) => {
                if b.len() != s.cout {
                    return Err(Error::tensor(
                        name,
                        format!("bias has {} values, expected {}", b.len(), s.cout),
                    ));
                }
                Some(Tensor::from_f32(
                    ctx,
                    &format!("{name}.bias"),
                    &[s.cout],
                    DType::F32,
                    b,
                )?)
            }
            None => None,
        };
        let (th, tws) = tile_grid(h, w, tile);
        let (rows, n) = self::band_rows(s, (h, w), tile, band_rows);
        // V and M of the largest band (own or shared), viewed per band.
        let tensor = |what: &str, c: usize, shared: Option<&Tensor>| {
            let (label, shape) = (format!("{name}.winograd_{what}"), [np * c, rows, tws]);
            match shared {
                Some(t) => t.view(&label, &shape),
                None => Tensor::new(ctx, &label, &shape, DType::F32),
            }
        };
        let v = tensor("v", s.cin, scratch.map(|sc| &sc.v))?;
        let m = tensor("m", s.cout, scratch.map(|sc| &sc.m))?;
        let bands = (0..n)
            .map(|b| {
                let (ty0, bth) = (b * rows, rows.min(th - b * rows));
                let view = |t: &Tensor, c: usize| {
                    t.view(&format!("{}.band{b}", t.name()), &[np * c, bth, tws])
                };
                Ok(Band {
                    ty0,
                    th: bth,
                    v: view(&v, s.cin)?,
                    m: view(&m, s.cout)?,
                })
            })
            .collect::<Result<Vec<_>>>()?;
        Ok(WinogradConv {
            shape: *s,
            tile,
            h,
            w,
            u,
            bias,
            bands,
        })
    }

    /// `<prefix>.weight` `[cin·9][cout]` and `<prefix>.bias` (if present) of a
    /// model, with scratch and bands as in [`Self::new_banded`].
    pub fn load(
        ctx: &Arc<Context>,
        model: &crate::model::HostModel,
        prefix: &str,
        s: &Conv2dShape,
        hw: (usize, usize),
        scratch: Option<&WinogradScratch>,
        band_rows: Option<usize>,
    ) -> Result<WinogradConv> {
        let wt = model.get(&format!("{prefix}.weight"), &[s.cin * 9, s.cout])?;
        let bias_name = format!("{prefix}.bias");
        let bias = match model.tensor(&bias_name) {
            Some(_) => Some(model.get(&bias_name, &[s.cout])?),
            None => None,
        };
        Self::new_banded(
            ctx,
            prefix,
            s,
            &wt.data,
            bias.as_ref().map(|b| &b.data[..]),
            hw,
            scratch,
            band_rows,
        )
    }

    pub fn shape(&self) -> &Conv2dShape {
        &self.shape
    }
    /// The Winograd tile ([`WinoTile::for_image`]).
    pub fn tile(&self) -> WinoTile {
        self.tile
    }
    /// The bands of tile rows the conv runs in (one unless M is large).
    pub fn bands(&self) -> &[Band] {
        &self.bands
    }
    /// A node label for band `b` (`label` itself when there is one band).
    pub fn band_label(&self, label: &str, b: usize) -> String {
        match self.bands.len() {
            1 => label.to_string(),
            _ => format!("{label}.band{b}"),
        }
    }
    /// The f32 bias, if any.
    pub fn bias(&self) -> Option<&Tensor> {
        self.bias.as_ref()
    }
    /// Device bytes of the transformed weights and the scratch.
    pub fn bytes(&self) -> u64 {
        let (v, m) = (&self.bands[0].v, &self.bands[0].m);
        let blocks = self.u.blocks.as_ref().map_or(0, |b| b.bytes());
        self.u.weight.bytes() + blocks + v.bytes() + m.bytes()
    }

    /// The push block for a transform of `band` over `c` channels.
    pub fn push(&self, band: &Band, c: usize) -> WinoPush {
        let (_, tws) = tile_grid(self.h, self.w, self.tile);
        WinoPush {
            c: c as u32,
            h: self.h as u32,
            w: self.w as u32,
            th: band.th as u32,
            tw: self.w.div_ceil(self.tile.tile()) as u32,
            tq: (tws / TILES_PER_INVOCATION) as u32,
            ty0: band.ty0 as u32,
            ..Default::default()
        }
    }
    /// Specialisation constants of the transforms (the image quad accesses).
    pub fn spec(&self) -> [(u32, SpecValue); 1] {
        [(0, SpecValue::U32(u32::from(self.w % 4 == 0)))]
    }
    /// The transform dispatch of `band` over `channels` channels.
    pub fn dispatch(&self, band: &Band, channels: usize, wg: u32) -> Dispatch {
        let (_, tws) = tile_grid(self.h, self.w, self.tile);
        let n = (band.th * tws / TILES_PER_INVOCATION * channels) as u64;
        Dispatch::cover(n, wg)
    }

    fn check_slice(&self, what: &str, label: &str, sl: &Slice<'_>, c: usize) -> Result<()> {
        if sl.channels != c || sl.h != self.h || sl.w != self.w {
            return Err(Error::Graph {
                graph: "conv2d_winograd".into(),
                node: format!("{label} ({what})"),
                reason: format!(
                    "[{}, {}, {}] given, expected [{c}, {}, {}]",
                    sl.channels, sl.h, sl.w, self.h, self.w
                ),
            });
        }
        Ok(())
    }

    /// Records steps 1 and 2 (input transform and GEMM) of band `b` into
    /// its [`Band::products`].
    pub fn record_products(
        &self,
        g: &mut Graph,
        ctx: &Arc<Context>,
        label: &str,
        b: usize,
        input: Slice<'_>,
        prologue: Option<&Prologue>,
    ) -> Result<()> {
        let s = &self.shape;
        check_storage(ctx, input.tensor)?;
        self.check_slice("input", label, &input, s.cin)?;
        let band = self.bands.get(b).ok_or_else(|| Error::Graph {
            graph: "conv2d_winograd".into(),
            node: label.to_string(),
            reason: format!("band {b} of {}", self.bands.len()),
        })?;
        let label = self.band_label(label, b);
        let mut push = self.push(band, s.cin);
        push.in_coff = input.offset as u32;
        if let Some(pr) = prologue {
            if pr.affine.dtype() != DType::F32 || pr.affine.numel() != 2 * s.cin {
                return Err(Error::Graph {
                    graph: "conv2d_winograd".into(),
                    node: format!("{label} (prologue)"),
                    reason: format!("needs 2x{} f32 values", s.cin),
                });
            }
            push.flags |= WF_PROLOGUE;
            (push.pro_act, push.pro_slope) = pr.act.code();
        }
        let shader = self.tile.pick(ctx, &registry::CONV_WINO_IN_BUILDS);
        let pin = pipeline::<WinoPush>(ctx, shader, &self.spec())?;
        let pro = prologue.map(|p| &p.affine).unwrap_or(input.tensor);
        g.dispatch(
            &format!("{label}.winograd_in"),
            &pin,
            &[
                ("X", input.tensor.into()),
                ("Xq", input.tensor.into()),
                ("Pro", pro.into()),
                ("Vq", (&band.v).into()),
            ],
            &push,
            self.dispatch(band, s.cin, pin.workgroup_size()[0]),
        )?;
        let gemm = Self::gemm_shape(s, self.tile);
        let io = conv2d::Io::new(Slice::all(&band.v)?, Slice::all(&band.m)?)
            .in_storage(StorageMode::F32);
        conv2d::record(
            g,
            ctx,
            &format!("{label}.winograd_gemm"),
            &gemm,
            &self.u,
            io,
            conv2d::Kernel::Auto,
        )
    }

    /// Records the whole convolution over `io`.
    pub fn record(&self, g: &mut Graph, ctx: &Arc<Context>, label: &str, io: Io<'_>) -> Result<()> {
        let Io {
            input,
            prologue,
            residual,
            output,
            ..
        } = io;
        let s = &self.shape;
        check_storage(ctx, output.tensor)?;
        self.check_slice("output", label, &output, s.cout)?;
        for (b, band) in self.bands.iter().enumerate() {
            self.record_products(g, ctx, label, b, input, prologue)?;
            self.record_out(g, ctx, &self.band_label(label, b), band, output, residual)?;
        }
        Ok(())
    }

    /// Step 3 of band `band`: the output transform with bias, residual, activation.
    fn record_out(
        &self,
        g: &mut Graph,
        ctx: &Arc<Context>,
        label: &str,
        band: &Band,
        output: Slice<'_>,
        residual: Option<Slice<'_>>,
    ) -> Result<()> {
        let s = &self.shape;
        let mut push = self.push(band, s.cout);
        push.out_coff = output.offset as u32;
        (push.act, push.slope) = s.act.code();
        if self.bias.is_some() {
            push.flags |= WF_BIAS;
        }
        if let Some(r) = &residual {
            check_storage(ctx, r.tensor)?;
            self.check_slice("residual", label, r, s.cout)?;
            push.flags |= WF_RESIDUAL;
            push.res_coff = r.offset as u32;
        }
        let shader = self.tile.pick(ctx, &registry::CONV_WINO_OUT_BUILDS);
        let pout = pipeline::<WinoPush>(ctx, shader, &self.spec())?;
        let bias = self.bias.as_ref().unwrap_or(&band.m);
        let res = residual.map(|r| r.tensor).unwrap_or(&band.m);
        g.dispatch(
            &format!("{label}.winograd_out"),
            &pout,
            &[
                ("Mq", (&band.m).into()),
                ("Bias", bias.into()),
                ("Res", res.into()),
                ("ResQ", res.into()),
                ("Y", output.tensor.into()),
                ("Yq", output.tensor.into()),
            ],
            &push,
            self.dispatch(band, s.cout, pout.workgroup_size()[0]),
        )?;
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// The transforms in f64 on the host reproduce a direct 3×3 conv on one
    /// tile (checks U, Bᵀ d B and Aᵀ M A together, independent of the GPU;
    /// the shaders spell out the same Bᵀ and Aᵀ).
    #[test]
    fn host_transforms_match_direct_conv() {
        // The shaders' Bᵀ and Aᵀ (wino.glsl BT6 / AT6 and BT8 / AT8).
        let bt4: Vec<Vec<f64>> = vec![
            vec![4.0, 0.0, -5.0, 0.0, 1.0, 0.0],
            vec![0.0, -4.0, -4.0, 1.0, 1.0, 0.0],
            vec![0.0, 4.0, -4.0, -1.0, 1.0, 0.0],
            vec![0.0, -2.0, -1.0, 2.0, 1.0, 0.0],
            vec![0.0, 2.0, -1.0, -2.0, 1.0, 0.0],
            vec![0.0, 4.0, 0.0, -5.0, 0.0, 1.0],
        ];
        let at4: Vec<Vec<f64>> = vec![
            vec![1.0, 1.0, 1.0, 1.0, 1.0, 0.0],
            vec![0.0, 1.0, -1.0, 2.0, -2.0, 0.0],
            vec![0.0, 1.0, 1.0, 4.0, 4.0, 0.0],
            vec![0.0, 1.0, -1.0, 8.0, -8.0, 1.0],
        ];
        let bt6: Vec<Vec<f64>> = vec![
            vec![1.0, 0.0, -5.25, 0.0, 5.25, 0.0, -1.0, 0.0],
            vec![0.0, 1.0, 1.0, -4.25, -4.25, 1.0, 1.0, 0.0],
            vec![0.0, -1.0, 1.0, 4.25, -4.25, -1.0, 1.0, 0.0],
            vec![0.0, 0.5, 0.25, -2.5, -1.25, 2.0, 1.0, 0.0],
            vec![0.0, -0.5, 0.25, 2.5, -1.25, -2.0, 1.0, 0.0],
            vec![0.0, 2.0, 4.0, -2.5, -5.0, 0.5, 1.0, 0.0],
            vec![0.0, -2.0, 4.0, 2.5, -5.0, -0.5, 1.0, 0.0],
            vec![0.0, -1.0, 0.0, 5.25, 0.0, -5.25, 0.0, 1.0],
        ];
        let at6: Vec<Vec<f64>> = vec![
            vec![1.0, 1.0, 1.0, 1.0, 1.0, 1.0, 1.0, 0.0],
            vec![0.0, 1.0, -1.0, 2.0, -2.0, 0.5, -0.5, 0.0],
            vec![0.0, 1.0, 1.0, 4.0, 4.0, 0.25, 0.25, 0.0],
            vec![0.0, 1.0, -1.0, 8.0, -8.0, 0.125, -0.125, 0.0],
            vec![0.0, 1.0, 1.0, 16.0, 16.0, 0.0625, 0.0625, 0.0],
            vec![0.0, 1.0, -1.0, 32.0, -32.0, 0.03125, -0.03125, 1.0],
        ];
        for (t, bt, at) in [(WinoTile::F4, bt4, at4), (WinoTile::F6, bt6, at6)] {
            let (n, np) = (t.tile() + 2, t.positions());
            let (cin, cout) = (3, 2);
            let wt: Vec<f32> = (0..cin * 9 * cout)
                .map(|i| ((i * 37 % 23) as f32 - 11.0) / 7.0)
                .collect();
            let d: Vec<f32> = (0..cin * np)
                .map(|i| ((i * 53 % 29) as f32 - 14.0) / 9.0)
                .collect();
            let u = transform_weights(&wt, cin, cout, t);
            for co in 0..cout {
                let mut mm = vec![vec![0f64; n]; n];
                for ci in 0..cin {
                    let patch = |r: usize, c: usize| f64::from(d[ci * np + r * n + c]);
                    for a in 0..n {
                        for b in 0..n {
                            let mut v = 0.0;
                            for r in 0..n {
                                for c in 0..n {
                                    v += bt[a][r] * patch(r, c) * bt[b][c];
                                }
                            }
                            mm[a][b] += v * f64::from(u[ci * np * cout + (n * a + b) * cout + co]);
                        }
                    }
                }
                for i in 0..t.tile() {
                    for j in 0..t.tile() {
                        let mut y = 0.0;
                        for a in 0..n {
                            for b in 0..n {
                                y += at[i][a] * mm[a][b] * at[j][b];
                            }
                        }
                        let mut want = 0.0;
                        for ci in 0..cin {
                            for ky in 0..3 {
                                for kx in 0..3 {
                                    want += f64::from(d[ci * np + (i + ky) * n + j + kx])
                                        * f64::from(wt[(ci * 9 + ky * 3 + kx) * cout + co]);
                                }
                            }
                        }
                        assert!(
                            (y - want).abs() < 1e-4,
                            "{t:?} ({co}, {i}, {j}): {y} vs {want}"
                        );
                    }
                }
            }
        }
    }

    #[test]
    fn tile_choice_follows_gemm_rows() {
        // The RCCV levels at 640x480: fine F(6x6), medium and coarse F(4x4).
        assert_eq!(WinoTile::by_size(120, 160), WinoTile::F6);
        assert_eq!(WinoTile::by_size(60, 80), WinoTile::F4);
        assert_eq!(WinoTile::by_size(30, 40), WinoTile::F4);
    }

    #[test]
    fn supports_only_3x3_s1_pad1_dense() {
        assert!(supports(&Conv2dShape::same(8, 8, 3, 1)));
        assert!(!supports(&Conv2dShape::same(8, 8, 3, 2)));
        assert!(!supports(&Conv2dShape::same(8, 8, 1, 1)));
        assert!(!supports(&Conv2dShape::same(8, 8, 3, 1).groups(2)));
        assert!(!supports(
            &Conv2dShape::same(8, 8, 3, 1).padding(Padding::Replicate)
        ));
    }
}
