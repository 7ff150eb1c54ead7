//! Device profiles: a named clamp on the engine's view of a device (API
//! version, features, limits, subgroup operations), so that a run on
//! lavapipe plans and executes within what a class of real devices offers.
//! Chosen with [`crate::vk::ContextOptions::profile`] (`--profile NAME`,
//! `CVRECON_PROFILE=NAME`); applied once, before the device is created and
//! the kernel policy resolved, so everything downstream sees the clamped
//! device. A profile never raises a value above what the device has.

use super::context::{DeviceFeatures, DeviceInfo, DeviceLimits};
use ash::vk;

/// What a profile leaves of the device's subgroups.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum ProfileSubgroups {
    /// The device's own.
    Device,
    /// Only these operations in compute shaders (size unchanged).
    Ops(vk::SubgroupFeatureFlags),
    /// None: subgroups of one lane with basic operations only.
    None,
}

/// A named device profile.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct DeviceProfile {
    pub name: &'static str,
    /// Where the values come from.
    pub source: &'static str,
    /// Highest API version reported (major, minor).
    pub api: (u32, u32),
    pub features: DeviceFeatures,
    /// `None`: the device's limits.
    pub limits: Option<DeviceLimits>,
    pub subgroups: ProfileSubgroups,
}

const ALL_FEATURES: DeviceFeatures = DeviceFeatures {
    storage_buffer_16bit: true,
    shader_float16: true,
    shader_int8: true,
    storage_buffer_8bit: true,
    shader_int64: true,
    subgroup_extended_types: true,
    subgroup_size_control: true,
    timestamps: true,
};

/// The profiles, by name.
pub const PROFILES: [DeviceProfile; 3] = [
    // VP_ANDROID_baseline_2022 (Khronos Vulkan-Profiles,
    // profiles/VP_ANDROID_baseline_2022.json, "Android Vulkan 1.0 baseline
    // 2022"): its VkPhysicalDeviceLimits. It lists none of the 16-bit or
    // 8-bit storage, float16/int8, int64 or subgroup-extended-type features,
    // nor VK_EXT_subgroup_size_control.
    // The profile's API version is 1.0.68; devices that run the engine have
    // at least Vulkan 1.1 (Android 10 and later require it), whose only
    // subgroup guarantee is basic operations in compute shaders.
    DeviceProfile {
        name: "android-baseline",
        source: "Khronos Vulkan-Profiles VP_ANDROID_baseline_2022 (limits and features), Vulkan 1.1 core subgroup minimum",
        api: (1, 1),
        features: DeviceFeatures {
            storage_buffer_16bit: false,
            shader_float16: false,
            shader_int8: false,
            storage_buffer_8bit: false,
            shader_int64: false,
            subgroup_extended_types: false,
            subgroup_size_control: false,
            timestamps: true,
        },
        limits: Some(DeviceLimits {
            max_storage_buffer_range: 268_435_456,
            max_uniform_buffer_range: 65_536,
            max_push_constants: 128,
            max_per_stage_storage_buffers: 35,
            max_per_stage_uniform_buffers: 12,
            max_shared_memory: 32_768,
            max_workgroup_invocations: 128,
            max_workgroup_size: [128, 128, 128],
            max_workgroup_count: [65_535, 65_535, 65_535],
            min_storage_buffer_offset_alignment: 256,
            min_uniform_buffer_offset_alignment: 64,
            max_per_stage_storage_images: 8,
            max_texel_buffer_elements: 65_536,
            min_texel_buffer_offset_alignment: 256,
        }),
        subgroups: ProfileSubgroups::Ops(vk::SubgroupFeatureFlags::BASIC),
    },
    // The device's features and limits, without any subgroup operation.
    DeviceProfile {
        name: "no-subgroups",
        source: "the device, with subgroups reduced to one lane",
        api: (1, 3),
        features: DeviceFeatures {
            subgroup_extended_types: false,
            subgroup_size_control: false,
            ..ALL_FEATURES
        },
        limits: None,
        subgroups: ProfileSubgroups::None,
    },
    // VP_LUNARG_desktop_baseline_2022 (Khronos Vulkan-Profiles,
    // profiles/VP_LUNARG_desktop_baseline_2022.json): its limits. It lists
    // VK_KHR_16bit_storage and VK_KHR_shader_float16_int8 but no
    // shaderInt64. Required subgroup sizes stay the device's (desktop
    // drivers of Vulkan 1.3, where the feature is core and mandatory).
    DeviceProfile {
        name: "desktop",
        source: "Khronos Vulkan-Profiles VP_LUNARG_desktop_baseline_2022 (limits, shaderInt64 absent)",
        api: (1, 3),
        features: DeviceFeatures {
            shader_int64: false,
            ..ALL_FEATURES
        },
        limits: Some(DeviceLimits {
            max_storage_buffer_range: 1_073_741_824,
            max_uniform_buffer_range: 65_536,
            max_push_constants: 128,
            max_per_stage_storage_buffers: 31,
            max_per_stage_uniform_buffers: 15,
            max_shared_memory: 32_768,
            max_workgroup_invocations: 1024,
            max_workgroup_size: [1024, 1024, 64],
            max_workgroup_count: [65_535, 65_535, 65_535],
            min_storage_buffer_offset_alignment: 64,
            min_uniform_buffer_offset_alignment: 256,
            max_per_stage_storage_images: 8,
            max_texel_buffer_elements: 67_108_864,
            min_texel_buffer_offset_alignment: 256,
        }),
        subgroups: ProfileSubgroups::Device,
    },
];

impl DeviceProfile {
    /// The profile called `name`.
    pub fn by_name(name: &str) -> Option<DeviceProfile> {
        PROFILES.iter().copied().find(|p| p.name == name)
    }

    /// The names, for error messages.
    pub fn names() -> String {
        PROFILES.map(|p| p.name).join(", ")
    }

    /// Clamps `info` to the profile (never raising a value).
    pub fn clamp(&self, info: &mut DeviceInfo) {
        let (maj, min, patch) = info.api_version;
        if (maj, min) > self.api {
            info.api_version = (self.api.0, self.api.1, patch);
        }
        info.features.clamp_to(&self.features);
        if let Some(l) = &self.limits {
            info.limits.clamp_to(l);
        }
        match self.subgroups {
            ProfileSubgroups::Device => {}
            ProfileSubgroups::Ops(ops) => info.subgroup_ops &= ops,
            ProfileSubgroups::None => {
                info.subgroup_ops = vk::SubgroupFeatureFlags::empty();
                info.subgroup_size = 1;
            }
        }
    }
}
