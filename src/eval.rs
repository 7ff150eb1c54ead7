//! `cvrecon eval`: a predicted mesh against a GT mesh (a file, or fused from
//! the scene's depth maps on the GPU) under the Atlas and TransformerFusion
//! protocols, plus the 2D depth metrics on the keyframes; a table or JSON,
//! and optionally an error-coloured copy of the prediction. Protocols and
//! formulas: `docs/eval.md`.
//!
//! Every input is checked and every number computed before any file is
//! written; files are written atomically.

use crate::reconstruct::check_output_file;
use cvrecon_engine::eval::fuse::{mesh_from_depth, FusionGrid};
use cvrecon_engine::eval::metrics::error_color;
use cvrecon_engine::eval::protocol::{
    evaluate, evaluate_depth, vertex_errors, EvalOptions, Protocol, ProtocolResult, Views,
};
use cvrecon_engine::eval::views::{depth_bounds, SceneViews};
use cvrecon_engine::eval::DepthMetrics;
use cvrecon_engine::mesh::{read_ply_data, write_ply, write_ply_with, Mesh};
use cvrecon_engine::scene::{keyframes::remove_redundant, KeyframeOptions, LoadOptions, Scene};
use cvrecon_engine::vk::Context;
use cvrecon_engine::{Error, Result};
use std::path::{Path, PathBuf};
use std::sync::Arc;

/// Which protocols to run.
#[derive(Clone, Copy, Debug, PartialEq, Eq, clap::ValueEnum)]
pub enum Which {
    Atlas,
    Transformerfusion,
    Both,
}

/// `eval`'s options.
#[derive(clap::Args, Debug, Clone)]
pub struct Args {
    /// The predicted mesh (binary PLY, metres).
    pub pred: PathBuf,
    /// The GT mesh (binary PLY, metres).
    #[arg(long, value_name = "FILE", conflicts_with = "gt_from_depth")]
    pub gt: Option<PathBuf>,
    /// Build the GT from the scene's depth maps instead (TSDF fusion at
    /// --gt-voxel / --gt-trunc, then marching cubes, on the GPU).
    #[arg(long, requires = "scene")]
    pub gt_from_depth: bool,
    /// The scene (scene.json, its folder or a ScanNet export): its poses and
    /// depth maps trim the prediction (Atlas), give the visibility mask
    /// (TransformerFusion) and the 2D metrics.
    #[arg(long, value_name = "PATH")]
    pub scene: Option<PathBuf>,
    #[arg(long, value_enum, default_value = "both")]
    pub protocol: Which,
    /// F-score threshold (metres).
    #[arg(long, default_value_t = 0.05)]
    pub threshold: f32,
    /// Points sampled on each mesh (TransformerFusion).
    #[arg(long, default_value_t = 200_000)]
    pub samples: usize,
    /// Seed of the point sampling.
    #[arg(long, default_value_t = 0)]
    pub seed: u64,
    /// Voxel size of --gt-from-depth (metres).
    #[arg(long, default_value_t = 0.02)]
    pub gt_voxel: f32,
    /// Truncation of --gt-from-depth (metres).
    #[arg(long, default_value_t = 0.06)]
    pub gt_trunc: f32,
    /// GT depths at or beyond this are invalid (metres).
    #[arg(long, default_value_t = 10.0)]
    pub max_depth: f32,
    /// Write the GT built by --gt-from-depth to FILE (PLY).
    #[arg(long, value_name = "FILE", requires = "gt_from_depth")]
    pub save_gt: Option<PathBuf>,
    /// Write a copy of the prediction coloured by its distance to the GT
    /// (blue 0 → red at --error-max) to FILE (PLY).
    #[arg(long, value_name = "FILE")]
    pub error_mesh: Option<PathBuf>,
    /// Distance shown red in --error-mesh (metres).
    #[arg(long, default_value_t = 0.1)]
    pub error_max: f32,
    #[arg(long)]
    pub json: bool,
}

fn positive(flag: &str, v: f32) -> Result<()> {
    if !(v.is_finite() && v > 0.0) {
        return Err(Error::invalid(
            flag,
            format!("{v} must be a positive number"),
        ));
    }
    Ok(())
}

fn check_args(a: &Args) -> Result<()> {
    if a.gt.is_none() && !a.gt_from_depth {
        return Err(Error::invalid(
            "cvrecon eval",
            "needs --gt FILE or --gt-from-depth",
        ));
    }
    for (flag, v) in [
        ("--threshold", a.threshold),
        ("--gt-voxel", a.gt_voxel),
        ("--gt-trunc", a.gt_trunc),
        ("--max-depth", a.max_depth),
        ("--error-max", a.error_max),
    ] {
        positive(flag, v)?;
    }
    if a.samples == 0 {
        return Err(Error::invalid("--samples", "must be at least 1"));
    }
    let inputs: Vec<&Path> = [Some(a.pred.as_path()), a.gt.as_deref()]
        .into_iter()
        .flatten()
        .collect();
    for (flag, p) in [("--save-gt", &a.save_gt), ("--error-mesh", &a.error_mesh)] {
        if let Some(p) = p {
            check_output_file(flag, p)?;
            if inputs.contains(&p.as_path()) {
                return Err(Error::invalid(
                    format!("{flag} {}", p.display()),
                    "would overwrite an input",
                ));
            }
        }
    }
    if a.save_gt.is_some() && a.save_gt == a.error_mesh {
        return Err(Error::invalid(
            "--save-gt",
            "is the same file as --error-mesh",
        ));
    }
    Ok(())
}

/// Reads a mesh for evaluation: PLY, finite, with faces.
fn read_mesh(what: &str, p: &Path) -> Result<Mesh> {
    let name = format!("{what} {}", p.display());
    let ext = p
        .extension()
        .and_then(|e| e.to_str())
        .unwrap_or("")
        .to_ascii_lowercase();
    if ext != "ply" {
        return Err(Error::invalid(
            name,
            "only binary PLY meshes are read (.ply)",
        ));
    }
    let mesh = read_ply_data(p)?.mesh;
    if mesh.faces.is_empty() {
        return Err(Error::invalid(
            name,
            format!(
                "has no faces ({} vertices): a mesh is needed",
                mesh.vertices.len()
            ),
        ));
    }
    cvrecon_engine::eval::metrics::check_mesh(&name, &mesh)?;
    Ok(mesh)
}

/// The GT fused from the scene's depth maps (all frames with depth).
pub fn gt_from_depth(
    ctx: &Arc<Context>,
    views: &SceneViews<'_>,
    a: &Args,
) -> Result<(Mesh, FusionGrid)> {
    let (lo, hi) = depth_bounds(views, 7, a.max_depth)?;
    let grid = FusionGrid::around(lo, hi, a.gt_voxel, a.gt_trunc, a.max_depth)?;
    let mesh = mesh_from_depth(ctx, grid, views.len(), views.size(), &mut |i| {
        let d = views
            .depth(i)?
            .into_iter()
            .map(|v| if v < a.max_depth { v } else { 0.0 })
            .collect();
        Ok((views.camera(i)?, d))
    })?;
    if mesh.faces.is_empty() {
        return Err(Error::invalid(
            "GT from depth",
            "the fused depth gives an empty mesh",
        ));
    }
    Ok((mesh, grid))
}

/// Everything `eval` reports.
#[derive(serde::Serialize)]
struct Report {
    pred: String,
    gt: String,
    gt_grid: Option<FusionGrid>,
    options: EvalOptions,
    protocols: Vec<ProtocolResult>,
    depth: Option<DepthMetrics>,
    depth_frames: Vec<usize>,
    notes: Vec<String>,
}

pub fn run(ctx: &Arc<Context>, a: &Args) -> Result<()> {
    check_args(a)?;
    let pred = read_mesh("prediction", &a.pred)?;
    let scene = match &a.scene {
        Some(p) => Some(Scene::load(p, &LoadOptions::default())?),
        None => None,
    };
    let mut notes = Vec::new();
    let views = match &scene {
        Some(s) if a.gt_from_depth => Some(SceneViews::new(s)?),
        Some(s) => match SceneViews::new(s) {
            Ok(v) => Some(v),
            Err(e) => {
                notes.push(format!("no scene views: {e}"));
                None
            }
        },
        None => None,
    };
    let (gt, gt_name, gt_grid) = match (&a.gt, &views) {
        (Some(p), _) => (read_mesh("GT mesh", p)?, p.display().to_string(), None),
        (None, Some(v)) => {
            let (m, g) = gt_from_depth(ctx, v, a)?;
            (m, format!("fused from {} depth maps", v.len()), Some(g))
        }
        (None, None) => {
            return Err(Error::invalid(
                "--gt-from-depth",
                "needs --scene with depth maps",
            ))
        }
    };
    let opts = EvalOptions {
        threshold: a.threshold,
        samples: a.samples,
        seed: a.seed,
        max_depth: a.max_depth,
        ..Default::default()
    };
    let protocols: &[Protocol] = match a.protocol {
        Which::Atlas => &[Protocol::Atlas],
        Which::Transformerfusion => &[Protocol::TransformerFusion],
        Which::Both => &[Protocol::Atlas, Protocol::TransformerFusion],
    };
    let pviews = views.as_ref().map(|v| v as &dyn Views);
    let results = protocols
        .iter()
        .map(|&p| evaluate(ctx, &pred, &gt, p, &opts, pviews))
        .collect::<Result<Vec<_>>>()?;
    let (depth, depth_frames) = match (&scene, &views) {
        (Some(s), Some(v)) => {
            let o = KeyframeOptions::default();
            let kf = v.restricted(&remove_redundant(s, o.rmin_deg, o.tmin));
            let all: Vec<usize> = (0..kf.len()).collect();
            (
                evaluate_depth(ctx, &pred, &kf, &all, a.max_depth)?,
                kf.frames.clone(),
            )
        }
        _ => (None, Vec::new()),
    };
    let errors = match &a.error_mesh {
        Some(_) => Some(vertex_errors(&pred, &gt, a.samples, a.seed)?),
        None => None,
    };
    // All computed: write the files, then report.
    if let (Some(p), Some(_)) = (&a.save_gt, &gt_grid) {
        write_ply(p, &gt, true)?;
        notes.push(format!("GT mesh written to {}", p.display()));
    }
    if let (Some(p), Some(e)) = (&a.error_mesh, &errors) {
        let colors: Vec<[u8; 3]> = e.iter().map(|d| error_color(*d, a.error_max)).collect();
        write_ply_with(p, &pred, true, Some(&colors))?;
        notes.push(format!(
            "error-coloured prediction (0 → {} m) written to {}",
            a.error_max,
            p.display()
        ));
    }
    let report = Report {
        pred: a.pred.display().to_string(),
        gt: gt_name,
        gt_grid,
        options: opts,
        protocols: results,
        depth,
        depth_frames,
        notes,
    };
    if a.json {
        let text = serde_json::to_string_pretty(&report)
            .map_err(|e| Error::invalid("eval report", e.to_string()))?;
        println!("{text}");
    } else {
        print_table(&report);
    }
    Ok(())
}

fn print_table(r: &Report) {
    println!("prediction: {}", r.pred);
    println!("GT: {}", r.gt);
    if let Some(g) = &r.gt_grid {
        println!(
            "GT fusion: {:?} voxels of {} m from {:?}, truncation {} m",
            g.dims, g.voxel_size, g.origin, g.trunc
        );
    }
    println!(
        "{:<18} {:>8} {:>8} {:>8} {:>7} {:>7} {:>7}",
        "protocol", "acc", "comp", "chamfer", "prec", "recall", "F"
    );
    for p in &r.protocols {
        let m = &p.metrics;
        println!(
            "{:<18} {:>8.4} {:>8.4} {:>8.4} {:>7.4} {:>7.4} {:>7.4}",
            p.protocol.name(),
            m.accuracy,
            m.completeness,
            m.chamfer,
            m.precision,
            m.recall,
            m.fscore
        );
    }
    println!("(distances in metres; F at {} m)", r.options.threshold);
    for p in &r.protocols {
        for n in &p.notes {
            println!("  {}: {n}", p.protocol.name());
        }
    }
    match &r.depth {
        Some(d) => {
            println!(
                "depth ({} keyframes {:?}, {} pixels): AbsDiff {:.4} AbsRel {:.4} SqRel {:.4} RMSE {:.4} logRMSE {:.4} δ<1.25 {:.4} δ<1.25² {:.4} δ<1.25³ {:.4} complete {:.4}",
                d.frames, r.depth_frames, d.pixels, d.abs_diff, d.abs_rel, d.sq_rel, d.rmse, d.log_rmse,
                d.delta[0], d.delta[1], d.delta[2], d.complete
            );
        }
        None => println!("depth: no 2D metrics (needs --scene with depth maps)"),
    }
    for n in &r.notes {
        println!("note: {n}");
    }
}
