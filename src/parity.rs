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

pub fn run(
    ctx: &Arc<Context>,
    args: &SceneArgs,
    golden_path: &Path,
    tiles: Option<usize>,
    json: bool,
) -> Result<bool> {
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
    levels(ctx, &scene, &model, &golden, &keyframes, tiles, &mut rows)?;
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

/// Teacher-forced levels: the golden keyframes, sources and survivor sets;
/// fused samples (and, without a crop, logits, TSDF signs and the mesh).
fn levels(
    ctx: &Arc<Context>,
    scene: &Scene,
    model: &cvrecon_engine::model::HostModel,
    golden: &Golden,
    keyframes: &[usize],
    tiles: Option<usize>,
    rows: &mut Vec<Row>,
) -> Result<()> {
    use cvrecon_engine::pipeline::{reconstruct, ReconstructOptions};
    if !golden.has("coarse.logit_pos_bits") {
        return Ok(());
    }
    let src = golden.int("sources")?.data;
    let sources: Vec<[usize; 7]> = src
        .chunks(7)
        .map(|c| std::array::from_fn(|i| c[i] as usize))
        .collect();
    let n = |name: &str| -> Result<usize> { Ok(golden.int(name)?.data[0] as usize) };
    let survivors = [
        golden.bits("coarse.logit_pos_bits", n("coarse.n_voxels")?)?,
        golden.bits("medium.logit_pos_bits", n("medium.n_voxels")?)?,
    ];
    let opts = ReconstructOptions {
        keyframes: Some(keyframes.to_vec()),
        sources: Some(sources),
        max_tiles: tiles,
        survivors: Some(survivors),
        ..Default::default()
    };
    let rec = reconstruct(ctx, model, scene, &opts, &mut |_, _, _| {})?;
    let n_tiles = golden.int("tiles.origin_ind")?.shape[0];
    let cropped = tiles.is_some_and(|t| t < n_tiles);
    for (li, level) in ["coarse", "medium", "fine"].into_iter().enumerate() {
        let r = &rec.levels[li];
        let idx = golden.int(&format!("fused.{level}.sample_idx"))?.data;
        let want_all = golden.f32(&format!("fused.{level}.sample"))?.data;
        let cha = r.cha;
        let (mut got, mut want) = (Vec::new(), Vec::new());
        for (j, &i) in idx.iter().enumerate() {
            let i = i as usize;
            if i < r.coords.len() {
                got.extend_from_slice(&r.fused[i * cha..(i + 1) * cha]);
                want.extend_from_slice(&want_all[j * cha..(j + 1) * cha]);
            }
        }
        let mut rw = row(&format!("fused.{level}.sample"), &got, &want);
        rw.note = format!(
            "{} of {} samples (teacher-forced{})",
            got.len() / cha.max(1),
            idx.len(),
            if cropped { ", cropped" } else { "" }
        );
        rows.push(rw);
        if li > 0 {
            let sc = golden.int(&format!("{level}.sample_coords"))?.data;
            let mut bad = 0usize;
            let mut seen = 0usize;
            for (j, &i) in idx.iter().enumerate() {
                if let Some(c) = r.coords.get(i as usize) {
                    seen += 1;
                    if (0..3).any(|a| i64::from(c[a]) != sc[3 * j + a]) {
                        bad += 1;
                    }
                }
            }
            rows.push(Row {
                stage: format!("{level}.coords"),
                max_abs_rel: bad as f64,
                mean_abs_rel: 0.0,
                rms: 0.0,
                pass: bad == 0,
                note: format!("{bad} of {seen} sampled coordinates differ"),
            });
        }
        if !cropped && li < 2 {
            let want = golden.f32(&format!("{level}.logits"))?.data;
            let mut rw = row(&format!("{level}.logits"), &r.logits, &want);
            let rms = rw.rms;
            let flips = r
                .logits
                .iter()
                .zip(&want)
                .filter(|(a, b)| (**a > 0.0) != (**b > 0.0) && b.abs() as f64 > 1e-2 * rms)
                .count();
            rw.note = format!("{flips} sign flips with |golden| > 1e-2 RMS");
            rw.pass &= flips == 0;
            rows.push(rw);
        }
    }
    if !cropped {
        let idx = golden.int("fused.fine.sample_idx")?.data;
        let want = golden.f32("fine.sample_tsdf")?.data;
        let r = &rec.levels[2];
        let got: Vec<f32> = idx
            .iter()
            .map(|&i| 1.05 * r.logits.get(i as usize).copied().unwrap_or(f32::NAN).tanh())
            .collect();
        let agree = got
            .iter()
            .zip(&want)
            .filter(|(a, b)| (**a > 0.0) == (**b > 0.0))
            .count();
        let mut rw = row("fine.sample_tsdf", &got, &want);
        rw.note = format!(
            "sign agreement {:.2} %",
            100.0 * agree as f64 / want.len().max(1) as f64
        );
        rows.push(rw);
        let verts = golden.f32("mesh.sample_verts")?.data;
        let n_golden = golden.int("mesh.n_verts")?.data[0];
        let mut close = 0usize;
        let mine = &rec.mesh.vertices;
        // brute-force nearest neighbour on a voxel hash of our vertices
        let mut hash: std::collections::HashMap<[i64; 3], Vec<[f32; 3]>> =
            std::collections::HashMap::new();
        for v in mine {
            hash.entry(v.map(|x| (x / 0.04).floor() as i64))
                .or_default()
                .push(*v);
        }
        for s in verts.chunks(3) {
            let k = [s[0], s[1], s[2]].map(|x| (x / 0.04).floor() as i64);
            let mut best = f32::INFINITY;
            for dx in -1..=1 {
                for dy in -1..=1 {
                    for dz in -1..=1 {
                        if let Some(list) = hash.get(&[k[0] + dx, k[1] + dy, k[2] + dz]) {
                            for v in list {
                                best = best.min(
                                    ((v[0] - s[0]).powi(2)
                                        + (v[1] - s[1]).powi(2)
                                        + (v[2] - s[2]).powi(2))
                                    .sqrt(),
                                );
                            }
                        }
                    }
                }
            }
            close += usize::from(best <= 0.002);
        }
        let frac = close as f64 / (verts.len() / 3).max(1) as f64;
        rows.push(Row {
            stage: "mesh.verts".into(),
            max_abs_rel: 1.0 - frac,
            mean_abs_rel: 0.0,
            rms: 0.0,
            pass: frac >= 0.99,
            note: format!(
                "{:.2} % of sampled golden vertices within 2 mm; {} vs {} vertices",
                100.0 * frac,
                mine.len(),
                n_golden
            ),
        });
    }
    Ok(())
}
