//! Compiled shaders and their reflection.
//!
//! SPIR-V comes from `vk_shader_macros::include_glsl!` at build time; the
//! descriptor layout with the bindings' names and accesses, push-constant
//! size, workgroup size and specialization constants are read back from the
//! SPIR-V with naga, never written by hand.

use super::Access;
use crate::error::{Error, Result};

/// A compiled compute shader.
#[derive(Clone, Copy, Debug)]
pub struct ShaderSource {
    pub name: &'static str,
    pub spirv: &'static [u32],
}

impl ShaderSource {
    /// The SPIR-V without its source text and line instructions, which the
    /// registry's debug build adds and naga's front end rejects (`OpLine`
    /// between type declarations); the names (`OpName`), which name the
    /// bindings, stay. What reflection reads and pipelines are created from.
    pub fn code(&self) -> Result<Vec<u32>> {
        // OpSourceContinued, OpSource, OpSourceExtension, OpString, OpLine,
        // OpNoLine, OpModuleProcessed.
        const DEBUG: [u32; 7] = [2, 3, 4, 7, 8, 317, 330];
        let words = self.spirv;
        let bad = || Error::Shader {
            shader: self.name.to_string(),
            reason: "malformed SPIR-V".into(),
        };
        let mut out = words.get(..HEADER).ok_or_else(bad)?.to_vec();
        let mut end = HEADER;
        for (at, op, n) in instructions(words) {
            if !DEBUG.contains(&op) {
                out.extend_from_slice(&words[at..at + n]);
            }
            end = at + n;
        }
        if end != words.len() {
            return Err(bad());
        }
        Ok(out)
    }
}

/// Words of the SPIR-V header.
const HEADER: usize = 5;

/// The instructions of SPIR-V `words` after the header, as (offset, opcode,
/// word count); the walk stops at a malformed one (zero words, or past the
/// end).
fn instructions(words: &[u32]) -> impl Iterator<Item = (usize, u32, usize)> + '_ {
    let mut i = HEADER;
    std::iter::from_fn(move || {
        let word = *words.get(i)?;
        let n = (word >> 16) as usize;
        if n == 0 || i + n > words.len() {
            return None;
        }
        let at = i;
        i += n;
        Some((at, word & 0xffff, n))
    })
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
    /// A read-only storage texel buffer (`layout(FMT) uniform readonly
    /// uimageBuffer`) in the declared format; the graph makes a buffer view
    /// per descriptor. llvmpipe fetches texels as a gather without its
    /// per-lane storage-buffer loop (the `TEXEL` sparse builds).
    Texel(TexelFormat),
}

/// The formats a texel binding may declare: a u32, an FP16 channel quad (4
/// 16-bit words) or an FP32 channel quad (4 32-bit words). All three are
/// storage formats without `shaderStorageImageExtendedFormats`.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash)]
pub enum TexelFormat {
    R32Uint,
    Rgba16Uint,
    Rgba32Uint,
}

impl TexelFormat {
    /// Bytes per texel.
    pub fn bytes(self) -> u64 {
        match self {
            TexelFormat::R32Uint => 4,
            TexelFormat::Rgba16Uint => 8,
            TexelFormat::Rgba32Uint => 16,
        }
    }
    fn of(f: naga::StorageFormat) -> Option<TexelFormat> {
        match f {
            naga::StorageFormat::R32Uint => Some(TexelFormat::R32Uint),
            naga::StorageFormat::Rgba16Uint => Some(TexelFormat::Rgba16Uint),
            naga::StorageFormat::Rgba32Uint => Some(TexelFormat::Rgba32Uint),
            _ => None,
        }
    }
}

/// One named buffer binding of set 0: what a dispatch binds by name.
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct ReflectedBinding {
    /// The block's type name (`buffer X { .. };` is `X`). The column blocks
    /// `NAME_b0 .. NAME_b3` of a column-blocked tensor (shaders/seg.glsl)
    /// are one binding `NAME`.
    pub name: String,
    /// Its (first) Vulkan binding number.
    pub binding: u32,
    /// What the shader may do to it, from its `readonly` / `writeonly`
    /// qualifiers (uniform buffers: read).
    pub access: Access,
    pub kind: BindingKind,
    /// Descriptors: 1, the length of an array of blocks, or the number of
    /// column blocks.
    pub count: u32,
    /// The descriptors are `count` consecutive Vulkan bindings of one
    /// descriptor each (column blocks), not one binding of `count`.
    pub blocks: bool,
}

impl ReflectedBinding {
    /// The Vulkan bindings it covers: (binding number, descriptors).
    pub fn vk_bindings(&self) -> impl Iterator<Item = (u32, u32)> + '_ {
        let (n, each) = match self.blocks {
            true => (self.count, 1),
            false => (1, self.count),
        };
        (0..n).map(move |i| (self.binding + i, each))
    }
}

/// The name a binding has: its block type's (the element type's for an
/// array of blocks), else the variable's.
fn block_name(module: &naga::Module, var: &naga::GlobalVariable) -> Option<String> {
    let ty = match &module.types[var.ty].inner {
        naga::TypeInner::BindingArray { base, .. } | naga::TypeInner::Array { base, .. } => *base,
        _ => var.ty,
    };
    let non_empty = |n: &Option<String>| n.clone().filter(|n| !n.is_empty());
    non_empty(&module.types[ty].name).or_else(|| non_empty(&var.name))
}

/// Column block `k` of binding `NAME` for a block named `NAME_b<k>`.
fn column_block(name: &str) -> Option<(&str, u32)> {
    let (base, k) = name.rsplit_once("_b")?;
    let k = k.parse().ok()?;
    (!base.is_empty()).then_some((base, k))
}

/// Merges the column blocks `NAME_b0 ..` at consecutive bindings into one
/// binding `NAME` (`raw` sorted by binding, one descriptor each).
fn merge_column_blocks(
    raw: Vec<ReflectedBinding>,
) -> std::result::Result<Vec<ReflectedBinding>, String> {
    let mut out: Vec<ReflectedBinding> = Vec::with_capacity(raw.len());
    for b in raw {
        let Some((base, k)) = column_block(&b.name).filter(|_| b.count == 1) else {
            out.push(b);
            continue;
        };
        if k == 0 {
            out.push(ReflectedBinding {
                name: base.to_string(),
                blocks: true,
                ..b
            });
            continue;
        }
        let prev = out
            .last_mut()
            .filter(|p| p.blocks && p.name == base && p.count == k)
            .filter(|p| p.binding + k == b.binding && (p.access, p.kind) == (b.access, b.kind));
        match prev {
            Some(p) => p.count += 1,
            None => {
                return Err(format!(
                    "binding {} (`{}`) does not continue the column blocks of `{base}`",
                    b.binding, b.name
                ))
            }
        }
    }
    Ok(out)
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
    /// Storage and uniform buffers of descriptor set 0, sorted by binding;
    /// what a dispatch binds by name.
    pub bindings: Vec<ReflectedBinding>,
    /// Size of the push-constant block in bytes (0 if none).
    pub push_constant_bytes: u32,
    /// Specialization constants: (constant id, type).
    pub spec_constants: Vec<(u32, SpecType)>,
    /// Bytes of workgroup (shared) memory the shader declares, for the
    /// check against maxComputeSharedMemorySize.
    pub shared_bytes: u32,
    /// The module declares a `GroupNonUniform*` capability: its code uses
    /// subgroup operations (the plan's required subgroup size applies).
    pub subgroup_ops: bool,
}

impl Reflection {
    /// Reflects `src` with naga's SPIR-V front end.
    pub fn of(src: &ShaderSource) -> Result<Reflection> {
        Self::of_code(src.name, &src.code()?)
    }

    /// Reflects the filtered SPIR-V `code` ([`ShaderSource::code`]) of the
    /// shader `name`.
    pub fn of_code(name: &'static str, code: &[u32]) -> Result<Reflection> {
        let err = |reason: String| Error::Shader {
            shader: name.to_string(),
            reason,
        };
        let code = &buffer_images_as_1d(code);
        let bytes: &[u8] = bytemuck::cast_slice(code);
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
        let named = |var: &naga::GlobalVariable, binding: u32| {
            block_name(&module, var)
                .ok_or_else(|| err(format!("binding {binding} has no block name")))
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
                        name: named(var, rb.binding)?,
                        binding: rb.binding,
                        access,
                        kind: BindingKind::Storage,
                        count: 1,
                        blocks: false,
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
                        name: named(var, rb.binding)?,
                        binding: rb.binding,
                        access: Access::Read,
                        kind: BindingKind::Uniform,
                        count,
                        blocks: false,
                    });
                }
                naga::AddressSpace::Handle => {
                    let rb = set0(var, "texel")?;
                    let (format, access) = texel_binding(&module.types[var.ty].inner)
                        .ok_or_else(|| {
                            err(format!(
                                "`{}`: only storage and uniform buffers, read-only r32ui / rgba16ui / \
                                 rgba32ui texel buffers and push constants are supported",
                                var.name.as_deref().unwrap_or("?")
                            ))
                        })?;
                    bindings.push(ReflectedBinding {
                        name: named(var, rb.binding)?,
                        binding: rb.binding,
                        access,
                        kind: BindingKind::Texel(format),
                        count: 1,
                        blocks: false,
                    });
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
        let bindings = merge_column_blocks(bindings).map_err(err)?;

        let spec_constants = spec_constants(&module).map_err(err)?;

        Ok(Reflection {
            name,
            workgroup_size: entry.workgroup_size,
            bindings,
            push_constant_bytes,
            spec_constants,
            shared_bytes,
            subgroup_ops: declares_subgroup_ops(code),
        })
    }
}

/// `code` with every buffer image (`OpTypeImage` of `Dim Buffer`) declared
/// 1-D instead, for naga, which has no buffer images. Our shaders declare
/// no 1-D images, so reflection reads every 1-D image as a texel buffer;
/// pipelines are created from the unchanged code.
fn buffer_images_as_1d(code: &[u32]) -> Vec<u32> {
    const OP_TYPE_IMAGE: u32 = 25;
    const DIM_1D: u32 = 0;
    const DIM_BUFFER: u32 = 5;
    let mut out = code.to_vec();
    for (at, op, n) in instructions(code) {
        if op == OP_TYPE_IMAGE && n > 3 && out[at + 3] == DIM_BUFFER {
            out[at + 3] = DIM_1D;
        }
    }
    out
}

/// The format and access of a read-only texel buffer binding of type `ty`
/// (a 1-D storage image after [`buffer_images_as_1d`]); `None` for any
/// other handle.
fn texel_binding(ty: &naga::TypeInner) -> Option<(TexelFormat, Access)> {
    let naga::TypeInner::Image {
        dim: naga::ImageDimension::D1,
        arrayed: false,
        class: naga::ImageClass::Storage { format, access },
    } = *ty
    else {
        return None;
    };
    let read_only = access.contains(naga::StorageAccess::LOAD)
        && !access.intersects(naga::StorageAccess::STORE | naga::StorageAccess::ATOMIC);
    Some((TexelFormat::of(format)?, Access::Read)).filter(|_| read_only)
}

/// Whether SPIR-V `code` declares one of the `GroupNonUniform*`
/// capabilities (61..=68: basic, vote, arithmetic, ballot, shuffle,
/// relative shuffle, clustered, quad). naga's module does not keep the
/// capabilities, so the `OpCapability` instructions (opcode 17, which come
/// first after the 5-word header) are read directly.
fn declares_subgroup_ops(code: &[u32]) -> bool {
    const OP_CAPABILITY: u32 = 17;
    instructions(code)
        .take_while(|&(_, op, n)| op == OP_CAPABILITY && n >= 2)
        .any(|(at, _, _)| (61..=68).contains(&code[at + 1]))
}

/// The specialization constants of `module`: (constant id, type), sorted.
fn spec_constants(module: &naga::Module) -> std::result::Result<Vec<(u32, SpecType)>, String> {
    let mut spec_constants = Vec::new();
    for (_, o) in module.overrides.iter() {
        let Some(id) = o.id else { continue };
        let ty = match module.types[o.ty].inner {
            naga::TypeInner::Scalar(s) => match (s.kind, s.width) {
                (naga::ScalarKind::Uint, 4) => SpecType::U32,
                (naga::ScalarKind::Sint, 4) => SpecType::I32,
                (naga::ScalarKind::Float, 4) => SpecType::F32,
                (naga::ScalarKind::Bool, _) => SpecType::Bool,
                _ => return Err(format!("specialization constant {id}: unsupported type")),
            },
            _ => return Err(format!("specialization constant {id}: not a scalar")),
        };
        spec_constants.push((u32::from(id), ty));
    }
    spec_constants.sort_by_key(|s| s.0);
    Ok(spec_constants)
}
