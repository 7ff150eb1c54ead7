//! `cvrecon`: the command-line front end of the engine.

use clap::{Parser, Subcommand};
use cvrecon_engine::vk::{enumerate_devices, DeviceInfo};
use std::process::ExitCode;

#[derive(Parser)]
#[command(
    name = "cvrecon",
    version,
    about = "CVRecon 3D reconstruction on Vulkan"
)]
struct Cli {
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
            "    fp16 storage: {}, fp16 arithmetic: {}, int8 arithmetic: {}, int8 storage: {}, int64: {}",
            yes(d.storage_buffer_16bit),
            yes(d.shader_float16),
            yes(d.shader_int8),
            yes(d.storage_buffer_8bit),
            yes(d.shader_int64)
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

fn main() -> ExitCode {
    let cli = Cli::parse();
    let result = match cli.command {
        Command::Devices { json } => devices(json),
    };
    match result {
        Ok(()) => ExitCode::SUCCESS,
        Err(e) => {
            eprintln!("cvrecon: error: {e}");
            ExitCode::FAILURE
        }
    }
}
