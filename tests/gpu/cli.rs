//! The `cvrecon` binary end to end on the full case-a grid: `cvrecon parity`
//! with the validation layer on must pass every stage (issue 8's
//! acceptance: medium and fine voxel sets within 0.5 %, fine TSDF signs
//! ≥ 99.9 % on the intersection, 99 % of the sampled mesh vertices within
//! 2 mm; dense stages within their tolerances).

use crate::common::shared;
use std::process::Command;

fn parity(extra: &[&str], mode: &str) {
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
    cmd.arg("--validation").args(extra).arg("parity");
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
    for stage in [
        "medium.voxels",
        "fine.voxels",
        "fine.tsdf_sign",
        "mesh.verts",
    ] {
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

/// The level graph ran as several submissions, each within the device
/// policy's budget. A batch of one node cannot be split further and is only
/// reported; a batch of several is held to twice the budget (its nodes were
/// predicted from measurements taken earlier in the same run, and the
/// machine's speed drifts).
fn check_submissions(v: &serde_json::Value) {
    let subs = v["level_submissions"]
        .as_array()
        .expect("level_submissions");
    assert!(!subs.is_empty(), "no level submissions reported");
    for s in subs {
        let budget = s["budget_ms"].as_f64().expect("budget_ms");
        let batches = s["batches"].as_array().expect("batches");
        let ms = |b: &serde_json::Value| b["gpu_ms"].as_f64().or(b["wall_ms"].as_f64());
        let longest = batches.iter().filter_map(ms).fold(0.0, f64::max);
        let single = batches
            .iter()
            .filter(|b| b["nodes"].as_u64() == Some(1))
            .filter_map(ms)
            .fold(0.0, f64::max);
        println!(
            "levels [{}]: {} submissions, longest {longest:.0} ms, longest single node {single:.0} ms, budget {budget:.0} ms",
            s["mode"],
            batches.len()
        );
        assert!(batches.len() > 1, "the levels ran as one submission");
        for b in batches {
            let t = ms(b).expect("batch time");
            if b["nodes"].as_u64() != Some(1) {
                assert!(
                    t <= 2.0 * budget,
                    "batch of {} nodes took {t:.0} ms, budget {budget:.0} ms",
                    b["nodes"]
                );
            }
        }
    }
}

/// Free-running in FP32 storage: the engine prunes by its own logits.
#[test]
fn case_a_parity_full_grid_free_running_fp32() {
    parity(&["--fp32"], "free");
}
