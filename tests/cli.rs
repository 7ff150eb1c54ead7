//! `cvrecon reconstruct` as a process: bad inputs and a too-small device
//! memory budget give a clear one-line error naming the thing, a non-zero
//! exit, no panic and no output file (partial or not). Everything here fails
//! before the network runs, so it is quick on lavapipe.

use std::path::{Path, PathBuf};
use std::process::Command;

fn temp_dir(tag: &str) -> PathBuf {
    let d = std::env::temp_dir().join(format!("cvrecon-cli-{tag}-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&d);
    std::fs::create_dir_all(&d).unwrap();
    d
}

/// Runs `cvrecon reconstruct ARGS`; returns (exit success, stderr).
fn reconstruct(args: &[&str]) -> (bool, String) {
    let out = Command::new(env!("CARGO_BIN_EXE_cvrecon"))
        .arg("reconstruct")
        .args(args)
        .output()
        .expect("running cvrecon");
    let stderr = String::from_utf8_lossy(&out.stderr).into_owned();
    println!("cvrecon reconstruct {}\n{stderr}", args.join(" "));
    (out.status.success(), stderr)
}

fn files_in(d: &Path) -> Vec<String> {
    let mut v: Vec<String> = std::fs::read_dir(d)
        .unwrap()
        .map(|e| e.unwrap().file_name().to_string_lossy().into_owned())
        .collect();
    v.sort();
    v
}

fn assert_clean_failure(ok: bool, stderr: &str, names: &[&str]) {
    assert!(!ok, "must fail");
    assert!(!stderr.contains("panicked"), "no panic: {stderr}");
    let line = stderr
        .lines()
        .find(|l| l.starts_with("cvrecon: error:"))
        .unwrap_or_else(|| panic!("no error line in: {stderr}"));
    for n in names {
        assert!(line.contains(n), "`{line}` should name `{n}`");
    }
}

#[test]
fn tiny_device_memory_budget_fails_without_output() {
    let d = temp_dir("budget");
    let out = d.join("out.ply");
    let tsdf = d.join("out.safetensors");
    let prev = d.join("previews");
    let (ok, err) = reconstruct(&[
        "-o",
        out.to_str().unwrap(),
        "--tsdf",
        tsdf.to_str().unwrap(),
        "--depth-preview",
        prev.to_str().unwrap(),
        "--max-device-memory",
        "1",
    ]);
    assert_clean_failure(
        ok,
        &err,
        &[
            "budget",
            "device memory: tensor",
            "--max-device-memory 1 MiB",
        ],
    );
    assert_eq!(
        files_in(&d),
        Vec::<String>::new(),
        "no output, no temporary file"
    );
    let _ = std::fs::remove_dir_all(&d);
}

#[test]
fn bad_inputs_are_named() {
    let d = temp_dir("bad");
    let out = d.join("out.ply");
    let o = out.to_str().unwrap();
    let missing = d.join("no-such-scene");
    let garbage = d.join("scene.json");
    std::fs::write(&garbage, "{ not json").unwrap();
    let sub = d.join("sub");
    std::fs::create_dir_all(&sub).unwrap();
    let cases: Vec<(Vec<String>, Vec<String>)> = vec![
        (
            vec![missing.display().to_string(), "-o".into(), o.into()],
            vec![missing.display().to_string()],
        ),
        (
            vec![garbage.display().to_string(), "-o".into(), o.into()],
            vec!["scene.json".into()],
        ),
        (
            vec!["-o".into(), d.join("nope/out.ply").display().to_string()],
            vec!["--output".into(), "nope".into()],
        ),
        (
            vec!["-o".into(), sub.display().to_string()],
            vec!["--output".into(), "folder".into()],
        ),
        (
            vec!["-o".into(), o.into(), "--tsdf".into(), o.into()],
            vec!["--tsdf".into(), "same file".into()],
        ),
        (
            vec![
                "-o".into(),
                o.into(),
                "--depth-preview".into(),
                garbage.display().to_string(),
            ],
            vec!["--depth-preview".into(), "not a folder".into()],
        ),
        (
            vec![
                "-o".into(),
                o.into(),
                "--fragment".into(),
                "2".into(),
                "--fragment-meshes".into(),
                garbage.display().to_string(),
            ],
            vec!["--fragment-meshes".into(), "not a folder".into()],
        ),
        (
            vec!["-o".into(), o.into(), "--fragment".into(), "0".into()],
            vec!["--fragment".into()],
        ),
        (
            vec![
                "-o".into(),
                o.into(),
                "--fragment".into(),
                "1".into(),
                "--window".into(),
                "1".into(),
            ],
            vec!["--window".into(), "at least 2".into()],
        ),
        (
            vec!["-o".into(), o.into(), "--tiles".into(), "0".into()],
            vec!["--tiles".into()],
        ),
        (
            vec![
                "-o".into(),
                o.into(),
                "--json".into(),
                d.join("nope/report.json").display().to_string(),
            ],
            vec!["--json".into(), "nope".into()],
        ),
        (
            vec![
                "-o".into(),
                o.into(),
                "--online".into(),
                "--depth-preview".into(),
                d.join("previews").display().to_string(),
            ],
            vec!["--depth-preview".into(), "--fragment".into()],
        ),
        (
            vec![
                "-o".into(),
                o.into(),
                "--max-device-memory".into(),
                "0".into(),
            ],
            vec!["--max-device-memory".into()],
        ),
    ];
    for (args, names) in &cases {
        let a: Vec<&str> = args.iter().map(String::as_str).collect();
        let n: Vec<&str> = names.iter().map(String::as_str).collect();
        let (ok, err) = reconstruct(&a);
        assert_clean_failure(ok, &err, &n);
        assert!(!out.exists(), "no output for {args:?}");
    }
    // Only the inputs this test made remain.
    assert_eq!(
        files_in(&d),
        vec!["scene.json".to_string(), "sub".to_string()]
    );
    let _ = std::fs::remove_dir_all(&d);
}

/// The success path on a small run (the embedded demo at 320x256, one tile):
/// mesh, sparse TSDF and depth previews are written, complete and readable.
#[test]
fn reconstruct_writes_mesh_tsdf_and_previews() {
    let d = temp_dir("ok");
    let out = d.join("room.ply");
    let tsdf = d.join("fine.safetensors");
    let prev = d.join("previews");
    let res = Command::new(env!("CARGO_BIN_EXE_cvrecon"))
        .args(["reconstruct", "--resize", "320x256", "--tiles", "1", "-o"])
        .arg(&out)
        .arg("--tsdf")
        .arg(&tsdf)
        .arg("--depth-preview")
        .arg(&prev)
        .output()
        .expect("running cvrecon");
    let stdout = String::from_utf8_lossy(&res.stdout).into_owned();
    println!("{stdout}{}", String::from_utf8_lossy(&res.stderr));
    assert!(res.status.success());
    let (mesh, normals) = cvrecon_engine::mesh::read_ply(&out).unwrap();
    assert!(normals.is_some());
    assert!(stdout.contains(&format!("{} triangles", mesh.faces.len())));
    let t = cvrecon_engine::sparse_tsdf::SparseTsdf::read(&tsdf).unwrap();
    assert!(stdout.contains(&format!("fine: {} voxels", t.coords.len())));
    assert_eq!(t.tsdf.len(), t.coords.len());
    assert!(t.tsdf.iter().all(|v| v.abs() <= 1.051));
    assert!((t.voxel_size - 0.04).abs() < 1e-7);
    let kf_line = stdout
        .lines()
        .find(|l| l.starts_with("keyframes:"))
        .unwrap();
    let n_kf: usize = kf_line.split_whitespace().nth(1).unwrap().parse().unwrap();
    let pngs = files_in(&prev);
    assert_eq!(pngs.len(), n_kf, "{pngs:?}");
    for p in &pngs {
        let img = image::open(prev.join(p)).unwrap();
        assert_eq!((img.width(), img.height()), (320 / 8, 256 / 8));
    }
    assert_eq!(
        files_in(&d),
        vec!["fine.safetensors", "previews", "room.ply"],
        "no temporary files"
    );
    let _ = std::fs::remove_dir_all(&d);
}

/// A fence timeout far below any real submission: the run stops with the
/// timeout error (naming what it waited for and the time waited), exits
/// non-zero without a panic or a crash (teardown waits for the device before
/// it frees anything), and leaves no output file.
#[test]
fn fence_timeout_is_a_clean_error() {
    let d = temp_dir("timeout");
    let out = d.join("out.ply");
    let (ok, err) = reconstruct(&[
        "--tiles",
        "1",
        "-o",
        out.to_str().unwrap(),
        "--fence-timeout-ms",
        "1",
    ]);
    assert_clean_failure(ok, &err, &["timed out after", "fence timeout 1 ms"]);
    assert_eq!(files_in(&d), Vec::<String>::new(), "no output file");
    let _ = std::fs::remove_dir_all(&d);
}

/// `--fragment`: the demo (320x256, one tile) streamed through a session,
/// with the JSON report of its keyframes and fragments.
#[test]
#[ignore = "acceptance run: about 2 min on lavapipe"]
fn reconstruct_streams_fragments_with_a_json_report() {
    let d = temp_dir("stream");
    let out = d.join("room.ply");
    let json = d.join("report.json");
    let res = Command::new(env!("CARGO_BIN_EXE_cvrecon"))
        .args([
            "reconstruct",
            "--resize",
            "320x256",
            "--tiles",
            "1",
            "--fragment",
            "3",
            "-o",
        ])
        .arg(&out)
        .arg("--json")
        .arg(&json)
        .output()
        .expect("running cvrecon");
    let stdout = String::from_utf8_lossy(&res.stdout).into_owned();
    println!("{stdout}{}", String::from_utf8_lossy(&res.stderr));
    assert!(res.status.success());
    let (mesh, _) = cvrecon_engine::mesh::read_ply(&out).unwrap();
    assert!(!mesh.faces.is_empty(), "a mesh");
    assert!(stdout.contains("front end"), "per-keyframe latency");
    assert!(stdout.contains("fragment 1:"), "per-fragment latency");
    let r: serde_json::Value = serde_json::from_slice(&std::fs::read(&json).unwrap()).unwrap();
    let kfs = r["keyframes"].as_array().unwrap().len();
    assert_eq!(r["keyframe_front_end_ms"].as_array().unwrap().len(), kfs);
    let frags = r["fragments"].as_array().unwrap();
    assert_eq!(frags.len(), kfs.div_ceil(3));
    assert!(r["peak_device_bytes"].as_u64().unwrap() > 0);
    assert!(r["global_tsdf"]["voxels"].as_u64().unwrap() > 0);
    assert!(r["global_tsdf"]["device_bytes"].as_u64().unwrap() > 0);
    assert!(r["encoded_frames"].as_u64().unwrap() >= kfs as u64);
    let _ = std::fs::remove_dir_all(&d);
}
