//! [`ConvertError`]: everything that can go wrong reading or converting a checkpoint.

use std::path::PathBuf;

use cvrecon_model::model::ModelError;

/// A conversion error. Every variant names the file, archive member or state-dict entry at fault.
#[derive(Debug, thiserror::Error)]
pub enum ConvertError {
    /// A file could not be read or written.
    #[error("{}: {source}", path.display())]
    Io {
        path: PathBuf,
        #[source]
        source: std::io::Error,
    },
    /// The file is not in a format the converter reads.
    #[error("{} is not a checkpoint: {reason}", path.display())]
    NotACheckpoint { path: PathBuf, reason: String },
    /// The zip archive (or a member of it) is damaged or incomplete.
    #[error("{}: corrupt archive{}: {reason}", path.display(), member.as_deref().map(|m| format!(" member {m}")).unwrap_or_default())]
    CorruptArchive {
        path: PathBuf,
        member: Option<String>,
        reason: String,
    },
    /// `data.pkl` cannot be unpickled.
    #[error("{}: corrupt pickle {member} {source}", path.display())]
    CorruptPickle {
        path: PathBuf,
        member: String,
        #[source]
        source: crate::pickle::PickleError,
    },
    /// A state-dict entry is not a tensor, or its tensor record is malformed.
    #[error("state-dict entry {name}: {reason}")]
    BadEntry { name: String, reason: String },
    /// The same entry appears twice (e.g. with and without the `cvrecon.` prefix).
    #[error("state-dict entry {name} appears twice")]
    DuplicateEntry { name: String },
    /// A required state-dict entry is absent.
    #[error("missing state-dict entry {name}")]
    MissingTensor { name: String },
    /// A state-dict entry the layer table does not know (a different architecture?).
    #[error("unknown state-dict entry {name} (not part of the CVRecon layer table)")]
    UnknownEntry { name: String },
    /// A state-dict entry has the wrong shape.
    #[error("state-dict entry {name}: expected shape {expected:?}, found {found:?}")]
    ShapeMismatch {
        name: String,
        expected: Vec<usize>,
        found: Vec<usize>,
    },
    /// A state-dict entry has the wrong element type.
    #[error("state-dict entry {name}: expected {expected}, found {found}")]
    DType {
        name: String,
        expected: &'static str,
        found: String,
    },
    /// A hyper-parameter cannot be inferred from the entry that defines it.
    #[error("cannot infer {quantity} from {name} (shape {shape:?}): {reason}")]
    Unrecognised {
        quantity: &'static str,
        name: String,
        shape: Vec<usize>,
        reason: String,
    },
    /// Two entries (or an entry and the recorded hyper-parameters) disagree on D, C, ...
    #[error("inconsistent {quantity}: {first} gives {first_value}, {second} gives {second_value}")]
    Inconsistent {
        quantity: &'static str,
        first: String,
        first_value: usize,
        second: String,
        second_value: usize,
    },
    /// A derived buffer does not match its formula (docs/design.md §8.3a).
    #[error("derived entry {name} does not match its formula: {reason}")]
    DerivedMismatch { name: String, reason: String },
    /// A weight holds NaN or infinity (or folding made one).
    #[error("tensor {name} has a non-finite value at index {index}")]
    NonFinite { name: String, index: usize },
    /// The result failed the model-file validation (or the model file is invalid).
    #[error(transparent)]
    Model(#[from] ModelError),
}
