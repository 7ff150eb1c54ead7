//! The engine model file: format, [`ModelConfig`], layer table and host-side loading.
//!
//! Pure host code (no Vulkan). `cvrecon-convert` (crate `cvrecon-tools`) writes these files from
//! the authors' PyTorch Lightning checkpoints; the GPU upload builds on [`HostModel`].
//!
//! # File format (`cvrecon-model/1`, extension `.cvrm`)
//!
//! A [safetensors](https://github.com/huggingface/safetensors) file whose `__metadata__` holds
//!
//! * `format` = [`FORMAT_VERSION`] (`cvrecon-model/1`); any other value is refused with
//!   [`ModelError::UnsupportedVersion`];
//! * `config` = the JSON of [`ModelConfig`] (D, C, K, F, attention heads and layers, per-level 2D
//!   and UNet widths, depth range, image normalisation, voxel sizes, storage dtype, and the
//!   source checkpoint's file name, SHA-256 and the converter version).
//!
//! Every float tensor is stored in the config's [`StorageDtype`] (F16 by default, F32 for the
//! engine's FP32 parity mode). The set of tensors, their shapes and their roles are fixed by the
//! config: [`expected_tensors`] computes them from [`layers`], the one table that both the
//! converter and [`HostModel::load`] use. A file with a missing, extra or misshapen tensor does
//! not load.
//!
//! # Names and layouts
//!
//! Tensor names are the state-dict keys without the `cvrecon.` prefix. Layouts are chosen so that
//! the engine never transposes at load ([`TensorKind`] keeps the original dimensions):
//!
//! * Conv2d weight `[cout, cin/g, kh, kw]` → `[cin/g·kh·kw, cout]` (= `weight.reshape(cout, -1).T`,
//!   rows in PyTorch's (ci, ky, kx) order).
//! * Linear weight `[out, in]` → `[in, out]` (attention `in_proj_weight` `[3E, E]` → `[E, 3E]`).
//! * torchsparse kernels `[K, in, out]` / `[in, out]` unchanged.
//! * A BatchNorm (eps 1e-5) directly after a conv / sparse conv, with no non-linearity between,
//!   is folded: scale = γ/√(σ²+ε) multiplies the weight's output column, and `<conv>.bias` =
//!   β − μ·scale + bias·scale (created when the conv had none). See [`Layer::folded_bn`].
//! * The FPN's pre-activation BNs (`cnn2d.{inner1,inner2,out1,out2,out3}.0`, BN → ReLU → conv)
//!   cannot be folded and are stored as `<bn>.scale` and `<bn>.shift`.
//! * Derived buffers (`upsampler.*`, `matching_encoder.net.3.1.filt`,
//!   `cost_volume.linear_ramp_1d11`, `cost_volume.backprojector.pix_coords_13N`,
//!   `cost_volume.projector.eps`) and `num_batches_tracked` are not stored; [`Derived::values`]
//!   gives the formulas the engine recomputes (and the converter checks).

mod config;
mod error;
mod file;
mod layers;

pub use config::{decimal_f64, sha256_hex, Level, ModelConfig, Provenance, StorageDtype, MAX_DIM};
pub use error::ModelError;
pub use file::{
    is_model_file, HostModel, HostTensor, ModelPath, CONFIG_KEY, FILE_EXTENSION, FORMAT_KEY,
    FORMAT_VERSION,
};
pub use layers::{
    expected_tensors, layer_tensors, layers, sparse_shape, Derived, DerivedValues, Layer, LayerOp,
    TensorKind, TensorSpec, BN_EPS, CV_MLP_HIDDEN, CV_SIZE, UPSAMPLE_OFFSETS,
    VIEW_ENCODING_CHANNELS,
};
