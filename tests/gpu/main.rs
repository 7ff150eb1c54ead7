//! GPU tests: one binary (one link) for all of them. Every test runs on
//! lavapipe (or the device chosen by CVRECON_DEVICE) with validation on.

mod cli;
mod common;
mod conv2d;
mod core;
mod cost_volume;
mod dense_ops;
mod eval;
mod fragment;
mod frontend;
mod fusion;
mod global_tsdf;
mod mesh;
mod pipeline;
mod rccv;
mod session;
mod sparse;
mod submit;
