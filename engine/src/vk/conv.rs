//! Pure conversions: `vk::Result` mapping and flag conversions, kept in one
//! place (wgpu-hal style). Nothing here touches a device.
//!
//! Each `map_*` function is named for the error codes the Vulkan call it is
//! used with may return by specification; any other code is still mapped (to
//! [`Error::Vk`]) so no code path panics on a misbehaving driver.

use super::shader::{BindingKind, TexelFormat};
use super::Access;
use crate::error::Error;
use ash::vk;

fn common(call: &'static str, r: vk::Result) -> Error {
    match r {
        vk::Result::ERROR_OUT_OF_HOST_MEMORY => Error::OutOfMemory { call, host: true },
        vk::Result::ERROR_OUT_OF_DEVICE_MEMORY => Error::OutOfMemory { call, host: false },
        vk::Result::ERROR_DEVICE_LOST => Error::DeviceLost { call },
        result => Error::Vk { call, result },
    }
}

/// For calls that may return `ERROR_OUT_OF_HOST_MEMORY` / `ERROR_OUT_OF_DEVICE_MEMORY`.
pub(crate) fn map_oom(call: &'static str) -> impl FnOnce(vk::Result) -> Error {
    move |r| common(call, r)
}

/// For calls that may also return `ERROR_DEVICE_LOST` (submits, waits).
pub(crate) fn map_oom_lost(call: &'static str) -> impl FnOnce(vk::Result) -> Error {
    move |r| common(call, r)
}

/// For instance/device creation, which may return `ERROR_INITIALIZATION_FAILED`,
/// `ERROR_LAYER_NOT_PRESENT`, `ERROR_EXTENSION_NOT_PRESENT`, `ERROR_FEATURE_NOT_PRESENT`,
/// `ERROR_INCOMPATIBLE_DRIVER` besides the memory codes.
pub(crate) fn map_create(call: &'static str) -> impl FnOnce(vk::Result) -> Error {
    move |r| common(call, r)
}

/// Pipeline stage and access mask of a buffer access by a compute dispatch.
pub(crate) fn shader_access(a: Access) -> (vk::PipelineStageFlags, vk::AccessFlags) {
    // Reads include uniform-buffer reads (a read binding may be either kind).
    let read = vk::AccessFlags::SHADER_READ | vk::AccessFlags::UNIFORM_READ;
    let access = match a {
        Access::Read => read,
        Access::Write => vk::AccessFlags::SHADER_WRITE,
        Access::ReadWrite => read | vk::AccessFlags::SHADER_WRITE,
    };
    (vk::PipelineStageFlags::COMPUTE_SHADER, access)
}

/// Descriptor type of a binding kind.
pub(crate) fn descriptor_type(k: BindingKind) -> vk::DescriptorType {
    match k {
        BindingKind::Storage => vk::DescriptorType::STORAGE_BUFFER,
        BindingKind::Uniform => vk::DescriptorType::UNIFORM_BUFFER,
        BindingKind::Texel(_) => vk::DescriptorType::STORAGE_TEXEL_BUFFER,
    }
}

/// The Vulkan format of a texel binding's buffer views.
pub(crate) fn texel_format(f: TexelFormat) -> vk::Format {
    match f {
        TexelFormat::R32Uint => vk::Format::R32_UINT,
        TexelFormat::Rgba16Uint => vk::Format::R16G16B16A16_UINT,
        TexelFormat::Rgba32Uint => vk::Format::R32G32B32A32_UINT,
    }
}

/// Stage and access of reading indirect dispatch arguments.
pub(crate) fn indirect_access() -> (vk::PipelineStageFlags, vk::AccessFlags) {
    (
        vk::PipelineStageFlags::DRAW_INDIRECT,
        vk::AccessFlags::INDIRECT_COMMAND_READ,
    )
}

/// Stage and access of a transfer command (fill / copy).
pub(crate) fn transfer_access(a: Access) -> (vk::PipelineStageFlags, vk::AccessFlags) {
    let access = match a {
        Access::Read => vk::AccessFlags::TRANSFER_READ,
        Access::Write => vk::AccessFlags::TRANSFER_WRITE,
        Access::ReadWrite => vk::AccessFlags::TRANSFER_READ | vk::AccessFlags::TRANSFER_WRITE,
    };
    (vk::PipelineStageFlags::TRANSFER, access)
}

/// Human-readable device type, and its preference rank (lower is better):
/// discrete > integrated > virtual > CPU > other.
pub(crate) fn device_type(t: vk::PhysicalDeviceType) -> (&'static str, u32) {
    match t {
        vk::PhysicalDeviceType::DISCRETE_GPU => ("discrete GPU", 0),
        vk::PhysicalDeviceType::INTEGRATED_GPU => ("integrated GPU", 1),
        vk::PhysicalDeviceType::VIRTUAL_GPU => ("virtual GPU", 2),
        vk::PhysicalDeviceType::CPU => ("CPU", 3),
        _ => ("other", 4),
    }
}

/// Whether an access writes the buffer.
pub(crate) fn is_write(a: Access) -> bool {
    matches!(a, Access::Write | Access::ReadWrite)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn device_rank_order() {
        let order = [
            vk::PhysicalDeviceType::DISCRETE_GPU,
            vk::PhysicalDeviceType::INTEGRATED_GPU,
            vk::PhysicalDeviceType::VIRTUAL_GPU,
            vk::PhysicalDeviceType::CPU,
            vk::PhysicalDeviceType::OTHER,
        ];
        let ranks: Vec<u32> = order.iter().map(|t| device_type(*t).1).collect();
        assert!(ranks.windows(2).all(|w| w[0] < w[1]), "{ranks:?}");
    }

    #[test]
    fn result_mapping() {
        assert!(matches!(
            map_oom("x")(vk::Result::ERROR_OUT_OF_DEVICE_MEMORY),
            Error::OutOfMemory { host: false, .. }
        ));
        assert!(matches!(
            map_oom_lost("x")(vk::Result::ERROR_DEVICE_LOST),
            Error::DeviceLost { .. }
        ));
        assert!(matches!(
            map_create("x")(vk::Result::ERROR_INITIALIZATION_FAILED),
            Error::Vk { .. }
        ));
    }
}
