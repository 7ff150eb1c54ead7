//! Cost volume (docs/design.md §2): the fused GPU path against its CPU twin on
//! synthetic inputs (awkward sizes, random weights, features and poses,
//! degenerate poses), parity with the case-a goldens, and the benchmark.

use crate::common::*;
use cvrecon_engine::cost_volume::reference::{reference, TwinInputs};
use cvrecon_engine::cost_volume::{
    depth_planes, CostVolume, CostVolumeConfig, CvParams, CvWeights, HIDDEN, MLP_IN, SLOTS,
    SOURCES, TOLERANCE_F16, TOLERANCE_F32,
};
use cvrecon_engine::scene::poses::keyframe_params;
use cvrecon_engine::scene::{Frame, LoadOptions, Scene, SceneFormat};
use cvrecon_engine::vk::{Binding, Context, Graph, StorageMode, Tensor};
use rand::Rng;
use std::path::PathBuf;
use std::sync::Arc;

/// Tolerances of the issue for golden parity: max abs ≤ 5e-2·RMS, mean abs ≤ 5e-3·RMS.
pub const PARITY_MAX: f64 = 5e-2;
pub const PARITY_MEAN: f64 = 5e-3;

/// PyTorch-default-like random MLP weights (U(±1/√in)).
pub fn random_weights(r: &mut impl Rng, channels: usize) -> CvWeights {
    let u = |r: &mut _, n: usize, fan_in: usize| {
        let b = 1.0 / (fan_in as f32).sqrt();
        random_vec(r, n, -b, b)
    };
    CvWeights {
        channels,
        w1: u(r, MLP_IN * HIDDEN, MLP_IN),
        b1: u(r, HIDDEN, MLP_IN),
        w2: u(r, HIDDEN * HIDDEN, HIDDEN),
        b2: u(r, HIDDEN, HIDDEN),
        w3: u(r, HIDDEN * channels, HIDDEN),
        b3: u(r, channels, HIDDEN),
    }
}

/// Camera-to-world: rotation about z by `yaw`, then about x by `pitch`
/// (degrees), camera looking roughly along world +y, at `t`.
fn pose(t: [f64; 3], yaw: f64, pitch: f64) -> [[f64; 4]; 4] {
    let (cy, sy) = (yaw.to_radians().cos(), yaw.to_radians().sin());
    let (cp, sp) = (pitch.to_radians().cos(), pitch.to_radians().sin());
    // Base: camera z (forward) = world y, camera x = world x, camera y = −world z.
    let base = [[1.0, 0.0, 0.0], [0.0, 0.0, 1.0], [0.0, -1.0, 0.0]];
    let rz = [[cy, -sy, 0.0], [sy, cy, 0.0], [0.0, 0.0, 1.0]];
    let rx = [[1.0, 0.0, 0.0], [0.0, cp, -sp], [0.0, sp, cp]];
    let mul = |a: [[f64; 3]; 3], b: [[f64; 3]; 3]| {
        let mut m = [[0.0; 3]; 3];
        for i in 0..3 {
            for j in 0..3 {
                m[i][j] = (0..3).map(|k| a[i][k] * b[k][j]).sum();
            }
        }
        m
    };
    let r = mul(rz, mul(rx, base));
    let mut p = [[0.0; 4]; 4];
    for i in 0..3 {
        p[i][..3].copy_from_slice(&r[i]);
        p[i][3] = t[i];
    }
    p[3][3] = 1.0;
    p
}

/// A synthetic scene of the given poses (only poses and intrinsics matter).
fn synthetic_scene(h: usize, w: usize, poses: &[[[f64; 4]; 4]]) -> Scene {
    let (iw, ih) = (8 * w, 8 * h);
    let f = 0.9 * iw as f32;
    Scene {
        name: "synthetic".into(),
        root: PathBuf::from("synthetic"),
        format: SceneFormat::Json,
        width: iw as u32,
        height: ih as u32,
        source_size: (iw as u32, ih as u32),
        intrinsics: [
            [f, 0.0, iw as f32 / 2.0 - 0.5],
            [0.0, f, ih as f32 / 2.0 - 0.5],
            [0.0, 0.0, 1.0],
        ],
        depth_scale: None,
        frames: poses
            .iter()
            .enumerate()
            .map(|(i, p)| Frame {
                index: i,
                id: format!("{i}"),
                color_path: PathBuf::new(),
                depth_path: None,
                pose: *p,
            })
            .collect(),
    }
}

/// Runs the GPU cost volume once.
pub fn run_gpu(
    ctx: &Arc<Context>,
    cfg: CostVolumeConfig,
    weights: &CvWeights,
    features: &Tensor,
    params: &CvParams,
) -> Vec<f32> {
    let cv = CostVolume::new(ctx, cfg, weights).unwrap();
    let out = Tensor::activation(
        ctx,
        "cv.out",
        &[weights.channels, cfg.depth_planes, cfg.h, cfg.w],
    )
    .unwrap();
    let mut g = Graph::new("cost_volume");
    cv.record(&mut g, features, Binding::from(&out)).unwrap();
    let mut cg = g.compile(ctx).unwrap();
    cv.set_params(params).unwrap();
    cg.run().unwrap();
    out.read_f32().unwrap()
}

struct Synthetic {
    h: usize,
    w: usize,
    d: usize,
    frames: usize,
    /// Feature buffer `[frames, 16, h, w]`, as stored (rounded in FP16 mode).
    features: Vec<f32>,
    slots: [u32; SLOTS],
    poses: [[[f64; 4]; 4]; SLOTS],
    scene: Scene,
}

fn synthetic(
    r: &mut impl Rng,
    h: usize,
    w: usize,
    d: usize,
    src_poses: [[[f64; 4]; 4]; SOURCES],
) -> Synthetic {
    let frames = 10;
    let features = random_vec(r, frames * 16 * h * w, -1.5, 1.5);
    let slots = [7, 2, 5, 2, 9, 0, 3, 8];
    let kf = pose([0.3, -0.2, 1.4], 20.0, -15.0);
    let mut poses = [kf; SLOTS];
    poses[1..].copy_from_slice(&src_poses);
    let scene = synthetic_scene(h, w, &poses);
    Synthetic {
        h,
        w,
        d,
        frames,
        features,
        slots,
        poses,
        scene,
    }
}

fn params_of(s: &Synthetic) -> CvParams {
    let sources: [usize; SOURCES] = std::array::from_fn(|k| k + 1);
    let kp = keyframe_params(&s.scene, 0, Some(&sources)).unwrap();
    CvParams::from_keyframe(&kp, s.slots, &depth_planes(s.d, 0.25, 5.0)).unwrap()
}

fn twin_of(s: &Synthetic, wts: &CvWeights, stored: &[f32]) -> Vec<f32> {
    let n = 16 * s.h * s.w;
    let feats: [&[f32]; SLOTS] =
        std::array::from_fn(|i| &stored[s.slots[i] as usize * n..(s.slots[i] as usize + 1) * n]);
    let depths = depth_planes(s.d, 0.25, 5.0);
    reference(
        wts,
        &TwinInputs {
            h: s.h,
            w: s.w,
            features: feats,
            poses: s.poses,
            intrinsics: s.scene.intrinsics,
            depths: &depths,
            invalid: false,
        },
    )
}

fn tolerance(storage: StorageMode) -> (f64, f64) {
    match storage {
        StorageMode::F16 => TOLERANCE_F16,
        StorageMode::F32 => TOLERANCE_F32,
    }
}

fn nearby_sources() -> [[[f64; 4]; 4]; SOURCES] {
    [
        pose([0.45, -0.2, 1.4], 17.0, -15.0),
        pose([0.2, -0.3, 1.45], 24.0, -12.0),
        pose([0.3, -0.05, 1.3], 20.0, -20.0),
        pose([0.1, -0.2, 1.5], 28.0, -15.0),
        pose([0.3, -0.2, 1.4], 20.0, -15.0), // identical to the keyframe
        pose([0.6, -0.4, 1.2], 10.0, -8.0),
        pose([0.25, -0.1, 1.6], 22.0, -25.0),
    ]
}

fn twin_case(storage: StorageMode, h: usize, w: usize, d: usize, c: usize, seed: u64) {
    let gpu = Gpu::with_storage(storage);
    twin_on(&gpu.ctx, storage, h, w, d, c, seed);
}

fn twin_on(
    ctx: &Arc<Context>,
    storage: StorageMode,
    h: usize,
    w: usize,
    d: usize,
    c: usize,
    seed: u64,
) {
    let mut r = rng(seed);
    let s = synthetic(&mut r, h, w, d, nearby_sources());
    let wts = random_weights(&mut r, c);
    let feat_t = Tensor::activation(ctx, "features", &[s.frames, 16, h, w]).unwrap();
    feat_t.write_f32(&s.features).unwrap();
    let stored = feat_t.read_f32().unwrap();
    let cfg = CostVolumeConfig {
        h,
        w,
        depth_planes: d,
        frames: s.frames,
    };
    let got = run_gpu(ctx, cfg, &wts, &feat_t, &params_of(&s));
    let want = twin_of(&s, &wts, &stored);
    assert!(got.iter().all(|v| v.is_finite()), "non-finite cost volume");
    let (mx, mn) = tolerance(storage);
    check_close(
        &format!("cost volume [{storage:?}] {h}x{w} D={d} C={c} vs twin"),
        &got,
        &want,
        mx,
        mn,
    );
}

#[test]
fn cost_volume_twin_48x64_fp16() {
    twin_case(StorageMode::F16, 48, 64, 8, 1, 11);
}

/// The fallback without shaderInt64 (two 128-bit shared accesses per 16 values).
#[test]
fn cost_volume_twin_without_int64_fp16() {
    let mut opts = options(StorageMode::F16);
    opts.mask.push(cvrecon_engine::vk::Feature::ShaderInt64);
    let ctx = Context::new(&opts).unwrap();
    let log = ctx.validation_log();
    twin_on(&ctx, StorageMode::F16, 24, 40, 8, 2, 15);
    let msgs = log.take();
    assert!(msgs.is_empty(), "validation: {msgs:?}");
}

#[test]
fn cost_volume_twin_48x64_fp32() {
    twin_case(StorageMode::F32, 48, 64, 8, 1, 12);
}

#[test]
fn cost_volume_twin_60x80_c7_fp16() {
    twin_case(StorageMode::F16, 60, 80, 8, 7, 13);
}

#[test]
fn cost_volume_twin_odd_size_c3_fp32() {
    // Neither dimension a multiple of 8; D = 16; 3 channels.
    twin_case(StorageMode::F32, 13, 21, 16, 3, 14);
}

/// Sources identical to the keyframe, behind it (turned around), and one
/// whose centre lies on a plane point: finite output that matches the twin.
#[test]
fn cost_volume_degenerate_poses() {
    let storage = StorageMode::F32;
    let gpu = Gpu::with_storage(storage);
    let ctx = &gpu.ctx;
    let mut r = rng(21);
    let kf = pose([0.3, -0.2, 1.4], 20.0, -15.0);
    // A point on plane 0 of the centre pixel, 0.25 m in front of the keyframe.
    let on_plane = {
        let fwd = [kf[0][2], kf[1][2], kf[2][2]];
        let d0 = 0.25;
        pose(
            [0.3 + d0 * fwd[0], -0.2 + d0 * fwd[1], 1.4 + d0 * fwd[2]],
            20.0,
            -15.0,
        )
    };
    let srcs = [
        kf,
        kf,
        pose([0.3, -0.2, 1.4], 200.0, -15.0), // turned around: every point behind it
        pose([0.3, 0.5, 1.4], 20.0, -15.0),   // 0.7 m ahead: near planes behind it
        on_plane,
        pose([0.3, -0.2, 1.4], 20.0, 75.0), // looking up, grazing
        kf,
    ];
    let s = synthetic(&mut r, 24, 32, 8, srcs);
    let wts = random_weights(&mut r, 2);
    let feat_t = Tensor::activation(ctx, "features", &[s.frames, 16, s.h, s.w]).unwrap();
    feat_t.write_f32(&s.features).unwrap();
    let stored = feat_t.read_f32().unwrap();
    let cfg = CostVolumeConfig {
        h: s.h,
        w: s.w,
        depth_planes: s.d,
        frames: s.frames,
    };
    let got = run_gpu(ctx, cfg, &wts, &feat_t, &params_of(&s));
    assert!(
        got.iter().all(|v| v.is_finite()),
        "non-finite output for degenerate poses"
    );
    let want = twin_of(&s, &wts, &stored);
    assert!(want.iter().all(|v| v.is_finite()), "twin non-finite");
    let (mx, mn) = tolerance(storage);
    check_close(
        "cost volume, degenerate poses, vs twin",
        &got,
        &want,
        mx,
        mn,
    );
}

#[test]
fn cost_volume_invalid_keyframe_is_zero_and_errors_are_typed() {
    let gpu = Gpu::new();
    let ctx = &gpu.ctx;
    let mut r = rng(31);
    let s = synthetic(&mut r, 16, 24, 8, nearby_sources());
    let wts = random_weights(&mut r, 1);
    let feat_t = Tensor::activation(ctx, "features", &[s.frames, 16, s.h, s.w]).unwrap();
    feat_t.write_f32(&s.features).unwrap();
    let cfg = CostVolumeConfig {
        h: s.h,
        w: s.w,
        depth_planes: s.d,
        frames: s.frames,
    };
    let mut p = params_of(&s);
    p.flags[0] = 1;
    let got = run_gpu(ctx, cfg, &wts, &feat_t, &p);
    assert!(
        got.iter().all(|v| *v == 0.0),
        "invalid keyframe must give a zero volume"
    );
    // D not a multiple of 8, too many channels, bad frame slot, NaN pose.
    assert!(CostVolume::new(
        ctx,
        CostVolumeConfig {
            depth_planes: 12,
            ..cfg
        },
        &wts
    )
    .is_err());
    let mut w9 = random_weights(&mut r, 1);
    w9.channels = 9;
    assert!(CostVolume::new(ctx, cfg, &w9).is_err());
    let cv = CostVolume::new(ctx, cfg, &wts).unwrap();
    let mut bad = params_of(&s);
    bad.frames[3] = 10;
    assert!(cv.set_params(&bad).is_err());
    let mut nan = params_of(&s);
    nan.proj[4][1] = f32::NAN;
    assert!(cv.set_params(&nan).is_err());
    let small = Tensor::activation(ctx, "small", &[4]).unwrap();
    let mut g = Graph::new("bad");
    assert!(cv.record(&mut g, &feat_t, Binding::from(&small)).is_err());
}

/// The scene, sources and feature slots of golden keyframe `kf`.
pub struct CaseKeyframe {
    pub frame: usize,
    pub sources: [usize; SOURCES],
}

pub fn case_a_keyframe(kf: usize) -> Option<CaseKeyframe> {
    let g = case_a_golden()?;
    let keyframes = g.int("keyframes").unwrap().data;
    let sources = g.int("sources").unwrap().data;
    Some(CaseKeyframe {
        frame: keyframes[kf] as usize,
        sources: std::array::from_fn(|k| sources[kf * SOURCES + k] as usize),
    })
}

pub fn case_a_scene() -> Option<Scene> {
    let dir = shared()?.join("fixtures/case-a");
    Some(Scene::load(&dir.join("scene.json"), &LoadOptions::default()).unwrap())
}

/// The golden cost volume of keyframe `kf` from the engine's own matching
/// features: `features` is `[frames, 16, 60, 80]` and `slot(frame)` says
/// where each scene frame is in it. Returns (got, want).
pub fn case_a_cost_volume(
    ctx: &Arc<Context>,
    model: &cvrecon_engine::model::HostModel,
    scene: &Scene,
    kf: usize,
    features: &Tensor,
    slot: &dyn Fn(usize) -> u32,
) -> (Vec<f32>, Vec<f32>) {
    let g = case_a_golden().unwrap();
    let k = case_a_keyframe(kf).unwrap();
    let cfg = model.config();
    let kp = keyframe_params(scene, k.frame, Some(&k.sources)).unwrap();
    let mut slots = [slot(k.frame); SLOTS];
    for (i, s) in k.sources.iter().enumerate() {
        slots[i + 1] = slot(*s);
    }
    let depths = depth_planes(cfg.depth_planes, cfg.depth_range[0], cfg.depth_range[1]);
    let p = CvParams::from_keyframe(&kp, slots, &depths).unwrap();
    let wts = CvWeights::from_model(model).unwrap();
    let ccfg = CostVolumeConfig {
        h: 60,
        w: 80,
        depth_planes: cfg.depth_planes,
        frames: features.shape()[0],
    };
    let got = run_gpu(ctx, ccfg, &wts, features, &p);
    let want = g.f32(&format!("cost_volume.kf{kf}")).unwrap().data;
    (got, want)
}

fn parity(storage: StorageMode) {
    let (Some(shared), Some(_golden), Some(model), Some(scene)) =
        (shared(), case_a_golden(), case_a_model(), case_a_scene())
    else {
        println!("SKIPPED cost volume parity: no case-a fixtures");
        return;
    };
    let gpu = Gpu::with_storage(storage);
    let ctx = &gpu.ctx;
    // Every frame that kf0 and kf1 use, encoded once into its own slot.
    let mut frames: Vec<usize> = Vec::new();
    for kf in 0..2 {
        let k = case_a_keyframe(kf).unwrap();
        frames.push(k.frame);
        frames.extend(k.sources);
    }
    frames.sort_unstable();
    frames.dedup();
    let mut enc =
        cvrecon_engine::frontend::MatchingEncoder::new(ctx, model, 480, 640, frames.len()).unwrap();
    for (slot, &f) in frames.iter().enumerate() {
        let fr = crate::frontend::case_a_frame(&shared, f);
        enc.encode(&fr.rgb, slot as u32).unwrap();
    }
    let slot = |f: usize| frames.iter().position(|&x| x == f).unwrap() as u32;
    for kf in 0..2 {
        let (got, want) = case_a_cost_volume(ctx, model, &scene, kf, enc.output(), &slot);
        check_close(
            &format!("[{storage:?}] cost_volume.kf{kf} (engine matching features)"),
            &got,
            &want,
            PARITY_MAX,
            PARITY_MEAN,
        );
    }
}

#[test]
fn cost_volume_parity_fp16() {
    parity(StorageMode::F16);
}

#[test]
fn cost_volume_parity_fp32() {
    parity(StorageMode::F32);
}

/// Timed submits per benchmark (`CVRECON_BENCH_RUNS`, default 5).
pub fn bench_runs() -> usize {
    std::env::var("CVRECON_BENCH_RUNS")
        .ok()
        .and_then(|v| v.parse().ok())
        .unwrap_or(5)
}

/// ms per keyframe at 640×480 (CV 60×80) for 32×1 (case-a weights, or
/// random) and 64×7 (random weights), GFLOP/s by BASELINES.md §3, and the
/// ratio to PyTorch CPU (1649 / 3158 ms).
#[test]
#[ignore]
fn cv_bench() {
    let gpu = Gpu::new();
    let ctx = &gpu.ctx;
    let mut r = rng(41);
    for (d, c, torch_ms) in [(32usize, 1usize, 1649.1f64), (64, 7, 3157.9)] {
        let wts = match case_a_model() {
            Some(m) if d == 32 => CvWeights::from_model(m).unwrap(),
            _ => random_weights(&mut r, c),
        };
        let s = synthetic(&mut r, 60, 80, d, nearby_sources());
        let feat_t = Tensor::activation(ctx, "features", &[s.frames, 16, 60, 80]).unwrap();
        feat_t.write_f32(&s.features).unwrap();
        let cfg = CostVolumeConfig {
            h: 60,
            w: 80,
            depth_planes: d,
            frames: s.frames,
        };
        let cv = CostVolume::new(ctx, cfg, &wts).unwrap();
        let out = Tensor::activation(ctx, "cv.out", &[c, d, 60, 80]).unwrap();
        let mut g = Graph::new("cost_volume");
        cv.record(&mut g, &feat_t, Binding::from(&out)).unwrap();
        let mut cg = g.compile(ctx).unwrap();
        cv.set_params(&params_of(&s)).unwrap();
        let t0 = std::time::Instant::now();
        cg.run().unwrap(); // first submit compiles the shaders (llvmpipe JIT)
        println!(
            "cv_bench D={d} C={c}: first submit {:.2} s",
            t0.elapsed().as_secs_f64()
        );
        let mut times = Vec::new();
        let mut nodes = String::new();
        for _ in 0..bench_runs() {
            cg.run().unwrap();
            if let Some(t) = cg.timings().unwrap() {
                nodes = t
                    .iter()
                    .map(|n| format!("{} {:.1}", n.label, n.nanos / 1e6))
                    .collect::<Vec<_>>()
                    .join(", ");
                times.push(t.iter().map(|n| n.nanos).sum::<f64>() / 1e6);
            }
        }
        times.sort_by(f64::total_cmp);
        let (best, median) = (times[0], times[times.len() / 2]);
        let gflop = cv.flops() as f64 / 1e9;
        println!(
            "cv_bench D={d} C={c}: best {best:.1} ms, median {median:.1} ms per keyframe, {gflop:.2} GFLOP, {:.1} GFLOP/s, {:.2}x PyTorch CPU ({torch_ms} ms) [ms: {nodes}]",
            gflop / (best / 1e3),
            torch_ms / best
        );
    }
}

/// A converted model with the config of `base` but D planes and C channels,
/// every tensor random U(±1/√rows) (for the 64×7 benchmarks).
pub fn random_model(
    base: &cvrecon_engine::model::HostModel,
    d: usize,
    c: usize,
    r: &mut impl Rng,
) -> cvrecon_engine::model::HostModel {
    use cvrecon_engine::model::{expected_tensors, HostModel, HostTensor};
    let mut cfg = base.config().clone();
    cfg.depth_planes = d;
    cfg.cv_channels = c;
    let tensors = expected_tensors(&cfg)
        .into_iter()
        .map(|s| {
            let b = 1.0 / (s.shape[0].max(1) as f32).sqrt();
            let t = HostTensor {
                shape: s.shape.clone(),
                data: random_vec(r, s.numel(), -b, b),
                kind: s.kind,
            };
            (s.name, t)
        })
        .collect();
    HostModel::new(cfg, tensors).unwrap()
}

/// RCCV, 3 levels, ms per keyframe at 640×480 for 32×1 (case-a weights) and
/// 64×7 (random weights), GFLOP/s by BASELINES.md §4, the ratio to PyTorch
/// CPU (167.6 / 501.2 ms), and device bytes per keyframe and level.
#[test]
#[ignore]
fn rccv_bench() {
    use cvrecon_engine::model::Level;
    use cvrecon_engine::rccv::RccvStage;
    let Some(base) = case_a_model() else {
        println!("SKIPPED rccv_bench: no case-a model");
        return;
    };
    let gpu = Gpu::new();
    let ctx = &gpu.ctx;
    let mut r = rng(51);
    const SIZES: [(usize, usize); 3] = [(30, 40), (60, 80), (120, 160)];
    for (d, c, torch_ms) in [(32usize, 1usize, 167.6f64), (64, 7, 501.2)] {
        let model = if d == 32 {
            base.clone()
        } else {
            random_model(base, d, c, &mut r)
        };
        let cv_t = Tensor::activation(ctx, "cv", &[c, d, 60, 80]).unwrap();
        cv_t.write_f32(&random_vec(&mut r, c * d * 4800, -0.3, 0.3))
            .unwrap();
        let feats: Vec<Tensor> = Level::ALL
            .iter()
            .zip(SIZES)
            .map(|(l, (h, w))| {
                let cha = model.config().cha(*l);
                let t = Tensor::activation(ctx, l.name(), &[cha, h, w]).unwrap();
                t.write_f32(&random_vec(&mut r, cha * h * w, -1.0, 1.0))
                    .unwrap();
                t
            })
            .collect();
        let stage = RccvStage::new(ctx, &model, 2, (60, 80), SIZES).unwrap();
        stage.set_slot(1).unwrap();
        let mut g = Graph::new("rccv");
        stage
            .record(&mut g, &cv_t, [&feats[0], &feats[1], &feats[2]])
            .unwrap();
        let mut cg = g.compile(ctx).unwrap();
        let t0 = std::time::Instant::now();
        cg.run().unwrap();
        println!(
            "rccv_bench D={d} C={c}: first submit {:.2} s",
            t0.elapsed().as_secs_f64()
        );
        let mut times = Vec::new();
        let mut nodes = String::new();
        for _ in 0..bench_runs() {
            cg.run().unwrap();
            if let Some(t) = cg.timings().unwrap() {
                nodes = t
                    .iter()
                    .map(|n| format!("{} {:.1}", n.label, n.nanos / 1e6))
                    .collect::<Vec<_>>()
                    .join(", ");
                times.push(t.iter().map(|n| n.nanos).sum::<f64>() / 1e6);
            }
        }
        times.sort_by(f64::total_cmp);
        let (best, median) = (times[0], times[times.len() / 2]);
        let gflop = stage.flops() as f64 / 1e9;
        println!(
            "rccv_bench D={d} C={c}: best {best:.1} ms, median {median:.1} ms per keyframe, {gflop:.2} GFLOP, {:.1} GFLOP/s, {:.2}x PyTorch CPU ({torch_ms} ms) [ms: {nodes}]",
            gflop / (best / 1e3),
            torch_ms / best
        );
        for l in Level::ALL {
            let (rb, cb) = stage.bytes_per_keyframe(l);
            println!(
                "rccv_bench D={d} C={c} {}: {rb} B ray + {cb} B ctx per keyframe",
                l.name()
            );
        }
    }
}
