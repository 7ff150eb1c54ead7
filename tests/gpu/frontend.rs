//! Parity of the 2D front end with the goldens of fixtures/case-a
//! (docs/design.md §1, §3): matching features of keyframes 0 and 1, the three
//! pyramid levels of keyframe 0.

use crate::common::*;
use cvrecon_engine::frontend::{FeaturePyramid, MatchingEncoder};
use cvrecon_engine::model::Level;
use cvrecon_engine::vk::StorageMode;
use std::path::Path;

/// Tolerances of the issue: max abs ≤ 5e-2·RMS, mean abs ≤ 5e-3·RMS.
const MAX_TOL: f64 = 5e-2;
const MEAN_TOL: f64 = 5e-3;

pub struct CaseFrame {
    pub rgb: Vec<u8>,
    pub pose: [[f64; 4]; 4],
}

pub fn case_a_k(shared: &Path) -> [[f64; 3]; 3] {
    let v: serde_json::Value =
        serde_json::from_slice(&std::fs::read(shared.join("fixtures/case-a/scene.json")).unwrap())
            .unwrap();
    let mut k = [[0.0; 3]; 3];
    for (r, row) in k.iter_mut().enumerate() {
        for (c, x) in row.iter_mut().enumerate() {
            *x = v["intrinsics"]["K"][r][c].as_f64().unwrap();
        }
    }
    k
}

pub fn case_a_frame(shared: &Path, index: usize) -> CaseFrame {
    let dir = shared.join("fixtures/case-a");
    let v: serde_json::Value =
        serde_json::from_slice(&std::fs::read(dir.join("scene.json")).unwrap()).unwrap();
    let f = &v["frames"][index];
    let img = image::open(dir.join(f["color"].as_str().unwrap()))
        .unwrap()
        .to_rgb8();
    let mut pose = [[0.0; 4]; 4];
    for (r, row) in pose.iter_mut().enumerate() {
        for (c, x) in row.iter_mut().enumerate() {
            *x = f["pose_cam_to_world"][r][c].as_f64().unwrap();
        }
    }
    CaseFrame {
        rgb: img.into_raw(),
        pose,
    }
}

fn parity(storage: StorageMode) {
    let (Some(shared), Some(golden), Some(model)) = (shared(), case_a_golden(), case_a_model())
    else {
        return;
    };
    let gpu = Gpu::with_storage(storage);
    let ctx = &gpu.ctx;
    let keyframes = golden.int("keyframes").unwrap().data;
    let mut enc = MatchingEncoder::new(ctx, model, 480, 640, 2).unwrap();
    for kf in 0..2 {
        let fr = case_a_frame(&shared, keyframes[kf] as usize);
        enc.encode(&fr.rgb, kf as u32).unwrap();
    }
    let all = enc.output().read_f32().unwrap();
    let n = 16 * 60 * 80;
    for kf in 0..2 {
        let want = golden.f32(&format!("matching_feats.kf{kf}")).unwrap().data;
        check_close(
            &format!("[{storage:?}] matching_feats.kf{kf}"),
            &all[kf * n..(kf + 1) * n],
            &want,
            MAX_TOL,
            MEAN_TOL,
        );
    }
    let mut pyr = FeaturePyramid::new(ctx, model, 480, 640).unwrap();
    let fr = case_a_frame(&shared, keyframes[0] as usize);
    pyr.run(&fr.rgb, &fr.pose, &case_a_k(&shared)).unwrap();
    for level in Level::ALL {
        let want = golden
            .f32(&format!("feats2d.{}.kf0", level.name()))
            .unwrap()
            .data;
        let got = pyr.features(level).read_f32().unwrap();
        check_close(
            &format!("[{storage:?}] feats2d.{}.kf0", level.name()),
            &got,
            &want,
            MAX_TOL,
            MEAN_TOL,
        );
    }
}

#[test]
fn frontend_parity_fp16() {
    parity(StorageMode::F16);
}

#[test]
fn frontend_parity_fp32() {
    parity(StorageMode::F32);
}

#[test]
fn frontend_rejects_sizes_not_multiple_of_32() {
    let Some(model) = case_a_model() else { return };
    let gpu = Gpu::new();
    let e = MatchingEncoder::new(&gpu.ctx, model, 480, 630, 1)
        .err()
        .expect("630 is not a multiple of 32");
    assert!(e.to_string().contains("multiples of 32"), "{e}");
    assert!(FeaturePyramid::new(&gpu.ctx, model, 100, 640).is_err());
}

/// Timing of the two stages at 640×480 without validation (run with
/// `cargo test --test gpu frontend_bench -- --ignored --nocapture`).
#[test]
#[ignore]
fn frontend_bench() {
    use cvrecon_engine::vk::{Context, ContextOptions};
    let (Some(shared), Some(model)) = (shared(), case_a_model()) else {
        return;
    };
    let ctx = Context::new(&ContextOptions::from_env()).unwrap();
    let fr = case_a_frame(&shared, 3);
    let mut enc = MatchingEncoder::new(&ctx, model, 480, 640, 1).unwrap();
    let mut pyr = FeaturePyramid::new(&ctx, model, 480, 640).unwrap();
    let k = case_a_k(&shared);
    for (name, flops) in [("matching", enc.flops()), ("pyramid", pyr.flops())] {
        let mut ms = Vec::new();
        let mut nodes = None;
        for _ in 0..5 {
            let t = std::time::Instant::now();
            if name == "matching" {
                enc.encode(&fr.rgb, 0).unwrap();
                nodes = enc.timings().unwrap();
            } else {
                pyr.run(&fr.rgb, &fr.pose, &k).unwrap();
                nodes = pyr.timings().unwrap();
            }
            ms.push(t.elapsed().as_secs_f64() * 1e3);
        }
        ms.sort_by(f64::total_cmp);
        let gpu_ms: f64 = nodes
            .as_ref()
            .map(|n| n.iter().map(|x| x.nanos).sum::<f64>() / 1e6)
            .unwrap_or(0.0);
        println!(
            "{name}: median wall {:.1} ms, gpu {:.1} ms, {:.2} GFLOP, {:.1} GFLOP/s",
            ms[2],
            gpu_ms,
            flops as f64 / 1e9,
            flops as f64 / 1e9 / (gpu_ms / 1e3)
        );
        if let Some(n) = nodes {
            let mut v: Vec<_> = n.into_iter().collect();
            v.sort_by(|a, b| b.nanos.total_cmp(&a.nanos));
            for x in v.iter().take(8) {
                println!("    {:>8.2} ms  {}", x.nanos / 1e6, x.label);
            }
        }
    }
}
