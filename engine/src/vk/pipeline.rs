//! Compute pipelines built from reflected shaders, cached per context.

use super::context::{Context, DeviceInfo};
use super::conv::{self, map_oom};
use super::shader::{BindingKind, ReflectedBinding, Reflection, ShaderSource, SpecType};
use super::Access;
use crate::error::{Error, Result};
use ash::vk;
use std::sync::Arc;

/// A specialization-constant value.
#[derive(Clone, Copy, Debug, PartialEq)]
pub enum SpecValue {
    U32(u32),
    I32(i32),
    F32(f32),
    Bool(bool),
}

impl SpecValue {
    fn ty(self) -> SpecType {
        match self {
            SpecValue::U32(_) => SpecType::U32,
            SpecValue::I32(_) => SpecType::I32,
            SpecValue::F32(_) => SpecType::F32,
            SpecValue::Bool(_) => SpecType::Bool,
        }
    }
    fn bits(self) -> u32 {
        match self {
            SpecValue::U32(v) => v,
            SpecValue::I32(v) => v as u32,
            SpecValue::F32(v) => v.to_bits(),
            SpecValue::Bool(v) => u32::from(v),
        }
    }
}

/// Specialization constant that sizes the workgroup of the kernels built on
/// `shaders/wg.glsl` (`local_size_x_id`).
pub const WORKGROUP_SIZE_SPEC: u32 = 100;
/// The same value for their code (`WG_SPEC`).
pub const WORKGROUP_CODE_SPEC: u32 = 101;

/// `spec` plus the workgroup-size constants a shader built on
/// `shaders/wg.glsl` declares, both at the value `spec` gives either of
/// them, else at `wg`; the reflection's workgroup size becomes that value.
fn with_workgroup(spec: &[(u32, SpecValue)], r: &mut Reflection, wg: u32) -> Vec<(u32, SpecValue)> {
    let ids = [WORKGROUP_SIZE_SPEC, WORKGROUP_CODE_SPEC];
    let wg = spec
        .iter()
        .find(|(i, _)| ids.contains(i))
        .map_or(wg, |(_, v)| v.bits());
    let mut out = spec.to_vec();
    for id in ids {
        let Some((_, ty)) = r.spec_constants.iter().find(|(i, _)| *i == id) else {
            continue;
        };
        if id == WORKGROUP_SIZE_SPEC {
            r.workgroup_size[0] = wg;
        }
        if !out.iter().any(|(i, _)| *i == id) {
            out.push((
                id,
                match ty {
                    SpecType::I32 => SpecValue::I32(i32::try_from(wg).unwrap_or(i32::MAX)),
                    _ => SpecValue::U32(wg),
                },
            ));
        }
    }
    out
}

/// The subgroup size a pipeline must require: the plan's
/// (`KernelPolicy::required_subgroup_size()`) for a shader that uses subgroup
/// operations in workgroups of exactly one such subgroup (the 8-lane
/// kernels: their tiles and broadcasts are built for it). Other shaders
/// take the device's default.
fn required_subgroup_size(policy: &super::KernelPolicy, r: &Reflection) -> Option<u32> {
    let n = policy.required_subgroup_size()?;
    (r.subgroup_ops && r.workgroup_size == [n, 1, 1]).then_some(n)
}

/// What the host side declares about a pipeline; checked against the
/// shader's reflection at creation.
#[derive(Clone, Debug)]
pub struct PipelineDesc<'a> {
    pub shader: ShaderSource,
    /// (constant id, value)
    pub spec: &'a [(u32, SpecValue)],
    /// `size_of` the host push-constant struct (0 if none).
    pub push_bytes: usize,
}

#[derive(Clone, Debug, PartialEq, Eq, Hash)]
pub(crate) struct PipelineKey {
    shader: &'static str,
    spirv_ptr: usize,
    spec: Vec<(u32, u32)>,
}

/// A compute pipeline with its layouts and reflection.
#[derive(Debug)]
pub struct Pipeline {
    pub(crate) raw: vk::Pipeline,
    pub(crate) layout: vk::PipelineLayout,
    pub(crate) set_layout: vk::DescriptorSetLayout,
    reflection: Reflection,
    label: String,
    /// The subgroup size this pipeline requires ([`required_subgroup_size`]).
    required_subgroup_size: Option<u32>,
}

impl Pipeline {
    /// The subgroup size every dispatch of this pipeline gets, where it was
    /// required at creation.
    pub fn required_subgroup_size(&self) -> Option<u32> {
        self.required_subgroup_size
    }
    pub fn reflection(&self) -> &Reflection {
        &self.reflection
    }
    pub fn label(&self) -> &str {
        &self.label
    }
    pub fn workgroup_size(&self) -> [u32; 3] {
        self.reflection.workgroup_size
    }
    /// The binding of each descriptor, in binding order (a binding of N
    /// descriptors appears N times in a row).
    pub fn descriptors(&self) -> impl Iterator<Item = &ReflectedBinding> + '_ {
        self.reflection
            .bindings
            .iter()
            .flat_map(|b| std::iter::repeat_n(b, b.count as usize))
    }
    /// Declared access of each descriptor, in binding order.
    pub fn accesses(&self) -> Vec<Access> {
        self.descriptors().map(|b| b.access).collect()
    }
    /// Descriptors of all bindings (what a dispatch binds, in order).
    pub fn descriptor_count(&self) -> usize {
        self.descriptors().count()
    }
    pub fn push_bytes(&self) -> u32 {
        self.reflection.push_constant_bytes
    }

    /// # Safety
    /// Called once by the context on teardown; no command buffer using the
    /// pipeline may be pending.
    pub(crate) unsafe fn destroy(&self, device: &ash::Device) {
        // SAFETY: per the function contract.
        unsafe {
            device.destroy_pipeline(self.raw, None);
            device.destroy_pipeline_layout(self.layout, None);
            device.destroy_descriptor_set_layout(self.set_layout, None);
        }
    }
}

/// Checks a shader against the device limits it depends on: descriptors per
/// stage of each kind, workgroup size and invocations, shared memory and
/// push constants. A shader over one is [`Error::DeviceLimit`].
pub(crate) fn check_limits(info: &DeviceInfo, r: &Reflection, label: &str) -> Result<()> {
    let over = |limit: &'static str, needed: u64, max: u64| Error::DeviceLimit {
        device: info.name.clone(),
        what: format!("pipeline `{label}`"),
        limit,
        needed,
        max,
    };
    let count = |f: fn(BindingKind) -> bool| -> u64 {
        r.bindings
            .iter()
            .filter(|b| f(b.kind))
            .map(|b| u64::from(b.count))
            .sum()
    };
    let checks = [
        (
            "maxPerStageDescriptorStorageBuffers",
            count(|k| k == BindingKind::Storage),
            u64::from(info.limits.max_per_stage_storage_buffers),
        ),
        (
            "maxPerStageDescriptorUniformBuffers",
            count(|k| k == BindingKind::Uniform),
            u64::from(info.limits.max_per_stage_uniform_buffers),
        ),
        (
            "maxPerStageDescriptorStorageImages",
            count(|k| matches!(k, BindingKind::Texel(_))),
            u64::from(info.limits.max_per_stage_storage_images),
        ),
        (
            "maxComputeWorkGroupInvocations",
            r.workgroup_size.iter().map(|&v| u64::from(v)).product(),
            u64::from(info.limits.max_workgroup_invocations),
        ),
        (
            "maxComputeSharedMemorySize",
            u64::from(r.shared_bytes),
            u64::from(info.limits.max_shared_memory),
        ),
        (
            "maxPushConstantsSize",
            u64::from(r.push_constant_bytes),
            u64::from(info.limits.max_push_constants),
        ),
    ];
    for (limit, needed, max) in checks {
        if needed > max {
            return Err(over(limit, needed, max));
        }
    }
    for (axis, (&n, &m)) in r
        .workgroup_size
        .iter()
        .zip(&info.limits.max_workgroup_size)
        .enumerate()
    {
        if n > m {
            let limit = [
                "maxComputeWorkGroupSize.x",
                "maxComputeWorkGroupSize.y",
                "maxComputeWorkGroupSize.z",
            ][axis];
            return Err(over(limit, u64::from(n), u64::from(m)));
        }
    }
    Ok(())
}

/// Checks that the binding names of `r` are unique and its Vulkan bindings
/// contiguous from 0 (what binding by name relies on).
pub(crate) fn check_bindings(r: &Reflection) -> std::result::Result<(), String> {
    let mut next = 0;
    for (i, b) in r.bindings.iter().enumerate() {
        if r.bindings[..i].iter().any(|o| o.name == b.name) {
            return Err(format!("binding name `{}` is declared twice", b.name));
        }
        for (n, _) in b.vk_bindings() {
            if n != next {
                return Err(format!(
                    "bindings must be contiguous from 0: `{}` is at binding {n}, expected {next}",
                    b.name
                ));
            }
            next += 1;
        }
    }
    Ok(())
}

/// Checks the host's push-constant size and specialization constants
/// against the shader, and the shader's bindings ([`check_bindings`]).
fn check_interface(desc: &PipelineDesc<'_>, r: &Reflection, label: &str) -> Result<()> {
    let mismatch = |reason: String| Error::InterfaceMismatch {
        pipeline: label.to_string(),
        reason,
    };
    if desc.push_bytes as u32 != r.push_constant_bytes {
        return Err(mismatch(format!(
            "push constants: host struct is {} bytes, shader block is {} bytes",
            desc.push_bytes, r.push_constant_bytes
        )));
    }
    check_bindings(r).map_err(mismatch)?;
    for (id, v) in desc.spec {
        match r.spec_constants.iter().find(|(sid, _)| sid == id) {
            None => {
                return Err(mismatch(format!(
                    "specialization constant {id} does not exist in the shader"
                )))
            }
            Some((_, ty)) if *ty != v.ty() => {
                return Err(mismatch(format!(
                    "specialization constant {id}: shader type {ty:?}, host value {v:?}"
                )))
            }
            _ => {}
        }
    }
    Ok(())
}

impl Context {
    /// Returns the pipeline for `desc`, creating and caching it on first use.
    pub fn pipeline(self: &Arc<Self>, desc: &PipelineDesc<'_>) -> Result<Arc<Pipeline>> {
        let key = PipelineKey {
            shader: desc.shader.name,
            spirv_ptr: desc.shader.spirv.as_ptr() as usize,
            spec: desc.spec.iter().map(|(i, v)| (*i, v.bits())).collect(),
        };
        if let Some(p) = self.pipelines().get(&key) {
            return Ok(p.clone());
        }
        let p = Arc::new(self.create_pipeline(desc)?);
        self.pipelines().insert(key, p.clone());
        Ok(p)
    }

    fn create_pipeline(&self, desc: &PipelineDesc<'_>) -> Result<Pipeline> {
        let code = desc.shader.code()?;
        let mut reflection = Reflection::of_code(desc.shader.name, &code)?;
        let label = if desc.spec.is_empty() {
            desc.shader.name.to_string()
        } else {
            let s: Vec<String> = desc
                .spec
                .iter()
                .map(|(i, v)| format!("{i}={v:?}"))
                .collect();
            format!("{}[{}]", desc.shader.name, s.join(","))
        };
        check_interface(desc, &reflection, &label)?;
        let spec = with_workgroup(desc.spec, &mut reflection, self.policy().workgroup);
        check_limits(self.info(), &reflection, &label)?;
        let device = &self.device;
        let bindings: Vec<vk::DescriptorSetLayoutBinding> = reflection
            .bindings
            .iter()
            .flat_map(|b| b.vk_bindings().map(move |(n, count)| (b.kind, n, count)))
            .map(|(kind, n, count)| {
                vk::DescriptorSetLayoutBinding::default()
                    .binding(n)
                    .descriptor_type(conv::descriptor_type(kind))
                    .descriptor_count(count)
                    .stage_flags(vk::ShaderStageFlags::COMPUTE)
            })
            .collect();
        let set_info = vk::DescriptorSetLayoutCreateInfo::default().bindings(&bindings);
        // SAFETY: valid device and create infos throughout; every handle made
        // here is destroyed on the error paths or owned by the returned value.
        unsafe {
            let set_layout = device
                .create_descriptor_set_layout(&set_info, None)
                .map_err(map_oom("vkCreateDescriptorSetLayout"))?;
            self.name(set_layout, &format!("{label}.set_layout"));
            let ranges = [vk::PushConstantRange::default()
                .stage_flags(vk::ShaderStageFlags::COMPUTE)
                .offset(0)
                .size(reflection.push_constant_bytes)];
            let set_layouts = [set_layout];
            let mut layout_info = vk::PipelineLayoutCreateInfo::default().set_layouts(&set_layouts);
            if reflection.push_constant_bytes > 0 {
                layout_info = layout_info.push_constant_ranges(&ranges);
            }
            let layout = match device.create_pipeline_layout(&layout_info, None) {
                Ok(l) => l,
                Err(e) => {
                    device.destroy_descriptor_set_layout(set_layout, None);
                    return Err(map_oom("vkCreatePipelineLayout")(e));
                }
            };
            self.name(layout, &format!("{label}.layout"));
            let module_info = vk::ShaderModuleCreateInfo::default().code(&code);
            let module = match device.create_shader_module(&module_info, None) {
                Ok(m) => m,
                Err(e) => {
                    device.destroy_pipeline_layout(layout, None);
                    device.destroy_descriptor_set_layout(set_layout, None);
                    return Err(map_oom("vkCreateShaderModule")(e));
                }
            };
            self.name(module, &format!("{label}.module"));
            let entries: Vec<vk::SpecializationMapEntry> = spec
                .iter()
                .enumerate()
                .map(|(i, (id, _))| vk::SpecializationMapEntry {
                    constant_id: *id,
                    offset: (i * 4) as u32,
                    size: 4,
                })
                .collect();
            let data: Vec<u32> = spec.iter().map(|(_, v)| v.bits()).collect();
            let spec_info = vk::SpecializationInfo::default()
                .map_entries(&entries)
                .data(bytemuck::cast_slice(&data));
            let mut stage = vk::PipelineShaderStageCreateInfo::default()
                .stage(vk::ShaderStageFlags::COMPUTE)
                .module(module)
                .name(c"main");
            if !spec.is_empty() {
                stage = stage.specialization_info(&spec_info);
            }
            let required = required_subgroup_size(self.policy(), &reflection);
            let mut size_info = vk::PipelineShaderStageRequiredSubgroupSizeCreateInfo::default()
                .required_subgroup_size(required.unwrap_or(0));
            if required.is_some() {
                stage = stage.push_next(&mut size_info);
            }
            let info = [vk::ComputePipelineCreateInfo::default()
                .stage(stage)
                .layout(layout)];
            let result = device.create_compute_pipelines(self.pipeline_cache, &info, None);
            device.destroy_shader_module(module, None);
            let raw = match result {
                Ok(p) => p[0],
                Err((_, e)) => {
                    device.destroy_pipeline_layout(layout, None);
                    device.destroy_descriptor_set_layout(set_layout, None);
                    return Err(map_oom("vkCreateComputePipelines")(e));
                }
            };
            self.name(raw, &label);
            Ok(Pipeline {
                raw,
                layout,
                set_layout,
                reflection,
                label,
                required_subgroup_size: required,
            })
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::vk::shader::ReflectedBinding;

    fn binding(name: &str, binding: u32, count: u32, blocks: bool) -> ReflectedBinding {
        ReflectedBinding {
            name: name.into(),
            binding,
            access: Access::Read,
            kind: BindingKind::Storage,
            count,
            blocks,
        }
    }

    fn reflection(bindings: Vec<ReflectedBinding>) -> Reflection {
        Reflection {
            name: "test",
            workgroup_size: [64, 1, 1],
            bindings,
            push_constant_bytes: 0,
            spec_constants: Vec::new(),
            shared_bytes: 0,
            subgroup_ops: false,
        }
    }

    #[test]
    fn binding_names_are_unique_and_bindings_contiguous() {
        let ok = reflection(vec![
            binding("X", 0, 1, false),
            binding("x", 1, 4, true),
            binding("W", 5, 12, false),
            binding("Y", 6, 1, false),
        ]);
        assert_eq!(check_bindings(&ok), Ok(()));
        let twice = reflection(vec![binding("X", 0, 1, false), binding("X", 1, 1, false)]);
        let e = check_bindings(&twice).expect_err("duplicate");
        assert!(e.contains("`X` is declared twice"), "{e}");
        let gap = reflection(vec![binding("X", 0, 1, false), binding("Y", 2, 1, false)]);
        let e = check_bindings(&gap).expect_err("gap");
        assert!(e.contains("`Y` is at binding 2, expected 1"), "{e}");
        let late = reflection(vec![binding("x", 1, 4, true)]);
        assert!(check_bindings(&late).is_err());
    }
}
