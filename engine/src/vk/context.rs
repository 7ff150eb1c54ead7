//! Instance, validation, physical-device choice, logical device, allocator
//! and the reusable staging area.

use super::buffer::RawBuffer;
use super::conv::{self, map_create, map_oom, map_oom_lost};
use super::pipeline::{Pipeline, PipelineKey};
use super::policy::{KernelOverrides, KernelPolicy, SubmitPolicy};
use super::profile::DeviceProfile;
use crate::error::{Error, Result};
use ash::vk;
use gpu_allocator::vulkan::{Allocator, AllocatorCreateDesc};
use gpu_allocator::{AllocationSizes, AllocatorDebugSettings, MemoryLocation};
use std::collections::HashMap;
use std::ffi::{c_void, CStr, CString};
use std::mem::ManuallyDrop;
use std::path::PathBuf;
use std::sync::atomic::{AtomicBool, AtomicI64, AtomicU64, Ordering};
use std::sync::{Arc, Mutex, MutexGuard};
use std::time::{Duration, Instant};

const VALIDATION_LAYER: &CStr = c"VK_LAYER_KHRONOS_validation";
/// Staging chunks never exceed this; larger transfers are split.
const STAGING_MAX: u64 = 16 << 20;

/// Which device to use: an index into [`enumerate_devices`] or a substring of its name.
#[derive(Clone, Debug, PartialEq, Eq)]
pub enum DeviceSelector {
    Index(usize),
    Name(String),
}

impl std::str::FromStr for DeviceSelector {
    type Err = std::convert::Infallible;
    fn from_str(s: &str) -> std::result::Result<Self, Self::Err> {
        Ok(match s.parse::<usize>() {
            Ok(i) => DeviceSelector::Index(i),
            Err(_) => DeviceSelector::Name(s.to_string()),
        })
    }
}

impl std::fmt::Display for DeviceSelector {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        match self {
            DeviceSelector::Index(i) => write!(f, "#{i}"),
            DeviceSelector::Name(n) => write!(f, "\"{n}\""),
        }
    }
}

/// Activation/weight storage precision of the whole engine.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Hash)]
pub enum StorageMode {
    /// FP16 buffers, f32 accumulation (the default).
    #[default]
    F16,
    /// FP32 buffers everywhere, for tight parity runs.
    F32,
}

impl StorageMode {
    /// The tensor dtype of activations and weights in this mode.
    pub fn dtype(self) -> super::DType {
        match self {
            StorageMode::F16 => super::DType::F16,
            StorageMode::F32 => super::DType::F32,
        }
    }
}

/// Device features the engine knows about.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash)]
pub enum Feature {
    StorageBuffer16BitAccess,
    ShaderFloat16,
    ShaderInt8,
    StorageBuffer8BitAccess,
    ShaderInt64,
    /// Subgroup operations on 64-bit (and 16-bit, 8-bit) values.
    ShaderSubgroupExtendedTypes,
    /// A pipeline may require a subgroup size (VK_EXT_subgroup_size_control:
    /// the engine's instance is Vulkan 1.2, where it is an extension), with
    /// compute among the stages that take one.
    SubgroupSizeControl,
    Timestamps,
}

impl Feature {
    pub const ALL: [Feature; 8] = [
        Feature::StorageBuffer16BitAccess,
        Feature::ShaderFloat16,
        Feature::ShaderInt8,
        Feature::StorageBuffer8BitAccess,
        Feature::ShaderInt64,
        Feature::ShaderSubgroupExtendedTypes,
        Feature::SubgroupSizeControl,
        Feature::Timestamps,
    ];

    /// The Vulkan spelling of the feature.
    pub fn vk_name(self) -> &'static str {
        match self {
            Feature::StorageBuffer16BitAccess => "storageBuffer16BitAccess",
            Feature::ShaderFloat16 => "shaderFloat16",
            Feature::ShaderInt8 => "shaderInt8",
            Feature::StorageBuffer8BitAccess => "storageBuffer8BitAccess",
            Feature::ShaderInt64 => "shaderInt64",
            Feature::ShaderSubgroupExtendedTypes => "shaderSubgroupExtendedTypes",
            Feature::SubgroupSizeControl => "subgroupSizeControl",
            Feature::Timestamps => "timestampComputeAndGraphics",
        }
    }

    pub fn from_vk_name(s: &str) -> Option<Feature> {
        Feature::ALL.into_iter().find(|f| f.vk_name() == s)
    }
}

/// Options for [`Context::new`]. [`ContextOptions::from_env`] reads the
/// environment switches documented in docs/devices.md.
#[derive(Clone, Debug, Default)]
pub struct ContextOptions {
    /// Enable `VK_LAYER_KHRONOS_validation` and collect its messages.
    pub validation: bool,
    /// Also enable synchronization validation (checks the derived barriers).
    pub sync_validation: bool,
    pub device: Option<DeviceSelector>,
    /// Extra features that must be present (beyond storageBuffer16BitAccess).
    pub require: Vec<Feature>,
    /// Features to treat as absent even if the device has them (tests, and the
    /// switches that turn fast paths off).
    pub mask: Vec<Feature>,
    pub storage: StorageMode,
    /// On-disk `VkPipelineCache`; off unless set.
    pub pipeline_cache: Option<PathBuf>,
    /// Treat bindings above this many bytes as too large for one descriptor
    /// (below the device's maxStorageBufferRange), so that the column-blocked
    /// path of [`crate::vk::Tensor::rows`] runs on small inputs (tests,
    /// `CVRECON_BINDING_LIMIT=<bytes>`).
    pub binding_limit: Option<u64>,
    /// Target GPU time of one submission, instead of the device policy's
    /// ([`SubmitPolicy::for_device`]; `CVRECON_SUBMIT_BUDGET_MS`).
    pub submit_budget: Option<Duration>,
    /// Longest wait on one submission's fence before [`Error::Timeout`],
    /// instead of the device policy's (`CVRECON_FENCE_TIMEOUT_MS`; tests set
    /// a few milliseconds to force the timeout path).
    pub fence_timeout: Option<Duration>,
    /// Kernel switches applied over the device's plan ([`KernelPolicy`]).
    pub kernels: KernelOverrides,
    /// A device profile to clamp the device to ([`DeviceProfile`] names;
    /// `CVRECON_PROFILE`).
    pub profile: Option<String>,
}

impl ContextOptions {
    /// `CVRECON_VALIDATION=1|sync`, `CVRECON_DEVICE=<index|name>`,
    /// `CVRECON_FP32=1`, `CVRECON_NO_FP16_ARITH=1`, `CVRECON_PIPELINE_CACHE=<file>`,
    /// `CVRECON_BINDING_LIMIT=<bytes>`, `CVRECON_SUBMIT_BUDGET_MS=<ms>`,
    /// `CVRECON_FENCE_TIMEOUT_MS=<ms>`.
    pub fn from_env() -> Self {
        let flag = |k: &str| {
            std::env::var(k)
                .map(|v| !v.is_empty() && v != "0")
                .unwrap_or(false)
        };
        let validation_var = std::env::var("CVRECON_VALIDATION").unwrap_or_default();
        let mut o = ContextOptions {
            validation: flag("CVRECON_VALIDATION"),
            sync_validation: validation_var == "sync",
            device: std::env::var("CVRECON_DEVICE")
                .ok()
                .filter(|s| !s.is_empty())
                .and_then(|s| s.parse().ok()),
            storage: if flag("CVRECON_FP32") {
                StorageMode::F32
            } else {
                StorageMode::F16
            },
            pipeline_cache: std::env::var_os("CVRECON_PIPELINE_CACHE").map(PathBuf::from),
            binding_limit: std::env::var("CVRECON_BINDING_LIMIT")
                .ok()
                .and_then(|s| s.parse().ok()),
            submit_budget: env_millis("CVRECON_SUBMIT_BUDGET_MS"),
            profile: std::env::var("CVRECON_PROFILE")
                .ok()
                .filter(|s| !s.is_empty()),
            fence_timeout: env_millis("CVRECON_FENCE_TIMEOUT_MS"),
            ..Default::default()
        };
        if flag("CVRECON_NO_FP16_ARITH") {
            o.mask.push(Feature::ShaderFloat16);
        }
        // `1` / `0` forces a choice on or off; unset or empty leaves the plan's.
        let switch = |k: &str| {
            std::env::var(k)
                .ok()
                .filter(|v| !v.is_empty())
                .map(|v| v != "0")
        };
        let num = |k: &str| {
            std::env::var(k)
                .ok()
                .and_then(|v| v.trim().parse::<u32>().ok())
        };
        o.kernels = KernelOverrides {
            no_fast_conv: flag("CVRECON_NO_FAST_CONV"),
            no_winograd: flag("CVRECON_NO_WINOGRAD"),
            winograd_tile: num("CVRECON_WINOGRAD_TILE"),
            no_uniform_weights: flag("CVRECON_NO_UNIFORM_WEIGHTS"),
            no_conv_quads: flag("CVRECON_NO_CONV_QUADS"),
            conv_tile_channels: num("CVRECON_CONV_TC"),
            workgroup: num("CVRECON_WORKGROUP"),
            no_fast_sparse: flag("CVRECON_NO_FAST_SPARSE"),
            sparse_rows_max_cout: num("CVRECON_SPARSE_ROWS_MAX"),
            sparse_planes: switch("CVRECON_SPARSE_PLANES"),
            sparse_texel: switch("CVRECON_SPARSE_TEXEL"),
            plane_window: num("CVRECON_PLANE_WINDOW"),
            no_uniform_windows: flag("CVRECON_NO_UNIFORM_WINDOWS"),
            no_int64: flag("CVRECON_NO_INT64"),
        };
        o
    }
}

/// A duration in milliseconds from the environment (fractions allowed).
fn env_millis(key: &str) -> Option<Duration> {
    std::env::var(key)
        .ok()
        .and_then(|s| s.trim().parse::<f64>().ok())
        .filter(|ms| ms.is_finite() && *ms > 0.0)
        .map(|ms| Duration::from_secs_f64(ms / 1e3))
}

/// The optional device features the engine uses; a profile's features have
/// the same form (`false`: absent under the profile, [`DeviceFeatures::clamp_to`]).
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct DeviceFeatures {
    pub storage_buffer_16bit: bool,
    pub shader_float16: bool,
    pub shader_int8: bool,
    pub storage_buffer_8bit: bool,
    pub shader_int64: bool,
    pub subgroup_extended_types: bool,
    /// Required subgroup sizes in compute pipelines
    /// ([`DeviceInfo::subgroup_sizes`]).
    pub subgroup_size_control: bool,
    /// Timestamp queries on the compute queue.
    pub timestamps: bool,
}

impl DeviceFeatures {
    /// The flag of feature `f`.
    pub fn flag(&mut self, f: Feature) -> &mut bool {
        match f {
            Feature::StorageBuffer16BitAccess => &mut self.storage_buffer_16bit,
            Feature::ShaderFloat16 => &mut self.shader_float16,
            Feature::ShaderInt8 => &mut self.shader_int8,
            Feature::StorageBuffer8BitAccess => &mut self.storage_buffer_8bit,
            Feature::ShaderInt64 => &mut self.shader_int64,
            Feature::ShaderSubgroupExtendedTypes => &mut self.subgroup_extended_types,
            Feature::SubgroupSizeControl => &mut self.subgroup_size_control,
            Feature::Timestamps => &mut self.timestamps,
        }
    }
    /// Keeps only what `p` has too.
    pub fn clamp_to(&mut self, p: &DeviceFeatures) {
        for f in Feature::ALL {
            *self.flag(f) &= p.has(f);
        }
    }

    /// Whether feature `f` is present.
    pub fn has(&self, f: Feature) -> bool {
        let mut copy = *self;
        *copy.flag(f)
    }
}

/// The limits of a device that the engine checks before use. A profile's
/// limits have the same form: maxima clamp down, alignments up
/// ([`DeviceLimits::clamp_to`]).
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct DeviceLimits {
    pub max_storage_buffer_range: u32,
    pub max_uniform_buffer_range: u32,
    pub max_push_constants: u32,
    pub max_per_stage_storage_buffers: u32,
    pub max_per_stage_uniform_buffers: u32,
    pub max_shared_memory: u32,
    pub max_workgroup_invocations: u32,
    pub max_workgroup_size: [u32; 3],
    pub max_workgroup_count: [u32; 3],
    pub min_storage_buffer_offset_alignment: u64,
    pub min_uniform_buffer_offset_alignment: u64,
    /// Storage texel buffers count against the storage images of a stage.
    pub max_per_stage_storage_images: u32,
    pub max_texel_buffer_elements: u32,
    pub min_texel_buffer_offset_alignment: u64,
}

impl DeviceLimits {
    fn of(l: &vk::PhysicalDeviceLimits) -> DeviceLimits {
        DeviceLimits {
            max_storage_buffer_range: l.max_storage_buffer_range,
            max_uniform_buffer_range: l.max_uniform_buffer_range,
            max_push_constants: l.max_push_constants_size,
            max_per_stage_storage_buffers: l.max_per_stage_descriptor_storage_buffers,
            max_per_stage_uniform_buffers: l.max_per_stage_descriptor_uniform_buffers,
            max_shared_memory: l.max_compute_shared_memory_size,
            max_workgroup_invocations: l.max_compute_work_group_invocations,
            max_workgroup_size: l.max_compute_work_group_size,
            max_workgroup_count: l.max_compute_work_group_count,
            min_storage_buffer_offset_alignment: l.min_storage_buffer_offset_alignment,
            min_uniform_buffer_offset_alignment: l.min_uniform_buffer_offset_alignment,
            max_per_stage_storage_images: l.max_per_stage_descriptor_storage_images,
            max_texel_buffer_elements: l.max_texel_buffer_elements,
            min_texel_buffer_offset_alignment: l.min_texel_buffer_offset_alignment,
        }
    }

    /// Clamps to `p`: each maximum down to `p`'s, each alignment up to
    /// `p`'s (never raising what the device offers).
    pub fn clamp_to(&mut self, p: &DeviceLimits) {
        let down = |v: &mut u32, m: u32| *v = (*v).min(m);
        down(
            &mut self.max_storage_buffer_range,
            p.max_storage_buffer_range,
        );
        down(
            &mut self.max_uniform_buffer_range,
            p.max_uniform_buffer_range,
        );
        down(&mut self.max_push_constants, p.max_push_constants);
        down(
            &mut self.max_per_stage_storage_buffers,
            p.max_per_stage_storage_buffers,
        );
        down(
            &mut self.max_per_stage_uniform_buffers,
            p.max_per_stage_uniform_buffers,
        );
        down(&mut self.max_shared_memory, p.max_shared_memory);
        down(
            &mut self.max_per_stage_storage_images,
            p.max_per_stage_storage_images,
        );
        down(
            &mut self.max_texel_buffer_elements,
            p.max_texel_buffer_elements,
        );
        down(
            &mut self.max_workgroup_invocations,
            p.max_workgroup_invocations,
        );
        for a in 0..3 {
            down(&mut self.max_workgroup_size[a], p.max_workgroup_size[a]);
            down(&mut self.max_workgroup_count[a], p.max_workgroup_count[a]);
        }
        let up = |v: &mut u64, m: u64| *v = (*v).max(m);
        let a = &mut self.min_storage_buffer_offset_alignment;
        up(a, p.min_storage_buffer_offset_alignment);
        let a = &mut self.min_uniform_buffer_offset_alignment;
        up(a, p.min_uniform_buffer_offset_alignment);
        let a = &mut self.min_texel_buffer_offset_alignment;
        up(a, p.min_texel_buffer_offset_alignment);
    }
}

/// What a physical device offers, as `cvrecon devices` prints it.
#[derive(Clone, Debug)]
pub struct DeviceInfo {
    pub index: usize,
    pub name: String,
    pub device_type: &'static str,
    pub api_version: (u32, u32, u32),
    pub driver: String,
    pub device_local_bytes: u64,
    pub host_visible_bytes: u64,
    /// The optional features the engine uses (a profile may take them away).
    pub features: DeviceFeatures,
    /// The default subgroup size (`subgroupSize`). A dispatch may get
    /// another one in `subgroup_sizes` unless its pipeline requires one.
    pub subgroup_size: u32,
    /// The subgroup sizes a compute pipeline may require (min, max), where
    /// the `SubgroupSizeControl` feature is present.
    pub subgroup_sizes: (u32, u32),
    /// Subgroup operations usable in compute shaders (`supportedOperations`,
    /// empty where `supportedStages` lacks COMPUTE).
    pub subgroup_ops: vk::SubgroupFeatureFlags,
    /// The driver is MoltenVK (Vulkan on Metal).
    pub moltenvk: bool,
    /// The limits the engine plans within (a profile may clamp them).
    pub limits: DeviceLimits,
    pub timestamp_period_ns: f32,
    pub compute_queue_family: Option<u32>,
    rank: u32,
    /// Extensions a 1.1 device offers for what 1.2 has in core.
    ext: DeviceExts,
}

impl DeviceInfo {
    /// Whether the device is a CPU implementation (lavapipe, SwiftShader).
    pub fn is_cpu(&self) -> bool {
        self.device_type == conv::device_type(vk::PhysicalDeviceType::CPU).0
    }

    /// Whether compute shaders may use these subgroup operations.
    pub fn has_subgroup_ops(&self, ops: vk::SubgroupFeatureFlags) -> bool {
        self.subgroup_ops.contains(ops)
    }

    pub fn has(&self, f: Feature) -> bool {
        self.features.has(f)
    }

    /// Whether a compute pipeline may require `lanes`-lane subgroups.
    pub fn can_require_subgroup_size(&self, lanes: u32) -> bool {
        let (lo, hi) = self.subgroup_sizes;
        self.has(Feature::SubgroupSizeControl) && (lo..=hi).contains(&lanes)
    }
}

/// Messages of the validation layer (and other debug-utils sources of
/// severity warning or error). Tests fail on any.
#[derive(Debug, Default)]
pub struct ValidationLog {
    messages: Mutex<Vec<String>>,
}

impl ValidationLog {
    fn lock(&self) -> MutexGuard<'_, Vec<String>> {
        self.messages.lock().unwrap_or_else(|p| p.into_inner())
    }
    pub fn push(&self, m: String) {
        self.lock().push(m);
    }
    pub fn take(&self) -> Vec<String> {
        std::mem::take(&mut *self.lock())
    }
    pub fn snapshot(&self) -> Vec<String> {
        self.lock().clone()
    }
    pub fn len(&self) -> usize {
        self.lock().len()
    }
    pub fn is_empty(&self) -> bool {
        self.len() == 0
    }
}

unsafe extern "system" fn debug_callback(
    severity: vk::DebugUtilsMessageSeverityFlagsEXT,
    types: vk::DebugUtilsMessageTypeFlagsEXT,
    data: *const vk::DebugUtilsMessengerCallbackDataEXT<'_>,
    user: *mut c_void,
) -> vk::Bool32 {
    // SAFETY: the loader passes a valid callback-data pointer for the duration
    // of the call; `user` is the `Arc<ValidationLog>` leaked in `Context::new`,
    // reclaimed only after the messenger and instance are destroyed.
    let (msg, log) = unsafe {
        let msg = if data.is_null() || (*data).p_message.is_null() {
            String::from("<no message>")
        } else {
            CStr::from_ptr((*data).p_message)
                .to_string_lossy()
                .into_owned()
        };
        (msg, &*(user as *const ValidationLog))
    };
    let line = format!("[{severity:?} {types:?}] {msg}");
    if severity.contains(vk::DebugUtilsMessageSeverityFlagsEXT::ERROR) {
        log::error!("{line}");
    } else {
        log::warn!("{line}");
    }
    log.push(line);
    vk::FALSE
}

fn cstr_field(raw: &[std::ffi::c_char]) -> String {
    let bytes: Vec<u8> = raw
        .iter()
        .take_while(|&&c| c != 0)
        .map(|&c| c as u8)
        .collect();
    String::from_utf8_lossy(&bytes).into_owned()
}

fn load_entry() -> Result<ash::Entry> {
    // SAFETY: loading the system Vulkan loader; it is kept alive by `Context`.
    unsafe { ash::Entry::load() }.map_err(|e| Error::Loader {
        reason: e.to_string(),
    })
}

struct InstanceBits {
    entry: ash::Entry,
    instance: ash::Instance,
    debug: Option<(ash::ext::debug_utils::Instance, vk::DebugUtilsMessengerEXT)>,
    log: Arc<ValidationLog>,
    log_ptr: *const ValidationLog,
}

fn create_instance(opts: &ContextOptions) -> Result<InstanceBits> {
    let entry = load_entry()?;
    // SAFETY: plain enumeration calls on a loaded entry.
    let layers = unsafe { entry.enumerate_instance_layer_properties() }
        .map_err(map_oom("vkEnumerateInstanceLayerProperties"))?;
    let have_validation = layers
        .iter()
        .any(|l| cstr_field(&l.layer_name) == VALIDATION_LAYER.to_string_lossy());
    if opts.validation && !have_validation {
        return Err(Error::NoValidationLayer {
            layer: VALIDATION_LAYER.to_string_lossy().into_owned(),
        });
    }
    // SAFETY: as above.
    let exts = unsafe { entry.enumerate_instance_extension_properties(None) }
        .map_err(map_oom("vkEnumerateInstanceExtensionProperties"))?;
    let has_ext = |name: &CStr| {
        exts.iter()
            .any(|e| cstr_field(&e.extension_name) == name.to_string_lossy())
    };
    let debug_utils = has_ext(ash::ext::debug_utils::NAME);
    let mut ext_names = Vec::new();
    if debug_utils {
        ext_names.push(ash::ext::debug_utils::NAME.as_ptr());
    }
    let mut layer_names = Vec::new();
    let mut validation_features = false;
    if opts.validation {
        layer_names.push(VALIDATION_LAYER.as_ptr());
        // SAFETY: enumeration for a layer we know is present.
        let lexts =
            unsafe { entry.enumerate_instance_extension_properties(Some(VALIDATION_LAYER)) }
                .map_err(map_oom("vkEnumerateInstanceExtensionProperties"))?;
        validation_features = lexts.iter().any(|e| {
            cstr_field(&e.extension_name) == ash::ext::validation_features::NAME.to_string_lossy()
        });
        if validation_features && opts.sync_validation {
            ext_names.push(ash::ext::validation_features::NAME.as_ptr());
        }
    }

    let app_name = c"cvrecon";
    let app = vk::ApplicationInfo::default()
        .application_name(app_name)
        .engine_name(app_name)
        .api_version(vk::API_VERSION_1_2);

    let log = Arc::new(ValidationLog::default());
    let log_ptr = Arc::into_raw(log.clone());
    let mut messenger_info = vk::DebugUtilsMessengerCreateInfoEXT::default()
        .message_severity(
            vk::DebugUtilsMessageSeverityFlagsEXT::WARNING
                | vk::DebugUtilsMessageSeverityFlagsEXT::ERROR,
        )
        .message_type(
            vk::DebugUtilsMessageTypeFlagsEXT::GENERAL
                | vk::DebugUtilsMessageTypeFlagsEXT::VALIDATION
                | vk::DebugUtilsMessageTypeFlagsEXT::PERFORMANCE,
        )
        .pfn_user_callback(Some(debug_callback))
        .user_data(log_ptr as *mut c_void);
    let enables = [vk::ValidationFeatureEnableEXT::SYNCHRONIZATION_VALIDATION];
    let mut vfeatures = vk::ValidationFeaturesEXT::default().enabled_validation_features(&enables);

    let mut info = vk::InstanceCreateInfo::default()
        .application_info(&app)
        .enabled_layer_names(&layer_names)
        .enabled_extension_names(&ext_names);
    if debug_utils {
        info = info.push_next(&mut messenger_info);
    }
    if opts.validation && opts.sync_validation && validation_features {
        info = info.push_next(&mut vfeatures);
    }
    // SAFETY: all pointers in `info` outlive the call.
    let instance = match unsafe { entry.create_instance(&info, None) } {
        Ok(i) => i,
        Err(e) => {
            // SAFETY: no instance holds the pointer any more.
            drop(unsafe { Arc::from_raw(log_ptr) });
            return Err(map_create("vkCreateInstance")(e));
        }
    };
    let debug = if debug_utils {
        let loader = ash::ext::debug_utils::Instance::new(&entry, &instance);
        let mi = vk::DebugUtilsMessengerCreateInfoEXT {
            p_next: std::ptr::null(),
            ..messenger_info
        };
        // SAFETY: valid instance and create info.
        match unsafe { loader.create_debug_utils_messenger(&mi, None) } {
            Ok(m) => Some((loader, m)),
            Err(e) => {
                // SAFETY: nothing else uses the instance yet.
                unsafe { instance.destroy_instance(None) };
                // SAFETY: the instance holding the pointer is gone.
                drop(unsafe { Arc::from_raw(log_ptr) });
                return Err(map_oom("vkCreateDebugUtilsMessengerEXT")(e));
            }
        }
    } else {
        None
    };
    Ok(InstanceBits {
        entry,
        instance,
        debug,
        log,
        log_ptr,
    })
}

fn destroy_instance(bits: InstanceBits) {
    // SAFETY: called once, after every child object has been destroyed.
    unsafe {
        if let Some((loader, m)) = &bits.debug {
            loader.destroy_debug_utils_messenger(*m, None);
        }
        bits.instance.destroy_instance(None);
        drop(Arc::from_raw(bits.log_ptr));
    }
    drop(bits.entry);
}

/// The features the engine enables, as queried (Vulkan 1.2 structs, or on
/// a 1.1 device the extension structs of the extensions it has).
#[derive(Clone, Copy, Debug, Default)]
struct Queried {
    storage16: bool,
    float16: bool,
    int8: bool,
    storage8: bool,
    subgroup_ext: bool,
}

/// Device extensions a Vulkan 1.1 device needs for what 1.2 has in core.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub(crate) struct DeviceExts {
    float16_int8: bool,
    storage_8bit: bool,
    subgroup_extended_types: bool,
    driver_properties: bool,
    /// VK_EXT_subgroup_size_control, enabled with the feature. The instance
    /// asks for Vulkan 1.2, so it is an extension on every device (core 1.3
    /// features are not in reach of a 1.2 instance).
    subgroup_size_control: bool,
}

impl DeviceExts {
    /// Which of them `pd` has.
    ///
    /// # Safety
    /// `pd` must come from `instance`.
    unsafe fn of(instance: &ash::Instance, pd: vk::PhysicalDevice) -> DeviceExts {
        // SAFETY: per the function's contract.
        let list =
            unsafe { instance.enumerate_device_extension_properties(pd) }.unwrap_or_default();
        let has = |n: &CStr| {
            list.iter()
                .any(|e| cstr_field(&e.extension_name) == n.to_string_lossy())
        };
        DeviceExts {
            float16_int8: has(ash::khr::shader_float16_int8::NAME),
            storage_8bit: has(ash::khr::_8bit_storage::NAME),
            subgroup_extended_types: has(ash::khr::shader_subgroup_extended_types::NAME),
            driver_properties: has(ash::khr::driver_properties::NAME),
            subgroup_size_control: has(ash::ext::subgroup_size_control::NAME),
        }
    }

    /// The extension names to enable on a 1.1 device for the features used.
    fn enabled(&self, info: &DeviceInfo) -> Vec<*const std::ffi::c_char> {
        let mut v = Vec::new();
        if self.float16_int8 && (info.features.shader_float16 || info.features.shader_int8) {
            v.push(ash::khr::shader_float16_int8::NAME.as_ptr());
        }
        if self.storage_8bit && info.features.storage_buffer_8bit {
            v.push(ash::khr::_8bit_storage::NAME.as_ptr());
        }
        if self.subgroup_extended_types && info.features.subgroup_extended_types {
            v.push(ash::khr::shader_subgroup_extended_types::NAME.as_ptr());
        }
        v
    }
}

/// Queries the features of a 1.2+ device through the core structs.
///
/// # Safety
/// `pd` must come from `instance`, which supports Vulkan 1.2 on it.
unsafe fn query_12(
    instance: &ash::Instance,
    pd: vk::PhysicalDevice,
) -> (vk::PhysicalDeviceFeatures, Queried) {
    let mut f11 = vk::PhysicalDeviceVulkan11Features::default();
    let mut f12 = vk::PhysicalDeviceVulkan12Features::default();
    let base = {
        let mut f2 = vk::PhysicalDeviceFeatures2::default()
            .push_next(&mut f11)
            .push_next(&mut f12);
        // SAFETY: per the function's contract.
        unsafe { instance.get_physical_device_features2(pd, &mut f2) };
        f2.features
    };
    let q = Queried {
        storage16: f11.storage_buffer16_bit_access == vk::TRUE,
        float16: f12.shader_float16 == vk::TRUE,
        int8: f12.shader_int8 == vk::TRUE,
        storage8: f12.storage_buffer8_bit_access == vk::TRUE,
        subgroup_ext: f12.shader_subgroup_extended_types == vk::TRUE,
    };
    (base, q)
}

/// Queries the features of a 1.1 device through the extension structs of
/// the extensions it has.
///
/// # Safety
/// `pd` must come from `instance`; `ext` must be what it supports.
unsafe fn query_11(
    instance: &ash::Instance,
    pd: vk::PhysicalDevice,
    ext: DeviceExts,
) -> (vk::PhysicalDeviceFeatures, Queried) {
    let mut s16 = vk::PhysicalDevice16BitStorageFeatures::default();
    let mut f16 = vk::PhysicalDeviceShaderFloat16Int8Features::default();
    let mut s8 = vk::PhysicalDevice8BitStorageFeatures::default();
    let mut sg = vk::PhysicalDeviceShaderSubgroupExtendedTypesFeatures::default();
    let base = {
        let mut f2 = vk::PhysicalDeviceFeatures2::default().push_next(&mut s16);
        if ext.float16_int8 {
            f2 = f2.push_next(&mut f16);
        }
        if ext.storage_8bit {
            f2 = f2.push_next(&mut s8);
        }
        if ext.subgroup_extended_types {
            f2 = f2.push_next(&mut sg);
        }
        // SAFETY: per the function's contract: only supported structs are chained.
        unsafe { instance.get_physical_device_features2(pd, &mut f2) };
        f2.features
    };
    let q = Queried {
        storage16: s16.storage_buffer16_bit_access == vk::TRUE,
        float16: f16.shader_float16 == vk::TRUE,
        int8: f16.shader_int8 == vk::TRUE,
        storage8: s8.storage_buffer8_bit_access == vk::TRUE,
        subgroup_ext: sg.shader_subgroup_extended_types == vk::TRUE,
    };
    (base, q)
}

fn describe(instance: &ash::Instance, pd: vk::PhysicalDevice, index: usize) -> DeviceInfo {
    // SAFETY: `pd` was enumerated from `instance`; the query structs are
    // default-initialised and chained only where the device supports them.
    unsafe {
        let props = instance.get_physical_device_properties(pd);
        let api = props.api_version;
        let (major, minor) = (vk::api_version_major(api), vk::api_version_minor(api));
        let has11 = major > 1 || minor >= 1;
        let has12 = major > 1 || minor >= 2;
        let mut ext = if has12 {
            DeviceExts::default()
        } else {
            DeviceExts::of(instance, pd)
        };
        if has12 {
            ext.subgroup_size_control = DeviceExts::of(instance, pd).subgroup_size_control;
        }
        // The extension needs Vulkan 1.1's properties2 / features2 queries.
        let size_control = has11 && ext.subgroup_size_control;
        let mut subgroup = vk::PhysicalDeviceSubgroupProperties::default();
        let mut driver = vk::PhysicalDeviceDriverProperties::default();
        let mut sizes = vk::PhysicalDeviceSubgroupSizeControlProperties::default();
        let mut props2 = vk::PhysicalDeviceProperties2::default().push_next(&mut subgroup);
        if has12 || ext.driver_properties {
            props2 = props2.push_next(&mut driver);
        }
        if size_control {
            props2 = props2.push_next(&mut sizes);
        }
        if has11 {
            instance.get_physical_device_properties2(pd, &mut props2);
        }
        let (base, q) = match (has12, has11) {
            (true, _) => query_12(instance, pd),
            (false, true) => query_11(instance, pd, ext),
            _ => (
                instance.get_physical_device_features(pd),
                Queried::default(),
            ),
        };

        // Required subgroup sizes: the feature, with compute among the stages.
        let size_control = size_control
            && sizes
                .required_subgroup_size_stages
                .contains(vk::ShaderStageFlags::COMPUTE)
            && {
                let mut f = vk::PhysicalDeviceSubgroupSizeControlFeatures::default();
                let mut f2 = vk::PhysicalDeviceFeatures2::default().push_next(&mut f);
                instance.get_physical_device_features2(pd, &mut f2);
                f.subgroup_size_control == vk::TRUE
            };

        let mem = instance.get_physical_device_memory_properties(pd);
        let mut device_local = 0;
        let mut host_visible = 0;
        for (i, heap) in mem.memory_heaps_as_slice().iter().enumerate() {
            if heap.flags.contains(vk::MemoryHeapFlags::DEVICE_LOCAL) {
                device_local += heap.size;
            }
            let visible = mem.memory_types_as_slice().iter().any(|t| {
                t.heap_index as usize == i
                    && t.property_flags
                        .contains(vk::MemoryPropertyFlags::HOST_VISIBLE)
            });
            if visible {
                host_visible += heap.size;
            }
        }
        let families = instance.get_physical_device_queue_family_properties(pd);
        let compute = families
            .iter()
            .position(|f| f.queue_flags.contains(vk::QueueFlags::COMPUTE))
            .map(|i| i as u32);
        let ts_bits = compute
            .map(|i| families[i as usize].timestamp_valid_bits)
            .unwrap_or(0);
        let l = props.limits;
        let (ty, rank) = conv::device_type(props.device_type);
        DeviceInfo {
            index,
            name: cstr_field(&props.device_name),
            device_type: ty,
            api_version: (
                vk::api_version_major(api),
                vk::api_version_minor(api),
                vk::api_version_patch(api),
            ),
            driver: format!(
                "{} {}",
                cstr_field(&driver.driver_name),
                cstr_field(&driver.driver_info)
            )
            .trim()
            .to_string(),
            device_local_bytes: device_local,
            host_visible_bytes: host_visible,
            features: DeviceFeatures {
                storage_buffer_16bit: q.storage16,
                shader_float16: q.float16,
                shader_int8: q.int8,
                storage_buffer_8bit: q.storage8,
                shader_int64: base.shader_int64 == vk::TRUE,
                subgroup_extended_types: q.subgroup_ext,
                subgroup_size_control: size_control,
                timestamps: ts_bits > 0 && l.timestamp_compute_and_graphics == vk::TRUE,
            },
            subgroup_size: subgroup.subgroup_size,
            subgroup_sizes: if size_control {
                (sizes.min_subgroup_size, sizes.max_subgroup_size)
            } else {
                (0, 0)
            },
            subgroup_ops: if subgroup
                .supported_stages
                .contains(vk::ShaderStageFlags::COMPUTE)
            {
                subgroup.supported_operations
            } else {
                vk::SubgroupFeatureFlags::empty()
            },
            moltenvk: driver.driver_id == vk::DriverId::MOLTENVK,
            limits: DeviceLimits::of(&l),
            timestamp_period_ns: l.timestamp_period,
            compute_queue_family: compute,
            rank: if has11 { rank } else { rank + 100 },
            ext,
        }
    }
}

/// Lists the Vulkan devices (creates a short-lived instance).
pub fn enumerate_devices() -> Result<Vec<DeviceInfo>> {
    let bits = create_instance(&ContextOptions::default())?;
    // SAFETY: valid instance.
    let pds = unsafe { bits.instance.enumerate_physical_devices() };
    let out = pds.map(|pds| {
        pds.iter()
            .enumerate()
            .map(|(i, pd)| describe(&bits.instance, *pd, i))
            .collect()
    });
    destroy_instance(bits);
    out.map_err(map_oom("vkEnumeratePhysicalDevices"))
}

/// Host-side bookkeeping of device memory, for `cvrecon bench` and budgets.
#[derive(Debug, Default)]
pub(crate) struct MemStats {
    pub live: AtomicU64,
    pub peak: AtomicU64,
    /// Budget on `live` in bytes (0 = none); see [`Context::set_memory_budget`].
    pub budget: AtomicU64,
    /// The live buffers by name, and the set that was live at the peak.
    ledger: Mutex<Ledger>,
}

/// Which buffers hold the memory: the live ones by Vulkan handle, and a copy
/// taken whenever the live figure passes the last copy's by more than
/// [`Ledger::STEP`] (so a growing phase copies the set rarely).
#[derive(Debug, Default)]
struct Ledger {
    live: HashMap<u64, (String, u64)>,
    at_peak: Vec<(String, u64)>,
    peak: u64,
}

impl Ledger {
    const STEP: u64 = 1 << 20;
    fn snapshot(&mut self, now: u64) {
        self.peak = now;
        self.at_peak = self.live.values().cloned().collect();
    }
}

impl MemStats {
    /// Fails with [`Error::Budget`] naming the buffer when allocating `bytes`
    /// more would take the live figure over the budget.
    pub fn check(&self, name: &str, bytes: u64) -> Result<()> {
        let budget = self.budget.load(Ordering::Relaxed);
        let needed = self.live.load(Ordering::Relaxed).saturating_add(bytes);
        if budget != 0 && needed > budget {
            return Err(Error::Budget {
                what: format!("device memory: tensor {name} ({bytes} bytes)"),
                needed,
                budget,
            });
        }
        Ok(())
    }
    fn ledger(&self) -> MutexGuard<'_, Ledger> {
        self.ledger.lock().unwrap_or_else(|p| p.into_inner())
    }
    /// Records buffer `handle` (`name`, `bytes`) as live.
    pub fn add(&self, handle: u64, name: &str, bytes: u64) {
        let now = self.live.fetch_add(bytes, Ordering::Relaxed) + bytes;
        self.peak.fetch_max(now, Ordering::Relaxed);
        let mut l = self.ledger();
        l.live.insert(handle, (name.to_string(), bytes));
        if now > l.peak.saturating_add(Ledger::STEP) {
            l.snapshot(now);
        }
    }
    pub fn sub(&self, handle: u64, bytes: u64) {
        self.live.fetch_sub(bytes, Ordering::Relaxed);
        self.ledger().live.remove(&handle);
    }
    fn reset_peak(&self) {
        let now = self.live.load(Ordering::Relaxed);
        self.peak.store(now, Ordering::Relaxed);
        self.ledger().snapshot(now);
    }
    /// The buffers live at the last copy near the peak, summed by name,
    /// largest first.
    fn peak_breakdown(&self) -> Vec<(String, u64)> {
        let mut by_name: HashMap<String, u64> = HashMap::new();
        for (name, bytes) in &self.ledger().at_peak {
            *by_name.entry(name.clone()).or_default() += bytes;
        }
        let mut v: Vec<_> = by_name.into_iter().collect();
        v.sort_by(|a, b| b.1.cmp(&a.1).then_with(|| a.0.cmp(&b.0)));
        v
    }
}

/// Restores the previous memory budget on drop ([`Context::memory_budget_scope`]).
pub struct MemoryBudgetScope<'a> {
    ctx: &'a Context,
    prev: Option<u64>,
}

impl Drop for MemoryBudgetScope<'_> {
    fn drop(&mut self) {
        self.ctx.set_memory_budget(self.prev);
    }
}

/// The reusable staging area and one-shot command buffer for transfers.
struct Transfer {
    pool: vk::CommandPool,
    cmd: vk::CommandBuffer,
    fence: vk::Fence,
    /// When the transfer in flight was submitted: set until its fence has
    /// been seen signalled (a timed-out copy stays pending, and nothing
    /// resets the command buffer or frees staging under it).
    pending: Option<Instant>,
    upload: Option<RawBuffer>,
    download: Option<RawBuffer>,
}

/// The device, its queue and allocator. Shared as `Arc<Context>`.
pub struct Context {
    inst: ManuallyDrop<InstanceBits>,
    debug_device: Option<ash::ext::debug_utils::Device>,
    pub(crate) device: ash::Device,
    queue: Mutex<vk::Queue>,
    pub(crate) queue_family: u32,
    allocator: ManuallyDrop<Mutex<Allocator>>,
    pub(crate) pipeline_cache: vk::PipelineCache,
    cache_path: Option<PathBuf>,
    transfer: Mutex<Transfer>,
    pipelines: Mutex<HashMap<PipelineKey, Arc<Pipeline>>>,
    pub(crate) mem: MemStats,
    live_objects: AtomicI64,
    info: DeviceInfo,
    storage: StorageMode,
    /// Fallbacks taken at creation (e.g. FP32 storage for want of FP16).
    notes: Vec<String>,
    binding_limit: Option<u64>,
    fp16_arith: bool,
    timestamps: bool,
    policy: KernelPolicy,
    /// Latched when any call returns `VK_ERROR_DEVICE_LOST`.
    lost: AtomicBool,
}

impl Context {
    /// Creates the instance, picks a device and creates the logical device.
    pub fn new(opts: &ContextOptions) -> Result<Arc<Context>> {
        let bits = create_instance(opts)?;
        match Self::with_instance(bits, opts) {
            Ok(ctx) => Ok(ctx),
            Err((bits, e)) => {
                if let Some(bits) = bits {
                    destroy_instance(bits);
                }
                Err(e)
            }
        }
    }

    fn with_instance(
        bits: InstanceBits,
        opts: &ContextOptions,
    ) -> std::result::Result<Arc<Context>, (Option<InstanceBits>, Error)> {
        // SAFETY: valid instance.
        let pds = match unsafe { bits.instance.enumerate_physical_devices() } {
            Ok(p) => p,
            Err(e) => return Err((Some(bits), map_oom("vkEnumeratePhysicalDevices")(e))),
        };
        let infos: Vec<DeviceInfo> = pds
            .iter()
            .enumerate()
            .map(|(i, pd)| describe(&bits.instance, *pd, i))
            .collect();
        let chosen = match choose_device(&infos, opts) {
            Ok(i) => i,
            Err(e) => return Err((Some(bits), e)),
        };
        let real_api = infos[chosen].api_version;
        let DevicePlan {
            info,
            storage,
            notes,
            policy,
        } = match DevicePlan::new(&infos[chosen], opts) {
            Ok(p) => p,
            Err(e) => return Err((Some(bits), e)),
        };
        let pd = pds[chosen];
        let Some(family) = info.compute_queue_family else {
            return Err((Some(bits), Error::NoComputeQueue { device: info.name }));
        };
        let has12 = real_api >= (1, 2, 0);
        // SAFETY: `pd` belongs to this instance; the features requested are
        // ones `describe` found on it (or fewer, after masks and profile).
        let device =
            match unsafe { create_device(&bits.instance, pd, &info, family, has12, storage) } {
                Ok(d) => d,
                Err(e) => return Err((Some(bits), e)),
            };
        // SAFETY: family/index 0 were requested above.
        let queue = unsafe { device.get_device_queue(family, 0) };
        let debug_device = bits
            .debug
            .as_ref()
            .map(|_| ash::ext::debug_utils::Device::new(&bits.instance, &device));
        let allocator = Allocator::new(&AllocatorCreateDesc {
            instance: bits.instance.clone(),
            device: device.clone(),
            physical_device: pd,
            debug_settings: {
                // Leaks are checked by tests through `allocator_report`.
                let mut d = AllocatorDebugSettings::default();
                d.log_leaks_on_shutdown = false;
                d
            },
            buffer_device_address: false,
            allocation_sizes: AllocationSizes::default(),
        });
        let allocator = match allocator {
            Ok(a) => a,
            Err(e) => {
                // SAFETY: nothing was created on the device yet.
                unsafe { device.destroy_device(None) };
                return Err((
                    Some(bits),
                    Error::Alloc {
                        name: "allocator".into(),
                        bytes: 0,
                        reason: e.to_string(),
                    },
                ));
            }
        };
        let cache_data = opts
            .pipeline_cache
            .as_ref()
            .and_then(|p| std::fs::read(p).ok())
            .unwrap_or_default();
        let fp16_arith = info.features.shader_float16;
        let timestamps = info.features.timestamps;
        let mut ctx = Context {
            inst: ManuallyDrop::new(bits),
            debug_device,
            device,
            queue: Mutex::new(queue),
            queue_family: family,
            allocator: ManuallyDrop::new(Mutex::new(allocator)),
            pipeline_cache: vk::PipelineCache::null(),
            cache_path: opts.pipeline_cache.clone(),
            transfer: Mutex::new(Transfer {
                pool: vk::CommandPool::null(),
                cmd: vk::CommandBuffer::null(),
                fence: vk::Fence::null(),
                pending: None,
                upload: None,
                download: None,
            }),
            pipelines: Mutex::new(HashMap::new()),
            mem: MemStats::default(),
            live_objects: AtomicI64::new(0),
            info,
            storage,
            notes,
            binding_limit: opts.binding_limit,
            fp16_arith,
            timestamps,
            policy,
            lost: AtomicBool::new(false),
        };
        // From here on `Drop for Context` cleans up whatever was created.
        if let Err(e) = ctx.init_objects(&cache_data) {
            // Dropping the context destroys what it created, instance included.
            drop(ctx);
            return Err((None, e));
        }
        Ok(Arc::new(ctx))
    }

    fn init_objects(&mut self, cache_data: &[u8]) -> Result<()> {
        let pc_info = vk::PipelineCacheCreateInfo::default().initial_data(cache_data);
        // SAFETY: valid device; a stale or foreign cache blob is rejected by the
        // driver's header check and treated as empty.
        self.pipeline_cache = match unsafe { self.device.create_pipeline_cache(&pc_info, None) } {
            Ok(c) => c,
            Err(_) => {
                let empty = vk::PipelineCacheCreateInfo::default();
                // SAFETY: as above, with no initial data.
                unsafe { self.device.create_pipeline_cache(&empty, None) }
                    .map_err(map_oom("vkCreatePipelineCache"))?
            }
        };
        self.name(self.pipeline_cache, "cvrecon.pipeline_cache");
        let t = self.transfer.get_mut().unwrap_or_else(|p| p.into_inner());
        let pool_info = vk::CommandPoolCreateInfo::default()
            .queue_family_index(self.queue_family)
            .flags(vk::CommandPoolCreateFlags::RESET_COMMAND_BUFFER);
        // SAFETY: valid device and family.
        t.pool = unsafe { self.device.create_command_pool(&pool_info, None) }
            .map_err(map_oom("vkCreateCommandPool"))?;
        let alloc = vk::CommandBufferAllocateInfo::default()
            .command_pool(t.pool)
            .command_buffer_count(1)
            .level(vk::CommandBufferLevel::PRIMARY);
        // SAFETY: the pool was just created.
        t.cmd = unsafe { self.device.allocate_command_buffers(&alloc) }
            .map_err(map_oom("vkAllocateCommandBuffers"))?[0];
        // SAFETY: valid device.
        t.fence = unsafe {
            self.device
                .create_fence(&vk::FenceCreateInfo::default(), None)
        }
        .map_err(map_oom("vkCreateFence"))?;
        let (pool, cmd, fence) = (t.pool, t.cmd, t.fence);
        self.name(pool, "cvrecon.transfer.pool");
        self.name(cmd, "cvrecon.transfer.cmd");
        self.name(fence, "cvrecon.transfer.fence");
        Ok(())
    }

    /// The raw `ash` device: an escape hatch for advanced users and for the
    /// tests that prove validation messages are caught. Objects created
    /// through it are the caller's to destroy.
    pub fn ash_device(&self) -> &ash::Device {
        &self.device
    }

    /// The chosen device.
    pub fn info(&self) -> &DeviceInfo {
        &self.info
    }
    pub fn storage(&self) -> StorageMode {
        self.storage
    }
    /// Fallbacks the context took at creation, one line each.
    pub fn notes(&self) -> &[String] {
        &self.notes
    }
    /// The largest range one storage-buffer descriptor may cover: the
    /// device's maxStorageBufferRange, or less when
    /// [`ContextOptions::binding_limit`] says so.
    pub fn binding_limit(&self) -> u64 {
        let dev = u64::from(self.info.limits.max_storage_buffer_range);
        self.binding_limit.map_or(dev, |l| l.clamp(256, dev))
    }
    /// Whether FP16 arithmetic (shaderFloat16) is enabled and not switched off.
    pub fn fp16_arith(&self) -> bool {
        self.fp16_arith
    }
    pub fn timestamps(&self) -> bool {
        self.timestamps
    }
    /// How graphs are cut into submissions and how long a wait may take.
    pub fn submit_policy(&self) -> SubmitPolicy {
        self.policy.submit
    }
    /// The kernel plan for this device (resolved once at creation).
    pub fn policy(&self) -> &KernelPolicy {
        &self.policy
    }
    /// Whether a call has returned `VK_ERROR_DEVICE_LOST`; every later
    /// submit and wait then fails with [`Error::DeviceLost`].
    pub fn is_lost(&self) -> bool {
        self.lost.load(Ordering::Relaxed)
    }
    /// Messages collected from the validation layer so far.
    pub fn validation_log(&self) -> Arc<ValidationLog> {
        self.inst.log.clone()
    }
    /// Bytes of device memory held by live engine buffers, and the peak.
    pub fn memory_bytes(&self) -> (u64, u64) {
        (
            self.mem.live.load(Ordering::Relaxed),
            self.mem.peak.load(Ordering::Relaxed),
        )
    }
    /// Sets a budget on the device memory held by engine buffers (the
    /// figure of [`Context::memory_bytes`], staging included): an allocation
    /// that would exceed it fails with [`Error::Budget`] naming the buffer,
    /// before anything is allocated. `None` removes it. Returns the previous one.
    pub fn set_memory_budget(&self, bytes: Option<u64>) -> Option<u64> {
        let prev = self
            .mem
            .budget
            .swap(bytes.map_or(0, |b| b.max(1)), Ordering::Relaxed);
        (prev != 0).then_some(prev)
    }
    /// The budget set by [`Context::set_memory_budget`].
    pub fn memory_budget(&self) -> Option<u64> {
        let b = self.mem.budget.load(Ordering::Relaxed);
        (b != 0).then_some(b)
    }
    /// Sets the budget until the returned guard drops (then restores the
    /// previous one); `None` leaves the current budget alone.
    pub fn memory_budget_scope(&self, bytes: Option<u64>) -> MemoryBudgetScope<'_> {
        let prev = match bytes {
            Some(b) => self.set_memory_budget(Some(b)),
            None => self.memory_budget(),
        };
        MemoryBudgetScope { ctx: self, prev }
    }
    /// Resets the peak to the current live figure.
    pub fn reset_peak(&self) {
        self.mem.reset_peak();
    }
    /// The engine buffers that were live at the peak since the last
    /// [`Context::reset_peak`] (to within 1 MiB), summed by buffer name,
    /// largest first: which tensors a memory budget has to make room for.
    pub fn peak_breakdown(&self) -> Vec<(String, u64)> {
        self.mem.peak_breakdown()
    }
    /// Vulkan objects created by engine wrappers and not yet destroyed
    /// (excluding the context's own).
    pub fn live_objects(&self) -> i64 {
        self.live_objects.load(Ordering::Relaxed)
    }
    pub(crate) fn track(&self, delta: i64) {
        self.live_objects.fetch_add(delta, Ordering::Relaxed);
    }
    /// gpu-allocator's report of live allocations (see [`Context::release_staging`]).
    pub fn allocator_report(&self) -> gpu_allocator::AllocatorReport {
        self.allocator().generate_report()
    }
    pub(crate) fn allocator(&self) -> MutexGuard<'_, Allocator> {
        self.allocator.lock().unwrap_or_else(|p| p.into_inner())
    }
    pub(crate) fn queue(&self) -> MutexGuard<'_, vk::Queue> {
        self.queue.lock().unwrap_or_else(|p| p.into_inner())
    }
    pub(crate) fn pipelines(&self) -> MutexGuard<'_, HashMap<PipelineKey, Arc<Pipeline>>> {
        self.pipelines.lock().unwrap_or_else(|p| p.into_inner())
    }
    pub(crate) fn debug_device(&self) -> Option<&ash::ext::debug_utils::Device> {
        self.debug_device.as_ref()
    }

    /// Labels a Vulkan object for debuggers and validation messages.
    pub(crate) fn name<H: vk::Handle>(&self, handle: H, name: &str) {
        let Some(d) = &self.debug_device else { return };
        let Ok(cname) = CString::new(name.replace('\0', " ")) else {
            return;
        };
        let info = vk::DebugUtilsObjectNameInfoEXT::default()
            .object_handle(handle)
            .object_name(&cname);
        // SAFETY: the handle belongs to this device; naming is best effort.
        let _ = unsafe { d.set_debug_utils_object_name(&info) };
    }

    /// Frees the staging buffers (they are re-created on demand), so that a
    /// leak check sees only the caller's allocations.
    pub fn release_staging(&self) -> Result<()> {
        let mut t = self.transfer.lock().unwrap_or_else(|p| p.into_inner());
        self.settle_transfer(&mut t)?;
        if let Some(b) = t.upload.take() {
            b.destroy(self);
        }
        if let Some(b) = t.download.take() {
            b.destroy(self);
        }
        Ok(())
    }

    /// Copies `data` into `dst` at `offset` through the staging area. Blocks
    /// until the copy is complete. Ordered after all earlier GPU work on the
    /// buffer and before all later work.
    pub(crate) fn upload_raw(&self, dst: vk::Buffer, offset: u64, data: &[u8]) -> Result<()> {
        let mut t = self.transfer.lock().unwrap_or_else(|p| p.into_inner());
        let mut done = 0usize;
        while done < data.len() {
            let chunk = ((data.len() - done) as u64).min(STAGING_MAX) as usize;
            let staging = self.staging(&mut t, true, chunk as u64)?;
            staging.write(0, &data[done..done + chunk])?;
            let src = staging.raw;
            let region = vk::BufferCopy {
                src_offset: 0,
                dst_offset: offset + done as u64,
                size: chunk as u64,
            };
            self.one_shot(&mut t, |cmd| {
                // SAFETY: recording into the transfer command buffer.
                unsafe { self.device.cmd_copy_buffer(cmd, src, dst, &[region]) }
            })?;
            done += chunk;
        }
        Ok(())
    }

    /// Reads `len` bytes of `src` at `offset` through the staging area.
    pub(crate) fn download_raw(&self, src: vk::Buffer, offset: u64, len: usize) -> Result<Vec<u8>> {
        let mut t = self.transfer.lock().unwrap_or_else(|p| p.into_inner());
        let mut out = vec![0u8; len];
        let mut done = 0usize;
        while done < len {
            let chunk = ((len - done) as u64).min(STAGING_MAX) as usize;
            let dst = self.staging(&mut t, false, chunk as u64)?.raw;
            let region = vk::BufferCopy {
                src_offset: offset + done as u64,
                dst_offset: 0,
                size: chunk as u64,
            };
            self.one_shot(&mut t, |cmd| {
                // SAFETY: recording into the transfer command buffer.
                unsafe { self.device.cmd_copy_buffer(cmd, src, dst, &[region]) }
            })?;
            let staging = self.staging(&mut t, false, chunk as u64)?;
            staging.read(0, &mut out[done..done + chunk])?;
            done += chunk;
        }
        Ok(out)
    }

    fn staging<'t>(&self, t: &'t mut Transfer, upload: bool, bytes: u64) -> Result<&'t RawBuffer> {
        // The staging buffers are rewritten or freed below: nothing may use them.
        self.settle_transfer(t)?;
        let slot = if upload {
            &mut t.upload
        } else {
            &mut t.download
        };
        let big_enough = slot.as_ref().is_some_and(|b| b.size >= bytes);
        if !big_enough {
            if let Some(old) = slot.take() {
                old.destroy(self);
            }
            let size = bytes
                .next_power_of_two()
                .clamp(1 << 16, STAGING_MAX.max(bytes));
            let (name, loc, usage) = if upload {
                (
                    "cvrecon.staging.upload",
                    MemoryLocation::CpuToGpu,
                    vk::BufferUsageFlags::TRANSFER_SRC,
                )
            } else {
                (
                    "cvrecon.staging.download",
                    MemoryLocation::GpuToCpu,
                    vk::BufferUsageFlags::TRANSFER_DST,
                )
            };
            *slot = Some(RawBuffer::new(self, name, size, usage, loc)?);
        }
        slot.as_ref()
            .ok_or_else(|| Error::invalid("staging", "missing"))
    }

    /// Records `f` between full memory barriers (so transfers are ordered
    /// against all other queue work), submits and waits.
    fn one_shot(&self, t: &mut Transfer, f: impl FnOnce(vk::CommandBuffer)) -> Result<()> {
        self.settle_transfer(t)?;
        let cmd = t.cmd;
        let full = vk::MemoryBarrier::default()
            .src_access_mask(vk::AccessFlags::MEMORY_WRITE)
            .dst_access_mask(vk::AccessFlags::MEMORY_READ | vk::AccessFlags::MEMORY_WRITE);
        let to_host = vk::MemoryBarrier::default()
            .src_access_mask(vk::AccessFlags::TRANSFER_WRITE)
            .dst_access_mask(vk::AccessFlags::HOST_READ);
        // SAFETY: the transfer command buffer is only used under the
        // `transfer` lock and is idle (we wait on its fence below).
        unsafe {
            self.device
                .reset_command_buffer(cmd, vk::CommandBufferResetFlags::empty())
                .map_err(map_oom("vkResetCommandBuffer"))?;
            let begin = vk::CommandBufferBeginInfo::default()
                .flags(vk::CommandBufferUsageFlags::ONE_TIME_SUBMIT);
            self.device
                .begin_command_buffer(cmd, &begin)
                .map_err(map_oom("vkBeginCommandBuffer"))?;
            self.device.cmd_pipeline_barrier(
                cmd,
                vk::PipelineStageFlags::ALL_COMMANDS,
                vk::PipelineStageFlags::TRANSFER,
                vk::DependencyFlags::empty(),
                &[full],
                &[],
                &[],
            );
            f(cmd);
            self.device.cmd_pipeline_barrier(
                cmd,
                vk::PipelineStageFlags::TRANSFER,
                vk::PipelineStageFlags::ALL_COMMANDS,
                vk::DependencyFlags::empty(),
                &[full],
                &[],
                &[],
            );
            self.device.cmd_pipeline_barrier(
                cmd,
                vk::PipelineStageFlags::TRANSFER,
                vk::PipelineStageFlags::HOST,
                vk::DependencyFlags::empty(),
                &[to_host],
                &[],
                &[],
            );
            self.device
                .end_command_buffer(cmd)
                .map_err(map_oom("vkEndCommandBuffer"))?;
        }
        self.submit_many(&[cmd], t.fence)?;
        t.pending = Some(Instant::now());
        self.settle_transfer(t)
    }

    /// Waits for the transfer in flight, if any; it stays pending when the
    /// wait fails.
    fn settle_transfer(&self, t: &mut Transfer) -> Result<()> {
        if let Some(since) = t.pending {
            self.wait(t.fence, "transfer (staging copy)", since)?;
            t.pending = None;
        }
        Ok(())
    }

    /// Submits command buffers in one batch, signalling `fence`.
    pub(crate) fn submit_many(&self, cmds: &[vk::CommandBuffer], fence: vk::Fence) -> Result<()> {
        self.check_lost("vkQueueSubmit")?;
        let submit = vk::SubmitInfo::default().command_buffers(cmds);
        let queue = self.queue();
        // SAFETY: the fence is unsignalled and the command buffers are
        // executable and not pending (callers settle before resubmitting).
        let r = unsafe { self.device.queue_submit(*queue, &[submit], fence) };
        r.map_err(|e| self.latch(map_oom_lost("vkQueueSubmit")(e)))
    }

    /// Waits for `fence` (submitted at `since`) at most the policy's fence
    /// timeout, then resets it. A timeout names `what` and the time waited.
    pub(crate) fn wait(&self, fence: vk::Fence, what: &str, since: Instant) -> Result<()> {
        self.check_lost("vkWaitForFences")?;
        let limit = self.policy.submit.fence_timeout;
        let nanos = u64::try_from(limit.as_nanos()).unwrap_or(u64::MAX);
        // SAFETY: the fence belongs to this device.
        let r = unsafe { self.device.wait_for_fences(&[fence], true, nanos) };
        match r {
            Ok(()) => {}
            Err(vk::Result::TIMEOUT) => {
                return Err(Error::Timeout {
                    what: what.to_string(),
                    call: "vkWaitForFences",
                    millis: since.elapsed().as_millis() as u64,
                    limit_ms: limit.as_millis() as u64,
                })
            }
            Err(e) => return Err(self.latch(map_oom_lost("vkWaitForFences")(e))),
        }
        // SAFETY: the fence has signalled and nothing waits on it.
        unsafe { self.device.reset_fences(&[fence]) }.map_err(map_oom("vkResetFences"))
    }

    /// Called before device memory is freed: a staging copy whose wait
    /// failed (timed out) may still read or write it, through raw handles
    /// that keep nothing alive. Then this waits (without a bound) for the
    /// device to go idle and clears the pending copy, so that the transfer
    /// path works again. False when the device cannot be made idle: the
    /// caller leaks the memory rather than free it under the copy.
    pub(crate) fn settle_transfer_before_free(&self) -> bool {
        let mut t = self.transfer.lock().unwrap_or_else(|p| p.into_inner());
        if t.pending.is_none() {
            return true;
        }
        if let Err(e) = self.wait_idle() {
            log::error!("{e} while a staging copy was pending: its memory is leaked");
            return false;
        }
        // SAFETY: the device is idle, so the transfer fence has signalled
        // and nothing waits on it.
        if let Err(e) = unsafe { self.device.reset_fences(&[t.fence]) } {
            log::error!("vkResetFences after a pending staging copy: {e:?}; memory is leaked");
            return false;
        }
        t.pending = None;
        true
    }

    /// Waits (without a bound) until the device is idle.
    pub(crate) fn wait_idle(&self) -> Result<()> {
        // SAFETY: valid device; queue access is externally synchronised by
        // the queue lock.
        let _queue = self.queue();
        let r = unsafe { self.device.device_wait_idle() };
        r.map_err(|e| self.latch(map_oom_lost("vkDeviceWaitIdle")(e)))
    }

    fn check_lost(&self, call: &'static str) -> Result<()> {
        match self.is_lost() {
            true => Err(Error::DeviceLost { call }),
            false => Ok(()),
        }
    }

    /// Latches a device-lost error.
    fn latch(&self, e: Error) -> Error {
        if matches!(e, Error::DeviceLost { .. }) {
            self.lost.store(true, Ordering::Relaxed);
        }
        e
    }
}

/// What the engine makes of a device under the options: its view of the
/// device (masks and profile applied), the storage mode (FP32 where FP16
/// storage is absent), the notes on fallbacks and the kernel policy. Pure:
/// `cvrecon devices` prints it for every device without creating one.
#[derive(Clone, Debug)]
pub struct DevicePlan {
    pub info: DeviceInfo,
    pub storage: StorageMode,
    pub notes: Vec<String>,
    pub policy: KernelPolicy,
}

impl DevicePlan {
    pub fn new(device: &DeviceInfo, opts: &ContextOptions) -> Result<DevicePlan> {
        let profile = match opts.profile.as_deref() {
            None => None,
            Some(n) => Some(DeviceProfile::by_name(n).ok_or_else(|| {
                Error::invalid(
                    "device profile",
                    format!("unknown profile `{n}`; known: {}", DeviceProfile::names()),
                )
            })?),
        };
        let mut info = device.clone();
        for &m in &opts.mask {
            *info.features.flag(m) = false;
        }
        if let Some(p) = &profile {
            p.clamp(&mut info);
        }
        // FP16 storage is optional: without it the engine stores FP32.
        let mut storage = opts.storage;
        let mut notes = Vec::new();
        if storage == StorageMode::F16 && !info.features.storage_buffer_16bit {
            storage = StorageMode::F32;
            notes.push(format!(
                "`{}` has no storageBuffer16BitAccess{}: FP32 storage instead of FP16",
                info.name,
                profile.map_or(String::new(), |p| format!(" under profile `{}`", p.name))
            ));
        }
        check_required(&info, opts)?;
        let submit = SubmitPolicy::resolve(&info, opts.submit_budget, opts.fence_timeout);
        let policy = KernelPolicy::resolve(&info, submit, &opts.kernels);
        Ok(DevicePlan {
            info,
            storage,
            notes,
            policy,
        })
    }
}

/// Creates the logical device with the features the engine uses: through
/// the Vulkan 1.1/1.2 core structs on a 1.2+ device, through the extension
/// structs (and their extensions) on a 1.1 device.
///
/// # Safety
/// `pd` must come from `instance`; `info` must describe it (features only
/// ever cleared relative to what it reported).
unsafe fn create_device(
    instance: &ash::Instance,
    pd: vk::PhysicalDevice,
    info: &DeviceInfo,
    family: u32,
    has12: bool,
    storage: StorageMode,
) -> Result<ash::Device> {
    let prio = [1.0f32];
    let qinfo = [vk::DeviceQueueCreateInfo::default()
        .queue_family_index(family)
        .queue_priorities(&prio)];
    let s16 = storage == StorageMode::F16 && info.features.storage_buffer_16bit;
    let base = vk::PhysicalDeviceFeatures::default().shader_int64(info.features.shader_int64);
    let mut f11 = vk::PhysicalDeviceVulkan11Features::default().storage_buffer16_bit_access(s16);
    let mut f12 = vk::PhysicalDeviceVulkan12Features::default()
        .shader_float16(info.features.shader_float16)
        .shader_int8(info.features.shader_int8)
        .storage_buffer8_bit_access(info.features.storage_buffer_8bit)
        .shader_subgroup_extended_types(info.features.subgroup_extended_types);
    let mut e16 =
        vk::PhysicalDevice16BitStorageFeatures::default().storage_buffer16_bit_access(s16);
    let mut ef16 = vk::PhysicalDeviceShaderFloat16Int8Features::default()
        .shader_float16(info.features.shader_float16)
        .shader_int8(info.features.shader_int8);
    let mut e8 = vk::PhysicalDevice8BitStorageFeatures::default()
        .storage_buffer8_bit_access(info.features.storage_buffer_8bit);
    let mut esg = vk::PhysicalDeviceShaderSubgroupExtendedTypesFeatures::default()
        .shader_subgroup_extended_types(info.features.subgroup_extended_types);
    let mut size_control =
        vk::PhysicalDeviceSubgroupSizeControlFeatures::default().subgroup_size_control(true);
    let mut f2 = vk::PhysicalDeviceFeatures2::default().features(base);
    if info.features.subgroup_size_control {
        f2 = f2.push_next(&mut size_control);
    }
    let mut exts = if has12 {
        f2 = f2.push_next(&mut f11).push_next(&mut f12);
        Vec::new()
    } else {
        f2 = f2.push_next(&mut e16);
        let x = info.ext;
        if x.float16_int8 {
            f2 = f2.push_next(&mut ef16);
        }
        if x.storage_8bit {
            f2 = f2.push_next(&mut e8);
        }
        if x.subgroup_extended_types {
            f2 = f2.push_next(&mut esg);
        }
        x.enabled(info)
    };
    if info.features.subgroup_size_control && info.ext.subgroup_size_control {
        exts.push(ash::ext::subgroup_size_control::NAME.as_ptr());
    }
    let dinfo = vk::DeviceCreateInfo::default()
        .queue_create_infos(&qinfo)
        .enabled_extension_names(&exts)
        .push_next(&mut f2);
    // SAFETY: per the function's contract.
    unsafe { instance.create_device(pd, &dinfo, None) }.map_err(map_create("vkCreateDevice"))
}

fn choose_device(infos: &[DeviceInfo], opts: &ContextOptions) -> Result<usize> {
    let available = || {
        infos
            .iter()
            .map(|d| format!("#{} {} ({})", d.index, d.name, d.device_type))
            .collect::<Vec<_>>()
            .join(", ")
    };
    if infos.is_empty() {
        return Err(Error::NoDevice {
            reason:
                "the Vulkan loader reports no physical device (is mesa-vulkan-drivers installed?)"
                    .into(),
        });
    }
    match &opts.device {
        Some(DeviceSelector::Index(i)) => {
            infos
                .iter()
                .position(|d| d.index == *i)
                .ok_or_else(|| Error::DeviceNotFound {
                    selector: format!("#{i}"),
                    available: available(),
                })
        }
        Some(DeviceSelector::Name(n)) => {
            let needle = n.to_lowercase();
            infos
                .iter()
                .position(|d| d.name.to_lowercase().contains(&needle))
                .ok_or_else(|| Error::DeviceNotFound {
                    selector: format!("\"{n}\""),
                    available: available(),
                })
        }
        None => {
            let mut order: Vec<usize> = (0..infos.len()).collect();
            order.sort_by_key(|&i| (infos[i].rank, i));
            // Prefer the best-ranked device that meets the requirements; if
            // none does, report the best one's missing feature.
            order
                .iter()
                .copied()
                .find(|&i| check_required(&infos[i], opts).is_ok())
                .or(order.first().copied())
                .ok_or_else(|| Error::NoDevice {
                    reason: "no device".into(),
                })
        }
    }
}

fn check_required(info: &DeviceInfo, opts: &ContextOptions) -> Result<()> {
    if info.api_version.0 == 1 && info.api_version.1 < 1 {
        return Err(Error::NoDevice {
            reason: format!(
                "`{}` supports Vulkan {}.{}, the engine needs 1.1",
                info.name, info.api_version.0, info.api_version.1
            ),
        });
    }
    if info.compute_queue_family.is_none() {
        return Err(Error::NoComputeQueue {
            device: info.name.clone(),
        });
    }
    let masked = |f: Feature| opts.mask.contains(&f);
    for f in opts.require.iter().copied() {
        if !info.has(f) || masked(f) {
            return Err(Error::MissingFeature {
                device: info.name.clone(),
                feature: f.vk_name(),
            });
        }
    }
    Ok(())
}

impl Drop for Context {
    fn drop(&mut self) {
        // SAFETY: the context is the last owner of everything below: every
        // other wrapper holds an Arc<Context>, so none is alive. Objects are
        // destroyed children-first, the device before the instance.
        unsafe {
            match self.device.device_wait_idle() {
                Ok(()) | Err(vk::Result::ERROR_DEVICE_LOST) => {}
                Err(e) => {
                    // Freeing under running work could crash the driver: leak.
                    log::error!(
                        "vkDeviceWaitIdle at context teardown: {e:?}; the device and its memory are leaked"
                    );
                    return;
                }
            }
            for (_, p) in self
                .pipelines
                .get_mut()
                .unwrap_or_else(|p| p.into_inner())
                .drain()
            {
                p.destroy(&self.device);
            }
            let t = self.transfer.get_mut().unwrap_or_else(|p| p.into_inner());
            let (up, down) = (t.upload.take(), t.download.take());
            let (pool, fence) = (t.pool, t.fence);
            for b in [up, down].into_iter().flatten() {
                b.destroy(self);
            }
            if fence != vk::Fence::null() {
                self.device.destroy_fence(fence, None);
            }
            if pool != vk::CommandPool::null() {
                self.device.destroy_command_pool(pool, None);
            }
            if self.pipeline_cache != vk::PipelineCache::null() {
                if let Some(path) = &self.cache_path {
                    if let Ok(data) = self.device.get_pipeline_cache_data(self.pipeline_cache) {
                        let tmp = path.with_extension("tmp");
                        if std::fs::write(&tmp, &data).is_ok() {
                            let _ = std::fs::rename(&tmp, path);
                        }
                    }
                }
                self.device
                    .destroy_pipeline_cache(self.pipeline_cache, None);
            }
            ManuallyDrop::drop(&mut self.allocator);
            self.device.destroy_device(None);
            destroy_instance(ManuallyDrop::take(&mut self.inst));
        }
    }
}
