//! Uploading model weights to the device (once, at stage construction).

use crate::error::Result;
use crate::model::HostModel;
use crate::vk::{Context, DType, Tensor};
use std::sync::Arc;

/// Uploads `name` from `model` (checked against `shape`, the error names the
/// path and expected vs found shape) as a `dtype` tensor: the engine's
/// storage dtype for weights, f32 for small per-channel vectors such as
/// biases and folded-BN shifts (where f32 costs nothing).
pub fn upload(
    ctx: &Arc<Context>,
    model: &HostModel,
    name: &str,
    shape: &[usize],
    dtype: DType,
) -> Result<Tensor> {
    let t = model.get(name, shape)?;
    Tensor::from_f32(ctx, name, shape, dtype, &t.data)
}
