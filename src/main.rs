//! `cvrecon`: the command-line front end of the engine.

mod bench;
mod common;
mod eval;
mod parity;
mod reconstruct;

use clap::{Parser, Subcommand};
use cvrecon_engine::vk::{
    enumerate_devices, Choice, Context, ContextOptions, DeviceInfo, DevicePlan,
};
use std::process::ExitCode;

#[derive(Parser)]
#[command(
    name = "cvrecon",
    version,
    about = "CVRecon 3D reconstruction on Vulkan"
)]
struct Cli {
    /// Device: index or name substring (see `cvrecon devices`); overrides CVRECON_DEVICE.
    #[arg(long, global = true)]
    device: Option<String>,
    /// Turn the Vulkan validation layer on (CVRECON_VALIDATION=1 does too).
    #[arg(long, global = true)]
    validation: bool,
    /// FP32 storage for the whole engine (FP16 is the default).
    #[arg(long, global = true)]
    fp32: bool,
    /// Target GPU time of one submission in ms (default: the device policy,
    /// 200 ms on a GPU; overrides CVRECON_SUBMIT_BUDGET_MS).
    #[arg(long, global = true, value_name = "MS", value_parser = positive_ms)]
    submit_budget_ms: Option<f64>,
    /// Longest wait for one submission in ms before a timeout error
    /// (default: the device policy; overrides CVRECON_FENCE_TIMEOUT_MS).
    #[arg(long, global = true, value_name = "MS", value_parser = positive_ms)]
    fence_timeout_ms: Option<f64>,
    /// Clamp the device to a profile (android-baseline, no-subgroups,
    /// desktop); overrides CVRECON_PROFILE.
    #[arg(long, global = true, value_name = "NAME")]
    profile: Option<String>,
    #[command(subcommand)]
    command: Command,
}

#[derive(Subcommand)]
enum Command {
    /// List Vulkan devices and the capabilities the engine uses.
    Devices {
        /// Print JSON instead of a table.
        #[arg(long)]
        json: bool,
    },
    /// Reconstruct a scene into a mesh (without arguments: the embedded demo).
    Reconstruct {
        #[command(flatten)]
        scene: common::SceneArgs,
        #[command(flatten)]
        args: reconstruct::Args,
    },
    /// Score a predicted mesh against a GT mesh (Atlas / TransformerFusion
    /// protocols, 2D depth metrics); see docs/eval.md.
    Eval {
        #[command(flatten)]
        args: eval::Args,
    },
    /// Per-stage latency: GPU timestamps and wall times (median, p90).
    Bench {
        #[command(flatten)]
        scene: common::SceneArgs,
        /// Stages to run (default: all). Repeat or comma-separate.
        #[arg(long, value_delimiter = ',')]
        stage: Vec<String>,
        /// Timed iterations per stage (after one warm-up).
        #[arg(long, default_value_t = 5)]
        iters: usize,
        #[arg(long)]
        json: bool,
    },
    /// Compare every stage with a golden file (fixtures' golden.safetensors).
    Parity {
        #[command(flatten)]
        scene: common::SceneArgs,
        /// The scene (same as the positional SCENE).
        #[arg(long = "scene", value_name = "DIR")]
        scene_dir: Option<std::path::PathBuf>,
        /// The golden tensors.
        #[arg(long)]
        golden: std::path::PathBuf,
        /// Run the voxel levels on the first N coarse tiles only (a prefix of
        /// the golden voxel orders; logits, TSDF and mesh need the full grid).
        #[arg(long)]
        tiles: Option<usize>,
        /// teacher: each level gets the golden survivors; free: the engine
        /// prunes by its own logits (sets compared, flips classified).
        #[arg(long, value_enum, default_value = "both")]
        mode: parity::Mode,
        #[arg(long)]
        json: bool,
    },
}

fn positive_ms(s: &str) -> Result<f64, String> {
    match s.parse::<f64>() {
        Ok(v) if v.is_finite() && v > 0.0 => Ok(v),
        _ => Err(format!("`{s}` is not a positive number of milliseconds")),
    }
}

fn mib(b: u64) -> String {
    format!("{:.0} MiB", b as f64 / (1 << 20) as f64)
}

fn yes(b: bool) -> &'static str {
    if b {
        "yes"
    } else {
        "no"
    }
}

fn device_json(d: &DeviceInfo) -> serde_json::Value {
    serde_json::json!({
        "index": d.index,
        "name": d.name,
        "type": d.device_type,
        "api_version": format!("{}.{}.{}", d.api_version.0, d.api_version.1, d.api_version.2),
        "driver": d.driver,
        "device_local_bytes": d.device_local_bytes,
        "host_visible_bytes": d.host_visible_bytes,
        "fp16_storage": d.features.storage_buffer_16bit,
        "fp16_arithmetic": d.features.shader_float16,
        "int8_arithmetic": d.features.shader_int8,
        "int8_storage": d.features.storage_buffer_8bit,
        "int64": d.features.shader_int64,
        "subgroup_extended_types": d.features.subgroup_extended_types,
        "subgroup_size": d.subgroup_size,
        "subgroup_size_control": d.features.subgroup_size_control,
        "required_subgroup_sizes": d.features.subgroup_size_control.then_some([d.subgroup_sizes.0, d.subgroup_sizes.1]),
        "max_storage_buffer_range": d.limits.max_storage_buffer_range,
        "max_workgroup_invocations": d.limits.max_workgroup_invocations,
        "max_workgroup_size": d.limits.max_workgroup_size,
        "max_workgroup_count": d.limits.max_workgroup_count,
        "max_shared_memory": d.limits.max_shared_memory,
        "max_push_constants": d.limits.max_push_constants,
        "timestamps": d.features.timestamps,
        "timestamp_period_ns": d.timestamp_period_ns,
        "subgroup_ops": format!("{:?}", d.subgroup_ops),
        "max_per_stage_storage_buffers": d.limits.max_per_stage_storage_buffers,
        "max_per_stage_uniform_buffers": d.limits.max_per_stage_uniform_buffers,
    })
}

/// The engine's plan for a device, as JSON.
fn plan_json(p: &DevicePlan) -> serde_json::Value {
    let k = &p.policy;
    let choice = |c: &Choice| serde_json::json!({ "on": c.on, "why": c.why });
    serde_json::json!({
        "dense_conv_kernel": if k.fast_conv.on { "conv2d_fast (8-lane subgroup GEMM)" } else { "conv2d (shared-memory tiles)" },
        "fast_conv": choice(&k.fast_conv),
        "winograd": choice(&k.winograd),
        "winograd_tiles": match k.winograd_tile { Some(t) => format!("F({t}x{t}) forced"), None => "F(4x4) / F(6x6) by image size".into() },
        "gemm_weights": if k.uniform_weights.on { "uniform-buffer blocks" } else { "storage buffers" },
        "uniform_weights": choice(&k.uniform_weights),
        "sparse_conv_kernel": if k.sparse_fast.on { "sparse_conv_fast / sparse_conv_rows (8-lane subgroup broadcasts); sparse_conv for unaligned inputs" } else { "sparse_conv (implicit GEMM, 64 lanes x TM rows)" },
        "sparse_fast": choice(&k.sparse_fast),
        "sparse_planes": choice(&k.sparse_planes),
        "sparse_texel": choice(&k.sparse_texel),
        "plane_window": k.plane_window,
        "workgroup": k.workgroup,
        "workgroup_why": k.workgroup_why,
        "fusion_lanes": if k.fusion_subgroups.on { "subgroup operations" } else { "shared memory (NO_SUBGROUPS build)" },
        "fusion_subgroups": choice(&k.fusion_subgroups),
        "fusion_weights": if k.uniform_windows.on { "uniform-buffer windows" } else { "storage buffer" },
        "uniform_windows": choice(&k.uniform_windows),
        "int64_words": k.int64,
        "conv_words64": choice(&k.conv_words64),
        "broadcasts_64bit": k.fast_conv.on && k.conv_words64.on,
        "conv_quads": k.conv_quads,
        "storage": format!("{:?}", p.storage),
        "notes": p.notes,
        "binding_limit_bytes": p.info.limits.max_storage_buffer_range,
        "subgroup_size": k.subgroup_size,
        "required_subgroup_size": k.required_subgroup_size(),
        "subgroup_size_control": choice(&k.subgroup_size_control),
        "dispatch_gflop": k.dispatch_flops / 1e9,
        "submit_budget_ms": k.submit.budget.as_secs_f64() * 1e3,
        "fence_timeout_ms": k.submit.fence_timeout.as_secs_f64() * 1e3,
        "api_version": format!("{}.{}", p.info.api_version.0, p.info.api_version.1),
        "max_workgroup_invocations": p.info.limits.max_workgroup_invocations,
        "max_shared_memory": p.info.limits.max_shared_memory,
    })
}

fn devices(cli: &Cli, json: bool) -> Result<(), cvrecon_engine::Error> {
    let list = enumerate_devices()?;
    let opts = options(cli);
    let plans: Vec<_> = list.iter().map(|d| DevicePlan::new(d, &opts)).collect();
    if let Some(Err(e)) = plans
        .iter()
        .find(|p| matches!(p, Err(cvrecon_engine::Error::Invalid { .. })))
    {
        return Err(cvrecon_engine::Error::invalid("--profile", e.to_string()));
    }
    if json {
        let v: Vec<_> = list
            .iter()
            .zip(&plans)
            .map(|(d, p)| {
                let mut j = device_json(d);
                j["plan"] = match p {
                    Ok(p) => plan_json(p),
                    Err(e) => serde_json::json!({ "unusable": e.to_string() }),
                };
                j["profile"] = serde_json::json!(opts.profile);
                j
            })
            .collect();
        println!("{}", serde_json::to_string_pretty(&v).unwrap_or_default());
        return Ok(());
    }
    if list.is_empty() {
        println!("no Vulkan devices (install mesa-vulkan-drivers for lavapipe)");
    }
    for (d, plan) in list.iter().zip(&plans) {
        println!(
            "#{} {} ({}), Vulkan {}.{}.{}, {}",
            d.index,
            d.name,
            d.device_type,
            d.api_version.0,
            d.api_version.1,
            d.api_version.2,
            d.driver
        );
        println!(
            "    memory: {} device-local, {} host-visible",
            mib(d.device_local_bytes),
            mib(d.host_visible_bytes)
        );
        println!(
            "    fp16 storage: {}, fp16 arithmetic: {}, int8 arithmetic: {}, int8 storage: {}, int64: {}, 64-bit subgroup ops: {}",
            yes(d.features.storage_buffer_16bit),
            yes(d.features.shader_float16),
            yes(d.features.shader_int8),
            yes(d.features.storage_buffer_8bit),
            yes(d.features.shader_int64),
            yes(d.features.subgroup_extended_types)
        );
        println!(
            "    subgroup size: {}{}, max storage buffer range: {}, workgroup: {} invocations, size {:?}, count {:?}, shared memory: {} KiB",
            d.subgroup_size,
            if d.features.subgroup_size_control {
                format!(" (pipelines may require {}..{})", d.subgroup_sizes.0, d.subgroup_sizes.1)
            } else {
                String::new()
            },
            mib(u64::from(d.limits.max_storage_buffer_range)),
            d.limits.max_workgroup_invocations,
            d.limits.max_workgroup_size,
            d.limits.max_workgroup_count,
            d.limits.max_shared_memory / 1024
        );
        println!(
            "    timestamps: {} (period {} ns), push constants: {} bytes",
            yes(d.features.timestamps),
            d.timestamp_period_ns,
            d.limits.max_push_constants
        );
        match plan {
            Ok(p) => print_plan(p, opts.profile.as_deref()),
            Err(e) => println!("    unusable: {e}"),
        }
    }
    Ok(())
}

/// The plan lines of `cvrecon devices`.
fn print_plan(p: &DevicePlan, profile: Option<&str>) {
    let k = &p.policy;
    let on = |c: &Choice| format!("{} ({})", if c.on { "yes" } else { "no" }, c.why);
    if let Some(name) = profile {
        println!(
            "    profile {name}: Vulkan {}.{}, subgroups {} lanes, workgroups <= {} invocations, shared memory {} KiB",
            p.info.api_version.0,
            p.info.api_version.1,
            p.info.subgroup_size,
            p.info.limits.max_workgroup_invocations,
            p.info.limits.max_shared_memory / 1024
        );
    }
    println!(
        "    plan: storage {:?}; fast conv {}; its words 64-bit {}",
        p.storage,
        on(&k.fast_conv),
        on(&k.conv_words64)
    );
    println!(
        "          winograd {} tiles {}; GEMM weights from uniform blocks {}; conv quads {}",
        on(&k.winograd),
        k.winograd_tile
            .map_or("by image size".into(), |t| format!("F({t}x{t})")),
        on(&k.uniform_weights),
        yes(k.conv_quads)
    );
    println!(
        "          1-D kernels in workgroups of {} ({}); fusion tile lanes exchange through subgroups {}; \
         fusion weights from uniform windows {}",
        k.workgroup,
        k.workgroup_why,
        on(&k.fusion_subgroups),
        on(&k.uniform_windows)
    );
    println!(
        "          sparse convs on the 8-lane subgroup kernels {}; k3 convs in z-plane passes {} (windows of {} rows)",
        on(&k.sparse_fast),
        on(&k.sparse_planes),
        k.plane_window
    );
    println!(
        "          sparse conv inputs from texel buffers {}",
        on(&k.sparse_texel)
    );
    println!(
        "          required subgroup size {}",
        on(&k.subgroup_size_control)
    );
    println!(
        "          64-bit memory words in cv_mlp / rccv_cat: {}",
        if k.int64 {
            "yes"
        } else {
            "no (shaderInt64 absent: 32-bit pair builds)"
        }
    );
    println!(
        "          sparse conv dispatch chunks of {:.1} GFLOP; submissions of {} ms, fence timeout {} s; descriptors up to {}",
        k.dispatch_flops / 1e9,
        k.submit.budget.as_millis(),
        k.submit.fence_timeout.as_secs(),
        mib(u64::from(p.info.limits.max_storage_buffer_range))
    );
    for n in &p.notes {
        println!("    note: {n}");
    }
}

/// Context options from the environment and the global flags.
fn options(cli: &Cli) -> ContextOptions {
    let mut o = ContextOptions::from_env();
    if let Some(d) = &cli.device {
        o.device = d.parse().ok();
    }
    o.validation |= cli.validation;
    if cli.fp32 {
        o.storage = cvrecon_engine::vk::StorageMode::F32;
    }
    let ms = |v: f64| std::time::Duration::from_secs_f64(v / 1e3);
    o.submit_budget = cli.submit_budget_ms.map(ms).or(o.submit_budget);
    o.fence_timeout = cli.fence_timeout_ms.map(ms).or(o.fence_timeout);
    o.profile = cli.profile.clone().or(o.profile);
    o
}

fn context(cli: &Cli) -> cvrecon_engine::Result<std::sync::Arc<Context>> {
    let ctx = Context::new(&options(cli))?;
    for n in ctx.notes() {
        eprintln!("note: {n}");
    }
    Ok(ctx)
}

/// Runs `f` on a new context; with the validation layer on, any message it
/// logged turns the run into an error (so `--validation` runs can gate CI).
fn with_context<T>(
    cli: &Cli,
    f: impl FnOnce(&std::sync::Arc<Context>) -> cvrecon_engine::Result<T>,
) -> cvrecon_engine::Result<T> {
    let ctx = context(cli)?;
    let out = f(&ctx)?;
    let msgs = ctx.validation_log().take();
    if let Some(first) = msgs.first() {
        for m in &msgs {
            eprintln!("validation: {m}");
        }
        return Err(cvrecon_engine::Error::invalid(
            "validation layer",
            format!("{} message(s); the first: {first}", msgs.len()),
        ));
    }
    Ok(out)
}

fn main() -> ExitCode {
    let cli = Cli::parse();
    let result = match &cli.command {
        Command::Devices { json } => devices(&cli, *json),
        Command::Reconstruct { scene, args } => {
            with_context(&cli, |ctx| reconstruct::run(ctx, scene, args))
        }
        Command::Eval { args } => with_context(&cli, |ctx| eval::run(ctx, args)),
        Command::Bench {
            scene,
            stage,
            iters,
            json,
        } => with_context(&cli, |ctx| bench::run(ctx, scene, stage, *iters, *json)),
        Command::Parity {
            scene,
            scene_dir,
            golden,
            tiles,
            mode,
            json,
        } => match with_context(&cli, |ctx| {
            let mut scene = scene.clone();
            if scene_dir.is_some() {
                scene.scene = scene_dir.clone();
            }
            parity::run(ctx, &scene, golden, *tiles, *mode, *json)
        }) {
            Ok(true) => Ok(()),
            Ok(false) => {
                eprintln!("cvrecon: parity failed");
                return ExitCode::FAILURE;
            }
            Err(e) => Err(e),
        },
    };
    match result {
        Ok(()) => ExitCode::SUCCESS,
        Err(e) => {
            eprintln!("cvrecon: error: {e}");
            ExitCode::FAILURE
        }
    }
}
