//! `cvrecon parity`: runs a scene with a golden file's keyframes, sources and
//! grid, compares every golden tensor it knows and prints a table.

use crate::common::{load_model, SceneArgs};
use cvrecon_engine::frontend::{FeaturePyramid, MatchingEncoder};
use cvrecon_engine::golden::Golden;
use cvrecon_engine::model::Level;
use cvrecon_engine::ops::rel_error;
use cvrecon_engine::scene::{LoadOptions, Scene};
use cvrecon_engine::vk::Context;
use cvrecon_engine::{Error, Result};
use std::path::Path;
use std::sync::Arc;

/// Dense-stage tolerances of the issues: max abs ≤ 5e-2·RMS, mean abs ≤ 5e-3·RMS.
pub const MAX_TOL: f64 = 5e-2;
pub const MEAN_TOL: f64 = 5e-3;

#[derive(Debug, Clone, serde::Serialize)]
pub struct Row {
    pub stage: String,
    pub max_abs_rel: f64,
    pub mean_abs_rel: f64,
    pub rms: f64,
    pub pass: bool,
    pub note: String,
}

fn row(stage: &str, got: &[f32], want: &[f32]) -> Row {
    let (max, mean) = rel_error(got, want);
    let rms =
        (want.iter().map(|v| f64::from(*v).powi(2)).sum::<f64>() / want.len().max(1) as f64).sqrt();
    Row {
        stage: stage.into(),
        max_abs_rel: max,
        mean_abs_rel: mean,
        rms,
        pass: max <= MAX_TOL && mean <= MEAN_TOL,
        note: String::new(),
    }
}

pub fn run(ctx: &Arc<Context>, args: &SceneArgs, golden_path: &Path, json: bool) -> Result<bool> {
    let scene_path = args
        .scene
        .as_ref()
        .ok_or_else(|| Error::invalid("cvrecon parity", "--scene is required"))?;
    let scene = Scene::load(
        scene_path,
        &LoadOptions {
            resize: args.resize,
            ..Default::default()
        },
    )?;
    let model = load_model(args.model.as_deref())?;
    let golden = Golden::open(golden_path)?;
    let keyframes: Vec<usize> = golden
        .int("keyframes")?
        .data
        .iter()
        .map(|v| *v as usize)
        .collect();
    let (h, w) = (scene.height as usize, scene.width as usize);
    let mut rows = Vec::new();

    // Matching features of the keyframes that the golden stores.
    let stored: Vec<usize> = (0..keyframes.len())
        .filter(|i| golden.has(&format!("matching_feats.kf{i}")))
        .collect();
    if !stored.is_empty() {
        let mut enc = MatchingEncoder::new(ctx, &model, h, w, stored.len())?;
        for (slot, &i) in stored.iter().enumerate() {
            enc.encode(&scene.load_rgb(keyframes[i])?, slot as u32)?;
        }
        let all = enc.output().read_f32()?;
        let n = all.len() / stored.len();
        for (slot, &i) in stored.iter().enumerate() {
            let name = format!("matching_feats.kf{i}");
            rows.push(row(
                &name,
                &all[slot * n..(slot + 1) * n],
                &golden.f32(&name)?.data,
            ));
        }
    }
    // 2D features of keyframe 0.
    if golden.has("feats2d.coarse.kf0") {
        let mut pyr = FeaturePyramid::new(ctx, &model, h, w)?;
        let f = keyframes[0];
        pyr.run(
            &scene.load_rgb(f)?,
            &scene.frames[f].pose,
            &scene.intrinsics_f64(),
        )?;
        for level in Level::ALL {
            let name = format!("feats2d.{}.kf0", level.name());
            if golden.has(&name) {
                rows.push(row(
                    &name,
                    &pyr.features(level).read_f32()?,
                    &golden.f32(&name)?.data,
                ));
            }
        }
    }
    let all_pass = rows.iter().all(|r| r.pass);
    if json {
        let v = serde_json::json!({ "device": ctx.info().name, "storage": format!("{:?}", ctx.storage()), "rows": rows, "pass": all_pass });
        println!("{}", serde_json::to_string_pretty(&v).unwrap_or_default());
    } else {
        println!("parity on {} ({:?} storage), tolerance max {MAX_TOL:.0e} / mean {MEAN_TOL:.0e} of the golden RMS", ctx.info().name, ctx.storage());
        println!(
            "{:<28} {:>12} {:>12} {:>10} {:>6}",
            "stage", "max abs/rms", "mean abs/rms", "rms", ""
        );
        for r in &rows {
            println!(
                "{:<28} {:>12.3e} {:>12.3e} {:>10.4} {:>6} {}",
                r.stage,
                r.max_abs_rel,
                r.mean_abs_rel,
                r.rms,
                if r.pass { "pass" } else { "FAIL" },
                r.note
            );
        }
    }
    Ok(all_pass)
}
