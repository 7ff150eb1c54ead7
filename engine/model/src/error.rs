//! [`HostError`]: the errors of host-side helpers outside the model and scene layers (reference
//! tensors, the embedded demo). The engine maps each variant onto its own `Error` variant of the
//! same name, so messages and matches are the same on both sides.

use crate::model::ModelError;

/// Result alias of [`HostError`].
pub type HostResult<T, E = HostError> = std::result::Result<T, E>;

#[derive(Debug, thiserror::Error)]
pub enum HostError {
    /// A file could not be read or written.
    #[error("I/O on `{path}`: {source}")]
    Io {
        path: String,
        #[source]
        source: std::io::Error,
    },

    /// Content that is not what it must be; `what` names the file or item.
    #[error("{what}: {reason}")]
    Invalid { what: String, reason: String },

    /// A model-file error.
    #[error("model: {0}")]
    Model(#[from] ModelError),
}

impl HostError {
    /// Shorthand for [`HostError::Invalid`].
    pub fn invalid(what: impl Into<String>, reason: impl Into<String>) -> Self {
        HostError::Invalid {
            what: what.into(),
            reason: reason.into(),
        }
    }
}
