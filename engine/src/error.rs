//! The engine's error type.
//!
//! One small enum with structured fields (wgpu-hal style): every variant names
//! the thing that failed so a CLI can print it as one line. `vk::Result`s are
//! mapped by the functions in [`crate::vk::conv`], named for the codes they
//! accept.

use ash::vk;

/// Result alias used across the engine.
pub type Result<T, E = Error> = std::result::Result<T, E>;

#[derive(Debug, thiserror::Error)]
pub enum Error {
    #[error("cannot load the Vulkan loader (libvulkan.so.1): {reason}")]
    Loader { reason: String },

    #[error("{call} failed: {result:?}")]
    Vk {
        call: &'static str,
        result: vk::Result,
    },

    #[error("{call}: out of {} memory", if *.host { "host" } else { "device" })]
    OutOfMemory { call: &'static str, host: bool },

    #[error("{call}: the Vulkan device was lost")]
    DeviceLost { call: &'static str },

    #[error(
        "{what}: {call} timed out after {millis} ms (fence timeout {limit_ms} ms; \
         raise it with CVRECON_FENCE_TIMEOUT_MS)"
    )]
    Timeout {
        what: String,
        call: &'static str,
        millis: u64,
        limit_ms: u64,
    },

    #[error("no usable Vulkan device: {reason}")]
    NoDevice { reason: String },

    #[error("device selector `{selector}` matches no device; available: {available}")]
    DeviceNotFound { selector: String, available: String },

    #[error("device `{device}` lacks required feature `{feature}`")]
    MissingFeature {
        device: String,
        feature: &'static str,
    },

    #[error("{what} needs {limit} = {needed}, device `{device}` allows {max}")]
    DeviceLimit {
        device: String,
        what: String,
        limit: &'static str,
        needed: u64,
        max: u64,
    },

    #[error("device `{device}` has no queue family with compute support")]
    NoComputeQueue { device: String },

    #[error(
        "validation layer `{layer}` requested but not installed (install vulkan-validationlayers)"
    )]
    NoValidationLayer { layer: String },

    #[error("allocating `{name}` ({bytes} bytes): {reason}")]
    Alloc {
        name: String,
        bytes: u64,
        reason: String,
    },

    #[error("shader `{shader}`: {reason}")]
    Shader { shader: String, reason: String },

    #[error("pipeline `{pipeline}`: host and shader disagree: {reason}")]
    InterfaceMismatch { pipeline: String, reason: String },

    #[error("tensor `{name}`: {reason}")]
    Tensor { name: String, reason: String },

    #[error("graph `{graph}`, node `{node}`: {reason}")]
    Graph {
        graph: String,
        node: String,
        reason: String,
    },

    #[error("budget `{what}` exceeded: needs {needed}, budget {budget}")]
    Budget {
        what: String,
        needed: u64,
        budget: u64,
    },

    #[error("{what}: {reason}")]
    Invalid { what: String, reason: String },

    /// A frame handed to a live session (`crate::session`) is unusable;
    /// `field` names the argument at fault (`rgb`, `image size`, `pose`,
    /// `intrinsics`).
    #[error("frame {frame}: {field} {reason}")]
    BadFrame {
        frame: usize,
        field: &'static str,
        reason: String,
    },

    #[error("I/O on `{path}`: {source}")]
    Io {
        path: String,
        #[source]
        source: std::io::Error,
    },

    #[error("model: {0}")]
    Model(#[from] crate::model::ModelError),

    #[error("scene: {0}")]
    Scene(#[from] crate::scene::SceneError),
}

impl Error {
    /// Shorthand for [`Error::Invalid`].
    pub fn invalid(what: impl Into<String>, reason: impl Into<String>) -> Self {
        Error::Invalid {
            what: what.into(),
            reason: reason.into(),
        }
    }

    pub(crate) fn tensor(name: impl Into<String>, reason: impl Into<String>) -> Self {
        Error::Tensor {
            name: name.into(),
            reason: reason.into(),
        }
    }
}

impl Error {
    /// A budget error whose `what` passes `applies` gets `note` appended to
    /// it (where the budget came from, what it was for); any other error is
    /// returned as it is.
    pub fn budget_note(self, applies: impl FnOnce(&str) -> bool, note: &str) -> Error {
        match self {
            Error::Budget {
                what,
                needed,
                budget,
            } if applies(&what) => Error::Budget {
                what: format!("{what}{note}"),
                needed,
                budget,
            },
            e => e,
        }
    }
}
