//! The engine's `model` module, compiled on its own for fuzzing.
#[path = "../../../engine/src/model/mod.rs"]
pub mod model;
