//! The Vulkan core: instance and device ([`Context`]), buffers and tensors,
//! reflected compute pipelines and recorded command graphs.
//!
//! Ownership follows piet-gpu-hal: every object that owns a Vulkan handle
//! holds an `Arc<Context>` and destroys its handle in `Drop`; a submitted
//! graph keeps everything it references alive until its fence has signalled.

pub mod buffer;
pub mod context;
pub(crate) mod conv;
pub mod graph;
pub mod pipeline;
pub mod policy;
pub mod profile;
pub mod shader;

pub use buffer::{
    Blocks, Buffer, BufferUsage, DType, IntElement, ParamBuffer, Tensor, MAX_BLOCKS, SEG_BUILDS,
};
pub use context::{
    enumerate_devices, Context, ContextOptions, DeviceFeatures, DeviceInfo, DeviceLimits,
    DevicePlan, DeviceSelector, Feature, MemoryBudgetScope, StorageMode, ValidationLog,
};
pub use graph::{BatchStat, Binding, Bound, CompiledGraph, Dispatch, Graph, Named, NodeTiming};
pub use pipeline::{Pipeline, PipelineDesc, SpecValue, WORKGROUP_CODE_SPEC, WORKGROUP_SIZE_SPEC};
pub use policy::{Choice, KernelOverrides, KernelPolicy, SubmitPolicy, UNIFORM_WINDOWS};
pub use profile::DeviceProfile;
pub use shader::{BindingKind, ReflectedBinding, Reflection, ShaderSource, TexelFormat};

/// How a graph node uses a buffer; barriers are derived from these.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash)]
pub enum Access {
    Read,
    Write,
    ReadWrite,
}
