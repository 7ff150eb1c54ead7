//! Image upload with normalisation on the GPU (shaders/normalize_image.comp):
//! RGB8 (packed RGBA8 words) → `[3, H, W]` of `(v − mean) / std`.

use super::{check_storage, record_cover, registry};
use crate::error::{Error, Result};
use crate::model::ModelConfig;
use crate::vk::{Context, DType, Graph, Tensor};
use std::sync::Arc;

#[repr(C)]
#[derive(Clone, Copy, Debug, bytemuck::Pod, bytemuck::Zeroable)]
pub struct NormPush {
    pub hw: u32,
    pub mean: [f32; 3],
    pub std: [f32; 3],
    pub _pad: u32,
}
const _: () = assert!(std::mem::size_of::<NormPush>() == 32);

/// Per-channel image statistics in 0–255 units: `y = (v − mean) / std` (docs/design.md §0.3).
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct PixelNorm {
    pub mean: [f32; 3],
    pub std: [f32; 3],
}

impl PixelNorm {
    /// The model's normalisation (`pixel_mean`, `pixel_std`; ScanNet's in the released model).
    pub fn of(cfg: &ModelConfig) -> PixelNorm {
        PixelNorm {
            mean: cfg.pixel_mean,
            std: cfg.pixel_std,
        }
    }
}

/// Packs RGB8 bytes into one u32 per pixel for upload.
pub fn pack_rgb(rgb: &[u8]) -> Vec<u32> {
    rgb.chunks_exact(3)
        .map(|p| u32::from(p[0]) | u32::from(p[1]) << 8 | u32::from(p[2]) << 16)
        .collect()
}

/// `rgba` u32 `[H·W]` → `y` `[3, H, W]`, normalised with `norm`.
pub fn record(
    g: &mut Graph,
    ctx: &Arc<Context>,
    label: &str,
    rgba: &Tensor,
    y: &Tensor,
    norm: &PixelNorm,
) -> Result<()> {
    check_storage(ctx, y)?;
    let [3, h, w] = *y.shape() else {
        return Err(Error::tensor(y.name(), "expected [3, H, W]"));
    };
    if rgba.dtype() != DType::U32 || rgba.numel() != h * w {
        return Err(Error::tensor(
            rgba.name(),
            format!("needs {} packed u32 pixels", h * w),
        ));
    }
    let push = NormPush {
        hw: (h * w) as u32,
        mean: norm.mean,
        std: norm.std,
        _pad: 0,
    };
    let bindings = [("X", rgba.into()), ("Y", y.into())];
    let shader = &registry::NORMALIZE_IMAGE;
    record_cover(g, ctx, label, shader, &bindings, &push, (h * w) as u64)
}

/// CPU twin.
pub fn reference(rgb: &[u8], h: usize, w: usize, norm: &PixelNorm) -> Vec<f32> {
    let mut out = vec![0f32; 3 * h * w];
    for i in 0..h * w {
        for c in 0..3 {
            out[c * h * w + i] = (f32::from(rgb[3 * i + c]) - norm.mean[c]) / norm.std[c];
        }
    }
    out
}
