//! Compiled shaders and their reflection.
//!
//! SPIR-V comes from `vk_shader_macros::include_glsl!` at build time; the
//! descriptor layout, push-constant size, workgroup size and specialization
//! constants are read back from the SPIR-V with naga, never written by hand.

use super::Access;
use crate::error::{Error, Result};

/// A compiled compute shader.
#[derive(Clone, Copy, Debug)]
pub struct ShaderSource {
    pub name: &'static str,
    pub spirv: &'static [u32],
}

/// What kind of buffer descriptor a binding takes.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum BindingKind {
    /// A storage buffer (`buffer` block).
    Storage,
    /// A uniform buffer (`uniform` block): read-only, at most
    /// maxUniformBufferRange bytes per descriptor. llvmpipe gathers
    /// lane-varying uniform-buffer loads without a per-lane loop, which
    /// makes them cheaper than storage-buffer loads (see conv2d_fast.comp).
    Uniform,
}

/// One buffer binding of set 0.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct ReflectedBinding {
    pub binding: u32,
    /// What the shader may do to it, from its `readonly` / `writeonly`
    /// qualifiers (uniform buffers: read).
    pub access: Access,
    pub kind: BindingKind,
    /// Descriptors: 1, or the length of an array of blocks.
    pub count: u32,
}

/// Scalar type of a specialization constant.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum SpecType {
    U32,
    I32,
    F32,
    Bool,
}

/// What the host needs to know about a shader.
#[derive(Clone, Debug)]
pub struct Reflection {
    pub name: &'static str,
    /// The literal `local_size`; for a kernel built on `shaders/wg.glsl`
    /// its default, which a pipeline replaces with the specialized size.
    pub workgroup_size: [u32; 3],
    /// Storage and uniform buffers of descriptor set 0, sorted by binding.
    pub bindings: Vec<ReflectedBinding>,
    /// Size of the push-constant block in bytes (0 if none).
    pub push_constant_bytes: u32,
    /// Specialization constants: (constant id, type).
    pub spec_constants: Vec<(u32, SpecType)>,
    /// Bytes of workgroup (shared) memory the shader declares, for the
    /// check against maxComputeSharedMemorySize.
    pub shared_bytes: u32,
}

impl Reflection {
    /// Reflects `src` with naga's SPIR-V front end.
    pub fn of(src: &ShaderSource) -> Result<Reflection> {
        let err = |reason: String| Error::Shader {
            shader: src.name.to_string(),
            reason,
        };
        let bytes: &[u8] = bytemuck::cast_slice(src.spirv);
        let options = naga::front::spv::Options {
            adjust_coordinate_space: false,
            strict_capabilities: false,
            block_ctx_dump_prefix: None,
        };
        let module = naga::front::spv::parse_u8_slice(bytes, &options)
            .map_err(|e| err(format!("SPIR-V reflection failed: {e}")))?;
        let entry = module
            .entry_points
            .iter()
            .find(|e| e.stage == naga::ShaderStage::Compute)
            .ok_or_else(|| err("no compute entry point".into()))?;
        if entry.workgroup_size_overrides.is_some() {
            return Err(err(
                "workgroup size from specialization constants is not supported; use literal local_size".into(),
            ));
        }
        let mut layouter = naga::proc::Layouter::default();
        layouter
            .update(module.to_ctx())
            .map_err(|e| err(format!("layout: {e}")))?;

        // The binding of a buffer, which must be in descriptor set 0.
        let set0 = |var: &naga::GlobalVariable, what: &str| -> Result<naga::ResourceBinding> {
            let Some(rb) = var.binding else {
                return Err(err(format!("{what} buffer without a binding")));
            };
            if rb.group != 0 {
                return Err(err(format!(
                    "binding {} uses descriptor set {}; only set 0 is supported",
                    rb.binding, rb.group
                )));
            }
            Ok(rb)
        };
        let mut bindings = Vec::new();
        let mut push_constant_bytes = 0;
        let mut shared_bytes = 0u32;
        for (_, var) in module.global_variables.iter() {
            match var.space {
                naga::AddressSpace::Storage { access } => {
                    let rb = set0(var, "storage")?;
                    let load = access.contains(naga::StorageAccess::LOAD);
                    let store =
                        access.intersects(naga::StorageAccess::STORE | naga::StorageAccess::ATOMIC);
                    let access = match (load, store) {
                        (true, false) => Access::Read,
                        (false, true) => Access::Write,
                        _ => Access::ReadWrite,
                    };
                    bindings.push(ReflectedBinding {
                        binding: rb.binding,
                        access,
                        kind: BindingKind::Storage,
                        count: 1,
                    });
                }
                naga::AddressSpace::Uniform => {
                    let rb = set0(var, "uniform")?;
                    // An array of blocks (`uniform B { .. } b[N];`) is one
                    // binding of N descriptors.
                    let count = match &module.types[var.ty].inner {
                        naga::TypeInner::BindingArray { size, .. }
                        | naga::TypeInner::Array { size, .. } => match size {
                            naga::ArraySize::Constant(n) => n.get(),
                            _ => {
                                return Err(err(format!(
                                    "uniform binding {}: arrays need a constant length",
                                    rb.binding
                                )))
                            }
                        },
                        _ => 1,
                    };
                    bindings.push(ReflectedBinding {
                        binding: rb.binding,
                        access: Access::Read,
                        kind: BindingKind::Uniform,
                        count,
                    });
                }
                naga::AddressSpace::Handle => {
                    return Err(err(format!(
                        "`{}`: only storage and uniform buffers and push constants are supported",
                        var.name.as_deref().unwrap_or("?")
                    )));
                }
                naga::AddressSpace::WorkGroup => {
                    shared_bytes = shared_bytes.saturating_add(layouter[var.ty].size);
                }
                naga::AddressSpace::Immediate => {
                    push_constant_bytes = match &module.types[var.ty].inner {
                        naga::TypeInner::Struct { span, .. } => *span,
                        _ => layouter[var.ty].size,
                    };
                }
                _ => {}
            }
        }
        bindings.sort_by_key(|b| b.binding);
        if let Some(w) = bindings.windows(2).find(|w| w[0].binding == w[1].binding) {
            return Err(err(format!("binding {} declared twice", w[0].binding)));
        }

        let mut spec_constants = Vec::new();
        for (_, o) in module.overrides.iter() {
            let Some(id) = o.id else { continue };
            let ty = match module.types[o.ty].inner {
                naga::TypeInner::Scalar(s) => match (s.kind, s.width) {
                    (naga::ScalarKind::Uint, 4) => SpecType::U32,
                    (naga::ScalarKind::Sint, 4) => SpecType::I32,
                    (naga::ScalarKind::Float, 4) => SpecType::F32,
                    (naga::ScalarKind::Bool, _) => SpecType::Bool,
                    _ => {
                        return Err(err(format!(
                            "specialization constant {id}: unsupported type"
                        )))
                    }
                },
                _ => return Err(err(format!("specialization constant {id}: not a scalar"))),
            };
            spec_constants.push((u32::from(id), ty));
        }
        spec_constants.sort_by_key(|s| s.0);

        Ok(Reflection {
            name: src.name,
            workgroup_size: entry.workgroup_size,
            bindings,
            push_constant_bytes,
            spec_constants,
            shared_bytes,
        })
    }
}
