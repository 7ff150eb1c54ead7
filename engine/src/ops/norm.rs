//! InstanceNorm as statistics + a fused affine (shaders/channel_stats.comp,
//! shaders/channel_affine.comp). The statistics kernel writes per-channel
//! `[scale | shift]`, which a following conv applies in its prologue (with
//! its activation), so the normalised tensor is only materialised where no
//! conv follows (`record_affine`).

use super::conv2d::Act;
use super::{check_storage, pipeline, record_cover, registry};
use crate::error::{Error, Result};
use crate::vk::{Binding, Buffer, Context, DType, Dispatch, Graph, Tensor};
use std::sync::Arc;

#[repr(C)]
#[derive(Clone, Copy, Debug, bytemuck::Pod, bytemuck::Zeroable)]
pub struct StatsPush {
    pub c: u32,
    pub hw: u32,
    pub eps: f32,
    pub _pad: u32,
}
const _: () = assert!(std::mem::size_of::<StatsPush>() == 16);

#[repr(C)]
#[derive(Clone, Copy, Debug, bytemuck::Pod, bytemuck::Zeroable)]
pub struct AffinePush {
    pub c: u32,
    pub hw: u32,
    pub act: u32,
    pub slope: f32,
    pub slot_index: u32,
    pub slot_stride: u32,
    pub _pad: [u32; 2],
}
const _: () = assert!(std::mem::size_of::<AffinePush>() == 32);

/// Statistics are f32 over FP16 inputs (exact inputs, f32 sums): the
/// normalised output differs from the twin by the output rounding only.
pub const TOLERANCE_F16: (f64, f64) = (4e-3, 1e-3);

/// InstanceNorm eps (docs/design.md §1).
pub const EPS: f32 = 1e-5;

/// Records `affine = [1/σ | −μ/σ]` per channel of `x` `[C, H, W]` (f32 `[2C]`).
pub fn record_stats(
    g: &mut Graph,
    ctx: &Arc<Context>,
    label: &str,
    x: &Tensor,
    affine: &Tensor,
) -> Result<()> {
    check_storage(ctx, x)?;
    let (c, h, w) = super::chw(x)?;
    if affine.dtype() != DType::F32 || affine.numel() != 2 * c {
        return Err(Error::tensor(
            affine.name(),
            format!("needs 2×{c} f32 values"),
        ));
    }
    let p = pipeline::<StatsPush>(ctx, &registry::CHANNEL_STATS, &[])?;
    let push = StatsPush {
        c: c as u32,
        hw: (h * w) as u32,
        eps: EPS,
        _pad: 0,
    };
    g.dispatch(
        label,
        &p,
        &[("X", x.into()), ("O", affine.into())],
        &push,
        Dispatch::Fixed([c as u32, 1, 1]),
    )?;
    Ok(())
}

/// Records `y[slot·stride + i] = act(x·scale + shift)`, the slot read at run
/// time from `slots[slot_index]` (u32). `slot_stride` = elements per slot.
#[allow(clippy::too_many_arguments)]
pub fn record_affine(
    g: &mut Graph,
    ctx: &Arc<Context>,
    label: &str,
    x: &Tensor,
    affine: &Tensor,
    act: Act,
    slots: &Arc<Buffer>,
    slot_index: u32,
    y: &Tensor,
) -> Result<()> {
    check_storage(ctx, x)?;
    check_storage(ctx, y)?;
    let (c, h, w) = super::chw(x)?;
    if y.numel() % x.numel() != 0 {
        return Err(Error::tensor(
            y.name(),
            format!("must hold whole slots of {} elements", x.numel()),
        ));
    }
    let (act, slope) = match act {
        Act::None => (0, 0.0),
        Act::Relu => (1, 0.0),
        Act::Leaky(s) => (2, s),
    };
    let push = AffinePush {
        c: c as u32,
        hw: (h * w) as u32,
        act,
        slope,
        slot_index,
        slot_stride: x.numel() as u32,
        _pad: [0; 2],
    };
    let slot_binding = Binding::range(slots, 0, (u64::from(slot_index) + 1) * 4);
    let bindings = [
        ("X", x.into()),
        ("A", affine.into()),
        ("S", slot_binding.into()),
        ("Y", y.into()),
    ];
    let (shader, n) = (&registry::CHANNEL_AFFINE, x.numel() as u64);
    record_cover(g, ctx, label, shader, &bindings, &push, n)
}

/// CPU twin of InstanceNorm (+ activation): biased variance, eps 1e-5.
pub fn reference_instance_norm(x: &[f32], c: usize, hw: usize, act: Act) -> Vec<f32> {
    let mut out = vec![0f32; x.len()];
    for ch in 0..c {
        let s = &x[ch * hw..(ch + 1) * hw];
        let mean = s.iter().map(|v| f64::from(*v)).sum::<f64>() / hw as f64;
        let var = s
            .iter()
            .map(|v| (f64::from(*v) - mean).powi(2))
            .sum::<f64>()
            / hw as f64;
        let inv = 1.0 / (var + f64::from(EPS)).sqrt();
        for (o, v) in out[ch * hw..(ch + 1) * hw].iter_mut().zip(s) {
            *o = act.apply(((f64::from(*v) - mean) * inv) as f32);
        }
    }
    out
}
