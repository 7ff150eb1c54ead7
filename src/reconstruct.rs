//! `cvrecon reconstruct`: scene in, mesh out (and optionally the sparse
//! TSDF, depth previews, an incremental fragment mode and a memory budget).
//!
//! Outputs are checked before any work starts and written only after the
//! reconstruction succeeded, each atomically (temporary file + rename), so a
//! failed run leaves no partial file.

use crate::common::{load_model_of, load_scene_or_demo, SceneArgs};
use cvrecon_engine::fragment::{FragmentOptions, FragmentReport};
use cvrecon_engine::mesh::{write_glb, write_ply, write_ply_with, Mesh};
use cvrecon_engine::pipeline::{ReconstructOptions, Reconstruction};
use cvrecon_engine::preview::{preview_name, DepthArgmax};
use cvrecon_engine::session::{Reconstructor, SessionOptions, SessionStats};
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
    /// Streaming (AR) mode: the frames are fed one at a time to a session
    /// that runs each keyframe's front end when it arrives and, every N new
    /// keyframes (and at the end), a fragment over the window of recent
    /// keyframes, folding its fine TSDF into a global TSDF (weighted running
    /// average) that is meshed at the end; prints each keyframe's and each
    /// fragment's latency and the running peak device memory.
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
    /// With --fragment the session streams (see there).
    #[arg(long)]
    pub online: bool,
    /// Write a JSON report: per-keyframe and per-fragment timings,
    /// peak_device_bytes (and per fragment the largest buffers at its peak),
    /// the budget and the global TSDF's voxels and bytes.
    #[arg(long, value_name = "FILE")]
    pub json: Option<PathBuf>,
    /// Device-memory budget in MiB: the run fails with an error naming the
    /// tensor before any allocation that would exceed it (default: 1024
    /// with --fragment, none otherwise).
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

/// An output file besides --output: usable, and not the same file.
fn check_second_output(flag: &str, p: &Path, output: &Path) -> Result<()> {
    check_output_file(flag, p)?;
    if p == output {
        return Err(Error::invalid(
            format!("{flag} {}", p.display()),
            "is the same file as --output",
        ));
    }
    Ok(())
}

fn check_args(a: &Args) -> Result<()> {
    check_output_file("--output", &a.output)?;
    if let Some(t) = &a.tsdf {
        check_second_output("--tsdf", t, &a.output)?;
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
    if a.online && a.fragment.is_none() && a.depth_preview.is_some() {
        return Err(Error::invalid(
            "--depth-preview",
            "needs --fragment with --online (the whole-mode session keeps no previews)",
        ));
    }
    if let Some(j) = &a.json {
        check_second_output("--json", j, &a.output)?;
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
    let session_opts = SessionOptions {
        name: scene.name.clone(),
        max_tiles,
        max_device_bytes: a.max_device_memory.map(|m| m.saturating_mul(1 << 20)),
        fragments: a.fragment.map(|n| FragmentOptions::new(n, a.window)),
        depth_argmax: a.depth_preview.is_some(),
        ..Default::default()
    };
    let session = Reconstructor::new(ctx.clone(), Arc::new(model), session_opts)?;
    let result = match (a.fragment, a.online) {
        (None, false) => single(session, &scene, &opts, a, &mut progress, &bar),
        (None, true) => online(session, &scene, a, &mut progress, &bar),
        (Some(_), _) => stream(session, &scene, a, &bar),
    };
    bar.finish_and_clear();
    // Name the flag in a budget error of ours.
    let result = result.map_err(|e| match a.max_device_memory {
        Some(m) => e.budget_note(
            |w| w.starts_with("device memory"),
            &format!("; --max-device-memory {m} MiB"),
        ),
        None => e,
    });
    match result {
        Err(Error::Invalid { what, reason })
            if what == "keyframes" && a.fragment.is_none() && reason.contains("at most") =>
        {
            Err(Error::Invalid {
                what,
                reason: format!("{reason} (--fragment N reconstructs it in windows)"),
            })
        }
        r => r,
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

/// The offline case: the scene from its files, one run over its bounds.
fn single(
    mut session: Reconstructor,
    scene: &cvrecon_engine::scene::Scene,
    opts: &ReconstructOptions,
    a: &Args,
    progress: &mut dyn FnMut(&str, usize, usize),
    bar: &ProgressBar,
) -> Result<()> {
    session.offline(scene, opts, progress)?;
    bar.finish_and_clear();
    finish_whole(&session, scene, a)
}

/// Feeds the scene's frames one at a time, as an app pushing camera frames
/// would; `on_event` sees each decision.
fn feed(
    session: &mut Reconstructor,
    scene: &cvrecon_engine::scene::Scene,
    bar: &ProgressBar,
    on_event: &mut dyn FnMut(
        &mut Reconstructor,
        &cvrecon_engine::session::FrameEvent,
    ) -> Result<()>,
) -> Result<()> {
    bar.set_prefix("frames");
    bar.set_length(scene.len() as u64);
    for f in 0..scene.len() {
        bar.set_position(f as u64 + 1);
        // Loaded one at a time, as a live app receives them.
        let rgb = scene.load_rgb(f)?;
        let pose = scene.frames[f].pose.map(|r| r.map(|v| v as f32));
        let ev = session.add_frame(&rgb, scene.width, scene.height, pose, scene.intrinsics)?;
        on_event(session, &ev)?;
    }
    Ok(())
}

/// `--online`: the frames pushed one by one into a whole-mode session.
fn online(
    mut session: Reconstructor,
    scene: &cvrecon_engine::scene::Scene,
    a: &Args,
    progress: &mut dyn FnMut(&str, usize, usize),
    bar: &ProgressBar,
) -> Result<()> {
    let mut new_views = 0;
    feed(&mut session, scene, bar, &mut |_, ev| {
        new_views += usize::from(ev.new_view);
        if let Some(s) = ev.sources {
            bar.suspend(|| {
                println!(
                    "frame {:>5}: keyframe {} (sources {s:?})",
                    ev.index, ev.keyframes
                )
            });
        }
        Ok(())
    })?;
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
    session.flush_with(progress)?;
    bar.finish_and_clear();
    finish_whole(&session, scene, a)
}

/// The summary and outputs of a whole-mode session's result.
fn finish_whole(
    session: &Reconstructor,
    scene: &cvrecon_engine::scene::Scene,
    a: &Args,
) -> Result<()> {
    let rec = session
        .reconstruction()
        .ok_or_else(|| Error::invalid("reconstruction", "the session kept no result"))?;
    summary(session.context(), scene, rec, a)?;
    if let Some(j) = &a.json {
        write_json(j, &report_json(session))?;
    }
    Ok(())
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

/// One fragment's line and its stage times.
fn print_fragment(r: &FragmentReport, peak: u64) {
    println!("{r} (session {:.1} MiB)", peak as f64 / 1048576.0);
    let stages: Vec<String> = r
        .stage_ms
        .iter()
        .map(|(s, ms)| format!("{s} {ms:.0} ms"))
        .collect();
    println!("    {}", stages.join(", "));
}

/// --fragment-meshes: the global TSDF after fragment `index`, meshed and
/// written atomically (a later failure keeps the earlier fragments' meshes,
/// as an AR client would).
fn write_fragment_mesh(
    session: &mut Reconstructor,
    d: &Path,
    index: usize,
    bar: &ProgressBar,
) -> Result<()> {
    std::fs::create_dir_all(d).map_err(|source| Error::Io {
        path: d.display().to_string(),
        source,
    })?;
    let t = std::time::Instant::now();
    let mesh = session.global_mesh()?;
    let ms = t.elapsed().as_secs_f64() * 1e3;
    let p = d.join(format!("fragment_{:03}.ply", index + 1));
    write_ply(&p, mesh, true)?;
    bar.suspend(|| {
        println!(
            "    global mesh: {} vertices, {} triangles in {ms:.0} ms -> {}",
            mesh.vertices.len(),
            mesh.faces.len(),
            p.display()
        )
    });
    Ok(())
}

/// `--fragment N`: the frames streamed through a session (see the flag).
fn stream(
    mut session: Reconstructor,
    scene: &cvrecon_engine::scene::Scene,
    a: &Args,
    bar: &ProgressBar,
) -> Result<()> {
    feed(&mut session, scene, bar, &mut |s, ev| {
        let st = s.stats();
        if let (true, Some(&(f, ms))) = (ev.keyframe, st.keyframe_ms.last()) {
            bar.suspend(|| {
                println!(
                    "frame {f:>5}: keyframe {}: front end {ms:.0} ms ({} frames encoded so far)",
                    ev.keyframes, st.encoded_frames
                )
            });
        }
        if let Some(r) = ev.fragment.and_then(|i| s.fragments().get(i)) {
            bar.suspend(|| print_fragment(r, st.peak_device_bytes));
            let index = r.index;
            if let Some(d) = &a.fragment_meshes {
                write_fragment_mesh(s, d, index, bar)?;
            }
        }
        Ok(())
    })?;
    let before = session.fragments().len();
    let t = std::time::Instant::now();
    session.flush()?;
    let flush_ms = t.elapsed().as_secs_f64() * 1e3;
    bar.finish_and_clear();
    let st = session.stats();
    for r in &session.fragments()[before..] {
        print_fragment(r, st.peak_device_bytes);
    }
    let mesh = session
        .mesh()
        .ok_or_else(|| Error::invalid("flush", "the session has no mesh"))?;
    write_output(session.context(), scene, session.keyframes(), mesh, a)?;
    println!("device: {}", session.context().info().name);
    if let Some(fo) = &session.options().fragments {
        println!(
            "keyframes: {} {:?}; {} fragments (every {} keyframes, window {})",
            st.keyframes,
            session.keyframes(),
            session.fragments().len(),
            fo.every,
            fo.window
        );
    }
    println!(
        "global TSDF: {} fine voxels ({:.1} MiB on the device)",
        st.global_voxels,
        st.global_bytes as f64 / 1048576.0
    );
    print_mesh(mesh, &a.output);
    println!("{flush_ms:>10.1} ms  flush (last fragment, global mesh)");
    print_latencies(&st, session.fragments());
    if let Some(p) = &a.tsdf {
        if let Some(g) = session.global_tsdf() {
            g.to_sparse()?.write(p)?;
            println!("global TSDF -> {}", p.display());
        }
    }
    if let Some(d) = &a.depth_preview {
        write_previews(d, session.depth_previews())?;
    }
    println!(
        "peak device memory: {:.1} MiB",
        st.peak_device_bytes as f64 / 1048576.0
    );
    if let Some(j) = &a.json {
        write_json(j, &report_json(&session))?;
    }
    Ok(())
}

/// Mean and maximum of the keyframe front ends and of the fragments.
fn print_latencies(st: &SessionStats, frags: &[FragmentReport]) {
    let stat = |v: &[f64]| {
        let mean = v.iter().sum::<f64>() / v.len().max(1) as f64;
        (mean, v.iter().copied().fold(0.0, f64::max))
    };
    let kf: Vec<f64> = st.keyframe_ms.iter().map(|k| k.1).collect();
    let fr: Vec<f64> = frags.iter().map(|r| r.total_ms).collect();
    let (km, kx) = stat(&kf);
    let (fm, fx) = stat(&fr);
    println!(
        "per-keyframe front end: mean {km:.0} ms, max {kx:.0} ms ({} keyframes)",
        kf.len()
    );
    println!(
        "per-fragment latency: mean {fm:.0} ms, max {fx:.0} ms ({} fragments)",
        fr.len()
    );
}

/// The `--json` report of a session.
fn report_json(session: &Reconstructor) -> serde_json::Value {
    let st = session.stats();
    let frags = session.fragments();
    let stages = |v: &[(String, f64)]| -> serde_json::Value {
        v.iter()
            .map(|(s, ms)| serde_json::json!({ "stage": s, "ms": ms }))
            .collect()
    };
    serde_json::json!({
        "device": session.context().info().name,
        "frames": st.frames,
        "keyframes": session.keyframes(),
        "keyframe_front_end_ms": st.keyframe_ms.iter()
            .map(|(f, ms)| serde_json::json!({ "frame": f, "ms": ms }))
            .collect::<Vec<_>>(),
        "fragments": frags.iter().map(|r| serde_json::json!({
            "index": r.index,
            "keyframes": r.keyframes,
            "fine_voxels": r.fine_voxels,
            "global_voxels": r.global_voxels,
            "total_ms": r.total_ms,
            "pipeline_ms": r.pipeline_ms,
            "integrate_ms": r.integrate_ms,
            "peak_device_bytes": r.peak_device_bytes,
            "peak_breakdown": breakdown_json(&r.peak_breakdown),
            "stages": stages(&r.stage_ms),
        })).collect::<Vec<_>>(),
        "encoded_frames": st.encoded_frames,
        "stages": stages(&st.stage_ms),
        "peak_device_bytes": st.peak_device_bytes,
        "device_budget_bytes": session.options().budget(),
        "global_tsdf": { "voxels": st.global_voxels, "device_bytes": st.global_bytes },
        "add_frame_ms": st.add_frame_ms,
    })
}

/// The largest buffers live at a peak (the rest summed into one row).
fn breakdown_json(v: &[(String, u64)]) -> serde_json::Value {
    const ROWS: usize = 24;
    let mut rows: Vec<_> = v
        .iter()
        .take(ROWS)
        .map(|(name, bytes)| serde_json::json!({ "buffer": name, "bytes": bytes }))
        .collect();
    if v.len() > ROWS {
        let rest: u64 = v[ROWS..].iter().map(|(_, b)| b).sum();
        let others = format!("{} others", v.len() - ROWS);
        rows.push(serde_json::json!({ "buffer": others, "bytes": rest }));
    }
    rows.into()
}

/// Writes a JSON file atomically.
fn write_json(p: &Path, v: &serde_json::Value) -> Result<()> {
    let text = serde_json::to_vec_pretty(v).map_err(|e| Error::invalid("--json", e.to_string()))?;
    cvrecon_engine::mesh::ply::write_atomic(p, |w| std::io::Write::write_all(w, &text))
}
