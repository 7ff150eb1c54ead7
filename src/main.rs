//! `cvrecon`: the command-line front end of the engine.

mod bench;
mod common;
mod eval;
mod parity;
mod reconstruct;

use clap::{Parser, Subcommand};
use cvrecon_engine::vk::{enumerate_devices, Context, ContextOptions, DeviceInfo};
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
        "fp16_storage": d.storage_buffer_16bit,
        "fp16_arithmetic": d.shader_float16,
        "int8_arithmetic": d.shader_int8,
        "int8_storage": d.storage_buffer_8bit,
        "int64": d.shader_int64,
        "subgroup_extended_types": d.subgroup_extended_types,
        "subgroup_size": d.subgroup_size,
        "max_storage_buffer_range": d.max_storage_buffer_range,
        "max_workgroup_invocations": d.max_workgroup_invocations,
        "max_workgroup_size": d.max_workgroup_size,
        "max_workgroup_count": d.max_workgroup_count,
        "max_shared_memory": d.max_shared_memory,
        "max_push_constants": d.max_push_constants,
        "timestamps": d.timestamps,
        "timestamp_period_ns": d.timestamp_period_ns,
    })
}

fn devices(json: bool) -> Result<(), cvrecon_engine::Error> {
    let list = enumerate_devices()?;
    if json {
        let v: Vec<_> = list.iter().map(device_json).collect();
        println!("{}", serde_json::to_string_pretty(&v).unwrap_or_default());
        return Ok(());
    }
    if list.is_empty() {
        println!("no Vulkan devices (install mesa-vulkan-drivers for lavapipe)");
    }
    for d in &list {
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
            yes(d.storage_buffer_16bit),
            yes(d.shader_float16),
            yes(d.shader_int8),
            yes(d.storage_buffer_8bit),
            yes(d.shader_int64),
            yes(d.subgroup_extended_types)
        );
        println!(
            "    subgroup size: {}, max storage buffer range: {}, workgroup: {} invocations, size {:?}, count {:?}, shared memory: {} KiB",
            d.subgroup_size,
            mib(u64::from(d.max_storage_buffer_range)),
            d.max_workgroup_invocations,
            d.max_workgroup_size,
            d.max_workgroup_count,
            d.max_shared_memory / 1024
        );
        println!(
            "    timestamps: {} (period {} ns), push constants: {} bytes",
            yes(d.timestamps),
            d.timestamp_period_ns,
            d.max_push_constants
        );
    }
    Ok(())
}

fn context(cli: &Cli) -> cvrecon_engine::Result<std::sync::Arc<Context>> {
    let mut o = ContextOptions::from_env();
    if let Some(d) = &cli.device {
        o.device = d.parse().ok();
    }
    o.validation |= cli.validation;
    if cli.fp32 {
        o.storage = cvrecon_engine::vk::StorageMode::F32;
    }
    Context::new(&o)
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
        Command::Devices { json } => devices(*json),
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
