//! Depth preview on the GPU: per pixel, the depth plane with the largest
//! score of the cost volume's last channel (shaders/cv_argmax.comp); the CPU
//! twin is [`crate::preview::argmax_planes`]. Only the `[h, w]` plane
//! indices are read back per keyframe, not the whole `[C, D, h, w]` volume.

use super::{check_storage, record_cover, registry};
use crate::error::{Error, Result};
use crate::vk::{Context, DType, Graph, Tensor};
use std::sync::Arc;

#[repr(C)]
#[derive(Clone, Copy, Debug, bytemuck::Pod, bytemuck::Zeroable)]
pub struct ArgmaxPush {
    pub planes: u32,
    pub pixels: u32,
    /// First element of the scored channel (`(C − 1)·D·h·w`).
    pub base: u32,
    pub _pad: u32,
}
const _: () = assert!(std::mem::size_of::<ArgmaxPush>() == 16);

/// Records `out[y·w + x] = argmax_i cv[C − 1, i, y, x]`: `cv` a `[C, D, h, w]`
/// storage-dtype tensor, `out` a U32 tensor of `h·w` elements.
pub fn record(
    g: &mut Graph,
    ctx: &Arc<Context>,
    label: &str,
    cv: &Tensor,
    out: &Tensor,
) -> Result<()> {
    check_storage(ctx, cv)?;
    let &[c, d, h, w] = cv.shape() else {
        return Err(Error::tensor(
            cv.name(),
            format!("shape {:?}, expected [C, D, h, w]", cv.shape()),
        ));
    };
    if c == 0 || d == 0 {
        return Err(Error::tensor(cv.name(), "has no channel or plane"));
    }
    if out.dtype() != DType::U32 || out.numel() != h * w {
        return Err(Error::tensor(
            out.name(),
            format!(
                "is {} with {} elements, expected U32 with {}",
                out.dtype().name(),
                out.numel(),
                h * w
            ),
        ));
    }
    let too_big = |_| Error::tensor(cv.name(), "too large for 32-bit indexing");
    let push = ArgmaxPush {
        planes: u32::try_from(d).map_err(too_big)?,
        pixels: u32::try_from(h * w).map_err(too_big)?,
        base: u32::try_from((c - 1) * d * h * w).map_err(too_big)?,
        _pad: 0,
    };
    let bindings = [("V", cv.into()), ("A", out.into())];
    record_cover(
        g,
        ctx,
        label,
        &registry::CV_ARGMAX,
        &bindings,
        &push,
        (h * w) as u64,
    )
}
