//! cvrecon-model: the host-side data of CVRecon, without Vulkan.
//!
//! * [`model`]: the engine model file (written by `cvrecon-convert`), its config and layer table.
//! * [`scene`]: scene input, validation, keyframes, sources, grid and pose data.
//! * [`layout`]: device layouts shared between stages.
//! * [`golden`]: reading reference tensors for parity checks.
//!
//! The engine (`cvrecon-engine`) re-exports these modules under the same names, so
//! `cvrecon_engine::model::…` and `cvrecon_model::model::…` are the same items. The converter
//! (`cvrecon-tools`) and the fuzzer depend on this crate alone and build no shader compiler.
//!
//! Section marks (§) in comments refer to `docs/design.md` unless they name another document.

mod error;
pub mod golden;
pub mod layout;
pub mod model;
pub mod scene;

pub use error::{HostError, HostResult};
