//! `cvrecon bench`: per-stage GPU timestamps and wall times.

use crate::common::{load_model_of, load_scene_or_demo, SceneArgs};
use cvrecon_engine::cost_volume::{
    cv_size, depth_planes, CostVolume, CostVolumeConfig, CvParams, CvWeights,
};
use cvrecon_engine::frontend::{FeaturePyramid, MatchingEncoder};
use cvrecon_engine::model::Level;
use cvrecon_engine::rccv::RccvStage;
use cvrecon_engine::sparse::unet;
use cvrecon_engine::vk::{Binding, CompiledGraph, Graph, Tensor};
use cvrecon_engine::vk::{Context, NodeTiming};
use cvrecon_engine::{Error, Result};
use std::sync::Arc;
use std::time::Instant;

/// Stages `cvrecon bench --stage` knows.
pub const STAGES: &[&str] = &["matching", "pyramid", "cost_volume", "rccv", "scene"];

/// BASELINES.md §7: the reference's whole case-a run (D = 32, C = 1), seconds.
const SCENE_BASELINE_S: &[(&str, f64)] = &[
    ("matching encoder", 19.1),
    ("2D features + cost volumes + RCCV", 20.1),
    ("coarse (fusion + UNet)", 27.0),
    ("medium (fusion + UNet)", 48.7),
    ("fine (fusion + UNet)", 110.2),
    ("TSDF + marching cubes", 1.4),
    ("total", 229.5),
];

/// One part of the whole-scene report: its time and, where the engine
/// counts them, its useful FLOPs (the fusions and the sparse UNets).
struct SceneRow {
    part: String,
    seconds: f64,
    useful_gflop: Option<f64>,
}

/// The whole-scene report with the FMA peak measured in the same run.
struct SceneReport {
    rows: Vec<SceneRow>,
    /// `ops::peak` before and after the scene, GFLOP/s (their mean is the
    /// peak the rows are compared with).
    fma_peak_gflops: [Option<f64>; 2],
}

impl SceneReport {
    fn peak(&self) -> Option<f64> {
        let v: Vec<f64> = self.fma_peak_gflops.iter().flatten().copied().collect();
        (!v.is_empty()).then(|| v.iter().sum::<f64>() / v.len() as f64)
    }

    /// (useful GFLOP/s, % of the FMA peak) of a row that counts its FLOPs.
    fn rate(&self, r: &SceneRow) -> Option<(f64, Option<f64>)> {
        let g = r.useful_gflop? / r.seconds.max(1e-9);
        Some((g, self.peak().map(|p| 100.0 * g / p)))
    }
}

/// The scene report's part for a level's UNet (its GPU time, and the
/// useful FLOPs matched to it).
fn unet_part(level: &str) -> String {
    format!("gpu: {level} UNet")
}

/// The scene report's part for a level's fusion.
fn fusion_part(level: &str) -> String {
    format!("gpu: {level} fusion")
}

/// The whole scene once (as BASELINES.md §7 times it: a single run), with
/// the voxel levels split by the GPU timestamps of their nodes, the useful
/// FLOPs of the fusions and UNets and the FMA peak before and after.
fn scene_stage(
    ctx: &Arc<Context>,
    model: &cvrecon_engine::model::HostModel,
    scene: &cvrecon_engine::scene::Scene,
    max_tiles: Option<usize>,
) -> Result<SceneReport> {
    use cvrecon_engine::pipeline::ReconstructOptions;
    use cvrecon_engine::session::{Reconstructor, SessionOptions};
    let opts = ReconstructOptions {
        max_tiles,
        ..Default::default()
    };
    let mut session = Reconstructor::new(
        ctx.clone(),
        Arc::new(model.clone()),
        SessionOptions::default(),
    )?;
    let peak_before = cvrecon_engine::ops::peak::measure_standard(ctx)?;
    let t0 = Instant::now();
    let rec = session.offline(scene, &opts, &mut |_, _, _| {})?;
    let total = t0.elapsed().as_secs_f64();
    let peak_after = cvrecon_engine::ops::peak::measure_standard(ctx)?;
    let mut rows: Vec<(String, f64)> = Vec::new();
    for (name, ms) in &rec.stage_ms {
        if !name.starts_with("levels") {
            rows.push((format!("wall: {name}"), ms / 1e3));
        }
    }
    // GPU time of the level graph by level and part.
    let mut parts: Vec<(String, f64)> = Vec::new();
    for n in &rec.level_nodes {
        let mut it = n.label.split('.');
        let first = it.next().unwrap_or("");
        let second = it.next().unwrap_or("");
        let key = match (first, second) {
            ("coarse" | "medium" | "fine", "fusion") => fusion_part(first),
            ("coarse" | "medium" | "fine", "prune") => format!("gpu: {first} pruning + upsampling"),
            ("fine", "tsdf") => "gpu: fine TSDF".to_string(),
            ("coarse" | "medium" | "fine", _) => unet_part(first),
            _ => "gpu: marching cubes".to_string(),
        };
        match parts.iter_mut().find(|(k, _)| *k == key) {
            Some((_, v)) => *v += n.nanos / 1e9,
            None => parts.push((key, n.nanos / 1e9)),
        }
    }
    rows.extend(parts);
    for (name, ms) in &rec.stage_ms {
        if name.starts_with("levels") {
            rows.push((format!("wall: {name}"), ms / 1e3));
        }
    }
    let v: Vec<usize> = rec.levels.iter().map(|l| l.coords.len()).collect();
    rows.push((
        format!(
            "wall: total ({} / {} / {} voxels, {} vertices, peak {:.0} MiB)",
            v.first().copied().unwrap_or(0),
            v.get(1).copied().unwrap_or(0),
            v.get(2).copied().unwrap_or(0),
            rec.mesh.vertices.len(),
            rec.peak_device_bytes as f64 / 1048576.0
        ),
        total,
    ));
    // Useful FLOPs of each level's fusion and UNet on the voxels they ran on.
    let cfg = model.config();
    let mut useful_gflop: Vec<(String, f64)> = Level::ALL
        .iter()
        .zip(&rec.levels)
        .flat_map(|(level, l)| {
            let unet = unet::useful_macs(cfg, *level, &l.coords);
            let fused = cvrecon_engine::fusion::useful_macs(cfg, *level, &l.visible);
            [
                (fusion_part(level.name()), 2.0 * fused / 1e9),
                (unet_part(level.name()), 2.0 * unet / 1e9),
            ]
        })
        .collect();
    // The front end's stages (their wall times: uploads included).
    let names = cvrecon_engine::pipeline::FRONT_STAGES;
    for (name, flops) in names.iter().zip(rec.front_flops) {
        useful_gflop.push((format!("wall: {name}"), flops / 1e9));
    }
    let rows = rows
        .into_iter()
        .map(|(part, seconds)| SceneRow {
            useful_gflop: useful_gflop.iter().find(|(k, _)| *k == part).map(|g| g.1),
            part,
            seconds,
        })
        .collect();
    Ok(SceneReport {
        rows,
        fma_peak_gflops: [peak_before, peak_after],
    })
}

/// PyTorch CPU reference (BASELINES.md, 2 threads, 640×480), ms.
fn baseline_ms(stage: &str, released: bool) -> Option<f64> {
    match (stage, released) {
        ("matching", _) => Some(131.7),
        ("pyramid", _) => Some(115.0),
        ("cost_volume", false) => Some(1649.1),
        ("cost_volume", true) => Some(3157.9),
        ("rccv", false) => Some(167.6),
        ("rccv", true) => Some(501.2),
        _ => None,
    }
}

#[derive(Debug, Clone)]
pub struct StageResult {
    pub stage: String,
    pub wall_ms: Vec<f64>,
    pub gpu_ms: Vec<f64>,
    pub gflop: f64,
    pub top_nodes: Vec<NodeTiming>,
}

fn quantile(v: &[f64], q: f64) -> f64 {
    if v.is_empty() {
        return f64::NAN;
    }
    let mut s = v.to_vec();
    s.sort_by(f64::total_cmp);
    s[((s.len() - 1) as f64 * q).round() as usize]
}

fn gpu_total(t: Option<Vec<NodeTiming>>) -> (f64, Vec<NodeTiming>) {
    let t = t.unwrap_or_default();
    (t.iter().map(|n| n.nanos).sum::<f64>() / 1e6, t)
}

/// Times `run` (returning its node timings) `iters` times after one
/// warm-up, as `stage` of `flops` FLOPs.
fn time_stage(
    stage: &str,
    iters: usize,
    flops: u64,
    mut run: impl FnMut() -> Result<Option<Vec<NodeTiming>>>,
) -> Result<StageResult> {
    // one warm-up (pipeline creation, first-touch of memory)
    run()?;
    let mut r = StageResult {
        stage: stage.into(),
        wall_ms: vec![],
        gpu_ms: vec![],
        gflop: flops as f64 / 1e9,
        top_nodes: vec![],
    };
    // CVRECON_BENCH_NODES: how many of the slowest dispatches to list (default 5).
    let keep = std::env::var("CVRECON_BENCH_NODES")
        .ok()
        .and_then(|v| v.parse().ok())
        .unwrap_or(5);
    for _ in 0..iters.max(1) {
        let t0 = Instant::now();
        let nodes = run()?;
        r.wall_ms.push(t0.elapsed().as_secs_f64() * 1e3);
        let (ms, mut nodes) = gpu_total(nodes);
        r.gpu_ms.push(ms);
        nodes.sort_by(|a, b| b.nanos.total_cmp(&a.nanos));
        nodes.truncate(keep);
        r.top_nodes = nodes;
    }
    Ok(r)
}

pub fn run(
    ctx: &Arc<Context>,
    args: &SceneArgs,
    stages: &[String],
    iters: usize,
    json: bool,
) -> Result<()> {
    let model = load_model_of(args)?;
    let scene = load_scene_or_demo(args)?;
    let input = BenchFrame::middle(&scene)?;
    let wanted: Vec<&str> = if stages.is_empty() {
        STAGES.to_vec()
    } else {
        stages.iter().map(|s| s.as_str()).collect()
    };
    let mut results = Vec::new();
    let mut scene_rows = None;
    for stage in wanted {
        let r = match stage {
            "scene" => {
                // The embedded demo keeps to the tiles `reconstruct` uses.
                let tiles = args
                    .scene
                    .is_none()
                    .then_some(crate::reconstruct::DEMO_TILES);
                scene_rows = Some(scene_stage(ctx, &model, &scene, tiles)?);
                continue;
            }
            "matching" => {
                let mut enc = MatchingEncoder::new(ctx, &model, input.h, input.w, 1)?;
                time_stage(stage, iters, enc.flops(), || {
                    enc.encode(&input.rgb, 0)?;
                    enc.timings()
                })?
            }
            "pyramid" => {
                let mut pyr = FeaturePyramid::new(ctx, &model, input.h, input.w)?;
                time_stage(stage, iters, pyr.flops(), || {
                    pyr.run(&input.rgb, &input.pose, &input.k)?;
                    pyr.timings()
                })?
            }
            "cost_volume" | "rccv" => {
                cost_volume_or_rccv(ctx, &model, &scene, &input, stage, iters)?
            }
            other => {
                return Err(Error::invalid(
                    format!("--stage {other}"),
                    format!("unknown stage; known: {}", STAGES.join(", ")),
                ));
            }
        };
        results.push(r);
    }
    let (live, peak) = ctx.memory_bytes();
    let report = Report {
        released: model.config().depth_planes == 64,
        live,
        peak,
        dev: ctx.info().name.clone(),
        size: (input.w, input.h),
        iters,
        results,
        scene_rows,
    };
    if json {
        report.print_json();
        return Ok(());
    }
    report.print_table();
    Ok(())
}

/// The frame the dense stages are timed on: the scene's middle one.
struct BenchFrame {
    frame: usize,
    h: usize,
    w: usize,
    rgb: Vec<u8>,
    pose: [[f64; 4]; 4],
    k: [[f64; 3]; 3],
}

impl BenchFrame {
    /// Loads the middle frame of `scene`.
    fn middle(scene: &cvrecon_engine::scene::Scene) -> Result<BenchFrame> {
        let (h, w) = (scene.height as usize, scene.width as usize);
        let frame = scene.frames.len() / 2;
        let rgb = scene.load_rgb(frame)?;
        let pose = scene.frames[frame].pose;
        let k = scene.intrinsics_f64();
        Ok(BenchFrame {
            frame,
            h,
            w,
            rgb,
            pose,
            k,
        })
    }
}

/// `--stage cost_volume` or `--stage rccv`: the cost volume of the frame
/// against the 7 before it, timed itself or as the RCCV's input.
fn cost_volume_or_rccv(
    ctx: &Arc<Context>,
    model: &cvrecon_engine::model::HostModel,
    scene: &cvrecon_engine::scene::Scene,
    input: &BenchFrame,
    stage: &str,
    iters: usize,
) -> Result<StageResult> {
    let (h, w, frame) = (input.h, input.w, input.frame);
    // The keyframe and the 7 frames before it (wrapping) as sources.
    let n = scene.frames.len();
    let mut enc = MatchingEncoder::new(ctx, model, h, w, 8)?;
    let ids: Vec<usize> = (0..8).map(|j| (frame + n - j) % n).collect();
    for (slot, &f) in ids.iter().enumerate() {
        enc.encode(&scene.load_rgb(f)?, slot as u32)?;
    }
    let cfg = model.config();
    let srcs: [usize; 7] = std::array::from_fn(|j| ids[j + 1]);
    let kp = cvrecon_engine::scene::keyframe_params(scene, frame, Some(&srcs))?;
    let ccfg = CostVolumeConfig::for_image(h, w, cfg.depth_planes, 8);
    let (ch, cw) = ccfg.size();
    let cv = CostVolume::new(ctx, ccfg, &CvWeights::from_model(model)?)?;
    cv.set_params(&CvParams::from_keyframe(
        &kp,
        std::array::from_fn(|j| j as u32),
        &depth_planes(cfg.depth_planes, cfg.depth_range[0], cfg.depth_range[1]),
    )?)?;
    let out = Tensor::activation(
        ctx,
        "bench.cv",
        &[cfg.cv_channels, cfg.depth_planes, ch, cw],
    )?;
    let mut g = Graph::new("bench.cost_volume");
    cv.record(&mut g, enc.output(), Binding::from(&out))?;
    let mut cvg = g.compile(ctx)?;
    if stage == "cost_volume" {
        time_graph(stage, iters, cv.flops(), &mut cvg)
    } else {
        cvg.run()?;
        rccv_stage(ctx, model, input, &out, stage, iters)
    }
}

/// `--stage rccv`: the RCCV of one keyframe on the cost volume `cv` and the
/// frame's feature pyramid.
fn rccv_stage(
    ctx: &Arc<Context>,
    model: &cvrecon_engine::model::HostModel,
    input: &BenchFrame,
    cv: &Tensor,
    stage: &str,
    iters: usize,
) -> Result<StageResult> {
    let (h, w) = (input.h, input.w);
    let mut pyr = FeaturePyramid::new(ctx, model, h, w)?;
    pyr.run(&input.rgb, &input.pose, &input.k)?;
    let rccv = RccvStage::new(ctx, model, 1, cv_size(h, w), Level::feature_sizes(h, w))?;
    let mut g = Graph::new("bench.rccv");
    rccv.record(&mut g, cv, pyr.all_features())?;
    let mut rg = g.compile(ctx)?;
    time_graph(stage, iters, rccv.flops(), &mut rg)
}

/// [`time_stage`] of running compiled graph `g`.
fn time_graph(stage: &str, iters: usize, flops: u64, g: &mut CompiledGraph) -> Result<StageResult> {
    time_stage(stage, iters, flops, || {
        g.run()?;
        g.timings()
    })
}

/// What `cvrecon bench` prints, as a table or JSON.
struct Report {
    /// Whether the model is the released configuration (D = 64), for the
    /// PyTorch baselines.
    released: bool,
    /// Device memory (live, peak) after the stages.
    live: u64,
    peak: u64,
    dev: String,
    /// Image size (w, h).
    size: (usize, usize),
    iters: usize,
    results: Vec<StageResult>,
    scene_rows: Option<SceneReport>,
}

impl Report {
    /// Prints the report as pretty JSON.
    fn print_json(&self) {
        let (w, h) = self.size;
        let (dev, iters, live, peak) = (&self.dev, self.iters, self.live, self.peak);
        let released = self.released;
        let v: Vec<serde_json::Value> = self
            .results
            .iter()
            .map(|r| {
                let gpu_med = quantile(&r.gpu_ms, 0.5);
                serde_json::json!({
                    "stage": r.stage,
                    "wall_ms_median": quantile(&r.wall_ms, 0.5),
                    "wall_ms_p90": quantile(&r.wall_ms, 0.9),
                    "gpu_ms_median": gpu_med,
                    "gpu_ms_p90": quantile(&r.gpu_ms, 0.9),
                    "gflop": r.gflop,
                    "gflop_per_s": r.gflop / (gpu_med / 1e3),
                    "pytorch_cpu_ms": baseline_ms(&r.stage, released),
                    "speedup_vs_pytorch_cpu": baseline_ms(&r.stage, released).map(|b| b / quantile(&r.wall_ms, 0.5)),
                })
            })
            .collect();
        let scene_v: Vec<serde_json::Value> = self
            .scene_rows
            .iter()
            .flat_map(|s| s.rows.iter().map(move |r| (s, r)))
            .map(|(s, r)| {
                let rate = s.rate(r);
                serde_json::json!({
                    "part": r.part,
                    "seconds": r.seconds,
                    "useful_gflop": r.useful_gflop,
                    "useful_gflop_per_s": rate.map(|x| x.0),
                    "percent_of_fma_peak": rate.and_then(|x| x.1),
                })
            })
            .collect();
        let scene_peak = self.scene_rows.as_ref().map(|s| s.fma_peak_gflops);
        let out = serde_json::json!({ "device": dev, "image": [w, h], "iters": iters, "stages": v, "scene": scene_v, "scene_fma_peak_gflop_per_s_before_after": scene_peak, "scene_pytorch_cpu_s": SCENE_BASELINE_S.iter().map(|(k, s)| serde_json::json!({"part": k, "seconds": s})).collect::<Vec<_>>(), "device_memory_live_bytes": live, "device_memory_peak_bytes": peak });
        println!("{}", serde_json::to_string_pretty(&out).unwrap_or_default());
    }

    /// Prints the report as a table: the stages, then the whole scene.
    fn print_table(&self) {
        let (w, h) = self.size;
        let (dev, iters) = (&self.dev, self.iters);
        println!("device: {dev}; image {w}x{h}; {iters} timed iterations after 1 warm-up");
        println!(
            "{:<12} {:>10} {:>10} {:>10} {:>10} {:>8} {:>9} {:>11} {:>8}",
            "stage",
            "wall med",
            "wall p90",
            "gpu med",
            "gpu p90",
            "GFLOP",
            "GFLOP/s",
            "PyTorch CPU",
            "ratio"
        );
        for r in &self.results {
            let gpu_med = quantile(&r.gpu_ms, 0.5);
            let wall = quantile(&r.wall_ms, 0.5);
            let base = baseline_ms(&r.stage, self.released);
            println!(
                "{:<12} {:>8.1}ms {:>8.1}ms {:>8.1}ms {:>8.1}ms {:>8.2} {:>9.2} {:>11} {:>8}",
                r.stage,
                wall,
                quantile(&r.wall_ms, 0.9),
                gpu_med,
                quantile(&r.gpu_ms, 0.9),
                r.gflop,
                r.gflop / (gpu_med / 1e3),
                base.map(|b| format!("{b:.1}ms"))
                    .unwrap_or_else(|| "-".into()),
                base.map(|b| format!("{:.2}x", b / wall))
                    .unwrap_or_else(|| "-".into()),
            );
            for n in &r.top_nodes {
                println!("    {:>9.2} ms  {}", n.nanos / 1e6, n.label);
            }
        }
        if let Some(scene) = &self.scene_rows {
            let peak = |p: Option<f64>| p.map_or("-".into(), |g| format!("{g:.1}"));
            println!(
                "whole scene, one run (seconds; FMA peak before / after {} / {} GFLOP/s):",
                peak(scene.fma_peak_gflops[0]),
                peak(scene.fma_peak_gflops[1])
            );
            for r in &scene.rows {
                let flops = match (r.useful_gflop, scene.rate(r)) {
                    (Some(g), Some((rate, pct))) => format!(
                        "  ({g:.1} GFLOP useful, {rate:.2} GFLOP/s, {} of the FMA peak)",
                        pct.map_or("-".into(), |p| format!("{p:.1} %"))
                    ),
                    _ => String::new(),
                };
                println!("    {:>9.2} s  {}{flops}", r.seconds, r.part);
            }
            println!("PyTorch CPU, whole case-a (BASELINES.md §7, seconds):");
            for (k, v) in SCENE_BASELINE_S {
                println!("    {v:>9.2} s  {k}");
            }
        }
        println!(
            "device memory: {:.1} MiB live, {:.1} MiB peak",
            self.live as f64 / 1048576.0,
            self.peak as f64 / 1048576.0
        );
    }
}
