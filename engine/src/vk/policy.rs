//! Per-device submission policy: how long one submission may run and how
//! long the host waits on one fence before it reports a timeout.
//!
//! Resolved once per device from its type ([`SubmitPolicy::for_device`]);
//! [`crate::vk::ContextOptions`] may override either value (the CLI and the
//! `CVRECON_SUBMIT_BUDGET_MS` / `CVRECON_FENCE_TIMEOUT_MS` switches go
//! there). A [`crate::vk::CompiledGraph`] runs as consecutive submissions of
//! node batches, each predicted to stay within the budget (see
//! `docs/design.md`, "Bounded submissions").

use super::context::{DeviceInfo, Feature};
use std::time::Duration;

/// Budget of one submission on a GPU. Desktop drivers reset a queue that runs
/// for about 2 s (Windows TDR) and Android drivers have job watchdogs of a
/// similar order, so a tenth of that leaves room for a slow frame.
pub const GPU_SUBMIT_BUDGET: Duration = Duration::from_millis(200);
/// Budget of one submission on a CPU device (lavapipe). No watchdog kills
/// it; the budget keeps the progress moving and every submission far from
/// the fence timeout. The heaviest single node of case-a's level graph
/// (the fine level's fusion) is the floor a submission cannot go under;
/// `docs/perf-log.md` has the measurement this value comes from.
pub const CPU_SUBMIT_BUDGET: Duration = Duration::from_secs(4);
/// Fence timeout on a GPU: a submission of the budget above that has not
/// finished after this long is hung.
pub const GPU_FENCE_TIMEOUT: Duration = Duration::from_secs(20);
/// Fence timeout on a CPU device, whose one node can take minutes on a
/// loaded machine: lavapipe compiles a kernel on its first dispatch, and the
/// cost-volume kernel's first dispatch passed 600 s at a load of 9 on 2
/// cores (docs/perf-log.md, 2026-12-23).
pub const CPU_FENCE_TIMEOUT: Duration = Duration::from_secs(1800);

/// How a graph's work is cut into submissions, and how long a wait may take.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct SubmitPolicy {
    /// Target GPU time of one submission.
    pub budget: Duration,
    /// Longest blocking wait on one submission's fence before
    /// [`crate::Error::Timeout`].
    pub fence_timeout: Duration,
}

impl SubmitPolicy {
    /// The policy for a device: CPU devices get the larger measured budget
    /// and timeout, every GPU the watchdog-safe ones.
    pub fn for_device(info: &DeviceInfo) -> SubmitPolicy {
        if info.is_cpu() {
            SubmitPolicy {
                budget: CPU_SUBMIT_BUDGET,
                fence_timeout: CPU_FENCE_TIMEOUT,
            }
        } else {
            SubmitPolicy {
                budget: GPU_SUBMIT_BUDGET,
                fence_timeout: GPU_FENCE_TIMEOUT,
            }
        }
    }

    /// The device's policy with the caller's overrides applied.
    pub fn resolve(
        info: &DeviceInfo,
        budget: Option<Duration>,
        fence_timeout: Option<Duration>,
    ) -> SubmitPolicy {
        let d = SubmitPolicy::for_device(info);
        SubmitPolicy {
            budget: budget.unwrap_or(d.budget).max(Duration::from_micros(1)),
            fence_timeout: fence_timeout
                .unwrap_or(d.fence_timeout)
                .max(Duration::from_micros(1)),
        }
    }
}

/// Kernel switches the caller sets instead of the device plan: the
/// environment switches and the CLI flags are parsed into this in one place
/// ([`crate::vk::ContextOptions::from_env`] and the CLI); no op reads the
/// environment.
#[derive(Clone, Debug, Default, PartialEq, Eq)]
pub struct KernelOverrides {
    /// Dense convs always on the generic kernel (`CVRECON_NO_FAST_CONV`).
    pub no_fast_conv: bool,
    /// 3×3 convs direct instead of Winograd (`CVRECON_NO_WINOGRAD`).
    pub no_winograd: bool,
    /// Force F(4×4) or F(6×6) Winograd tiles (`CVRECON_WINOGRAD_TILE=4|6`).
    pub winograd_tile: Option<u32>,
    /// GEMM weights from storage instead of uniform buffers (`CVRECON_NO_UNIFORM_WEIGHTS`).
    pub no_uniform_weights: bool,
    /// One pixel per fast-conv access instead of quads (`CVRECON_NO_CONV_QUADS`).
    pub no_conv_quads: bool,
    /// Output channels per workgroup of the generic conv (`CVRECON_CONV_TC`, 1–16; tuning).
    pub conv_tile_channels: Option<u32>,
    /// Workgroup size of the 1-D kernels, 128 or 256, at most the device's
    /// (tests run the 128-invocation builds on any device with it).
    pub workgroup: Option<u32>,
    /// Sparse convs always on the generic kernel (`CVRECON_NO_FAST_SPARSE`).
    pub no_fast_sparse: bool,
    /// Widest output of the lanes-own-rows sparse kernel instead of
    /// [`SPARSE_ROWS_MAX_COUT`] (`CVRECON_SPARSE_ROWS_MAX`, 0 or a multiple
    /// of 4 up to [`SPARSE_ROWS_LIMIT`]; tuning).
    pub sparse_rows_max_cout: Option<u32>,
    /// Sparse k3 convs as z-plane passes over sorted rows (`Some(true)`) or
    /// in one pass over the caller's row order (`Some(false)`) instead of
    /// the device's plan (`CVRECON_SPARSE_PLANES=1|0`).
    pub sparse_planes: Option<bool>,
    /// Sparse conv inputs from storage texel buffers (`Some(true)`) or
    /// storage buffers (`Some(false)`) instead of the device's plan
    /// (`CVRECON_SPARSE_TEXEL=1|0`).
    pub sparse_texel: Option<bool>,
    /// Rows per sorting window of the plane orders instead of
    /// [`PLANE_WINDOW`] (`CVRECON_PLANE_WINDOW`, a power of two in
    /// [`PLANE_WINDOWS`]; tuning).
    pub plane_window: Option<u32>,
    /// Fusion weights from storage instead of uniform-buffer windows
    /// (`CVRECON_NO_UNIFORM_WINDOWS`).
    pub no_uniform_windows: bool,
    /// Plan as if the device had no shaderInt64 (`CVRECON_NO_INT64`): the
    /// `NO_INT64` builds (32-bit pairs) everywhere, no 64-bit broadcasts.
    pub no_int64: bool,
}

/// One decision of the plan and why it was taken (shown by `cvrecon devices`).
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct Choice {
    pub on: bool,
    pub why: String,
}

impl Choice {
    fn on(why: impl Into<String>) -> Choice {
        Choice {
            on: true,
            why: why.into(),
        }
    }
    fn off(why: impl Into<String>) -> Choice {
        Choice {
            on: false,
            why: why.into(),
        }
    }
    /// On where the device `support`s it (why, or why not), unless the
    /// caller's `switch` turned it off.
    fn supported(support: &std::result::Result<String, String>, off: bool, switch: &str) -> Choice {
        match (support, off) {
            (Err(why), _) => Choice::off(why.clone()),
            (Ok(_), true) => Choice::off(format!("switched off ({switch})")),
            (Ok(why), false) => Choice::on(why.clone()),
        }
    }
}

/// The engine's kernel plan for one device, resolved once from its
/// features, limits, subgroup properties and driver, with the caller's
/// [`KernelOverrides`] applied. Every op takes its choices from here
/// ([`crate::vk::Context::policy`]).
#[derive(Clone, Debug, PartialEq)]
pub struct KernelPolicy {
    pub submit: SubmitPolicy,
    /// conv2d_fast.comp (subgroup-broadcast GEMM) for dense and grouped convs.
    pub fast_conv: Choice,
    /// Whether the device can run the fast kernel at all (tests force it
    /// where the plan switched it off).
    pub fast_conv_supported: bool,
    /// The subgroup kernels' memory quads and broadcasts as 64-bit words
    /// (shaderInt64, shaderSubgroupExtendedTypes, not MoltenVK): the fast
    /// conv, Winograd's transforms and the subgroup sparse convs. Off: their
    /// `NO_INT64` builds, 32-bit pairs and two- or four-component broadcasts.
    pub conv_words64: Choice,
    /// Whether the device can run the subgroup sparse kernels at all (the
    /// fast conv's needs; 64-bit words where `conv_words64`, else pairs).
    pub sparse_fast_supported: bool,
    /// Winograd F(m×m, 3×3) for dense 3×3 convs (its GEMM is the fast kernel).
    pub winograd: Choice,
    /// A forced Winograd tile (4 or 6); `None`: chosen per image size.
    pub winograd_tile: Option<u32>,
    /// The fast kernel's GEMM weights from uniform-buffer blocks.
    pub uniform_weights: Choice,
    /// The subgroup sparse conv kernels (shaders/sparse_conv_fast.comp and
    /// sparse_conv_rows.comp, `sparse::conv::Kernel`) for every conv with
    /// quad-aligned inputs; off: the generic kernel for all.
    pub sparse_fast: Choice,
    /// Outputs up to this many channels take the lanes-own-rows kernel,
    /// wider ones the wide kernel.
    pub sparse_rows_max_cout: u32,
    /// The subgroup sparse kernels run k3 convs as three z-plane passes,
    /// each over the rows sorted by their offsets in that plane
    /// (`sparse::planes`); off: one pass in the caller's row order.
    pub sparse_planes: Choice,
    /// Rows per window the plane orders sort (`sparse::planes`).
    pub plane_window: u32,
    /// The subgroup sparse kernels read their kernel map, input rows and
    /// weights from storage texel buffers (their `TEXEL_X` builds, a u32 or
    /// one channel quad per texel) instead of storage buffers ([`sparse_texel`]).
    pub sparse_texel: Choice,
    /// The fast kernel's 64-bit pixel-quad accesses.
    pub conv_quads: bool,
    /// Output channels per workgroup of the generic conv, if forced.
    pub conv_tile_channels: Option<u32>,
    /// The subgroup size the subgroup kernels are planned for: the required
    /// size where the device takes one, else its default `subgroupSize`.
    pub subgroup_size: u32,
    /// Whether the 8-lane subgroup kernels' pipelines require 8-lane
    /// subgroups (VK_EXT_subgroup_size_control), and why
    /// ([`KernelPolicy::required_subgroup_size`]).
    pub subgroup_size_control: Choice,
    /// Invocations per workgroup of the 1-D kernels (`shaders/wg.glsl`):
    /// [`WORKGROUP_MAX`], or [`WORKGROUP_MIN`] where the device's workgroups
    /// are smaller. The pipeline layer specializes every such shader with it,
    /// so `Pipeline::workgroup_size` and every dispatch follow.
    pub workgroup: u32,
    /// Why that size.
    pub workgroup_why: String,
    /// 64-bit words in shaders (shaderInt64): cv_mlp.comp and rccv_cat.comp
    /// access memory through them; without, their `NO_INT64` builds use
    /// 32-bit pairs.
    pub int64: bool,
    /// fusion_tile.comp's subgroup build (its 8-lane tile is one subgroup:
    /// broadcasts, ballots, subgroup min/max/add); off: the `NO_SUBGROUPS`
    /// build, whose lanes exchange through shared memory.
    pub fusion_subgroups: Choice,
    /// fusion_tile.comp's `WEIGHTS_UBO` build: every lane reads the same
    /// linear-layer weights from uniform-buffer windows at uniform offsets,
    /// instead of one weight per lane from a storage buffer and 8
    /// broadcasts. A level whose weights need more than [`UNIFORM_WINDOWS`]
    /// windows keeps the storage build.
    pub uniform_windows: Choice,
    /// Most (estimated) FLOPs one dispatch may take: ops that scale with the
    /// data (sparse convs, the fusion tiles) split larger work into chunks
    /// of this size, so no single node approaches the submission budget.
    pub dispatch_flops: f64,
}

/// The fast conv's workgroup is one subgroup of this many lanes (its tiles
/// and broadcasts are built for it). It is planned only on devices whose
/// subgroups have exactly this width: narrower ones cannot run it, and on
/// wider ones (16–128 lanes on real GPUs) most lanes would idle, so the
/// generic kernel runs there until a wide-subgroup variant exists.
pub const FAST_CONV_SUBGROUP: u32 = 8;
/// The sparse convs' lanes-own-rows kernel takes outputs up to this many
/// channels (engine/src/sparse/conv.rs has the measurements).
pub const SPARSE_ROWS_MAX_COUT: u32 = 24;
/// The most it can take: 8 channel quads, one per lane
/// (shaders/sparse_conv_rows.comp).
pub const SPARSE_ROWS_LIMIT: u32 = 32;
/// Rows per window of the plane orders (`sparse::planes`): larger windows
/// group more rows of equal offsets, smaller ones keep a tile's gathers
/// closer together (docs/perf-log.md, "Plane passes").
pub const PLANE_WINDOW: u32 = 4096;
/// The windows an override may pick (powers of two).
pub const PLANE_WINDOWS: std::ops::RangeInclusive<u32> = 32..=65536;
/// Whether the subgroup sparse kernels (`fast`) run k3 convs as z-plane
/// passes: on GPUs, whose lanes pay for every offset a tile executes, so
/// executing 1.09–1.10 instead of 1.27–1.47 times the useful pairs (sparse-a)
/// is the gain; not on CPU devices, where a masked-off lane skips its
/// gathers already and the passes measured no gain on lavapipe
/// (docs/perf-log.md, "Plane passes"); `force` overrides.
fn sparse_planes(info: &DeviceInfo, fast: bool, force: Option<bool>) -> Choice {
    const WHAT: &str = "k3 convs as 3 z-plane passes over rows sorted by their offsets";
    match (fast, force) {
        (false, _) => Choice::off("needs the subgroup sparse kernels"),
        (true, Some(false)) => Choice::off("switched off (CVRECON_SPARSE_PLANES=0)"),
        (true, Some(true)) => Choice::on(format!("{WHAT} (forced: CVRECON_SPARSE_PLANES=1)")),
        (true, None) if info.is_cpu() => Choice::off(
            "a CPU device: masked-off lanes skip their gathers already (no gain measured on lavapipe)",
        ),
        (true, None) => Choice::on(format!("{WHAT}: a GPU's lanes pay for every offset a tile executes")),
    }
}

/// Storage texel buffers the `TEXEL_X` sparse builds bind per stage: one
/// view each over the kernel map, the input and the weights.
pub const SPARSE_TEXEL_BINDINGS: u32 = 3;
/// Whether the subgroup sparse kernels (`fast`, in 64-bit words: the only
/// `TEXEL_X` builds) read their kernel map, input rows and weights from
/// storage texel buffers: on CPU devices, where llvmpipe fetches a texel as one gather but loads from a
/// storage buffer in a loop over the lanes (docs/perf-log.md, "Texel
/// gathers"); not on GPUs, where it is unmeasured; `force` overrides where
/// the device can.
fn sparse_texel(info: &DeviceInfo, fast: bool, words64: bool, force: Option<bool>) -> Choice {
    const WHAT: &str =
        "kernel map, input rows and weights from storage texel buffers (TEXEL_X builds)";
    let images = info.limits.max_per_stage_storage_images;
    if !fast || !words64 {
        return Choice::off("needs the subgroup sparse kernels in 64-bit words");
    }
    if images < SPARSE_TEXEL_BINDINGS {
        return Choice::off(format!(
            "maxPerStageDescriptorStorageImages {images} < {SPARSE_TEXEL_BINDINGS}"
        ));
    }
    match force {
        Some(false) => Choice::off("switched off (CVRECON_SPARSE_TEXEL=0)"),
        Some(true) => Choice::on(format!("{WHAT} (forced: CVRECON_SPARSE_TEXEL=1)")),
        None if info.is_cpu() => Choice::on(format!(
            "{WHAT}: a CPU device fetches a texel as one gather, a storage-buffer load lane by lane"
        )),
        None => Choice::off("a GPU: storage-buffer gathers (texel gathers unmeasured there)"),
    }
}

/// Uniform buffers one fast-conv dispatch binds (its `WEIGHTS_UBO` build).
pub const FAST_CONV_UBOS: u32 = 12;
/// Uniform-buffer windows fusion_tile.comp's `WEIGHTS_UBO` build binds
/// (`UNIFORM_WINDOWS` in the shader; Vulkan guarantees 12 uniform buffers
/// per stage).
pub const UNIFORM_WINDOWS: u32 = 12;
/// Workgroup size of the 1-D kernels where the device allows it (the size
/// their shared arrays are declared for, `WG_MAX` in shaders/wg.glsl).
pub const WORKGROUP_MAX: u32 = 256;
/// Their size on devices with smaller workgroups: every Vulkan device
/// offers 128 invocations (`WG_MIN` in shaders/wg.glsl).
pub const WORKGROUP_MIN: u32 = 128;
/// Lanes of one fusion tile (`local_size_x` of fusion_tile.comp).
pub const FUSION_TILE_LANES: u32 = 8;

impl KernelPolicy {
    /// Resolves the plan for `info` (already clamped by a profile, if any).
    pub fn resolve(info: &DeviceInfo, submit: SubmitPolicy, o: &KernelOverrides) -> KernelPolicy {
        let supported = fast_conv_support(info);
        let subgroup_size_control = if info.can_require_subgroup_size(FAST_CONV_SUBGROUP) {
            let (lo, hi) = info.subgroup_sizes;
            Choice::on(format!(
                "the {FAST_CONV_SUBGROUP}-lane kernels require {FAST_CONV_SUBGROUP}-lane subgroups (the device takes {lo}..{hi})"
            ))
        } else if info.has(Feature::SubgroupSizeControl) {
            let (lo, hi) = info.subgroup_sizes;
            Choice::off(format!(
                "required sizes are {lo}..{hi}, not {FAST_CONV_SUBGROUP}: the default subgroup size applies"
            ))
        } else {
            Choice::off("no subgroupSizeControl: the default subgroup size applies")
        };
        let fast_conv = Choice::supported(&supported, o.no_fast_conv, "CVRECON_NO_FAST_CONV");
        let words64 = words64_support(info, o.no_int64);
        let conv_words64 = match &words64 {
            Ok(why) => Choice::on(why.clone()),
            Err(why) => Choice::off(format!("{why}: 32-bit pairs (NO_INT64 builds)")),
        };
        let sparse_support = supported.clone().map(|s| match &words64 {
            Ok(w) => format!("{s}, {w}"),
            Err(_) => format!("{s}, 32-bit pairs (NO_INT64 builds)"),
        });
        // Its transforms and GEMM have 64-bit-word and NO_INT64 builds alike.
        let winograd = match (fast_conv.on, o.no_winograd) {
            (false, _) => Choice::off("needs the fast conv kernel for its GEMM"),
            (true, true) => Choice::off("switched off (CVRECON_NO_WINOGRAD)"),
            (true, false) => Choice::on(if conv_words64.on {
                "3x3 stride-1 convs where it pays"
            } else {
                "3x3 stride-1 convs where it pays (32-bit-pair builds)"
            }),
        };
        let uniform_weights = if !fast_conv.on {
            Choice::off("needs the fast conv kernel")
        } else {
            uniform_buffers(
                info,
                FAST_CONV_UBOS,
                o.no_uniform_weights,
                "CVRECON_NO_UNIFORM_WEIGHTS",
                "GEMM weights as uniform-buffer blocks".into(),
            )
        };
        // The sparse kernels have the fast conv's needs (and its word size).
        let sparse_fast =
            Choice::supported(&sparse_support, o.no_fast_sparse, "CVRECON_NO_FAST_SPARSE");
        let sparse_planes = sparse_planes(info, sparse_fast.on, o.sparse_planes);
        let sparse_texel = sparse_texel(info, sparse_fast.on, conv_words64.on, o.sparse_texel);
        let (mut workgroup, mut workgroup_why) = workgroup_size(info);
        if let Some(w) = o.workgroup {
            if (w == WORKGROUP_MIN || w == WORKGROUP_MAX) && w <= workgroup {
                workgroup = w;
                workgroup_why = "forced by the caller".into();
            }
        }
        KernelPolicy {
            submit,
            fast_conv,
            fast_conv_supported: supported.is_ok(),
            conv_words64,
            sparse_fast_supported: sparse_support.is_ok(),
            winograd,
            winograd_tile: o.winograd_tile.filter(|t| matches!(t, 4 | 6)),
            uniform_weights,
            sparse_fast,
            sparse_rows_max_cout: o
                .sparse_rows_max_cout
                .filter(|c| c % 4 == 0 && *c <= SPARSE_ROWS_LIMIT)
                .unwrap_or(SPARSE_ROWS_MAX_COUT),
            sparse_planes,
            sparse_texel,
            plane_window: o
                .plane_window
                .filter(|w| w.is_power_of_two() && PLANE_WINDOWS.contains(w))
                .unwrap_or(PLANE_WINDOW),
            conv_quads: !o.no_conv_quads,
            conv_tile_channels: o.conv_tile_channels.filter(|v| (1..=16).contains(v)),
            subgroup_size: if subgroup_size_control.on {
                FAST_CONV_SUBGROUP
            } else {
                info.subgroup_size
            },
            subgroup_size_control,
            workgroup,
            workgroup_why,
            int64: info.has(Feature::ShaderInt64) && !o.no_int64,
            fusion_subgroups: fusion_subgroups(info),
            uniform_windows: uniform_buffers(
                info,
                UNIFORM_WINDOWS,
                o.no_uniform_windows,
                "CVRECON_NO_UNIFORM_WINDOWS",
                format!(
                    "fusion weights as up to {UNIFORM_WINDOWS} uniform-buffer windows, read at uniform offsets"
                ),
            ),
            dispatch_flops: 0.25 * submit.budget.as_secs_f64() * sustained_flops(info),
        }
    }

    /// The subgroup size the 8-lane subgroup kernels' pipelines require, so
    /// that a dispatch gets exactly the subgroup their tiles and broadcasts
    /// are built for; `None` where the device cannot require it (the plan
    /// then relies on the default `subgroupSize`).
    pub fn required_subgroup_size(&self) -> Option<u32> {
        self.subgroup_size_control.on.then_some(FAST_CONV_SUBGROUP)
    }

    /// Whether the device can run the subgroup sparse conv kernels at all
    /// ([`KernelPolicy::sparse_fast_supported`], the field).
    pub fn sparse_fast_supported(&self) -> bool {
        self.sparse_fast_supported
    }

    /// Rows of `flops_per_row` each that fit one dispatch, in whole
    /// multiples of `granule` (at least one).
    pub fn rows_per_dispatch(&self, flops_per_row: f64, granule: u32) -> u32 {
        let g = granule.max(1);
        let rows = (self.dispatch_flops / flops_per_row.max(1.0)).min(f64::from(u32::MAX));
        ((rows as u32) / g).max(1).saturating_mul(g)
    }
}

/// A conservative estimate of the FLOP/s the data-sized kernels sustain,
/// used only to size dispatch chunks: lavapipe's sparse conv ran at 3–10
/// GFLOP/s on 2 shared cores; a mobile GPU's at a few hundred.
fn sustained_flops(info: &DeviceInfo) -> f64 {
    if info.is_cpu() {
        4e9
    } else {
        200e9
    }
}

/// The 1-D kernels' workgroup size on `info`, and why.
fn workgroup_size(info: &DeviceInfo) -> (u32, String) {
    let inv = info.limits.max_workgroup_invocations;
    let x = info.limits.max_workgroup_size[0];
    if inv >= WORKGROUP_MAX && x >= WORKGROUP_MAX {
        (WORKGROUP_MAX, "the device allows it".into())
    } else {
        (
            WORKGROUP_MIN,
            format!("maxComputeWorkGroupInvocations {inv}, maxComputeWorkGroupSize.x {x}"),
        )
    }
}

/// Whether fusion_tile.comp's 8 lanes can exchange through subgroup
/// operations: they must sit in one subgroup that offers broadcasts,
/// ballots and arithmetic. Otherwise its `NO_SUBGROUPS` build runs.
fn fusion_subgroups(info: &DeviceInfo) -> Choice {
    use ash::vk::SubgroupFeatureFlags as Ops;
    let needed = Ops::BASIC | Ops::BALLOT | Ops::ARITHMETIC;
    if !info.has_subgroup_ops(needed) {
        Choice::off("compute subgroups lack basic + ballot + arithmetic operations: lanes exchange through shared memory")
    } else if info.subgroup_size < FUSION_TILE_LANES
        && !info.can_require_subgroup_size(FUSION_TILE_LANES)
    {
        Choice::off(format!(
            "{}-lane subgroups are narrower than the {FUSION_TILE_LANES}-lane tile: lanes exchange through shared memory",
            info.subgroup_size
        ))
    } else {
        Choice::on(format!(
            "the {FUSION_TILE_LANES}-lane tile is one subgroup: broadcasts, ballots, subgroup reductions"
        ))
    }
}

/// A kernel build that binds `needed` uniform buffers per stage: on (`why`)
/// where the device has them, unless the caller's `switch` turned it off.
fn uniform_buffers(info: &DeviceInfo, needed: u32, off: bool, switch: &str, why: String) -> Choice {
    if off {
        Choice::off(format!("switched off ({switch})"))
    } else if info.limits.max_per_stage_uniform_buffers < needed {
        Choice::off(format!(
            "maxPerStageDescriptorUniformBuffers {} < {needed}",
            info.limits.max_per_stage_uniform_buffers
        ))
    } else {
        Choice::on(why)
    }
}

/// Whether shaders may use 64-bit words and 64-bit subgroup broadcasts:
/// why, or why not.
fn words64_support(info: &DeviceInfo, off: bool) -> std::result::Result<String, String> {
    if off {
        Err("switched off (CVRECON_NO_INT64)".into())
    } else if !info.has(Feature::ShaderInt64) {
        Err("no shaderInt64".into())
    } else if !info.has(Feature::ShaderSubgroupExtendedTypes) {
        Err("no shaderSubgroupExtendedTypes (64-bit subgroup broadcasts)".into())
    } else if info.moltenvk {
        Err("MoltenVK cannot compile 64-bit subgroup operations".into())
    } else {
        Ok("64-bit words and broadcasts".into())
    }
}

/// Whether the device can run the fast conv kernel (in one of its builds):
/// why, or why not.
fn fast_conv_support(info: &DeviceInfo) -> std::result::Result<String, String> {
    use ash::vk::SubgroupFeatureFlags as Ops;
    let needed = Ops::BASIC | Ops::BALLOT;
    if !info.has_subgroup_ops(needed) {
        Err("compute subgroups lack basic + ballot (broadcast) operations".into())
    } else if info.can_require_subgroup_size(FAST_CONV_SUBGROUP) {
        Ok(format!(
            "subgroup broadcasts, {FAST_CONV_SUBGROUP}-lane subgroups (required)"
        ))
    } else if info.subgroup_size != FAST_CONV_SUBGROUP {
        Err(format!(
            "{}-lane subgroups that cannot be required to be {FAST_CONV_SUBGROUP} (the kernel is built for {FAST_CONV_SUBGROUP})",
            info.subgroup_size
        ))
    } else {
        Ok(format!(
            "subgroup broadcasts, {}-lane subgroups",
            info.subgroup_size
        ))
    }
}

/// Plans the node batches of one run of a graph: a batch takes nodes while
/// their predicted GPU time stays within the budget (always at least one
/// node). Pure, so it is tested without a device.
///
/// Nodes fall into classes (the graph uses one per pipeline and label
/// prefix, so the convs of one level share a class). A node's prediction is
/// its own time in the last run that measured it, else the longest time
/// measured in its class. A node with no prediction (the first of its class
/// on a first run) runs alone: every batch of several nodes is fully
/// predicted, and new kinds of work are measured before they are batched.
#[derive(Clone, Debug)]
pub(crate) struct BatchPlanner {
    /// Per node: its measured GPU time (ns), if any.
    node_ns: Vec<Option<f64>>,
    /// Per node: its class.
    class: Vec<usize>,
    /// Per class: the longest measured node time (ns).
    class_ns: Vec<Option<f64>>,
}

impl BatchPlanner {
    /// `class[i]` is node i's class (small integers).
    pub(crate) fn new(class: Vec<usize>) -> BatchPlanner {
        let n_class = class.iter().copied().max().map_or(0, |m| m + 1);
        BatchPlanner {
            node_ns: vec![None; class.len()],
            class,
            class_ns: vec![None; n_class],
        }
    }

    /// Node `i`'s predicted GPU time (ns), if it has one.
    fn predict(&self, i: usize) -> Option<f64> {
        self.node_ns[i].or(self.class_ns[self.class[i]])
    }

    /// The predicted GPU time (ns) of nodes `start..end`; `None` when a node
    /// has no prediction.
    pub(crate) fn predicted(&self, start: usize, end: usize) -> Option<f64> {
        (start..end.min(self.node_ns.len()))
            .map(|i| self.predict(i))
            .sum()
    }

    /// The end (exclusive) of the batch that starts at node `start`.
    pub(crate) fn next_end(&self, start: usize, budget_ns: f64) -> usize {
        let n = self.node_ns.len();
        if start >= n {
            return start;
        }
        let Some(mut sum) = self.predict(start) else {
            return start + 1;
        };
        let mut end = start + 1;
        while let Some(p) = (end < n).then(|| self.predict(end)).flatten() {
            if sum + p > budget_ns {
                break;
            }
            sum += p;
            end += 1;
        }
        end
    }

    /// Records the measured GPU times of nodes `start..start + ns.len()`.
    pub(crate) fn record(&mut self, start: usize, ns: &[f64]) {
        for (k, &t) in ns.iter().enumerate() {
            let i = start + k;
            self.node_ns[i] = Some(t);
            let c = &mut self.class_ns[self.class[i]];
            *c = Some(c.map_or(t, |v| v.max(t)));
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Runs a whole plan against true node times; returns the batches.
    fn plan(p: &mut BatchPlanner, truth: &[f64], budget: f64) -> Vec<(usize, usize, f64)> {
        let mut out = Vec::new();
        let mut s = 0;
        while s < truth.len() {
            let e = p.next_end(s, budget);
            assert!(e > s && e <= truth.len());
            p.record(s, &truth[s..e]);
            out.push((s, e, truth[s..e].iter().sum()));
            s = e;
        }
        out
    }

    #[test]
    fn batches_cover_every_node_once_and_respect_the_budget_when_measured() {
        // 40 nodes: cheap fills (class 0) and heavy convs (class 1) mixed.
        let truth: Vec<f64> = (0..40)
            .map(|i| if i % 4 == 3 { 90.0 } else { 1.0 })
            .collect();
        let class: Vec<usize> = (0..40).map(|i| usize::from(i % 4 == 3)).collect();
        let mut p = BatchPlanner::new(class);
        let first = plan(&mut p, &truth, 200.0);
        assert_eq!(
            first.first().map(|b| (b.0, b.1)),
            Some((0, 1)),
            "first batch is one node"
        );
        assert!(first.iter().all(|b| b.2 <= 200.0), "{first:?}");
        let covered: usize = first.iter().map(|b| b.1 - b.0).sum();
        assert_eq!(covered, 40);
        // Second run: every node is measured, so every batch fits, and each
        // is as long as the budget allows: the next node would not fit.
        let second = plan(&mut p, &truth, 200.0);
        assert!(second.iter().all(|b| b.2 <= 200.0), "{second:?}");
        for w in second.windows(2) {
            assert!(w[0].2 + truth[w[1].0] > 200.0, "{w:?}");
        }
    }

    #[test]
    fn a_node_over_the_budget_runs_alone() {
        let truth = [1.0, 500.0, 1.0, 1.0];
        let mut p = BatchPlanner::new(vec![0, 1, 0, 0]);
        plan(&mut p, &truth, 100.0);
        let second = plan(&mut p, &truth, 100.0);
        assert!(second.contains(&(1, 2, 500.0)), "{second:?}");
    }

    #[test]
    fn a_new_class_is_measured_before_more_of_it_is_batched() {
        // 8 cheap nodes, then 8 heavy ones of a second class: the first node
        // of each class runs alone (it has no prediction), and its time then
        // predicts the rest of its class.
        let truth: Vec<f64> = (0..16).map(|i| if i < 8 { 1.0 } else { 60.0 }).collect();
        let class: Vec<usize> = (0..16).map(|i| usize::from(i >= 8)).collect();
        let mut p = BatchPlanner::new(class);
        let b = plan(&mut p, &truth, 100.0);
        assert!(b.iter().all(|b| b.2 <= 100.0), "{b:?}");
        assert_eq!(b[0], (0, 1, 1.0), "{b:?}");
        assert_eq!(b[1], (1, 8, 7.0), "{b:?}");
        assert!(b.contains(&(8, 9, 60.0)), "{b:?}");
        // Every later heavy node runs alone: two would pass the budget.
        assert_eq!(b.iter().filter(|b| b.0 >= 9).count(), 7, "{b:?}");
    }

    #[test]
    fn a_batch_of_several_nodes_is_fully_predicted() {
        // Classes 0..4 interleaved; on the first run every multi-node batch
        // has a prediction, within the budget, and equal to its true time
        // here (every class has one time).
        let class: Vec<usize> = (0..30).map(|i| (i * 7) % 5).collect();
        let truth: Vec<f64> = class.iter().map(|&c| 1.0 + 10.0 * c as f64).collect();
        let mut p = BatchPlanner::new(class);
        let mut s = 0;
        while s < truth.len() {
            let e = p.next_end(s, 50.0);
            if e - s > 1 {
                let pred = p.predicted(s, e);
                assert!(pred.is_some_and(|v| v <= 50.0), "{s}..{e}: {pred:?}");
                let t: f64 = truth[s..e].iter().sum();
                assert!(pred.is_some_and(|v| (v - t).abs() < 1e-9), "{s}..{e}");
            }
            p.record(s, &truth[s..e]);
            s = e;
        }
        assert!(p.predicted(0, 1).is_some_and(|v| (v - 1.0).abs() < 1e-9));
        assert_eq!(BatchPlanner::new(vec![0, 1]).predicted(0, 2), None);
    }

    #[test]
    fn an_empty_graph_plans_nothing() {
        let p = BatchPlanner::new(Vec::new());
        assert_eq!(p.next_end(0, 1.0), 0);
    }
}
