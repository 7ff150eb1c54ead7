//! `cvrecon-tools`: converts the authors' PyTorch Lightning checkpoints into the engine's model
//! file (`cvrecon-model/1`, see [`cvrecon_model::model`]).
//!
//! Pipeline ([`convert_file`]):
//!
//! 1. [`Checkpoint::open`] reads the state dict of a Lightning `.ckpt`, a `torch.save` state dict
//!    or a safetensors state dict ([`checkpoint`], with the non-executing [`pickle`] reader; see
//!    there for why candle-core's reader is not used). The `cvrecon.` key prefix is optional.
//! 2. [`infer_config`] reads D, C, K, F, the per-level widths and the transformer depth off the
//!    shapes (heads from `hyper_parameters`, else 2) and cross-checks D and C across
//!    `cost_volume.mlp.net.4`, `cv_global_encoder.*`, `unshared_conv.*` and `depth_mlp`
//!    ([`ConvertError::Inconsistent`] names the disagreeing tensors).
//! 3. [`convert`] checks every entry of the [`plan`] (the state-dict view of the engine's layer
//!    table) for presence, dtype and shape, refuses unknown entries, verifies derived buffers
//!    against their formulas, transposes conv/linear weights, folds BatchNorms and builds a
//!    validated [`HostModel`](cvrecon_model::model::HostModel). Every entry ends up
//!    [`Disposition::Used`], `Folded`, `Derived` or `Ignored`.
//! 4. [`write_atomic`] writes the model file through a temporary file in the output directory
//!    and a rename, so a failed conversion never leaves a (partial) output file.

pub mod checkpoint;
pub mod convert;
mod error;
pub mod inspect;
pub mod pickle;
pub mod plan;

pub use checkpoint::{Checkpoint, SourceDtype, SourceFormat, SourceTensor, TensorData};
pub use convert::{
    convert, convert_file, infer_config, load_model, write_atomic, Conversion, CONVERTER,
};
pub use error::ConvertError;
pub use inspect::{inspect, Report};
pub use plan::{plan, Disposition, PlannedEntry};
