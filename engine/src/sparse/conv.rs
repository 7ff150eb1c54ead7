//! Sparse convolution over a kernel map (shaders/sparse_conv.comp) and the
//! 1-channel output layer (shaders/sparse_logit.comp).
//!
//! `out[j] = act(Σ_k x[src(j,k)]·W[k] + bias + res[j])` with W `[K, cin, cout]`
//! (torchsparse layout, no transpose), the folded-BN shift as `bias` (f32),
//! an optional residual slice and ReLU, FP16 or FP32 storage and f32
//! accumulation. Inputs, outputs and residuals are column slices
//! ([`Cols`]), so `torchsparse.cat` is two producers writing disjoint
//! columns of one buffer (no copy pass).
//!
//! # Why implicit GEMM (measured on lavapipe: Mesa 22.3 llvmpipe, 2 shared cores)
//!
//! Implicit GEMM: one dispatch per conv; an invocation owns a register tile
//! of TM = 8 output rows × 8 output channels and walks the K offsets,
//! gathering the input rows its map names (shaders/sparse_conv.comp).
//! Gather-GEMM-scatter runs 3 dispatches per offset (gather the offset's
//! input rows, a dense GEMM with W[k], scatter-add into f32 accumulators)
//! over compacted per-offset pair lists.
//!
//! On the most expensive conv of the coarse UNet (k3, 128 → 96 channels,
//! sparse-a) the implicit GEMM was faster than gather-GEMM-scatter even
//! with the latter's pair lists given for free (docs/perf-log.md, "Sparse
//! convolution").
//!
//! On lavapipe every buffer load inside a loop is a per-lane loop costing
//! ~10–40 FMAs, so the kernel is load-bound and the register tile is what
//! matters; the waste of implicit GEMM (offsets without input still cost
//! their loads when a neighbouring row of the tile has one) is smaller than
//! gather-GEMM-scatter's extra passes over memory, before even counting the
//! per-offset pair compaction and the f32 epilogue pass it also needs.
//!
//! # Three kernels, one binding list ([`Kernel`])
//!
//! Where the device plan allows them (`KernelPolicy::sparse_fast`: 8-lane
//! subgroups with broadcasts, as for the dense fast conv) and the input is
//! quad-aligned, a conv runs on one of two subgroup kernels that share the
//! generic kernel's bindings and push constants (shaders/sparse_conv_sg.glsl).
//! Each has a 64-bit-word build and a `NO_INT64` one (32-bit pairs, for
//! devices without shaderInt64 or 64-bit broadcasts, and MoltenVK), picked by
//! `KernelPolicy::conv_words64`:
//! * [`Kernel::Fast`] (shaders/sparse_conv_fast.comp), wider outputs: a
//!   workgroup of 8 lanes owns 32 rows × 32·nh channels; each lane gathers 4
//!   rows' 4-channel quads with one 64-bit load each and the subgroup
//!   broadcasts them, so every gathered row feeds all of the tile's channels
//!   (the generic kernel re-gathers it once per 8-channel slice);
//! * [`Kernel::Rows`] (shaders/sparse_conv_rows.comp), outputs up to
//!   `vk::policy::SPARSE_ROWS_MAX_COUT` channels: each lane owns 8 rows and
//!   every channel, gathers its own rows and gets the weights by broadcast
//!   (a 32-channel tile would be 25–75 % padding at 24–8 channels).
//!
//! Both keep the generic kernel's order (offsets in index order, each
//! offset's product summed on its own, f32). The generic kernel runs
//! elsewhere (`CVRECON_NO_FAST_SPARSE=1` forces it). On sparse-a, per conv
//! and level, the subgroup kernels measured 1.5–5.7× faster than the generic
//! one, and the lanes-own-rows kernel 1.5–3.9× faster than the wide one at
//! 8 and 16 channels (docs/perf-log.md, "Sparse convolution", 2026-12-24).

use super::planes::{self, Planes};
use super::{Recorder, Rows, NONE};
use crate::error::{Error, Result};
use crate::model::HostModel;
use crate::ops::{check_plain, check_storage, expand_bindings, pipeline, registry, Bind};
use crate::vk::{Context, DType, SpecValue, Tensor};
use std::sync::Arc;

/// Most column blocks of a kernel map the sparse conv binds: its widest
/// build's `map` binding (shaders/seg.glsl `SEG_BUFFER_NARROW`, 4 in every
/// segmented build). A level whose maps need more cannot run.
pub(crate) fn map_blocks() -> Result<usize> {
    let shader = &registry::SPARSE_CONV_SEG8;
    crate::ops::binding_width(&crate::ops::binding_widths(shader)?, "map").ok_or_else(|| {
        Error::InterfaceMismatch {
            pipeline: shader.name.to_string(),
            reason: "no `map` binding".into(),
        }
    })
}

/// Output rows per invocation (the `TM` specialization constant; see the module docs).
pub const DEFAULT_TILE: u32 = 8;

/// Largest tile (`TM_MAX` in the shader).
pub const MAX_TILE: u32 = 8;

#[repr(C)]
#[derive(Clone, Copy, Debug, Default, bytemuck::Pod, bytemuck::Zeroable)]
pub struct SparseConvPush {
    pub count_index: u32,
    pub kvol: u32,
    pub cin: u32,
    pub cout: u32,
    pub x_stride: u32,
    pub x_col: u32,
    pub out_stride: u32,
    pub out_col: u32,
    pub res_stride: u32,
    pub res_col: u32,
    /// Row stride of the kernel map (its block width when column-blocked).
    pub map_stride: u32,
    /// Rows `[row0, row_end)` of this dispatch (a row chunk of the conv).
    pub row0: u32,
    pub row_end: u32,
    /// The z-plane pass of a `PLANES` build ([`super::planes`]), else 0.
    pub pass: u32,
    /// Texels from one kernel-map block to the next in a `TEXEL_X` build's
    /// one view over the map (0: not column-blocked).
    pub map_block: u32,
    /// The same for the input.
    pub x_block: u32,
}
const _: () = assert!(std::mem::size_of::<SparseConvPush>() == 64);

#[repr(C)]
#[derive(Clone, Copy, Debug, bytemuck::Pod, bytemuck::Zeroable)]
pub struct LogitPush {
    pub count_index: u32,
    pub channels: u32,
    pub f_stride: u32,
    pub f_col: u32,
    pub out_stride: u32,
    pub out_col: u32,
}
const _: () = assert!(std::mem::size_of::<LogitPush>() == 24);

/// One conv against the CPU twin: f32 accumulation in another order plus one
/// FP16 rounding of the output (2⁻¹¹ relative) and of the residual.
pub const TOLERANCE: f64 = 4e-3;

const F_RELU: u32 = 1;
const F_RES: u32 = 2;
const F_BIAS: u32 = 4;

/// Columns `[col, col + channels)` of every row of a row-major `[rows, stride]` tensor.
#[derive(Clone, Copy)]
pub struct Cols<'a> {
    pub t: &'a Tensor,
    pub stride: usize,
    pub col: usize,
}

impl<'a> Cols<'a> {
    /// The whole rows of a `[rows, C]` tensor.
    pub fn whole(t: &'a Tensor) -> Cols<'a> {
        let stride = t.shape().get(1).copied().unwrap_or(1);
        Cols { t, stride, col: 0 }
    }
    pub fn cols(t: &'a Tensor, col: usize) -> Cols<'a> {
        Cols {
            col,
            ..Self::whole(t)
        }
    }
    /// The row stride the shader indexes with: the block width of a
    /// column-blocked tensor (shaders/seg.glsl), else `stride`.
    pub fn phys_stride(&self) -> usize {
        self.t.blocks().map_or(self.stride, |b| b.width)
    }

    fn check(
        &self,
        ctx: &Context,
        what: &str,
        rows: usize,
        channels: usize,
        vec4: bool,
    ) -> Result<()> {
        check_storage(ctx, self.t)?;
        if let Some(b) = self.t.blocks() {
            let shape = self.t.shape();
            if self.stride != shape[1] || rows > shape[0] || self.col + channels > shape[1] {
                return Err(Error::tensor(
                    self.t.name(),
                    format!(
                        "{what}: a column-blocked {shape:?} tensor is only used with its own \
                         stride (got stride {}, columns {}..{}, {rows} rows)",
                        self.stride,
                        self.col,
                        self.col + channels
                    ),
                ));
            }
            if vec4 && (self.col % 4 != 0 || b.width % 4 != 0) {
                return Err(Error::tensor(
                    self.t.name(),
                    format!("{what}: column {} must be a multiple of 4", self.col),
                ));
            }
            return Ok(());
        }
        if self.col + channels > self.stride || rows * self.stride > self.t.numel() {
            return Err(Error::tensor(
                self.t.name(),
                format!(
                    "{what}: columns {}..{} of stride {} for {rows} rows exceed {} elements",
                    self.col,
                    self.col + channels,
                    self.stride,
                    self.t.numel()
                ),
            ));
        }
        if vec4 && (self.stride % 4 != 0 || self.col % 4 != 0) {
            return Err(Error::tensor(
                self.t.name(),
                format!(
                    "{what}: stride {} and column {} must be multiples of 4",
                    self.stride, self.col
                ),
            ));
        }
        Ok(())
    }
}

/// Which input row feeds output row j at offset k.
#[derive(Clone, Copy)]
pub enum MapRef<'a> {
    /// `map[j·kvol + k]` ([`NONE`] = none).
    Table { map: &'a Tensor, kvol: usize },
    /// Row j itself (1×1 convs).
    Identity,
    /// `map[2j]` at the one offset `map[2j + 1]` (transposed k2 s2 conv).
    Single(&'a Tensor),
    /// A k3 table (27 offsets) with its plane orders: the subgroup kernels
    /// run it as three z-plane passes where the plan has them
    /// ([`super::planes`]), every other kernel as the table.
    Planes(Planes<'a>),
}

/// A conv's weights on the device: W `[kvol, cin, cout]` in storage dtype,
/// bias (folded BN) `[cout]` in f32.
pub struct ConvWeights {
    pub w: Tensor,
    pub bias: Option<Tensor>,
    pub kvol: usize,
    pub cin: usize,
    pub cout: usize,
}

impl ConvWeights {
    /// `<name>.kernel` (and `<name>.bias` when `bias`) from the model.
    pub fn upload(
        ctx: &Arc<Context>,
        model: &HostModel,
        name: &str,
        kvol: usize,
        cin: usize,
        cout: usize,
        bias: bool,
    ) -> Result<ConvWeights> {
        let shape = crate::model::sparse_shape(kvol, cin, cout);
        let w = crate::weights::upload(
            ctx,
            model,
            &format!("{name}.kernel"),
            &shape,
            ctx.storage().dtype(),
        )?;
        let bias = if bias {
            Some(crate::weights::upload(
                ctx,
                model,
                &format!("{name}.bias"),
                &[cout],
                crate::vk::DType::F32,
            )?)
        } else {
            None
        };
        Ok(ConvWeights {
            w,
            bias,
            kvol,
            cin,
            cout,
        })
    }

    /// From host values (tests).
    pub fn from_host(
        ctx: &Arc<Context>,
        name: &str,
        w: &[f32],
        bias: Option<&[f32]>,
        kvol: usize,
        cin: usize,
        cout: usize,
    ) -> Result<ConvWeights> {
        let dtype = match ctx.storage() {
            crate::vk::StorageMode::F16 => DType::F16,
            crate::vk::StorageMode::F32 => DType::F32,
        };
        let w = Tensor::from_f32(ctx, name, &[kvol * cin * cout], dtype, w)?;
        let bias = match bias {
            Some(b) => Some(Tensor::from_f32(
                ctx,
                &format!("{name}.bias"),
                &[cout],
                DType::F32,
                b,
            )?),
            None => None,
        };
        Ok(ConvWeights {
            w,
            bias,
            kvol,
            cin,
            cout,
        })
    }
}

/// A conv's kernel map as the shader reads it.
struct ConvMap<'a> {
    /// Map mode of the shader: 0 table, 1 identity, 2 single.
    mode: u32,
    /// The map tensor (the weights as a stand-in for an identity map).
    t: &'a Tensor,
    kvol: usize,
    /// Row stride the shader indexes the map with.
    stride: usize,
}

impl<'a> ConvMap<'a> {
    /// Checks `map` against weights `w` and `rows` output rows of conv
    /// `name`, and resolves how the shader reads it.
    fn resolve(
        name: &str,
        map: MapRef<'a>,
        w: &'a ConvWeights,
        rows: usize,
    ) -> Result<ConvMap<'a>> {
        // A plane map reads its table like a table map.
        let table = match map {
            MapRef::Table { map, kvol } => Some((map, kvol)),
            MapRef::Planes(pl) => Some((pl.map, super::kmap::K3_VOL)),
            MapRef::Identity | MapRef::Single(_) => None,
        };
        let (mode, map_t, kvol) = match (table, map) {
            (Some((map, kvol)), _) => {
                if map.numel() < rows * kvol {
                    return Err(Error::tensor(
                        map.name(),
                        format!("needs ≥ {} entries", rows * kvol),
                    ));
                }
                if map.blocks().is_some() && map.shape()[1] != kvol {
                    return Err(Error::tensor(
                        map.name(),
                        format!("a column-blocked map must be [rows, {kvol}]"),
                    ));
                }
                (0u32, map, kvol)
            }
            (None, MapRef::Single(map)) => {
                if map.numel() < rows * 2 {
                    return Err(Error::tensor(
                        map.name(),
                        format!("needs ≥ {} entries", rows * 2),
                    ));
                }
                (2, map, w.kvol)
            }
            (None, _) => (1, &w.w, 1),
        };
        if kvol != w.kvol {
            return Err(Error::invalid(
                name,
                format!("map has {kvol} offsets, weights {}", w.kvol),
            ));
        }
        if mode != 1 && map_t.dtype() != DType::U32 {
            return Err(Error::tensor(map_t.name(), "kernel maps are u32"));
        }
        let map_stride = match (mode, map_t.blocks()) {
            (0, Some(b)) => b.width,
            (0, None) => kvol,
            (_, Some(_)) => {
                return Err(Error::tensor(
                    map_t.name(),
                    "only a k-offset table map may be column-blocked",
                ))
            }
            _ => 1,
        };
        Ok(ConvMap {
            mode,
            t: map_t,
            kvol,
            stride: map_stride,
        })
    }
}

/// The specialised epilogue flags: the map mode in bits 8.., then ReLU,
/// residual and bias.
fn epilogue_flags(mode: u32, relu: bool, res: bool, bias: bool) -> u32 {
    let mut flags = mode << 8;
    if relu {
        flags |= F_RELU;
    }
    if res {
        flags |= F_RES;
    }
    if bias {
        flags |= F_BIAS;
    }
    flags
}

/// Which kernel runs one conv, and its tile.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Kernel {
    /// shaders/sparse_conv.comp: `tile` rows × 4·`tn4` channels per invocation.
    Generic { tile: u32, tn4: u32 },
    /// shaders/sparse_conv_fast.comp: 32 rows × 32·`nh` channels per 8-lane
    /// workgroup (`nh` channel quads per lane).
    Fast { nh: u32 },
    /// shaders/sparse_conv_rows.comp: 64 rows × all `cq` (≤ 8) channel quads
    /// per 8-lane workgroup (narrow outputs).
    Rows { cq: u32 },
}

/// Rows one fast-kernel workgroup owns (`32` in shaders/sparse_conv_fast.comp:
/// 8 lanes gather 4 rows each).
pub const FAST_ROWS: u32 = 32;
/// Output channels of a fast-kernel tile per channel quad of a lane (8
/// lanes × 4 channels): a tile has `FAST_QUAD_CHANNELS · nh` channels.
pub const FAST_QUAD_CHANNELS: u32 = 4 * crate::vk::policy::FAST_CONV_SUBGROUP;
/// Most channel quads per lane of the fast kernel (its `NH`).
pub const FAST_MAX_NH: u32 = 3;
/// Rows one lanes-own-rows workgroup owns (`64` in
/// shaders/sparse_conv_rows.comp: 8 rows per lane).
pub const ROWS_ROWS: u32 = 64;

impl Kernel {
    /// The kernel for a conv with `cout` output channels: a subgroup kernel
    /// where the device runs them and the input is quad-aligned (the
    /// lanes-own-rows one up to `KernelPolicy::sparse_rows_max_cout`
    /// channels), else the generic one with row tile `tile`. Measured per
    /// conv in docs/perf-log.md ("Sparse convolution").
    pub fn choose(
        policy: &crate::vk::KernelPolicy,
        x_vec4: bool,
        cout: usize,
        tile: u32,
    ) -> Kernel {
        if policy.sparse_fast.on && x_vec4 {
            if cout <= policy.sparse_rows_max_cout as usize {
                return Kernel::Rows {
                    cq: (cout / 4) as u32,
                };
            }
            return Kernel::Fast {
                nh: fast_quads(cout),
            };
        }
        Kernel::Generic {
            tile: tile.clamp(1, MAX_TILE),
            // Four output channels per vec4; two vec4s per invocation when they fit.
            tn4: if cout % 8 == 0 { 2 } else { 1 },
        }
    }

    /// The shader builds this kernel runs (plain and column-blocked): the
    /// subgroup kernels' `TEXEL_X` builds where `texel` ([`texel_input`]),
    /// else their 64-bit-word or `NO_INT64` builds as the plan's
    /// `conv_words64` says; the generic kernel's vec4 or scalar-input build.
    pub fn builds(
        &self,
        policy: &crate::vk::KernelPolicy,
        x_vec4: bool,
        texel: bool,
    ) -> crate::ops::Builds {
        let words64 = policy.conv_words64.on;
        match self {
            Kernel::Fast { .. } if texel => registry::SPARSE_CONV_FAST_TEXEL_BUILDS,
            Kernel::Rows { .. } if texel => registry::SPARSE_CONV_ROWS_TEXEL_BUILDS,
            Kernel::Fast { .. } if words64 => registry::SPARSE_CONV_FAST_BUILDS,
            Kernel::Fast { .. } => registry::SPARSE_CONV_FAST_NO64_BUILDS,
            Kernel::Rows { .. } if words64 => registry::SPARSE_CONV_ROWS_BUILDS,
            Kernel::Rows { .. } => registry::SPARSE_CONV_ROWS_NO64_BUILDS,
            Kernel::Generic { .. } if x_vec4 => registry::SPARSE_CONV_BUILDS,
            Kernel::Generic { .. } => registry::SPARSE_CONV_XS_BUILDS,
        }
    }

    /// The `PLANES` build of a subgroup kernel (plain tensors only), in the
    /// plan's word size; `None` for the generic kernel.
    pub fn plane_build(
        &self,
        policy: &crate::vk::KernelPolicy,
    ) -> Option<&'static crate::ops::registry::OpShader> {
        let words64 = policy.conv_words64.on;
        match self {
            Kernel::Fast { .. } if words64 => Some(&registry::SPARSE_CONV_FAST_PLANES),
            Kernel::Fast { .. } => Some(&registry::SPARSE_CONV_FAST_PLANES_NO64),
            Kernel::Rows { .. } if words64 => Some(&registry::SPARSE_CONV_ROWS_PLANES),
            Kernel::Rows { .. } => Some(&registry::SPARSE_CONV_ROWS_PLANES_NO64),
            Kernel::Generic { .. } => None,
        }
    }

    /// Output rows each invocation owns (a workgroup owns this many times
    /// its size).
    pub fn rows_per_invocation(&self) -> u32 {
        match *self {
            Kernel::Generic { tile, .. } => tile,
            Kernel::Fast { .. } => FAST_ROWS / crate::vk::policy::FAST_CONV_SUBGROUP,
            Kernel::Rows { .. } => ROWS_ROWS / crate::vk::policy::FAST_CONV_SUBGROUP,
        }
    }

    /// The specialization constants and the channel-tile count (z) of a
    /// dispatch with epilogue `flags` and `cout` output channels.
    fn spec(&self, flags: u32, cout: u32) -> (Vec<(u32, SpecValue)>, u32) {
        match *self {
            Kernel::Generic { tile, tn4 } => (
                vec![
                    (0, SpecValue::U32(tile)),
                    (1, SpecValue::U32(tn4)),
                    (2, SpecValue::U32(flags)),
                ],
                cout / (4 * tn4),
            ),
            Kernel::Fast { nh } => (
                vec![(0, SpecValue::U32(nh)), (2, SpecValue::U32(flags))],
                cout.div_ceil(FAST_QUAD_CHANNELS * nh),
            ),
            Kernel::Rows { cq } => (vec![(0, SpecValue::U32(cq)), (2, SpecValue::U32(flags))], 1),
        }
    }
}

/// The fast kernel's channel quads per lane for `cout` channels: the fewest
/// padded channels (`FAST_QUAD_CHANNELS · nh` per workgroup), the wider
/// tile on a tie.
pub fn fast_quads(cout: usize) -> u32 {
    (1..=FAST_MAX_NH)
        .min_by_key(|&nh| {
            let tile = (FAST_QUAD_CHANNELS * nh) as usize;
            (cout.div_ceil(tile) * tile, FAST_MAX_NH - nh)
        })
        .unwrap_or(1)
}

/// Records one conv over the `counted` rows: one dispatch per row chunk,
/// or per chunk and z plane where the map has plane orders and the plan
/// runs them ([`plane_passes`]).
#[allow(clippy::too_many_arguments)]
pub fn record(
    r: &mut Recorder<'_>,
    name: &str,
    counted: Rows<'_>,
    map: MapRef<'_>,
    x: Cols<'_>,
    w: &ConvWeights,
    res: Option<Cols<'_>>,
    relu: bool,
    out: Cols<'_>,
    tile: u32,
) -> Result<()> {
    let ctx = r.ctx.clone();
    let (count, count_index, cap) = (counted.count, counted.index, counted.cap);
    if w.cout % 4 != 0 || w.cin == 0 {
        return Err(Error::invalid(
            name,
            format!(
                "cout {} must be a multiple of 4 (cin {} ≥ 1)",
                w.cout, w.cin
            ),
        ));
    }
    let rows = cap as usize;
    // Input rows are only bounded by the map; require the output's row count.
    x.check(&ctx, "input", 1, w.cin, false)?;
    out.check(&ctx, "output", rows, w.cout, true)?;
    if let Some(res) = &res {
        res.check(&ctx, "residual", rows, w.cout, true)?;
    }
    let m = ConvMap::resolve(name, map, w, rows)?;
    let flags = epilogue_flags(m.mode, relu, res.is_some(), w.bias.is_some());
    let x_vec4 = w.cin % 4 == 0 && x.phys_stride() % 4 == 0 && x.col % 4 == 0;
    let kernel = Kernel::choose(ctx.policy(), x_vec4, w.cout, tile);
    let bias = w.bias.as_ref().unwrap_or(&w.w);
    let res_t = res.map(|s| s.t).unwrap_or(&w.w);
    let texel = texel_input(&ctx, &[m.t, x.t, &w.w]);
    // A texel build takes the map and the input as one view each, blocks
    // and all (shaders/sparse_conv_sg.glsl).
    let (map_bind, x_bind) = match texel {
        true => (Bind::One(m.t), Bind::One(x.t)),
        false => (Bind::Blocks(m.t), Bind::Blocks(x.t)),
    };
    let (shader, mut bindings) = expand_bindings(
        kernel.builds(ctx.policy(), x_vec4, texel),
        &[
            ("C", Bind::One(count)),
            ("map", map_bind),
            ("x", x_bind),
            ("W", Bind::One(&w.w)),
            ("B", Bind::One(bias)),
            ("res", Bind::Blocks(res_t)),
            ("outv", Bind::Blocks(out.t)),
        ],
    )?;
    let planes = match map {
        MapRef::Planes(pl) => plane_passes(&ctx, kernel, pl, &[x.t, res_t, out.t], rows, w.cout)?,
        _ => None,
    };
    let (shader, passes) = match planes {
        Some((pl, build)) => {
            bindings.push(("Perm", pl.perm.into()));
            bindings.push(("Acc", pl.acc.into()));
            (build, planes::PLANES as u32)
        }
        _ => (shader, 1),
    };
    // Without a residual the res binding is a stand-in that is never read
    // (F_RES off); its stride only has to be non-zero.
    let (res_stride, res_col) = match res {
        Some(s) => (s.phys_stride(), s.col),
        None => (1, 0),
    };
    let push = SparseConvPush {
        count_index,
        kvol: m.kvol as u32,
        cin: w.cin as u32,
        cout: w.cout as u32,
        x_stride: x.phys_stride() as u32,
        x_col: x.col as u32,
        out_stride: out.phys_stride() as u32,
        out_col: out.col as u32,
        res_stride: res_stride as u32,
        res_col: res_col as u32,
        map_stride: m.stride as u32,
        row0: 0,
        row_end: 0,
        pass: 0,
        map_block: block_texels(m.t),
        x_block: block_texels(x.t),
    };
    // Row chunks bound each dispatch's work (the policy's dispatch budget,
    // counted in multiply-adds of every offset the dispatch walks).
    let per_row = 2.0 * (m.kvol * w.cin * w.cout) as f64 / f64::from(passes);
    let label = r.label(name);
    // The map mode and the epilogue flags are specialised too: llvmpipe pays
    // for branches on push-constant values in the per-offset loop (sparse-a,
    // `sparse_bench`, same machine state: coarse / medium / fine 1250 / 359 /
    // 253 ms -> 1235 / 347 / 223–230 ms). The plane pass is a push constant:
    // it only bounds that loop and picks the prologue and epilogue, and one
    // pipeline serves the three passes (lavapipe compiles each pipeline).
    let (spec, z) = kernel.spec(flags, w.cout as u32);
    let p = pipeline::<SparseConvPush>(&ctx, shader, &spec)?;
    let wg_rows = kernel.rows_per_invocation() * p.workgroup_size()[0];
    let chunk = ctx.policy().rows_per_dispatch(per_row, wg_rows);
    // Every pass covers the same positions, so the same chunks.
    let ds = r.chunked_z(counted, wg_rows, chunk, z)?;
    let n = ds.len();
    for pass in 0..passes {
        for (c, (d, rows)) in ds.iter().cloned().enumerate() {
            let push = SparseConvPush {
                row0: rows.start,
                row_end: rows.end,
                pass,
                ..push
            };
            let label = match (passes, n) {
                (1, 1) => label.clone(),
                (1, _) => format!("{label}[{c}/{n}]"),
                (_, 1) => format!("{label}.z{pass}"),
                _ => format!("{label}.z{pass}[{c}/{n}]"),
            };
            r.g.dispatch(&label, &p, &bindings, &push, d)?;
        }
    }
    Ok(())
}

/// Whether a subgroup kernel reads its kernel map, input and weights
/// (`tensors`) from storage texel buffers: where the plan says so and each
/// fits one texel view over its whole buffer (a u32, or an FP16 or FP32
/// channel quad per texel); else the storage-buffer builds. (Column blocks
/// start 256 bytes apart, so whole texels apart.)
pub fn texel_input(ctx: &Context, tensors: &[&Tensor]) -> bool {
    let max = u64::from(ctx.info().limits.max_texel_buffer_elements);
    ctx.policy().sparse_texel.on
        && tensors
            .iter()
            .all(|t| t.buffer().size() / texel_bytes(t) <= max)
}

/// Bytes of one texel of `t` in a `TEXEL_X` build: a u32 of a kernel map,
/// else a channel quad.
fn texel_bytes(t: &Tensor) -> u64 {
    let elem = t.dtype().size() as u64;
    if t.dtype() == DType::U32 {
        elem
    } else {
        4 * elem
    }
}

/// Texels from one block of `t` to the next in a `TEXEL_X` build's one view
/// over it (0 when it is not column-blocked). Where that build runs, the
/// whole buffer is within maxTexelBufferElements, a u32 ([`texel_input`]).
fn block_texels(t: &Tensor) -> u32 {
    t.blocks()
        .map_or(0, |b| (b.stride_bytes / texel_bytes(t)) as u32)
}

/// The plane orders a conv runs with and `kernel`'s `PLANES` build: `Some`
/// where the plan has plane passes, `kernel` is a subgroup kernel and every
/// bound tensor is plain (the `PLANES` builds have no column-blocked
/// variant: such a conv runs its table in one pass); the caller's orders
/// and scratch are checked.
fn plane_passes<'a>(
    ctx: &Context,
    kernel: Kernel,
    pl: Planes<'a>,
    tensors: &[&Tensor],
    rows: usize,
    cout: usize,
) -> Result<Option<(Planes<'a>, &'static crate::ops::registry::OpShader)>> {
    let Some(build) = kernel
        .plane_build(ctx.policy())
        .filter(|_| ctx.policy().sparse_planes.on)
    else {
        return Ok(None);
    };
    if tensors
        .iter()
        .chain([&pl.map])
        .any(|t| t.blocks().is_some())
    {
        return Ok(None);
    }
    check_plain(pl.perm, DType::U32, planes::PLANES * rows, "plane orders")?;
    check_plain(pl.acc, DType::F32, rows * cout, "plane sums")?;
    Ok(Some((pl, build)))
}

/// Records `out[j] = f[j] · w` (one output channel, no bias) for `rows`;
/// `w` holds `channels` values.
pub fn record_logit(
    r: &mut Recorder<'_>,
    name: &str,
    rows: Rows<'_>,
    f: Cols<'_>,
    channels: usize,
    w: &Tensor,
    out: Cols<'_>,
) -> Result<()> {
    let ctx = r.ctx.clone();
    let (count, count_index, cap) = (rows.count, rows.index, rows.cap);
    f.check(&ctx, "features", cap as usize, channels, false)?;
    out.check(&ctx, "logits", cap as usize, 1, false)?;
    check_storage(&ctx, w)?;
    if w.numel() < channels {
        return Err(Error::tensor(w.name(), format!("needs {channels} weights")));
    }
    let (shader, bindings) = expand_bindings(
        registry::SPARSE_LOGIT_BUILDS,
        &[
            ("C", Bind::One(count)),
            ("f", Bind::Blocks(f.t)),
            ("W", Bind::One(w)),
            ("O", Bind::One(out.t)),
        ],
    )?;
    if out.t.blocks().is_some() {
        return Err(Error::tensor(
            out.t.name(),
            "logits cannot be column-blocked",
        ));
    }
    let p = pipeline::<LogitPush>(&ctx, shader, &[])?;
    r.dispatch_rows(
        name,
        &p,
        rows,
        &bindings,
        &LogitPush {
            count_index,
            channels: channels as u32,
            f_stride: f.phys_stride() as u32,
            f_col: f.col as u32,
            out_stride: out.stride as u32,
            out_col: out.col as u32,
        },
    )?;
    Ok(())
}

/// A host column slice (CPU twins).
#[derive(Clone, Copy)]
pub struct HostSlice<'a> {
    pub data: &'a [f32],
    pub stride: usize,
    pub col: usize,
}

impl<'a> HostSlice<'a> {
    pub fn whole(data: &'a [f32], channels: usize) -> HostSlice<'a> {
        HostSlice {
            data,
            stride: channels,
            col: 0,
        }
    }
    fn row(&self, r: usize, channels: usize) -> &'a [f32] {
        let b = r * self.stride + self.col;
        &self.data[b..b + channels]
    }
}

/// A host kernel map (CPU twins).
#[derive(Clone, Copy)]
pub enum HostMap<'a> {
    Table { map: &'a [u32], kvol: usize },
    Identity,
    Single(&'a [[u32; 2]]),
}

impl HostMap<'_> {
    fn src(&self, j: usize, k: usize) -> u32 {
        match self {
            HostMap::Table { map, kvol } => map[j * kvol + k],
            HostMap::Identity => j as u32,
            HostMap::Single(m) => {
                if m[j][1] as usize == k {
                    m[j][0]
                } else {
                    NONE
                }
            }
        }
    }
}

/// CPU twin (f32): torchsparse's CPU order, zero then offsets 0..K−1, each
/// offset's product summed on its own. Returns `[n_out, cout]`.
#[allow(clippy::too_many_arguments)]
pub fn reference(
    n_out: usize,
    map: HostMap<'_>,
    x: HostSlice<'_>,
    w: &[f32],
    kvol: usize,
    cin: usize,
    cout: usize,
    bias: Option<&[f32]>,
    res: Option<HostSlice<'_>>,
    relu: bool,
) -> Vec<f32> {
    let mut out = vec![0f32; n_out * cout];
    let mut part = vec![0f32; cout];
    for j in 0..n_out {
        let acc = &mut out[j * cout..(j + 1) * cout];
        for k in 0..kvol {
            let s = map.src(j, k);
            if s == NONE {
                continue;
            }
            part.iter_mut().for_each(|v| *v = 0.0);
            let xr = x.row(s as usize, cin);
            let wk = &w[k * cin * cout..(k + 1) * cin * cout];
            for (c, &xv) in xr.iter().enumerate() {
                for (p, &wv) in part.iter_mut().zip(&wk[c * cout..(c + 1) * cout]) {
                    *p += xv * wv;
                }
            }
            acc.iter_mut().zip(&part).for_each(|(a, p)| *a += p);
        }
        if let Some(b) = bias {
            acc.iter_mut().zip(b).for_each(|(a, b)| *a += b);
        }
        if let Some(res) = &res {
            acc.iter_mut()
                .zip(res.row(j, cout))
                .for_each(|(a, r)| *a += r);
        }
        if relu {
            acc.iter_mut().for_each(|a| *a = a.max(0.0));
        }
    }
    out
}

/// CPU twin of the output layer: `[n]`.
pub fn reference_logit(f: HostSlice<'_>, n: usize, channels: usize, w: &[f32]) -> Vec<f32> {
    (0..n)
        .map(|j| f.row(j, channels).iter().zip(w).map(|(a, b)| a * b).sum())
        .collect()
}
