//! cvrecon-engine: CVRecon inference on raw Vulkan.
//!
//! * [`vk`]: the Vulkan core (context, tensors, reflected pipelines, recorded graphs).
//! * [`ops`]: GPU ops, each with a CPU f32 twin.
//! * [`model`]: the engine model file (written by `cvrecon-convert`).
//! * [`scene`]: scene input, validation, keyframes, sources, grid and pose data.

pub mod cost_volume;
pub mod error;
pub mod eval;
pub mod fragment;
pub mod frontend;
pub mod fusion;
pub mod golden;
pub mod layout;
pub mod mesh;
pub mod model;
pub mod ops;
pub mod pipeline;
pub mod preview;
pub mod rccv;
pub mod scene;
pub mod sparse;
pub mod sparse_tsdf;
pub mod vk;
pub mod weights;

pub use error::{Error, Result};
