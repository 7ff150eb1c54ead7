//! Compiles the C programs of `tests/c` (the smoke test of the API and the
//! streaming example) with the system C compiler (`$CC`, else `cc` or `gcc`
//! on the PATH) against the built shared library and runs them. Prints
//! SKIPPED when there is no compiler or no built library.

use std::path::{Path, PathBuf};
use std::process::Command;

fn compiler() -> Option<String> {
    let candidates = std::env::var("CC")
        .ok()
        .into_iter()
        .chain(["cc".to_string(), "gcc".to_string()]);
    candidates.filter(|c| !c.is_empty()).find(|c| {
        Command::new(c)
            .arg("--version")
            .output()
            .is_ok_and(|o| o.status.success())
    })
}

/// The folder holding `libcvrecon_capi.so` (cargo builds the cdylib next to
/// the test binary's `deps/` folder).
fn library_dir() -> Option<PathBuf> {
    let exe = std::env::current_exe().ok()?;
    let deps = exe.parent()?.to_path_buf();
    let up = deps.parent()?.to_path_buf();
    [deps, up]
        .into_iter()
        .find(|d| d.join("libcvrecon_capi.so").is_file())
}

/// The case-a checkpoint of the shared fixtures, if present.
fn fixture_model() -> Option<PathBuf> {
    let root = Path::new(env!("CARGO_MANIFEST_DIR")).join("../..");
    let shared = cvrecon_engine::golden::shared_dir(&root)?;
    Some(shared.join("fixtures/case-a/model.ckpt")).filter(|p| p.is_file())
}

/// Compiles `tests/c/{name}.c` against the library; None (with SKIPPED
/// printed) when there is no compiler or no built library.
fn compile(name: &str) -> Option<PathBuf> {
    let Some(cc) = compiler() else {
        println!("SKIPPED: no C compiler ($CC, cc, gcc)");
        return None;
    };
    let Some(lib) = library_dir() else {
        println!("SKIPPED: libcvrecon_capi.so not found beside the test binary");
        return None;
    };
    let here = Path::new(env!("CARGO_MANIFEST_DIR"));
    let exe = Path::new(env!("CARGO_TARGET_TMPDIR")).join(format!("cvrecon-{name}"));
    let out = Command::new(&cc)
        .args(["-std=c99", "-Wall", "-Wextra", "-Werror", "-o"])
        .arg(&exe)
        .arg(here.join(format!("tests/c/{name}.c")))
        .arg("-I")
        .arg(here.join("include"))
        .arg("-L")
        .arg(&lib)
        .arg(format!("-Wl,-rpath,{}", lib.display()))
        .args(["-lcvrecon_capi", "-lm"])
        .output()
        .unwrap_or_else(|e| panic!("running {cc}: {e}"));
    assert!(
        out.status.success(),
        "{cc} failed:\n{}",
        String::from_utf8_lossy(&out.stderr)
    );
    Some(exe)
}

#[test]
fn c_smoke_test() {
    let Some(exe) = compile("smoke") else {
        return;
    };
    let model = fixture_model();
    let arg = model
        .as_ref()
        .map_or("-".to_string(), |p| p.display().to_string());
    let t = std::time::Instant::now();
    let run = Command::new(&exe)
        .arg(&arg)
        .output()
        .unwrap_or_else(|e| panic!("running the smoke test: {e}"));
    let stdout = String::from_utf8_lossy(&run.stdout);
    println!("{stdout}({:.1} s)", t.elapsed().as_secs_f64());
    assert!(
        run.status.success() && stdout.contains("PASSED"),
        "smoke.c failed ({:?}):\n{stdout}\n{}",
        run.status,
        String::from_utf8_lossy(&run.stderr)
    );
}

/// `tests/c/stream.c` streams the demo scene (10 frames at 320x256, one
/// tile per fragment, a fragment every 3 keyframes) and writes a mesh.
#[test]
#[ignore = "acceptance run: about 1 min on lavapipe"]
fn c_stream_example_writes_a_mesh() {
    let Some(exe) = compile("stream") else {
        return;
    };
    let dir =
        Path::new(env!("CARGO_TARGET_TMPDIR")).join(format!("c-stream-{}", std::process::id()));
    let scene = cvrecon_demo::render_scene(&cvrecon_demo::DemoOptions {
        frames: 10,
        ..cvrecon_demo::DemoOptions::with_size(320, 256)
    })
    .expect("demo scene");
    cvrecon_demo::write_scene(&dir, &scene).expect("writing the demo scene");
    let ply = dir.join("stream.ply");
    let t = std::time::Instant::now();
    let run = Command::new(&exe)
        .arg(&dir)
        .arg(&ply)
        .args(["-", "1", "3"])
        .output()
        .unwrap_or_else(|e| panic!("running the stream example: {e}"));
    let stdout = String::from_utf8_lossy(&run.stdout);
    println!("{stdout}({:.1} s)", t.elapsed().as_secs_f64());
    assert!(
        run.status.success(),
        "stream.c failed ({:?}):\n{stdout}\n{}",
        run.status,
        String::from_utf8_lossy(&run.stderr)
    );
    let (mesh, _) = cvrecon_engine::mesh::read_ply(&ply).expect("the mesh");
    assert!(!mesh.faces.is_empty());
    // a fragment every 3 keyframes, the last at the flush
    let field = |name: &str| -> usize {
        let rest = stdout.split(&format!("{name} ")).nth(1).unwrap_or("");
        rest.split(',')
            .next()
            .unwrap_or("")
            .trim()
            .parse()
            .unwrap_or(0)
    };
    let kfs = field("keyframes");
    assert!(kfs >= 2, "{stdout}");
    assert_eq!(field("fragments"), kfs.div_ceil(3), "{stdout}");
    let _ = std::fs::remove_dir_all(&dir);
}
