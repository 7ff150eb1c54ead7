//! The `cvrecon` binary end to end on case-a: `cvrecon parity` with the
//! validation layer on must pass every stage.
//!
//! - On one coarse tile (in CI): every dense stage within its tolerance and
//!   the fused samples of the tile, with the level graph in bounded
//!   submissions.
//! - On the full grid (an acceptance run, about 21 min on lavapipe:
//!   `cargo test --test gpu -- --ignored cli::`): issue 8's acceptance,
//!   medium and fine voxel sets within 0.5 %, fine TSDF signs ≥ 99.9 % on
//!   the intersection, 99 % of the sampled mesh vertices within 2 mm.

use crate::common::shared;
use std::process::Command;

/// Runs `cvrecon parity` with `extra` options in `mode`; every row must
/// pass and the rows starting with each of `stages` must be there.
fn parity(extra: &[&str], mode: &str, stages: &[&str]) {
    let Some(shared) = shared() else {
        println!("SKIPPED: ../shared missing");
        return;
    };
    let case = shared.join("fixtures/case-a");
    if !case.join("golden.safetensors").exists() {
        println!("SKIPPED: case-a golden missing");
        return;
    }
    let mut cmd = Command::new(env!("CARGO_BIN_EXE_cvrecon"));
    cmd.arg("--validation").arg("parity").args(extra);
    cmd.arg("--scene").arg(&case);
    cmd.arg("--model").arg(case.join("model.ckpt"));
    cmd.arg("--golden").arg(case.join("golden.safetensors"));
    cmd.args(["--mode", mode, "--json"]);
    let t0 = std::time::Instant::now();
    let out = cmd.output().expect("running cvrecon");
    let stderr = String::from_utf8_lossy(&out.stderr);
    print!("{stderr}");
    let v: serde_json::Value = serde_json::from_slice(&out.stdout)
        .unwrap_or_else(|e| panic!("parity JSON: {e}\n{}", String::from_utf8_lossy(&out.stdout)));
    println!(
        "cvrecon {} parity --mode {mode}: {:.0} s on {} ({} storage)",
        extra.join(" "),
        t0.elapsed().as_secs_f64(),
        v["device"],
        v["storage"]
    );
    let rows = v["rows"].as_array().expect("rows");
    for r in rows {
        println!(
            "{:<34} {:>10.3e} {:>10.3e} {:>5} {}",
            r["stage"].as_str().unwrap_or("?"),
            r["max_abs_rel"].as_f64().unwrap_or(f64::NAN),
            r["mean_abs_rel"].as_f64().unwrap_or(f64::NAN),
            if r["pass"].as_bool() == Some(true) {
                "pass"
            } else {
                "FAIL"
            },
            r["note"].as_str().unwrap_or("")
        );
    }
    for stage in stages {
        assert!(
            rows.iter()
                .any(|r| r["stage"].as_str().is_some_and(|s| s.starts_with(stage))),
            "no `{stage}` row"
        );
    }
    check_submissions(&v);
    assert!(
        out.status.success(),
        "cvrecon parity exited with {}",
        out.status
    );
    assert_eq!(v["pass"].as_bool(), Some(true), "a parity row failed");
}

/// The level graph ran as several submissions planned within the device
/// policy's budget, and none came near the fence timeout (the crash of
/// issue 20: one long submission killed the run).
///
/// Measured times are reported, not held to the budget: a batch's
/// prediction comes from nodes measured earlier in the run, and on a shared
/// machine the same work takes several times longer under load. What is
/// asserted is the plan (every batch of several nodes was predicted within
/// the budget) and the margin to the timeout (a tenth of it).
fn check_submissions(v: &serde_json::Value) {
    let subs = v["level_submissions"]
        .as_array()
        .expect("level_submissions");
    assert!(!subs.is_empty(), "no level submissions reported");
    for s in subs {
        let budget = s["budget_ms"].as_f64().expect("budget_ms");
        let timeout = s["fence_timeout_ms"].as_f64().expect("fence_timeout_ms");
        let batches = s["batches"].as_array().expect("batches");
        let ms = |b: &serde_json::Value| b["gpu_ms"].as_f64().or(b["wall_ms"].as_f64());
        let longest = batches.iter().filter_map(ms).fold(0.0, f64::max);
        // Measured over predicted, for batches predicted at a tenth of the
        // budget or more (tiny predictions make the ratio noise).
        let ratio = batches
            .iter()
            .filter_map(|b| {
                let p = b["predicted_ms"].as_f64().filter(|&p| p >= budget / 10.0)?;
                Some(ms(b)? / p)
            })
            .fold(0.0, f64::max);
        println!(
            "levels [{}]: {} submissions, longest {longest:.0} ms, worst measured / predicted {ratio:.2} (batches predicted ≥ {:.0} ms), budget {budget:.0} ms, fence timeout {timeout:.0} ms",
            s["mode"],
            batches.len(),
            budget / 10.0
        );
        assert!(batches.len() > 1, "the levels ran as one submission");
        for b in batches {
            let n = b["nodes"].as_u64().expect("nodes");
            match b["predicted_ms"].as_f64() {
                Some(p) if n > 1 => assert!(p <= budget, "{n} nodes planned at {p:.0} ms"),
                None if n > 1 => panic!("a batch of {n} nodes had no prediction"),
                _ => {}
            }
        }
        assert!(
            longest <= timeout / 10.0,
            "a submission took {longest:.0} ms, a tenth of the fence timeout is {:.0} ms",
            timeout / 10.0
        );
    }
}

/// Free-running in FP32 storage on the full grid: the engine prunes by its
/// own logits.
#[test]
#[ignore = "acceptance run: about 21 min on lavapipe"]
fn case_a_parity_full_grid_free_running_fp32() {
    parity(
        &["--fp32"],
        "free",
        &[
            "medium.voxels",
            "fine.voxels",
            "fine.tsdf_sign",
            "mesh.verts",
        ],
    );
}

/// Free-running in FP32 storage on the first coarse tile: the dense stages
/// of every keyframe and the tile's fused samples at each level.
#[test]
fn case_a_parity_one_tile_free_running_fp32() {
    parity(
        &["--fp32", "--tiles", "1"],
        "free",
        &[
            "matching_feats",
            "feats2d",
            "cost_volume",
            "rccv.",
            "fused.coarse.sample",
            "fused.medium.sample",
            "fused.fine.sample",
        ],
    );
}
