//! Uploading model weights to the device (once, at stage construction).

use crate::error::Result;
use crate::model::HostModel;
use crate::vk::{Context, Tensor};
use std::sync::Arc;

/// Uploads `name` from `model` (checked against `shape`, the error names the
/// path and expected vs found shape) as a tensor of the engine's storage dtype.
pub fn upload(
    ctx: &Arc<Context>,
    model: &HostModel,
    name: &str,
    shape: &[usize],
) -> Result<Tensor> {
    let t = model.get(name, shape)?;
    Tensor::from_f32(ctx, name, shape, ctx.storage().dtype(), &t.data)
}

/// Uploads `name` as f32 whatever the storage mode (for small per-channel
/// vectors such as biases and folded-BN shifts, where f32 costs nothing).
pub fn upload_f32(
    ctx: &Arc<Context>,
    model: &HostModel,
    name: &str,
    shape: &[usize],
) -> Result<Tensor> {
    let t = model.get(name, shape)?;
    Tensor::from_f32(ctx, name, shape, crate::vk::DType::F32, &t.data)
}
