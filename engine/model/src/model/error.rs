//! [`ModelError`]: everything that can go wrong reading, validating or writing a model file.

use std::path::PathBuf;

/// An error of the model-file layer. Every variant names the file, key or tensor at fault.
#[derive(Debug, thiserror::Error)]
pub enum ModelError {
    /// The file could not be read or written.
    #[error("{}: {source}", path.display())]
    Io {
        path: PathBuf,
        #[source]
        source: std::io::Error,
    },
    /// The bytes are not a safetensors file with cvrecon metadata.
    #[error("not a cvrecon model file: {reason}")]
    NotAModelFile { reason: String },
    /// The `format` metadata names a version this build cannot read.
    #[error("unsupported model file format {found:?} (this build reads {supported:?})")]
    UnsupportedVersion {
        found: String,
        supported: &'static str,
    },
    /// The `config` metadata is not valid JSON for [`ModelConfig`](super::ModelConfig).
    #[error("model config is not valid: {reason}")]
    ConfigSyntax { reason: String },
    /// The config parses but describes a network the engine does not support.
    #[error("unsupported model config: {field}: {reason}")]
    InvalidConfig { field: &'static str, reason: String },
    /// A tensor the config requires is absent.
    #[error("missing tensor {name}")]
    MissingTensor { name: String },
    /// A tensor the config does not know about is present.
    #[error("unexpected tensor {name} (not part of this config's layer table)")]
    UnexpectedTensor { name: String },
    /// A tensor has the wrong shape.
    #[error("tensor {name}: expected shape {expected:?}, found {found:?}")]
    ShapeMismatch {
        name: String,
        expected: Vec<usize>,
        found: Vec<usize>,
    },
    /// A tensor has the wrong element type.
    #[error("tensor {name}: expected dtype {expected}, found {found}")]
    DType {
        name: String,
        expected: String,
        found: String,
    },
    /// A tensor's data length does not match its shape.
    #[error("tensor {name}: {len} values do not fill shape {shape:?}")]
    DataLength {
        name: String,
        len: usize,
        shape: Vec<usize>,
    },
    /// A tensor has a different role than the layer table gives it.
    #[error("tensor {name}: kind {found} does not match the layer table ({expected})")]
    KindMismatch {
        name: String,
        expected: String,
        found: String,
    },
    /// safetensors refused to serialize the tensors.
    #[error("cannot serialize model file: {reason}")]
    Serialize { reason: String },
}
