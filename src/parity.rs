//! `cvrecon parity`: runs a scene with a golden file's keyframes, sources and
//! grid, compares every golden tensor it knows and prints a table.

use crate::common::{load_model_of, SceneArgs};
use cvrecon_engine::cost_volume::cv_size;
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
    /// Expected but not in the golden (not compared, does not fail).
    pub skipped: bool,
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
        skipped: false,
    }
}

/// Per-keyframe dense tensors parity expects for keyframes 0 and 1 (the
/// fixtures' layout; a compact golden may omit any of them beyond kf0).
const EXPECTED_KF: usize = 2;

/// A `skipped` row: `name` was expected but the golden has neither it nor
/// its pixel sample.
fn skipped(name: &str, reason: &str) -> Row {
    Row {
        stage: name.into(),
        max_abs_rel: 0.0,
        mean_abs_rel: 0.0,
        rms: 0.0,
        pass: true,
        note: format!("skipped: {reason}"),
        skipped: true,
    }
}

/// Whether the golden has `name` in full or as a pixel sample
/// (`NAME.sample` at the flat pixel indices `NAME.sample_pix`,
/// fixtures README "Compact goldens").
fn has_any(golden: &Golden, name: &str) -> bool {
    golden.has(name)
        || (golden.has(&format!("{name}.sample")) && golden.has(&format!("{name}.sample_pix")))
}

/// Compares the engine's `got` (in the golden's layout `[..., h, w]`,
/// `hw` = h·w) with the golden's `name`: in full, at its pixel sample, or
/// a skipped row when it has neither.
fn compare(golden: &Golden, name: &str, got: &[f32], hw: usize) -> Result<Row> {
    if golden.has(name) {
        return Ok(row(name, got, &golden.f32(name)?.data));
    }
    if !has_any(golden, name) {
        return Ok(skipped(
            name,
            "not in the golden (neither the tensor nor its .sample)",
        ));
    }
    let want = golden.f32(&format!("{name}.sample"))?.data;
    let pix = golden.int(&format!("{name}.sample_pix"))?.data;
    let s = pix.len();
    let lead = got.len() / hw.max(1);
    if s == 0 || want.len() != lead * s || got.len() != lead * hw {
        return Err(Error::invalid(
            format!("golden `{name}.sample`"),
            format!(
                "{} values for {lead} × {s} samples of a {} × {hw} tensor",
                want.len(),
                lead
            ),
        ));
    }
    if let Some(p) = pix.iter().find(|&&p| p < 0 || p as usize >= hw) {
        return Err(Error::invalid(
            format!("golden `{name}.sample_pix`"),
            format!("pixel {p} outside 0..{hw}"),
        ));
    }
    let picked: Vec<f32> = (0..lead)
        .flat_map(|l| pix.iter().map(move |&p| got[l * hw + p as usize]))
        .collect();
    let mut r = row(name, &picked, &want);
    r.note = format!("{s} of {hw} pixels (sample)");
    Ok(r)
}

pub fn run(
    ctx: &Arc<Context>,
    args: &SceneArgs,
    golden_path: &Path,
    tiles: Option<usize>,
    mode: Mode,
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
    let model = load_model_of(args)?;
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
    let expected = EXPECTED_KF.min(keyframes.len());
    let stored: Vec<usize> = (0..expected)
        .filter(|i| has_any(&golden, &format!("matching_feats.kf{i}")))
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
            let got = &all[slot * n..(slot + 1) * n];
            let (ch, cw) = cv_size(h, w);
            rows.push(compare(&golden, &name, got, ch * cw)?);
        }
    }
    for i in (0..expected).filter(|i| !stored.contains(i)) {
        rows.push(compare(&golden, &format!("matching_feats.kf{i}"), &[], 1)?);
    }
    // 2D features of keyframe 0.
    let f2d = |l: Level| format!("feats2d.{}.kf0", l.name());
    if Level::ALL.into_iter().any(|l| has_any(&golden, &f2d(l))) {
        let mut pyr = FeaturePyramid::new(ctx, &model, h, w)?;
        let f = keyframes[0];
        pyr.run(
            &scene.load_rgb(f)?,
            &scene.frames[f].pose,
            &scene.intrinsics_f64(),
        )?;
        for level in Level::ALL {
            let got = pyr.features(level).read_f32()?;
            let (lh, lw) = level.feature_size(h, w);
            rows.push(compare(&golden, &f2d(level), &got, lh * lw)?);
        }
    } else {
        rows.extend(
            Level::ALL
                .into_iter()
                .map(|l| skipped(&f2d(l), "not in the golden")),
        );
    }
    cost_volume_and_rccv(ctx, &scene, &model, &golden, &keyframes, &mut rows)?;
    let modes: &[Mode] = match mode {
        Mode::Both => &[Mode::Teacher, Mode::Free],
        Mode::Teacher => &[Mode::Teacher],
        Mode::Free => &[Mode::Free],
    };
    let mut submissions = Vec::new();
    if !golden.has("coarse.logit_pos_bits") {
        rows.push(skipped(
            "voxel levels",
            "the golden has no coarse.logit_pos_bits (no level tensors)",
        ));
    }
    for &m in modes {
        levels(
            ctx,
            &scene,
            &model,
            &golden,
            &keyframes,
            tiles,
            m,
            &mut rows,
            &mut submissions,
        )?;
    }
    let all_pass = rows.iter().all(|r| r.pass || r.skipped);
    if json {
        let v = serde_json::json!({
            "device": ctx.info().name,
            "storage": format!("{:?}", ctx.storage()),
            "rows": rows,
            "level_submissions": submissions,
            "pass": all_pass,
        });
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
                if r.skipped {
                    "skip"
                } else if r.pass {
                    "pass"
                } else {
                    "FAIL"
                },
                r.note
            );
        }
    }
    Ok(all_pass)
}

/// `cost_volume.kf*` from the engine's matching features of the golden
/// sources, and `rccv.*.kf0` from the engine's own kf0 cost volume and 2D
/// features (the whole engine chain, as the pipeline runs it).
fn cost_volume_and_rccv(
    ctx: &Arc<Context>,
    scene: &Scene,
    model: &cvrecon_engine::model::HostModel,
    golden: &Golden,
    keyframes: &[usize],
    rows: &mut Vec<Row>,
) -> Result<()> {
    use cvrecon_engine::cost_volume::{
        depth_planes, CostVolume, CostVolumeConfig, CvParams, CvWeights, SLOTS,
    };
    use cvrecon_engine::rccv::RccvStage;
    use cvrecon_engine::vk::{Binding, Graph, Tensor};
    let expected = EXPECTED_KF.min(keyframes.len());
    let kfs: Vec<usize> = (0..expected)
        .filter(|i| has_any(golden, &format!("cost_volume.kf{i}")))
        .collect();
    for i in (0..expected).filter(|i| !kfs.contains(i)) {
        rows.push(compare(golden, &format!("cost_volume.kf{i}"), &[], 1)?);
    }
    let rccv_names = |l: Level| {
        [
            format!("rccv.{}.ray.kf0", l.name()),
            format!("rccv.{}.ctx.kf0", l.name()),
        ]
    };
    if !kfs.contains(&0) {
        for l in Level::ALL {
            for n in rccv_names(l) {
                rows.push(skipped(
                    &n,
                    "needs the engine's kf0 cost volume, which the golden does not check",
                ));
            }
        }
    }
    if kfs.is_empty() {
        return Ok(());
    }
    let src = golden.int("sources")?.data;
    let sources = |kf: usize| -> [usize; 7] { std::array::from_fn(|j| src[kf * 7 + j] as usize) };
    let mut frames: Vec<usize> = Vec::new();
    for &kf in &kfs {
        frames.push(keyframes[kf]);
        frames.extend(sources(kf));
    }
    frames.sort_unstable();
    frames.dedup();
    let (h, w) = (scene.height as usize, scene.width as usize);
    let mut enc = MatchingEncoder::new(ctx, model, h, w, frames.len())?;
    for (slot, &f) in frames.iter().enumerate() {
        enc.encode(&scene.load_rgb(f)?, slot as u32)?;
    }
    let slot = |f: usize| frames.iter().position(|&x| x == f).unwrap_or(0) as u32;
    let cfg = model.config();
    let (d, c) = (cfg.depth_planes, cfg.cv_channels);
    let ccfg = CostVolumeConfig::for_image(h, w, d, frames.len());
    let (ch, cw) = ccfg.size();
    let cv = CostVolume::new(ctx, ccfg, &CvWeights::from_model(model)?)?;
    let out = Tensor::activation(ctx, "parity.cv", &[c, d, ch, cw])?;
    let mut g = Graph::new("parity.cost_volume");
    cv.record(&mut g, enc.output(), Binding::from(&out))?;
    let mut cvg = g.compile(ctx)?;
    let depths = depth_planes(d, cfg.depth_range[0], cfg.depth_range[1]);
    let sizes = Level::feature_sizes(h, w);
    for &kf in &kfs {
        let frame = keyframes[kf];
        let srcs = sources(kf);
        let kp = cvrecon_engine::scene::keyframe_params(scene, frame, Some(&srcs))?;
        let mut slots = [slot(frame); SLOTS];
        for (i, s) in srcs.iter().enumerate() {
            slots[i + 1] = slot(*s);
        }
        cv.set_params(&CvParams::from_keyframe(&kp, slots, &depths)?)?;
        cvg.run()?;
        let name = format!("cost_volume.kf{kf}");
        rows.push(compare(golden, &name, &out.read_f32()?, ch * cw)?);
        if kf != 0 {
            continue;
        }
        if !Level::ALL
            .into_iter()
            .any(|l| rccv_names(l).iter().any(|n| has_any(golden, n)))
        {
            for l in Level::ALL {
                rows.extend(
                    rccv_names(l)
                        .iter()
                        .map(|n| skipped(n, "not in the golden")),
                );
            }
            continue;
        }
        let mut pyr = FeaturePyramid::new(ctx, model, h, w)?;
        pyr.run(
            &scene.load_rgb(frame)?,
            &scene.frames[frame].pose,
            &scene.intrinsics_f64(),
        )?;
        let stage = RccvStage::new(ctx, model, 1, (ch, cw), sizes)?;
        stage.set_slot(0)?;
        let mut g = Graph::new("parity.rccv");
        stage.record(&mut g, &out, pyr.all_features())?;
        g.compile(ctx)?.run()?;
        for (l, (lh, lw)) in Level::ALL.into_iter().zip(sizes) {
            let hw = lh * lw;
            // engine ray [h][w][D] → golden [D, h, w]
            let ray = stage.ray(l).read_f32()?;
            let got: Vec<f32> = (0..d * hw).map(|i| ray[(i % hw) * d + i / hw]).collect();
            let [ray_name, ctx_name] = rccv_names(l);
            rows.push(compare(golden, &ray_name, &got, hw)?);
            // engine ctx [D][h][w][C] → golden [C, D, h, w]
            let cx = stage.ctx(l).read_f32()?;
            let got: Vec<f32> = (0..c * d * hw)
                .map(|i| {
                    let (q, r) = (i / (d * hw), i % (d * hw));
                    cx[r * c + q]
                })
                .collect();
            rows.push(compare(golden, &ctx_name, &got, hw)?);
        }
    }
    Ok(())
}

/// How the voxel levels are run against the golden.
#[derive(Clone, Copy, Debug, PartialEq, Eq, clap::ValueEnum)]
pub enum Mode {
    /// Each level is fed the golden survivor set (`logit_pos_bits`), so every
    /// stage is judged on its own.
    Teacher,
    /// The engine prunes by its own logits; voxel sets are compared as sets and
    /// every sign flip is classified by the golden |logit|.
    Free,
    /// Both, one after the other.
    Both,
}

/// The children of `parents[i]` for every `keep[i]`, in the reference order
/// (fixtures README, "Medium / fine order"; the engine's upsampler order).
fn children(parents: &[[i32; 3]], keep: &[bool]) -> Vec<[i32; 3]> {
    use cvrecon_engine::sparse::prune::CHILDREN as CHILD;
    let mut out = Vec::with_capacity(8 * keep.iter().filter(|k| **k).count());
    for (p, _) in parents.iter().zip(keep).filter(|(_, k)| **k) {
        for o in CHILD {
            out.push([2 * p[0] + o[0], 2 * p[1] + o[1], 2 * p[2] + o[2]]);
        }
    }
    out
}

/// Sign flips between `got` and the golden `want` logits, binned by the
/// golden |logit| (the bins of the fixtures README's level statistics).
fn flip_bins(pairs: impl Iterator<Item = (f32, f32)>) -> (usize, [usize; 4]) {
    let mut bins = [0usize; 4];
    let mut n = 0;
    for (g, w) in pairs {
        if (g > 0.0) != (w > 0.0) {
            n += 1;
            let a = w.abs();
            bins[if a < 1e-5 {
                0
            } else if a < 1e-4 {
                1
            } else if a < 1e-3 {
                2
            } else {
                3
            }] += 1;
        }
    }
    (n, bins)
}

/// Golden voxel sets of the three levels, rebuilt from the coarse coords and
/// the pos bits (the golden stores medium and fine coords only as samples).
struct GoldenLevels {
    coords: [Vec<[i32; 3]>; 3],
    pos: [Vec<bool>; 3],
}

impl GoldenLevels {
    fn load(golden: &Golden) -> Result<GoldenLevels> {
        let n = |name: &str| -> Result<usize> { Ok(golden.int(name)?.data[0] as usize) };
        let coarse: Vec<[i32; 3]> = golden
            .int("coarse.coords")?
            .data
            .chunks(3)
            .map(|c| [c[0] as i32, c[1] as i32, c[2] as i32])
            .collect();
        let pc = golden.bits("coarse.logit_pos_bits", coarse.len())?;
        let medium = children(&coarse, &pc);
        if medium.len() != n("medium.n_voxels")? {
            return Err(Error::invalid(
                "golden medium.n_voxels",
                format!("children of the coarse survivors give {}", medium.len()),
            ));
        }
        let pm = golden.bits("medium.logit_pos_bits", medium.len())?;
        let fine = children(&medium, &pm);
        if fine.len() != n("fine.n_voxels")? {
            return Err(Error::invalid(
                "golden fine.n_voxels",
                format!("children of the medium survivors give {}", fine.len()),
            ));
        }
        let pf = golden.bits("fine.logit_pos_bits", fine.len())?;
        Ok(GoldenLevels {
            coords: [coarse, medium, fine],
            pos: [pc, pm, pf],
        })
    }
}

/// The level graph's submissions of one mode, for the JSON report.
fn submissions_json(
    ctx: &Context,
    tag: &str,
    batches: &[cvrecon_engine::vk::BatchStat],
) -> serde_json::Value {
    let list: Vec<_> = batches
        .iter()
        .map(|b| {
            serde_json::json!({
                "nodes": b.nodes.len(),
                "gpu_ms": b.gpu_ns.map(|n| n / 1e6),
                "wall_ms": b.wall_ns / 1e6,
                "predicted_ms": b.predicted_ns.map(|n| n / 1e6),
            })
        })
        .collect();
    serde_json::json!({
        "mode": tag,
        "budget_ms": ctx.submit_policy().budget.as_secs_f64() * 1e3,
        "fence_timeout_ms": ctx.submit_policy().fence_timeout.as_secs_f64() * 1e3,
        "batches": list,
    })
}

/// The voxel levels (fused samples, coordinates, voxel sets, logits, fine
/// TSDF signs, mesh) in `mode`, on the golden keyframes and sources.
#[allow(clippy::too_many_arguments)]
fn levels(
    ctx: &Arc<Context>,
    scene: &Scene,
    model: &cvrecon_engine::model::HostModel,
    golden: &Golden,
    keyframes: &[usize],
    tiles: Option<usize>,
    mode: Mode,
    rows: &mut Vec<Row>,
    submissions: &mut Vec<serde_json::Value>,
) -> Result<()> {
    use cvrecon_engine::session::{Reconstructor, SessionOptions};
    if !golden.has("coarse.logit_pos_bits") {
        return Ok(());
    }
    let gl = GoldenLevels::load(golden)?;
    let teacher = mode == Mode::Teacher;
    let tag = if teacher { "tf" } else { "free" };
    let (opts, cropped) = level_options(golden, &gl, keyframes, tiles, teacher)?;
    let t0 = std::time::Instant::now();
    let mut session = Reconstructor::new(
        ctx.clone(),
        Arc::new(model.clone()),
        SessionOptions::default(),
    )?;
    let rec = session.offline(scene, &opts, &mut |_, _, _| {})?;
    eprintln!(
        "parity [{tag}]: reconstruction took {:.1} s, peak device memory {:.0} MiB",
        t0.elapsed().as_secs_f64(),
        rec.peak_device_bytes as f64 / (1 << 20) as f64
    );
    submissions.push(submissions_json(ctx, tag, &rec.level_batches));
    let check = LevelCheck {
        golden,
        gl: &gl,
        rec,
        tag,
        teacher,
        cropped,
    };
    let mut sets_differ = [false; 3];
    for (li, level) in ["coarse", "medium", "fine"].into_iter().enumerate() {
        sets_differ[li] = check.level_rows(li, level, rows)?;
    }
    if cropped {
        return Ok(());
    }
    check.fine_rows(sets_differ[2], rows)
}

/// The reconstruction options of one mode on the golden's keyframes and
/// sources, and whether `tiles` crops the golden's grid.
fn level_options(
    golden: &Golden,
    gl: &GoldenLevels,
    keyframes: &[usize],
    tiles: Option<usize>,
    teacher: bool,
) -> Result<(cvrecon_engine::pipeline::ReconstructOptions, bool)> {
    let src = golden.int("sources")?.data;
    let sources: Vec<[usize; 7]> = src
        .chunks(7)
        .map(|c| std::array::from_fn(|i| c[i] as usize))
        .collect();
    let n_tiles = golden.int("tiles.origin_ind")?.shape[0];
    let cropped = tiles.is_some_and(|t| t < n_tiles);
    // Capacities from the golden counts (exact when teacher-forced, 3 % + 256
    // of slack when free-running): keeps the fine level at its real size.
    let caps = if cropped {
        None
    } else {
        let slack = |n: usize| if teacher { n } else { n + n / 33 + 256 };
        Some([
            gl.coords[0].len(),
            slack(gl.coords[1].len()),
            slack(gl.coords[2].len()),
        ])
    };
    let opts = cvrecon_engine::pipeline::ReconstructOptions {
        keyframes: Some(keyframes.to_vec()),
        sources: Some(sources),
        max_tiles: tiles,
        survivors: teacher.then(|| [gl.pos[0].clone(), gl.pos[1].clone()]),
        max_voxels: caps,
        ..Default::default()
    };
    Ok((opts, cropped))
}

/// One mode's reconstruction against the golden levels.
struct LevelCheck<'a> {
    golden: &'a Golden,
    gl: &'a GoldenLevels,
    rec: &'a cvrecon_engine::pipeline::Reconstruction,
    /// The mode's tag in the row names.
    tag: &'a str,
    teacher: bool,
    /// Whether the grid is cropped (only the sampled rows then).
    cropped: bool,
}

/// One level of the engine's result and the golden's voxels of that level.
struct LevelView<'a> {
    r: &'a cvrecon_engine::pipeline::LevelResult,
    /// Engine row of each voxel.
    index: std::collections::HashMap<[i32; 3], usize>,
    gcoords: &'a [[i32; 3]],
}

impl<'a> LevelCheck<'a> {
    /// Level `li` of the engine and of the golden.
    fn view(&self, li: usize) -> LevelView<'a> {
        let r = &self.rec.levels[li];
        LevelView {
            r,
            index: r.coords.iter().enumerate().map(|(i, c)| (*c, i)).collect(),
            gcoords: &self.gl.coords[li],
        }
    }

    /// The rows of level `li` (`level` its name): fused samples, sampled
    /// coordinates, and uncropped the voxel set and logits. Returns whether
    /// the voxel sets differ.
    fn level_rows(&self, li: usize, level: &str, rows: &mut Vec<Row>) -> Result<bool> {
        // Engine row of each golden voxel (orders differ when free-running).
        let v = self.view(li);
        let idx = self.golden.int(&format!("fused.{level}.sample_idx"))?.data;
        rows.push(self.fused_row(level, &v, &idx)?);
        if li > 0 {
            rows.extend(self.coords_row(level, &v, &idx)?);
        }
        if self.cropped {
            return Ok(false);
        }
        let (rw, differ) = self.voxels_row(level, &v);
        rows.push(rw);
        // Logits (full golden for coarse and medium) on the intersection.
        if li < 2 {
            rows.push(self.logits_row(level, &v, differ)?);
        }
        Ok(differ)
    }

    /// The fused features at the golden's samples `idx` of the level.
    fn fused_row(&self, level: &str, v: &LevelView<'_>, idx: &[i64]) -> Result<Row> {
        let (r, tag) = (v.r, self.tag);
        let cha = r.cha;
        let want_all = self.golden.f32(&format!("fused.{level}.sample"))?.data;
        let (mut got, mut want) = (Vec::new(), Vec::new());
        for (j, &i) in idx.iter().enumerate() {
            let Some(gc) = v.gcoords.get(i as usize) else {
                continue;
            };
            if let Some(&e) = v.index.get(gc) {
                got.extend_from_slice(&r.fused[e * cha..(e + 1) * cha]);
                want.extend_from_slice(&want_all[j * cha..(j + 1) * cha]);
            }
        }
        let mut rw = row(&format!("fused.{level}.sample [{tag}]"), &got, &want);
        rw.note = format!(
            "{} of {} samples{}",
            got.len() / cha.max(1),
            idx.len(),
            if self.cropped { " (cropped)" } else { "" }
        );
        Ok(rw)
    }

    /// Medium and fine: the golden's sampled coordinates against the rebuilt
    /// sets, and (teacher-forced) against the engine's order; a row only when
    /// teacher-forced.
    fn coords_row(&self, level: &str, v: &LevelView<'_>, idx: &[i64]) -> Result<Option<Row>> {
        let (r, gcoords, tag) = (v.r, v.gcoords, self.tag);
        // The golden's sampled coordinates against the rebuilt sets.
        let sc = self.golden.int(&format!("{level}.sample_coords"))?.data;
        let bad = idx
            .iter()
            .enumerate()
            .filter(|(j, &i)| {
                gcoords
                    .get(i as usize)
                    .is_none_or(|c| (0..3).any(|a| i64::from(c[a]) != sc[3 * j + a]))
            })
            .count();
        if !self.teacher {
            return Ok(None);
        }
        let differ = idx
            .iter()
            .filter(|&&i| {
                let i = i as usize;
                i < r.coords.len() && gcoords.get(i) != Some(&r.coords[i])
            })
            .count();
        Ok(Some(Row {
            stage: format!("{level}.coords [{tag}]"),
            max_abs_rel: differ as f64,
            mean_abs_rel: 0.0,
            rms: 0.0,
            pass: differ == 0 && bad == 0,
            note: format!(
                "{differ} of {} sampled voxels in another order; {bad} golden samples off the rebuilt set",
                idx.len()
            ),
            skipped: false,
        }))
    }

    /// The engine's voxel set against the golden's; and whether they differ.
    fn voxels_row(&self, level: &str, v: &LevelView<'_>) -> (Row, bool) {
        let (r, gcoords, tag) = (v.r, v.gcoords, self.tag);
        // Voxel sets.
        let common = gcoords.iter().filter(|c| v.index.contains_key(*c)).count();
        let sym = (gcoords.len() - common) + (r.coords.len() - common);
        let frac = sym as f64 / gcoords.len().max(1) as f64;
        let rw = Row {
            stage: format!("{level}.voxels [{tag}]"),
            max_abs_rel: frac,
            mean_abs_rel: 0.0,
            rms: 0.0,
            pass: frac <= 0.005,
            note: format!(
                "{} engine vs {} golden voxels; symmetric difference {sym} ({:.3} %)",
                r.coords.len(),
                gcoords.len(),
                100.0 * frac
            ),
            skipped: false,
        };
        (rw, sym > 0)
    }

    /// The logits on the voxels both sets have, with their sign flips
    /// classified (informational when the sets differ).
    fn logits_row(&self, level: &str, v: &LevelView<'_>, sets_differ: bool) -> Result<Row> {
        let (r, tag) = (v.r, self.tag);
        let want_l = self.golden.f32(&format!("{level}.logits"))?.data;
        let (mut g, mut w) = (Vec::new(), Vec::new());
        for (gi, c) in v.gcoords.iter().enumerate() {
            if let Some(&e) = v.index.get(c) {
                g.push(r.logits[e]);
                w.push(want_l[gi]);
            }
        }
        let mut rw = row(&format!("{level}.logits [{tag}]"), &g, &w);
        let rms = rw.rms;
        let (flips, bins) = flip_bins(g.iter().copied().zip(w.iter().copied()));
        let big = g
            .iter()
            .zip(&w)
            .filter(|(a, b)| (**a > 0.0) != (**b > 0.0) && f64::from(b.abs()) > 1e-2 * rms)
            .count();
        rw.note = format!(
            "{flips} sign flips on {} voxels: |golden| < 1e-5: {}, < 1e-4: {}, < 1e-3: {}, ≥ 1e-3: {}; {big} above 1e-2·RMS",
            g.len(),
            bins[0],
            bins[1],
            bins[2],
            bins[3]
        );
        if sets_differ {
            // Where the UNet's input set differs, its neighbourhoods (and
            // so its outputs near the differences) do too: the sets are
            // the check then, the logits are reported only.
            rw.note += "; informational: the voxel sets differ";
            rw.pass = true;
        } else {
            rw.pass &= big == 0;
        }
        Ok(rw)
    }

    /// The fine TSDF and mesh rows (uncropped only); `sets_differ`: whether
    /// the fine voxel sets differ.
    fn fine_rows(&self, sets_differ: bool, rows: &mut Vec<Row>) -> Result<()> {
        // Fine TSDF: signs on the whole intersection (pos bits), values on the samples.
        let v = self.view(2);
        rows.push(self.tsdf_sign_row(&v));
        rows.push(self.sample_tsdf_row(&v, sets_differ)?);
        rows.push(mesh_row(self.golden, &self.rec.mesh.vertices, self.tag)?);
        Ok(())
    }

    /// The fine TSDF signs against the golden pos bits on the common voxels.
    fn tsdf_sign_row(&self, v: &LevelView<'_>) -> Row {
        let (r, tag) = (v.r, self.tag);
        let (mut common, mut agree) = (0usize, 0usize);
        for (c, &p) in self.gl.coords[2].iter().zip(&self.gl.pos[2]) {
            if let Some(&e) = v.index.get(c) {
                common += 1;
                agree += usize::from((r.logits[e] > 0.0) == p);
            }
        }
        let share = agree as f64 / common.max(1) as f64;
        Row {
            stage: format!("fine.tsdf_sign [{tag}]"),
            max_abs_rel: 1.0 - share,
            mean_abs_rel: 0.0,
            rms: 0.0,
            pass: share >= 0.999,
            note: format!(
                "signs agree on {agree} of {common} common voxels ({:.3} %)",
                100.0 * share
            ),
            skipped: false,
        }
    }

    /// The fine TSDF values at the golden's samples (informational when the
    /// sets differ).
    fn sample_tsdf_row(&self, v: &LevelView<'_>, sets_differ: bool) -> Result<Row> {
        let (r, tag) = (v.r, self.tag);
        let idx = self.golden.int("fused.fine.sample_idx")?.data;
        let want_t = self.golden.f32("fine.sample_tsdf")?.data;
        let (mut got, mut want) = (Vec::new(), Vec::new());
        for (j, &i) in idx.iter().enumerate() {
            if let Some(&e) = self.gl.coords[2]
                .get(i as usize)
                .and_then(|c| v.index.get(c))
            {
                got.push(1.05 * r.logits[e].tanh());
                want.push(want_t[j]);
            }
        }
        let mut rw = row(&format!("fine.sample_tsdf [{tag}]"), &got, &want);
        rw.note = format!("{} of {} samples", got.len(), idx.len());
        if sets_differ {
            rw.note += "; informational: the voxel sets differ (the signs above are the check)";
            rw.pass = true;
        }
        Ok(rw)
    }
}

/// Share of the golden's sampled mesh vertices within 2 mm of an engine vertex.
fn mesh_row(golden: &Golden, mine: &[[f32; 3]], tag: &str) -> Result<Row> {
    let verts = golden.f32("mesh.sample_verts")?.data;
    let n_golden = golden.int("mesh.n_verts")?.data[0];
    // nearest neighbour on a 4 cm voxel hash of our vertices
    let mut hash: std::collections::HashMap<[i64; 3], Vec<[f32; 3]>> =
        std::collections::HashMap::new();
    for v in mine {
        hash.entry(v.map(|x| (x / 0.04).floor() as i64))
            .or_default()
            .push(*v);
    }
    let mut close = 0usize;
    for s in verts.chunks(3) {
        let k = [s[0], s[1], s[2]].map(|x| (x / 0.04).floor() as i64);
        let mut best = f32::INFINITY;
        for dx in -1..=1 {
            for dy in -1..=1 {
                for dz in -1..=1 {
                    for v in hash
                        .get(&[k[0] + dx, k[1] + dy, k[2] + dz])
                        .into_iter()
                        .flatten()
                    {
                        best = best.min(
                            ((v[0] - s[0]).powi(2) + (v[1] - s[1]).powi(2) + (v[2] - s[2]).powi(2))
                                .sqrt(),
                        );
                    }
                }
            }
        }
        close += usize::from(best <= 0.002);
    }
    let frac = close as f64 / (verts.len() / 3).max(1) as f64;
    Ok(Row {
        stage: format!("mesh.verts [{tag}]"),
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
        skipped: false,
    })
}
