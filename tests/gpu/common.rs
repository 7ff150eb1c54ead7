//! Test harness: every GPU test runs on a context with the validation layer
//! (and synchronization validation) on; any message fails the test.
#![allow(dead_code)]

use cvrecon_engine::vk::{Context, ContextOptions, StorageMode, ValidationLog};
use rand::{Rng, SeedableRng};
use std::sync::Arc;

pub struct Gpu {
    pub ctx: Arc<Context>,
    log: Arc<ValidationLog>,
}

pub fn options(storage: StorageMode) -> ContextOptions {
    let mut o = ContextOptions::from_env();
    o.validation = true;
    o.sync_validation = true;
    o.storage = storage;
    o
}

impl Gpu {
    pub fn new() -> Gpu {
        Self::with_storage(StorageMode::F16)
    }

    pub fn with_storage(storage: StorageMode) -> Gpu {
        Self::with_options(&options(storage))
    }

    /// A context whose descriptors cover at most `limit` bytes, so that row
    /// tensors above it are column-blocked (`Tensor::rows`) on small inputs.
    pub fn with_binding_limit(storage: StorageMode, limit: u64) -> Gpu {
        let mut o = options(storage);
        o.binding_limit = Some(limit);
        Self::with_options(&o)
    }

    /// A context whose 1-D kernels run in workgroups of 128 invocations
    /// (the size the plan takes on devices with smaller workgroups).
    pub fn with_workgroup_128(storage: StorageMode) -> Gpu {
        let mut o = options(storage);
        o.kernels.workgroup = Some(128);
        Self::with_options(&o)
    }

    /// A context under a device profile (`android-baseline`, `no-subgroups`).
    pub fn with_profile(storage: StorageMode, profile: &str) -> Gpu {
        let mut o = options(storage);
        o.profile = Some(profile.into());
        Self::with_options(&o)
    }

    pub fn with_options(o: &ContextOptions) -> Gpu {
        let ctx = match Context::new(o) {
            Ok(c) => c,
            Err(e) => panic!("creating the test context: {e}"),
        };
        let log = ctx.validation_log();
        Gpu { ctx, log }
    }
}

impl Drop for Gpu {
    fn drop(&mut self) {
        let msgs = self.log.take();
        if !msgs.is_empty() && !std::thread::panicking() {
            panic!("{} validation message(s):\n{}", msgs.len(), msgs.join("\n"));
        }
    }
}

pub fn rng(seed: u64) -> rand::rngs::StdRng {
    rand::rngs::StdRng::seed_from_u64(seed)
}

pub fn random_vec(rng: &mut impl Rng, n: usize, lo: f32, hi: f32) -> Vec<f32> {
    (0..n).map(|_| rng.random_range(lo..hi)).collect()
}

/// Asserts relative errors and prints them (the figures go in closing notes).
pub fn check_close(what: &str, got: &[f32], want: &[f32], max_tol: f64, mean_tol: f64) {
    let (max, mean) = cvrecon_engine::ops::rel_error(got, want);
    println!("{what}: max abs / rms = {max:.3e}, mean abs / rms = {mean:.3e} (tol {max_tol:.1e} / {mean_tol:.1e}, n = {})", want.len());
    assert!(
        max <= max_tol && mean <= mean_tol,
        "{what}: max {max:.3e} (tol {max_tol:.1e}), mean {mean:.3e} (tol {mean_tol:.1e})"
    );
}

/// The shared fixtures folder (`$CVRECON_SHARED` or `../shared`), or None
/// (the caller prints that it skips).
pub fn shared() -> Option<std::path::PathBuf> {
    let d = cvrecon_engine::golden::shared_dir(std::path::Path::new(env!("CARGO_MANIFEST_DIR")));
    if d.is_none() {
        println!("SKIPPED: no shared fixtures folder (set CVRECON_SHARED)");
    }
    d
}

/// `fixtures/case-a/golden.safetensors`, loaded once per test binary.
pub fn case_a_golden() -> Option<&'static cvrecon_engine::golden::Golden> {
    static G: std::sync::OnceLock<Option<cvrecon_engine::golden::Golden>> =
        std::sync::OnceLock::new();
    G.get_or_init(|| {
        let p = shared()?.join("fixtures/case-a/golden.safetensors");
        Some(cvrecon_engine::golden::Golden::open(p).expect("golden.safetensors"))
    })
    .as_ref()
}

/// The case-a checkpoint converted in memory (values kept in f32; the
/// engine rounds to its storage dtype at upload). Converted once per binary.
pub fn case_a_model() -> Option<&'static cvrecon_engine::model::HostModel> {
    static M: std::sync::OnceLock<Option<cvrecon_engine::model::HostModel>> =
        std::sync::OnceLock::new();
    M.get_or_init(|| {
        let p = shared()?.join("fixtures/case-a/model.ckpt");
        let ckpt = cvrecon_tools::Checkpoint::open(&p).expect("open model.ckpt");
        let conv = cvrecon_tools::convert(&ckpt, cvrecon_engine::model::StorageDtype::F32)
            .expect("convert model.ckpt");
        Some(conv.model)
    })
    .as_ref()
}

/// The embedded demo room, 10 frames at 320×256 (1 tile's worth), written
/// into `dir` and loaded back as a scene (the end-to-end tests' input).
pub fn demo_scene_320x256(dir: &std::path::Path) -> cvrecon_engine::scene::Scene {
    use cvrecon_demo::{self as demo, DemoOptions};
    let demo_scene = demo::render_scene(&DemoOptions {
        frames: 10,
        ..DemoOptions::with_size(320, 256)
    })
    .unwrap();
    let json = demo::write_scene(dir, &demo_scene).unwrap();
    let opts = cvrecon_engine::scene::LoadOptions::default();
    cvrecon_engine::scene::Scene::load(&json, &opts).unwrap()
}

/// Vertices some face uses.
pub fn used_vertices(m: &cvrecon_engine::mesh::Mesh) -> usize {
    let set: std::collections::HashSet<u32> = m.faces.iter().flatten().copied().collect();
    set.len()
}

/// The same triangles (by centroid, within `tol` m) on as many used
/// vertices (a welded mesh keeps only those).
pub fn same_surface(
    what: &str,
    got: &cvrecon_engine::mesh::Mesh,
    want: &cvrecon_engine::mesh::Mesh,
    tol: f32,
) {
    let used = used_vertices(want);
    println!(
        "{what}: {} / {used} used vertices, {} / {} faces",
        got.vertices.len(),
        got.faces.len(),
        want.faces.len()
    );
    assert_eq!(got.faces.len(), want.faces.len(), "{what}: faces");
    assert_eq!(
        used_vertices(got),
        got.vertices.len(),
        "{what}: unused vertices"
    );
    assert_eq!(got.vertices.len(), used, "{what}: vertices");
    let centroid = |m: &cvrecon_engine::mesh::Mesh, f: &[u32; 3]| {
        [0, 1, 2].map(|a| f.iter().map(|&v| m.vertices[v as usize][a]).sum::<f32>() / 3.0)
    };
    let cell = |p: [f32; 3]| p.map(|v| (v / tol).floor() as i64);
    let mut at: std::collections::HashMap<[i64; 3], Vec<[f32; 3]>> =
        std::collections::HashMap::new();
    for f in &want.faces {
        let c = centroid(want, f);
        at.entry(cell(c)).or_default().push(c);
    }
    let mut worst = 0f32;
    for f in &got.faces {
        let c = centroid(got, f);
        let k = cell(c);
        let mut best = f32::INFINITY;
        for d in 0..27 {
            let n = [k[0] + d % 3 - 1, k[1] + (d / 3) % 3 - 1, k[2] + d / 9 - 1];
            for w in at.get(&n).into_iter().flatten() {
                let e = (0..3).map(|a| (w[a] - c[a]).abs()).fold(0f32, f32::max);
                best = best.min(e);
            }
        }
        assert!(best <= tol, "{what}: no triangle near {c:?} ({best})");
        worst = worst.max(best);
    }
    println!("{what}: worst centroid difference {worst:.2e} m");
}

/// The CPU twin's mesh with its values rounded as the GPU's storage mode
/// stores them for meshing.
pub fn twin_mesh(
    cpu: &cvrecon_engine::fragment::GlobalTsdf,
    storage: StorageMode,
) -> cvrecon_engine::mesh::Mesh {
    let mut s = cpu.to_sparse();
    if storage == StorageMode::F16 {
        for t in &mut s.tsdf {
            *t = half::f16::from_f32(*t).to_f32();
        }
    }
    cvrecon_engine::fragment::GlobalTsdf::from_sparse(&s)
        .mesh_cpu()
        .unwrap()
}
