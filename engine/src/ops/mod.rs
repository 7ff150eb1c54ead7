//! GPU ops. One op = one shader in `shaders/`, one host wrapper and CPU f32
//! twin in a file named like it here, and one test in `tests/gpu/`. Shaders
//! are registered in one place, [`registry`].
//!
//! Each wrapper declares its tolerance against the CPU twin beside it
//! (`TOLERANCE`), as a bound on |gpu − cpu| relative to the twin's RMS.

pub mod registry;

pub mod axpy;
pub mod compact;
pub mod conv2d;
pub mod conv2d_winograd;
pub mod copy;
pub mod cv_argmax;
pub mod image;
pub mod indirect;
pub mod norm;
pub mod peak;
pub mod pool;
pub mod reduce;
pub mod resize;
pub mod scale;
pub mod view_encoding;
pub mod view_store;

use crate::error::{Error, Result};
use crate::vk::{
    Binding, Bound, Context, Pipeline, PipelineDesc, Reflection, SpecValue, StorageMode, Tensor,
};
use registry::OpShader;
use std::collections::HashMap;
use std::sync::{Arc, Mutex, OnceLock};

/// Records one dispatch of `shader` (no specialization constants) with one
/// invocation per item of `n`.
pub(crate) fn record_cover<P: bytemuck::Pod>(
    g: &mut crate::vk::Graph,
    ctx: &Arc<Context>,
    label: &str,
    shader: &OpShader,
    bindings: &crate::vk::Named<'_>,
    push: &P,
    n: u64,
) -> Result<()> {
    let p = pipeline::<P>(ctx, shader, &[])?;
    let wg = p.workgroup_size()[0];
    g.dispatch(label, &p, bindings, push, crate::vk::Dispatch::cover(n, wg))?;
    Ok(())
}

/// The pipeline of `shader` for the context's storage mode, with the push
/// block `P` and `spec` checked against the shader's reflection.
pub(crate) fn pipeline<P>(
    ctx: &Arc<Context>,
    shader: &OpShader,
    spec: &[(u32, SpecValue)],
) -> Result<Arc<Pipeline>> {
    pipeline_in::<P>(ctx, ctx.storage(), shader, spec)
}

/// [`pipeline`] for the build of a given storage mode (f32 intermediates
/// of an FP16 engine).
pub(crate) fn pipeline_in<P>(
    ctx: &Arc<Context>,
    mode: StorageMode,
    shader: &OpShader,
    spec: &[(u32, SpecValue)],
) -> Result<Arc<Pipeline>> {
    ctx.pipeline(&PipelineDesc {
        shader: shader.source(mode),
        spec,
        push_bytes: std::mem::size_of::<P>(),
    })
}

/// What a kernel with a `SEGMENTED` build (shaders/seg.glsl) binds to one
/// named binding: `Blocks` tensors take their column blocks there (as many
/// bindings as the build has, [`crate::vk::SEG_BUILDS`]) and one range in
/// the plain build.
pub(crate) enum Bind<'a> {
    One(&'a Tensor),
    Blocks(&'a Tensor),
    Raw(Binding),
    /// One range per descriptor of an array binding.
    Each(Vec<Binding>),
}

/// The builds of a block-aware kernel: `[plain, SEGMENTED, SEGMENTED + SEG8]`
/// (shaders/seg.glsl; [`crate::vk::SEG_BUILDS`] bindings per blocked tensor).
pub type Builds = [&'static OpShader; 1 + crate::vk::SEG_BUILDS.len()];

/// The build of a kernel to run and the named bindings for it: the plain
/// build when no `Blocks` binding holds a column-blocked tensor, else the
/// narrowest segmented build whose reflected bindings hold every bound
/// tensor's blocks (the 8-binding builds need more descriptors per stage
/// than some devices have, so they are only created where 4 do not
/// suffice; the sparse conv's kernel map keeps 4 bindings in every build).
/// A tensor with more blocks than every build takes is [`Error::Budget`]
/// naming it and the binding.
pub(crate) fn expand_bindings<'n>(
    builds: Builds,
    binds: &[(&'n str, Bind<'_>)],
) -> Result<(&'static OpShader, Vec<(&'n str, Bound)>)> {
    let blocked: Vec<(&str, &Tensor, usize)> = binds
        .iter()
        .filter_map(|(name, b)| match b {
            Bind::Blocks(t) => t.blocks().map(|bl| (*name, *t, bl.count)),
            _ => None,
        })
        .collect();
    let plain = |b: &Bind<'_>| -> Bound {
        match b {
            Bind::Raw(b) => b.clone().into(),
            Bind::Each(v) => Bound::Each(v.clone()),
            Bind::One(t) | Bind::Blocks(t) => (*t).into(),
        }
    };
    if blocked.is_empty() {
        let bound = binds.iter().map(|(n, b)| (*n, plain(b))).collect();
        return Ok((builds[0], bound));
    }
    let mut short = None;
    for &shader in &builds[1..] {
        let widths = binding_widths(shader)?;
        let width = |name: &str| binding_width(&widths, name).unwrap_or(1);
        short = blocked.iter().find(|(name, _, n)| *n > width(name));
        if short.is_none() {
            let bound = binds
                .iter()
                .map(|(name, b)| match b {
                    Bind::Blocks(t) => (*name, Bound::Each(t.block_bindings(width(name)))),
                    _ => (*name, plain(b)),
                })
                .collect();
            return Ok((shader, bound));
        }
    }
    let (name, tensor, count) = short.copied().unwrap_or(blocked[0]);
    let width = binding_width(&binding_widths(builds[builds.len() - 1])?, name).unwrap_or(1);
    Err(Error::Budget {
        what: format!(
            "column blocks of `{}` at binding `{name}` of {} (its widest build takes {width})",
            tensor.name(),
            builds[0].name
        ),
        needed: count as u64,
        budget: width as u64,
    })
}

/// The descriptor count of each named binding of a shader, as reflected
/// (the same in both storage builds); reflected once per shader and kept,
/// since recordings ask for it on every blocked dispatch.
pub(crate) fn binding_widths(shader: &'static OpShader) -> Result<Arc<Vec<(String, usize)>>> {
    type Cache = Mutex<HashMap<&'static str, Arc<Vec<(String, usize)>>>>;
    static CACHE: OnceLock<Cache> = OnceLock::new();
    let cache = CACHE.get_or_init(Cache::default);
    if let Some(w) = cache
        .lock()
        .unwrap_or_else(|p| p.into_inner())
        .get(shader.name)
    {
        return Ok(w.clone());
    }
    let r = Reflection::of(&shader.source(StorageMode::F16))?;
    let widths: Arc<Vec<(String, usize)>> = Arc::new(
        r.bindings
            .iter()
            .map(|b| (b.name.clone(), b.count as usize))
            .collect(),
    );
    let mut c = cache.lock().unwrap_or_else(|p| p.into_inner());
    Ok(c.entry(shader.name).or_insert(widths).clone())
}

/// The descriptor count of binding `name` in `widths` ([`binding_widths`]).
pub(crate) fn binding_width(widths: &[(String, usize)], name: &str) -> Option<usize> {
    widths.iter().find(|(n, _)| n == name).map(|w| w.1)
}

/// Relative error summary of `got` against `want`: (max |d|, mean |d|) / RMS(want).
pub fn rel_error(got: &[f32], want: &[f32]) -> (f64, f64) {
    let n = want.len().max(1) as f64;
    let rms = (want.iter().map(|v| f64::from(*v).powi(2)).sum::<f64>() / n)
        .sqrt()
        .max(1e-30);
    let mut max = 0f64;
    let mut sum = 0f64;
    for (g, w) in got.iter().zip(want) {
        let d = (f64::from(*g) - f64::from(*w)).abs();
        let d = if d.is_nan() { f64::INFINITY } else { d };
        max = max.max(d);
        sum += d;
    }
    if got.len() != want.len() {
        return (f64::INFINITY, f64::INFINITY);
    }
    (max / rms, sum / n / rms)
}

/// Rounds through f16, as FP16 storage does.
pub fn round_f16(v: f32) -> f32 {
    half::f16::from_f32(v).to_f32()
}

/// Checks that an activation tensor has the storage dtype of the context.
pub(crate) fn check_storage(ctx: &Context, t: &crate::vk::Tensor) -> Result<()> {
    check_storage_in(ctx.storage(), t)
}

/// Checks that a tensor has the dtype of a storage mode.
pub(crate) fn check_storage_in(mode: StorageMode, t: &crate::vk::Tensor) -> Result<()> {
    let want = mode.dtype();
    if t.dtype() != want {
        return Err(crate::error::Error::tensor(
            t.name(),
            format!(
                "is {}, the engine's storage mode needs {}",
                t.dtype().name(),
                want.name()
            ),
        ));
    }
    Ok(())
}

pub(crate) fn check_numel(t: &crate::vk::Tensor, n: usize) -> Result<()> {
    if t.numel() != n {
        return Err(crate::error::Error::tensor(
            t.name(),
            format!("has {} elements, expected {n}", t.numel()),
        ));
    }
    Ok(())
}

/// Checks that `t` holds a u32 count at element `index` (a count tensor
/// written on the GPU: voxels, rows, active points).
pub(crate) fn check_count(t: &crate::vk::Tensor, index: u32) -> Result<()> {
    if t.dtype() != crate::vk::DType::U32 || t.numel() <= index as usize {
        return Err(crate::error::Error::tensor(
            t.name(),
            format!("needs a u32 count at index {index}"),
        ));
    }
    Ok(())
}

/// Checks that `t` is a plain (not column-blocked) `dtype` tensor of at
/// least `min` elements, for `what`.
pub(crate) fn check_plain(
    t: &crate::vk::Tensor,
    dtype: crate::vk::DType,
    min: usize,
    what: &str,
) -> Result<()> {
    if t.dtype() != dtype || t.numel() < min || t.blocks().is_some() {
        return Err(crate::error::Error::tensor(
            t.name(),
            format!(
                "{what} must be a plain {} tensor of ≥ {min} elements",
                dtype.name()
            ),
        ));
    }
    Ok(())
}

/// The `(C, H, W)` of a `[C, H, W]` tensor, or an error naming it.
pub(crate) fn chw(t: &crate::vk::Tensor) -> Result<(usize, usize, usize)> {
    match *t.shape() {
        [c, h, w] => Ok((c, h, w)),
        _ => Err(crate::error::Error::tensor(
            t.name(),
            format!("expected [C, H, W], got {:?}", t.shape()),
        )),
    }
}

/// Push block of the per-element `[C, H, W]` → `[C, H', W']` maps
/// (maxpool2.comp, upsample2x.comp): the input's sizes.
#[repr(C)]
#[derive(Clone, Copy, Debug, bytemuck::Pod, bytemuck::Zeroable)]
pub struct ChwPush {
    pub c: u32,
    pub h: u32,
    pub w: u32,
    pub _pad: u32,
}
const _: () = assert!(std::mem::size_of::<ChwPush>() == 16);

/// A per-element map from `[C, H, W]` to `[C, H', W']`
/// ([`ChwPush`]): its shader and its output shape (None: the input is too
/// small).
pub struct ChwMap {
    pub shader: &'static OpShader,
    pub out: fn(usize, usize, usize) -> Option<[usize; 3]>,
}

impl ChwMap {
    /// Records the map from `x` `[C, H, W]` to `y` (its shape checked), one
    /// invocation per output element.
    pub fn record(
        &self,
        g: &mut crate::vk::Graph,
        ctx: &Arc<Context>,
        label: &str,
        x: &crate::vk::Tensor,
        y: &crate::vk::Tensor,
    ) -> Result<()> {
        check_storage(ctx, x)?;
        check_storage(ctx, y)?;
        let (c, h, w) = chw(x)?;
        let want = (self.out)(c, h, w).ok_or_else(|| {
            crate::error::Error::tensor(
                x.name(),
                format!("[{c}, {h}, {w}] is too small for {label}"),
            )
        })?;
        if y.shape() != want {
            return Err(crate::error::Error::tensor(
                y.name(),
                format!("expected {want:?}, got {:?}", y.shape()),
            ));
        }
        let push = ChwPush {
            c: c as u32,
            h: h as u32,
            w: w as u32,
            _pad: 0,
        };
        let bindings = [("X", x.into()), ("Y", y.into())];
        record_cover(
            g,
            ctx,
            label,
            self.shader,
            &bindings,
            &push,
            y.numel() as u64,
        )
    }
}
