//! `cvrecon reconstruct`: scene in, mesh out (and optionally the sparse
//! TSDF, depth previews, an incremental fragment mode and a memory budget).
//!
//! Outputs are checked before any work starts and written only after the
//! reconstruction succeeded, each atomically (temporary file + rename), so a
//! failed run leaves no partial file.

use crate::common::{load_model_of, load_scene_or_demo, SceneArgs};
use cvrecon_engine::fragment::{reconstruct_fragments, FragmentOptions};
use cvrecon_engine::mesh::{write_glb, write_ply, write_ply_with, Mesh};
use cvrecon_engine::pipeline::{reconstruct, ReconstructOptions, Reconstruction};
use cvrecon_engine::preview::{preview_name, DepthArgmax};
use cvrecon_engine::sparse_tsdf::SparseTsdf;
use cvrecon_engine::vk::Context;
use cvrecon_engine::{Error, Result};
use indicatif::{ProgressBar, ProgressStyle};
use std::collections::BTreeMap;
use std::path::{Path, PathBuf};
use std::sync::Arc;

/// Tiles the embedded demo reconstructs by default.
pub const DEMO_TILES: usize = 2;

/// `reconstruct`'s own options.
#[derive(clap::Args, Debug, Clone)]
pub struct Args {
    /// Output mesh: binary PLY, or glTF 2.0 binary when it ends in .glb.
    #[arg(short, long, default_value = "cvrecon.ply")]
    pub output: PathBuf,
    /// Output format, overriding the extension of --output.
    #[arg(long, value_enum)]
    pub format: Option<MeshFormat>,
    /// Colour the vertices from the keyframes (visible views blended by
    /// viewing angle): PLY red/green/blue, glTF COLOR_0.
    #[arg(long)]
    pub color: bool,
    /// Reconstruct only the first N coarse tiles (3.84 x 3.84 x 1.92 m each).
    #[arg(long)]
    pub tiles: Option<usize>,
    /// Also write the fine sparse TSDF as safetensors: coords i32 [N,3],
    /// tsdf f32 [N] (+ weight f32 [N] with --fragment), origin, voxel_size.
    #[arg(long, value_name = "FILE")]
    pub tsdf: Option<PathBuf>,
    /// Write a depth preview PNG per keyframe into DIR (created if needed):
    /// the argmax of the keyframe's cost volume over its depth planes,
    /// turbo colours (blue near, red far), at the cost volume's size (1/8).
    #[arg(long, value_name = "DIR")]
    pub depth_preview: Option<PathBuf>,
    /// Incremental (AR) mode: reconstruct a fragment every N new keyframes
    /// from the window of recent keyframes, integrate its fine TSDF into a
    /// global TSDF (weighted running average) and mesh that at the end;
    /// prints the latency of each fragment.
    #[arg(long, value_name = "N")]
    pub fragment: Option<usize>,
    /// Keyframes per fragment with --fragment (default: N, at least 2).
    #[arg(long, value_name = "K", requires = "fragment")]
    pub window: Option<usize>,
    /// With --fragment: after each fragment also mesh the global TSDF and
    /// write it to DIR/fragment_NNN.ply (created if needed), with its latency.
    #[arg(long, value_name = "DIR", requires = "fragment")]
    pub fragment_meshes: Option<PathBuf>,
    /// Live mode: feed the scene's frames one at a time to a session (as an
    /// app pushing camera frames would; keyframes and sources are decided
    /// online), then flush it; prints the per-frame keyframe decisions.
    #[arg(long, conflicts_with_all = ["fragment", "depth_preview"])]
    pub online: bool,
    /// Device-memory budget in MiB: the run fails with an error naming the
    /// tensor before any allocation that would exceed it.
    #[arg(long, value_name = "MIB")]
    pub max_device_memory: Option<u64>,
}

/// Mesh file formats of --output.
#[derive(Clone, Copy, Debug, PartialEq, Eq, clap::ValueEnum)]
pub enum MeshFormat {
    Ply,
    Glb,
}

impl Args {
    /// The format of --output: --format, else by extension (.glb), else PLY.
    pub fn mesh_format(&self) -> MeshFormat {
        let glb = self
            .output
            .extension()
            .is_some_and(|e| e.eq_ignore_ascii_case("glb"));
        self.format.unwrap_or(if glb {
            MeshFormat::Glb
        } else {
            MeshFormat::Ply
        })
    }
}

/// Writes the output mesh in its format, coloured from `keyframes` of
/// `scene` with --color.
fn write_output(
    ctx: &Arc<Context>,
    scene: &cvrecon_engine::scene::Scene,
    keyframes: &[usize],
    mesh: &Mesh,
    a: &Args,
) -> Result<()> {
    use cvrecon_engine::eval::color::{vertex_colors, ColorOptions, ColorView};
    let colors = if a.color && !mesh.vertices.is_empty() {
        let images = keyframes
            .iter()
            .map(|&f| Ok(scene.load_rgb(f)?))
            .collect::<Result<Vec<_>>>()?;
        let mut views = Vec::with_capacity(images.len());
        for (f, rgb) in keyframes.iter().zip(&images) {
            views.push(ColorView {
                cam: cvrecon_engine::eval::views::color_camera(scene, *f)?,
                rgb,
            });
        }
        let (c, unseen) = vertex_colors(ctx, mesh, &views, &ColorOptions::default())?;
        println!(
            "colour: {} keyframes, {unseen} of {} vertices seen by none (grey)",
            views.len(),
            mesh.vertices.len()
        );
        Some(c)
    } else {
        None
    };
    match a.mesh_format() {
        MeshFormat::Ply => write_ply_with(&a.output, mesh, true, colors.as_deref()),
        MeshFormat::Glb => write_glb(&a.output, mesh, colors.as_deref()),
    }
}

/// An output file must go into an existing folder and must not be a folder.
pub(crate) fn check_output_file(flag: &str, p: &Path) -> Result<()> {
    let what = format!("{flag} {}", p.display());
    if p.as_os_str().is_empty() {
        return Err(Error::invalid(what, "empty path"));
    }
    if p.is_dir() {
        return Err(Error::invalid(what, "is a folder, expected a file"));
    }
    let parent = match p.parent() {
        Some(d) if !d.as_os_str().is_empty() => d,
        _ => Path::new("."),
    };
    if !parent.is_dir() {
        return Err(Error::invalid(
            what,
            format!("folder `{}` does not exist", parent.display()),
        ));
    }
    Ok(())
}

fn check_args(a: &Args) -> Result<()> {
    check_output_file("--output", &a.output)?;
    if let Some(t) = &a.tsdf {
        check_output_file("--tsdf", t)?;
        if t == &a.output {
            return Err(Error::invalid(
                format!("--tsdf {}", t.display()),
                "is the same file as --output",
            ));
        }
    }
    if let Some(d) = &a.depth_preview {
        if d.exists() && !d.is_dir() {
            return Err(Error::invalid(
                format!("--depth-preview {}", d.display()),
                "exists and is not a folder",
            ));
        }
    }
    if let Some(d) = &a.fragment_meshes {
        if d.exists() && !d.is_dir() {
            return Err(Error::invalid(
                format!("--fragment-meshes {}", d.display()),
                "exists and is not a folder",
            ));
        }
    }
    if a.tiles == Some(0) {
        return Err(Error::invalid("--tiles", "must be at least 1"));
    }
    if a.max_device_memory == Some(0) {
        return Err(Error::invalid(
            "--max-device-memory",
            "must be at least 1 MiB",
        ));
    }
    if let Some(n) = a.fragment {
        // the same checks the engine makes, before the scene is loaded
        FragmentOptions::new(n, a.window).validate()?;
    }
    Ok(())
}

fn progress_bar() -> ProgressBar {
    let bar = ProgressBar::new(1);
    bar.set_style(
        ProgressStyle::with_template("{prefix:>28} [{bar:30}] {pos}/{len} {elapsed}")
            .unwrap_or_else(|_| ProgressStyle::default_bar()),
    );
    bar
}

/// Writes the depth previews into `dir` (one PNG per keyframe).
fn write_previews(dir: &Path, previews: &BTreeMap<usize, DepthArgmax>) -> Result<()> {
    std::fs::create_dir_all(dir).map_err(|source| Error::Io {
        path: dir.display().to_string(),
        source,
    })?;
    for a in previews.values() {
        a.write_png(dir.join(preview_name(a.frame)))?;
    }
    println!(
        "depth previews: {} PNGs ({}x{}) -> {}",
        previews.len(),
        previews.values().next().map_or(0, |a| a.w),
        previews.values().next().map_or(0, |a| a.h),
        dir.display()
    );
    Ok(())
}

pub fn run(ctx: &Arc<Context>, args: &SceneArgs, a: &Args) -> Result<()> {
    check_args(a)?;
    let _budget = ctx.memory_budget_scope(a.max_device_memory.map(|m| m.saturating_mul(1 << 20)));
    let model = load_model_of(args)?;
    if args.model.is_none() {
        let (d, c) = args.seeded.unwrap_or((32, 1));
        eprintln!("note: no --model given: using embedded seeded, UNTRAINED weights ({d} x {c}). They exercise the whole pipeline and give real latencies, not a real reconstruction.");
    }
    let scene = load_scene_or_demo(args)?;
    let bar = progress_bar();
    let mut last = String::new();
    let mut progress = |stage: &str, done: usize, total: usize| {
        if stage != last {
            last = stage.to_string();
            bar.set_prefix(stage.to_string());
            bar.set_length(total as u64);
        }
        bar.set_position((done as u64 + 1).min(total as u64));
    };
    // The embedded default (demo scene, seeded weights) keeps most voxels at
    // every level (untrained logits), so its full grid would exceed lavapipe's
    // 128 MiB storage buffers at the fine level; it reconstructs the first
    // DEMO_TILES tiles unless --tiles says otherwise.
    let embedded = args.scene.is_none() && args.model.is_none();
    let max_tiles = a.tiles.or(embedded.then_some(DEMO_TILES));
    if embedded && a.tiles.is_none() {
        eprintln!("note: the embedded demo reconstructs its first {DEMO_TILES} tiles (pass --tiles N for more)");
    }
    let opts = ReconstructOptions {
        max_tiles,
        depth_argmax: a.depth_preview.is_some(),
        ..Default::default()
    };
    let result = match a.fragment {
        None if a.online => online(ctx, model, &scene, max_tiles, a, &mut progress, &bar),
        None => single(ctx, &model, &scene, &opts, a, &mut progress, &bar),
        Some(n) => fragments(ctx, &model, &scene, &opts, a, n, &mut progress, &bar),
    };
    bar.finish_and_clear();
    // Name the flag in a budget error of ours.
    match (result, a.max_device_memory) {
        (
            Err(Error::Budget {
                what,
                needed,
                budget,
            }),
            Some(m),
        ) if what.starts_with("device memory") => Err(Error::Budget {
            what: format!("{what}; --max-device-memory {m} MiB"),
            needed,
            budget,
        }),
        (Err(Error::Invalid { what, reason }), _)
            if what == "keyframes" && a.fragment.is_none() && reason.contains("at most") =>
        {
            Err(Error::Invalid {
                what,
                reason: format!("{reason} (--fragment N reconstructs it in windows)"),
            })
        }
        (r, _) => r,
    }
}

fn print_mesh(mesh: &Mesh, output: &Path) {
    println!(
        "mesh: {} vertices, {} triangles -> {}",
        mesh.vertices.len(),
        mesh.faces.len(),
        output.display()
    );
}

/// The level graph's submissions against the device's budget.
fn print_submissions(ctx: &Context, rec: &Reconstruction) {
    let b = &rec.level_batches;
    let longest = b
        .iter()
        .map(|s| s.gpu_ns.unwrap_or(s.wall_ns))
        .fold(0.0f64, f64::max);
    println!(
        "levels: {} submissions, longest {:.1} ms (budget {} ms)",
        b.len(),
        longest / 1e6,
        ctx.submit_policy().budget.as_millis()
    );
    let mut nodes: Vec<_> = rec.level_nodes.iter().collect();
    nodes.sort_by(|a, b| b.nanos.total_cmp(&a.nanos));
    for n in nodes.iter().take(5) {
        println!("{:>10.1} ms  node {}", n.nanos / 1e6, n.label);
    }
}

fn print_levels(rec: &Reconstruction) {
    for (l, r) in ["coarse", "medium", "fine"].iter().zip(&rec.levels) {
        let kept = r.logits.iter().filter(|v| **v > 0.0).count();
        println!("{l:>7}: {} voxels, {kept} with logit > 0", r.coords.len());
    }
}

fn single(
    ctx: &Arc<Context>,
    model: &cvrecon_engine::model::HostModel,
    scene: &cvrecon_engine::scene::Scene,
    opts: &ReconstructOptions,
    a: &Args,
    progress: &mut dyn FnMut(&str, usize, usize),
    bar: &ProgressBar,
) -> Result<()> {
    let rec = reconstruct(ctx, model, scene, opts, progress)?;
    bar.finish_and_clear();
    summary(ctx, scene, &rec, a)
}

/// `--online`: the scene's frames pushed one by one into a session.
fn online(
    ctx: &Arc<Context>,
    model: cvrecon_engine::model::HostModel,
    scene: &cvrecon_engine::scene::Scene,
    max_tiles: Option<usize>,
    a: &Args,
    progress: &mut dyn FnMut(&str, usize, usize),
    bar: &ProgressBar,
) -> Result<()> {
    use cvrecon_engine::session::{Reconstructor, SessionOptions};
    let opts = SessionOptions {
        name: scene.name.clone(),
        max_tiles,
        ..Default::default()
    };
    let mut session = Reconstructor::new(ctx.clone(), Arc::new(model), opts)?;
    let mut new_views = 0;
    for f in 0..scene.len() {
        progress("frames (online)", f, scene.len());
        // Loaded one at a time, as a live app receives them.
        let rgb = scene.load_rgb(f)?;
        let pose = scene.frames[f].pose.map(|r| r.map(|v| v as f32));
        let ev = session.add_frame(&rgb, scene.width, scene.height, pose, scene.intrinsics)?;
        new_views += usize::from(ev.new_view);
        if let Some(s) = ev.sources {
            bar.suspend(|| println!("frame {f:>5}: keyframe {} (sources {s:?})", ev.keyframes));
        }
    }
    let st = session.stats();
    bar.suspend(|| {
        println!(
            "online: {} frames, {new_views} new views, {} keyframes; {} truncated source walks; \
             colour of {} frames held ({:.1} MiB); add_frame {:.1} ms in all",
            st.frames,
            st.keyframes,
            st.truncated_walks,
            st.held_frames,
            st.held_bytes as f64 / 1048576.0,
            st.add_frame_ms
        )
    });
    let rec = session.flush_with(progress)?;
    bar.finish_and_clear();
    summary(ctx, scene, rec, a)
}

/// Writes the outputs of a finished run and prints its summary.
fn summary(
    ctx: &Arc<Context>,
    scene: &cvrecon_engine::scene::Scene,
    rec: &Reconstruction,
    a: &Args,
) -> Result<()> {
    write_output(ctx, scene, &rec.keyframes, &rec.mesh, a)?;
    println!("device: {}", ctx.info().name);
    println!("keyframes: {} {:?}", rec.keyframes.len(), rec.keyframes);
    print_levels(rec);
    print_mesh(&rec.mesh, &a.output);
    if let Some(p) = &a.tsdf {
        let fine = rec
            .levels
            .get(2)
            .map(|l| l.coords.clone())
            .unwrap_or_default();
        let n = fine.len();
        SparseTsdf {
            coords: fine,
            tsdf: rec.fine_tsdf.clone(),
            weight: None,
            origin: rec.grid_origin,
            voxel_size: rec.fine_voxel_size,
        }
        .write(p)?;
        println!("fine TSDF: {n} voxels -> {}", p.display());
    }
    if let Some(d) = &a.depth_preview {
        let previews = rec
            .depth_argmax
            .iter()
            .map(|x| (x.frame, x.clone()))
            .collect();
        write_previews(d, &previews)?;
    }
    for (s, ms) in &rec.stage_ms {
        println!("{:>10.1} ms  {s}", ms);
    }
    print_submissions(ctx, rec);
    println!(
        "peak device memory: {:.1} MiB",
        rec.peak_device_bytes as f64 / 1048576.0
    );
    Ok(())
}

#[allow(clippy::too_many_arguments)]
fn fragments(
    ctx: &Arc<Context>,
    model: &cvrecon_engine::model::HostModel,
    scene: &cvrecon_engine::scene::Scene,
    opts: &ReconstructOptions,
    a: &Args,
    every: usize,
    progress: &mut dyn FnMut(&str, usize, usize),
    bar: &ProgressBar,
) -> Result<()> {
    let fo = FragmentOptions::new(every, a.window);
    let mut on_fragment = |r: &cvrecon_engine::fragment::FragmentReport,
                           g: &cvrecon_engine::fragment::GlobalTsdf| {
        bar.suspend(|| {
            println!(
                "fragment {}/{}: keyframes {:?}: {} fine voxels, global {}; {:.0} ms (pipeline {:.0} ms + integrate {:.1} ms), peak device memory {:.1} MiB",
                r.index + 1,
                r.count,
                r.keyframes,
                r.fine_voxels,
                r.global_voxels,
                r.total_ms,
                r.pipeline_ms,
                r.integrate_ms,
                r.peak_device_bytes as f64 / 1048576.0
            );
            let stages: Vec<String> = r
                .stage_ms
                .iter()
                .map(|(s, ms)| format!("{s} {ms:.0} ms"))
                .collect();
            println!("    {}", stages.join(", "));
        });
        if let Some(d) = &a.fragment_meshes {
            // Each file is complete (atomic); a later failure keeps the
            // earlier fragments' meshes, as an AR client would.
            std::fs::create_dir_all(d).map_err(|source| Error::Io {
                path: d.display().to_string(),
                source,
            })?;
            let t = std::time::Instant::now();
            let mesh = g.mesh(ctx)?;
            let ms = t.elapsed().as_secs_f64() * 1e3;
            let p = d.join(format!("fragment_{:03}.ply", r.index + 1));
            write_ply(&p, &mesh, true)?;
            bar.suspend(|| {
                println!(
                    "    global mesh: {} vertices, {} triangles in {ms:.0} ms -> {}",
                    mesh.vertices.len(),
                    mesh.faces.len(),
                    p.display()
                )
            });
        }
        Ok(())
    };
    let run = reconstruct_fragments(ctx, model, scene, opts, &fo, progress, &mut on_fragment)?;
    let t = std::time::Instant::now();
    let mesh = run.global.mesh(ctx)?;
    let mesh_ms = t.elapsed().as_secs_f64() * 1e3;
    bar.finish_and_clear();
    write_output(ctx, scene, &run.keyframes, &mesh, a)?;
    println!("device: {}", ctx.info().name);
    println!(
        "keyframes: {} {:?}; {} fragments (every {} keyframes, window {})",
        run.keyframes.len(),
        run.keyframes,
        run.reports.len(),
        fo.every,
        fo.window
    );
    println!("global TSDF: {} fine voxels", run.global.len());
    print_mesh(&mesh, &a.output);
    println!("{mesh_ms:>10.1} ms  global mesh (densify + marching cubes)");
    let lat: Vec<f64> = run.reports.iter().map(|r| r.total_ms).collect();
    let mean = lat.iter().sum::<f64>() / lat.len().max(1) as f64;
    let max = lat.iter().copied().fold(0.0, f64::max);
    println!("per-fragment latency: mean {mean:.0} ms, max {max:.0} ms");
    if let Some(p) = &a.tsdf {
        run.global.to_sparse().write(p)?;
        println!("global TSDF -> {}", p.display());
    }
    if let Some(d) = &a.depth_preview {
        write_previews(d, &run.depth_argmax)?;
    }
    println!(
        "peak device memory: {:.1} MiB",
        run.reports
            .iter()
            .map(|r| r.peak_device_bytes)
            .max()
            .unwrap_or(0)
            .max(ctx.memory_bytes().1) as f64
            / 1048576.0
    );
    Ok(())
}
