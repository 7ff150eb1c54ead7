//! cvrecon-engine: CVRecon inference on raw Vulkan.
//!
//! * [`vk`]: the Vulkan core (context, tensors, reflected pipelines, recorded graphs).
//! * [`ops`]: GPU ops, each with a CPU f32 twin.
//! * [`model`], [`scene`], [`layout`], [`golden`]: the host-side data (model file, scene
//!   formats, device layouts, reference tensors), from the Vulkan-free crate `cvrecon-model`,
//!   re-exported here under the same names.
//!
//! Section marks (§) in comments refer to `docs/design.md` (how the engine runs the network)
//! unless they name another document.

pub mod cost_volume;
pub mod error;
pub mod eval;
pub mod fragment;
pub mod frontend;
pub mod fusion;
pub mod global_tsdf;
pub mod mesh;
pub mod ops;
pub mod pipeline;
pub mod preview;
pub mod rccv;
pub mod session;
pub mod sparse;
pub mod sparse_tsdf;
pub mod vk;
pub mod weights;

pub use cvrecon_model::{golden, layout, model, scene};
pub use error::{Error, Result};

/// The host crate's errors become the engine's variants of the same name.
impl From<cvrecon_model::HostError> for Error {
    fn from(e: cvrecon_model::HostError) -> Self {
        match e {
            cvrecon_model::HostError::Io { path, source } => Error::Io { path, source },
            cvrecon_model::HostError::Invalid { what, reason } => Error::Invalid { what, reason },
            cvrecon_model::HostError::Model(m) => Error::Model(m),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::Error;
    use cvrecon_model::scene::SceneError;
    use cvrecon_model::HostError;

    #[test]
    fn host_errors_convert_to_the_engine_error() {
        let e: Error = SceneError::FrameIndex { index: 2, count: 2 }.into();
        assert!(matches!(e, Error::Scene(_)));
        let e: Error = HostError::invalid("golden.safetensors", "no such tensor").into();
        assert!(matches!(e, Error::Invalid { ref what, .. } if what == "golden.safetensors"));
        assert_eq!(e.to_string(), "golden.safetensors: no such tensor");
    }
}
