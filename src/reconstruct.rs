//! `cvrecon reconstruct`: scene in, mesh out.

use crate::common::{load_model, load_scene_or_demo, SceneArgs};
use cvrecon_engine::mesh::write_ply;
use cvrecon_engine::pipeline::{reconstruct, ReconstructOptions};
use cvrecon_engine::vk::Context;
use cvrecon_engine::Result;
use indicatif::{ProgressBar, ProgressStyle};
use std::path::Path;
use std::sync::Arc;

/// Tiles the embedded demo reconstructs by default.
pub const DEMO_TILES: usize = 2;

pub fn run(
    ctx: &Arc<Context>,
    args: &SceneArgs,
    output: &Path,
    max_tiles: Option<usize>,
) -> Result<()> {
    let model = load_model(args.model.as_deref())?;
    if args.model.is_none() {
        eprintln!("note: no --model given: using the embedded seeded, UNTRAINED reduced model (32 x 1). It exercises the whole pipeline and gives real latencies, not a real reconstruction.");
    }
    let scene = load_scene_or_demo(args)?;
    let bar = ProgressBar::new(1);
    bar.set_style(
        ProgressStyle::with_template("{prefix:>28} [{bar:30}] {pos}/{len} {elapsed}")
            .unwrap_or_else(|_| ProgressStyle::default_bar()),
    );
    let mut last = String::new();
    let mut progress = |stage: &str, done: usize, total: usize| {
        if stage != last {
            last = stage.to_string();
            bar.set_prefix(stage.to_string());
            bar.set_length(total as u64);
        }
        bar.set_position(done as u64 + 1);
    };
    // The embedded default (demo scene, seeded weights) keeps most voxels at
    // every level (untrained logits), so its full grid would exceed lavapipe's
    // 128 MiB storage buffers at the fine level; it reconstructs the first
    // DEMO_TILES tiles unless --tiles says otherwise.
    let embedded = args.scene.is_none() && args.model.is_none();
    let max_tiles = max_tiles.or(embedded.then_some(DEMO_TILES));
    if embedded && max_tiles == Some(DEMO_TILES) {
        eprintln!("note: the embedded demo reconstructs its first {DEMO_TILES} tiles (pass --tiles N for more)");
    }
    let opts = ReconstructOptions {
        max_tiles,
        ..Default::default()
    };
    let rec = reconstruct(ctx, &model, &scene, &opts, &mut progress)?;
    bar.finish_and_clear();
    write_ply(output, &rec.mesh, true)?;
    println!("device: {}", ctx.info().name);
    println!("keyframes: {} {:?}", rec.keyframes.len(), rec.keyframes);
    for (l, r) in ["coarse", "medium", "fine"].iter().zip(&rec.levels) {
        let kept = r.logits.iter().filter(|v| **v > 0.0).count();
        println!("{l:>7}: {} voxels, {kept} with logit > 0", r.coords.len());
    }
    println!(
        "mesh: {} vertices, {} triangles -> {}",
        rec.mesh.vertices.len(),
        rec.mesh.faces.len(),
        output.display()
    );
    for (s, ms) in &rec.stage_ms {
        println!("{:>10.1} ms  {s}", ms);
    }
    println!(
        "peak device memory: {:.1} MiB",
        rec.peak_device_bytes as f64 / 1048576.0
    );
    Ok(())
}
