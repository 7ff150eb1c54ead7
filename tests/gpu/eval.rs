//! Evaluation: the depth renderer and TSDF fusion ops against their CPU
//! twins, and the acceptance tests of `cvrecon eval` (issue 19).

use crate::common::*;
use cvrecon_engine::eval::render::{self, DepthRenderer};
use cvrecon_engine::eval::Camera;
use cvrecon_engine::mesh::Mesh;
use rand::Rng;

fn look_at(centre: [f64; 3], target: [f64; 3]) -> [[f64; 4]; 4] {
    let f = {
        let d = [0, 1, 2].map(|i| target[i] - centre[i]);
        let n = (d[0] * d[0] + d[1] * d[1] + d[2] * d[2]).sqrt();
        d.map(|v| v / n)
    };
    let up = [0.0, 0.0, 1.0];
    let cross = |a: [f64; 3], b: [f64; 3]| {
        [
            a[1] * b[2] - a[2] * b[1],
            a[2] * b[0] - a[0] * b[2],
            a[0] * b[1] - a[1] * b[0],
        ]
    };
    let r = cross(f, up);
    let rn = (r[0] * r[0] + r[1] * r[1] + r[2] * r[2]).sqrt();
    let r = r.map(|v| v / rn);
    let d = cross(f, r);
    [
        [r[0], d[0], f[0], centre[0]],
        [r[1], d[1], f[1], centre[1]],
        [r[2], d[2], f[2], centre[2]],
        [0.0, 0.0, 0.0, 1.0],
    ]
}

fn k_for(w: u32, h: u32, f: f64) -> [[f64; 3]; 3] {
    [
        [f, 0.0, (f64::from(w) - 1.0) / 2.0],
        [0.0, f, (f64::from(h) - 1.0) / 2.0],
        [0.0, 0.0, 1.0],
    ]
}

/// Random triangles around the origin, some crossing the near plane.
fn random_soup(r: &mut impl Rng, n: usize) -> Mesh {
    let mut m = Mesh::default();
    for i in 0..n {
        let c = [0, 1, 2].map(|_| r.random_range(-1.5f32..1.5));
        for _ in 0..3 {
            m.vertices
                .push(std::array::from_fn(|k| c[k] + r.random_range(-0.4f32..0.4)));
        }
        m.faces
            .push([3 * i as u32, 3 * i as u32 + 1, 3 * i as u32 + 2]);
    }
    m
}

#[test]
fn depth_render_matches_cpu_twin() {
    let gpu = Gpu::new();
    let mut r = rng(19);
    // Awkward sizes; the last camera sits among the triangles (near clipping).
    for (w, h, n, centre) in [
        (37u32, 29u32, 200usize, [3.0, 0.4, 0.8]),
        (64, 48, 1000, [-2.5, -2.0, 1.0]),
        (33, 65, 300, [0.2, 0.1, 0.0]),
    ] {
        let mesh = random_soup(&mut r, n);
        let cam = Camera::new(
            &k_for(w, h, 0.9 * f64::from(w)),
            &look_at(centre, [0.0; 3]),
            w,
            h,
        )
        .unwrap();
        let mut rd = DepthRenderer::new(&gpu.ctx, &mesh).unwrap();
        let got = rd.render(&cam).unwrap();
        let want = render::render_cpu(&mesh, &cam).unwrap();
        let cover_diff = got
            .iter()
            .zip(&want)
            .filter(|(g, w)| (**g > 0.0) != (**w > 0.0))
            .count();
        let covered = want.iter().filter(|v| **v > 0.0).count();
        assert!(covered > (w * h / 4) as usize, "{covered} pixels covered");
        let share = cover_diff as f64 / want.len() as f64;
        assert!(
            share <= render::COVERAGE_TOLERANCE,
            "{cover_diff} pixels differ in coverage"
        );
        let (g2, w2): (Vec<f32>, Vec<f32>) = got
            .iter()
            .zip(&want)
            .filter(|(g, w)| **g > 0.0 && **w > 0.0)
            .map(|(g, w)| (*g, *w))
            .unzip();
        check_close(
            &format!("depth_render {w}x{h}, {n} faces"),
            &g2,
            &w2,
            render::TOLERANCE,
            render::TOLERANCE,
        );
    }
}

#[test]
fn depth_render_of_a_plane_is_exact() {
    let gpu = Gpu::new();
    // A 4 m × 4 m square at z = 0 seen from 1.5 m straight above.
    let mut plane = cvrecon_engine::eval::shapes::plane(0.0, 3);
    for v in &mut plane.vertices {
        v[0] = 4.0 * v[0] - 2.0;
        v[1] = 4.0 * v[1] - 2.0;
    }
    let pose = [
        [1.0, 0.0, 0.0, 0.1],
        [0.0, -1.0, 0.0, 0.0],
        [0.0, 0.0, -1.0, 1.5],
        [0.0, 0.0, 0.0, 1.0],
    ];
    let (w, h) = (40, 30);
    let cam = Camera::new(&k_for(w, h, 30.0), &pose, w, h).unwrap();
    let d = DepthRenderer::new(&gpu.ctx, &plane)
        .unwrap()
        .render(&cam)
        .unwrap();
    let max_err = d.iter().map(|z| (z - 1.5).abs()).fold(0f32, f32::max);
    println!("plane depth: max |z - 1.5| = {max_err:.2e}");
    assert!(max_err < 1e-5, "{max_err}");
}

#[test]
fn tsdf_fusion_matches_cpu_twin() {
    use cvrecon_engine::eval::fuse::{self, FusionGrid, TsdfFusion};
    use cvrecon_engine::vk::{DType, Tensor};
    let gpu = Gpu::new();
    let mut r = rng(23);
    let (w, h) = (29u32, 23u32);
    // 10 frames: one full chunk and a padded one; depth a tilted plane with
    // noise and holes (0) and a few values past max_depth.
    let frames: Vec<(Camera, Vec<f32>)> = (0..10)
        .map(|i| {
            let a = i as f64 * 0.4;
            let centre = [1.5 * a.cos(), 1.5 * a.sin(), 0.3];
            let cam = Camera::new(&k_for(w, h, 25.0), &look_at(centre, [0.0; 3]), w, h).unwrap();
            let depth = (0..w * h)
                .map(|p| {
                    let (u, v) = ((p % w) as f32, (p / w) as f32);
                    match r.random_range(0..20) {
                        0 => 0.0,
                        1 => 9.0,
                        _ => 1.4 + 0.01 * u - 0.004 * v + r.random_range(-0.02f32..0.02),
                    }
                })
                .collect();
            (cam, depth)
        })
        .collect();
    let grid = FusionGrid {
        origin: [-0.61, -0.53, -0.37],
        dims: [13, 17, 11],
        voxel_size: 0.09,
        trunc: 0.2,
        max_depth: 5.0,
    };
    let target = Tensor::new(&gpu.ctx, "fused", &[grid.points() as usize + 5], DType::F32).unwrap();
    let mut f = TsdfFusion::new(&gpu.ctx, grid, w, h, &target).unwrap();
    let refs: Vec<(Camera, &[f32])> = frames.iter().map(|(c, d)| (*c, d.as_slice())).collect();
    f.integrate(&refs[..3]).unwrap();
    f.integrate(&refs[3..]).unwrap();
    let (t, wt) = f.read().unwrap();
    let (t_cpu, w_cpu) = fuse::fuse_cpu(&grid, &refs).unwrap();
    let observed = w_cpu.iter().filter(|v| **v > 0.0).count();
    assert!(observed > t.len() / 4, "{observed} of {} observed", t.len());
    let mut off = 0usize;
    let mut max = 0f64;
    for i in 0..t.len() {
        let same_nan = t[i].is_nan() == t_cpu[i].is_nan();
        let d = if t[i].is_nan() && t_cpu[i].is_nan() {
            0.0
        } else {
            f64::from((t[i] - t_cpu[i]).abs()) + f64::from((wt[i] - w_cpu[i]).abs())
        };
        if !same_nan || d.is_nan() || d > fuse::TOLERANCE {
            off += 1;
        } else {
            max = max.max(d);
        }
    }
    println!(
        "tsdf_fuse {:?}: {observed} observed voxels, {off} beyond tolerance, max |d| {max:.2e} elsewhere",
        grid.dims
    );
    assert!(
        off as f64 <= fuse::TIE_SHARE * t.len() as f64,
        "{off} voxels differ"
    );
}

/// The npm package and version of the Khronos glTF validator.
const VALIDATOR: &str = "gltf-validator@2.0.0-dev.3.10";

/// Runs the Khronos glTF validator on `glb`: installed on first use with
/// `npm install --prefix` into a cache folder outside the repository
/// (`$CVRECON_NPM_CACHE`, else `$CARGO_TARGET_DIR/npm`, else
/// `$HOME/.cache/cvrecon/npm`). `None` (the caller prints SKIPPED) only when
/// node or npm is absent; an install or validation failure panics.
pub fn khronos_validate(glb: &std::path::Path) -> Option<serde_json::Value> {
    use std::process::Command;
    let has = |tool: &str| {
        Command::new(tool)
            .arg("--version")
            .output()
            .is_ok_and(|o| o.status.success())
    };
    if !has("node") || !has("npm") {
        return None;
    }
    let prefix = std::env::var_os("CVRECON_NPM_CACHE")
        .map(std::path::PathBuf::from)
        .or_else(|| {
            std::env::var_os("CARGO_TARGET_DIR").map(|d| std::path::PathBuf::from(d).join("npm"))
        })
        .or_else(|| {
            std::env::var_os("HOME").map(|h| std::path::PathBuf::from(h).join(".cache/cvrecon/npm"))
        })
        .expect("a cache folder for the glTF validator (HOME unset)");
    let module = prefix.join("node_modules/gltf-validator");
    if !module.join("package.json").is_file() {
        std::fs::create_dir_all(&prefix).unwrap();
        let out = Command::new("npm")
            .args(["install", "--no-audit", "--no-fund", "--prefix"])
            .arg(&prefix)
            .arg(VALIDATOR)
            .output()
            .unwrap();
        assert!(
            out.status.success(),
            "npm install {VALIDATOR} failed:\n{}",
            String::from_utf8_lossy(&out.stderr)
        );
    }
    let script = "const v = require(process.argv[1]); const fs = require('fs');\
        v.validateBytes(new Uint8Array(fs.readFileSync(process.argv[2])))\
        .then(r => console.log(JSON.stringify(r)), e => { console.error(String(e)); process.exit(2); });";
    let out = Command::new("node")
        .arg("-e")
        .arg(script)
        .arg(&module)
        .arg(glb)
        .output()
        .unwrap();
    assert!(
        out.status.success(),
        "validator: {}",
        String::from_utf8_lossy(&out.stderr)
    );
    Some(serde_json::from_slice(&out.stdout).expect("validator JSON report"))
}

/// Asserts a validator report has no errors and prints its summary.
pub fn assert_valid_gltf(what: &str, glb: &std::path::Path) {
    let Some(report) = khronos_validate(glb) else {
        println!("SKIPPED: {what}: node/npm absent, the Khronos glTF validator cannot run");
        return;
    };
    let issues = &report["issues"];
    println!(
        "{what}: Khronos glTF validator: {} errors, {} warnings, {} infos, {} hints; messages {}",
        issues["numErrors"],
        issues["numWarnings"],
        issues["numInfos"],
        issues["numHints"],
        issues["messages"]
    );
    assert_eq!(issues["numErrors"].as_u64(), Some(0), "{what}: {report}");
}

#[test]
fn glb_passes_khronos_validator() {
    let dir = tempfile::tempdir().unwrap();
    let mut m = cvrecon_engine::eval::shapes::sphere(1.0, 24);
    // An isolated vertex (no faces: zero area-weighted normal) must still
    // give a unit normal.
    m.vertices.push([2.0, 0.0, 0.0]);
    let colors: Vec<[u8; 3]> = (0..m.vertices.len())
        .map(|i| [(i * 7) as u8, 128, 255])
        .collect();
    let p = dir.path().join("sphere.glb");
    cvrecon_engine::mesh::write_glb(&p, &m, Some(&colors)).unwrap();
    assert_valid_gltf("sphere.glb", &p);
    let back = cvrecon_engine::mesh::read_glb(&p).unwrap();
    assert_eq!(back.mesh.faces.len(), m.faces.len());
    assert_eq!(back.mesh.vertices.len(), m.vertices.len());
}

/// The demo room's GT mesh fused from its depth maps (2 cm voxels,
/// truncation 6 cm), with the scene it came from.
fn demo_gt(gpu: &Gpu, dir: &std::path::Path) -> (cvrecon_engine::scene::Scene, Mesh, f32) {
    use cvrecon_engine::eval::fuse::{mesh_from_depth, FusionGrid};
    use cvrecon_engine::eval::protocol::Views;
    use cvrecon_engine::eval::views::{depth_bounds, SceneViews};
    let scene = demo_scene_320x256(dir);
    let voxel = 0.02;
    let gt = {
        let views = SceneViews::new(&scene).unwrap();
        let (lo, hi) = depth_bounds(&views, 7, 10.0).unwrap();
        let grid = FusionGrid::around(lo, hi, voxel, 3.0 * voxel, 10.0).unwrap();
        let t = std::time::Instant::now();
        let m = mesh_from_depth(&gpu.ctx, grid, views.len(), views.size(), &mut |i| {
            Ok((views.camera(i)?, views.depth(i)?))
        })
        .unwrap();
        println!(
            "GT from depth: {} frames into {:?} voxels: {} vertices, {} faces in {:.1} s",
            views.len(),
            grid.dims,
            m.vertices.len(),
            m.faces.len(),
            t.elapsed().as_secs_f64()
        );
        m
    };
    (scene, gt, voxel)
}

#[test]
fn demo_room_gt_from_depth_geometry_depth_and_colour() {
    use cvrecon_demo::geometry::Caster;
    use cvrecon_engine::eval::color::{vertex_colors, ColorOptions, ColorView};
    use cvrecon_engine::eval::protocol::evaluate_depth;
    use cvrecon_engine::eval::views::{color_camera, SceneViews};
    let gpu = Gpu::new();
    let dir = tempfile::tempdir().unwrap();
    let (scene, gt, voxel) = demo_gt(&gpu, dir.path());
    assert!(gt.faces.len() > 10_000);
    // Against the analytic room: the exact distance of every vertex to the
    // nearest surface.
    let mut d: Vec<f64> = gt
        .vertices
        .iter()
        .map(|v| Caster::clearance(v.map(f64::from)).abs())
        .collect();
    d.sort_by(f64::total_cmp);
    let mean = d.iter().sum::<f64>() / d.len() as f64;
    let p99 = d[d.len() * 99 / 100];
    println!(
        "GT-from-depth vs analytic room: mean {:.2} mm, median {:.2} mm, p99 {:.2} mm, max {:.2} mm (voxel {} mm)",
        mean * 1e3,
        d[d.len() / 2] * 1e3,
        p99 * 1e3,
        d[d.len() - 1] * 1e3,
        voxel * 1e3
    );
    assert!(
        mean < f64::from(voxel) / 4.0 && p99 < f64::from(voxel),
        "mean {mean}, p99 {p99}"
    );
    // 2D: the GT mesh rendered into every frame reproduces the depth maps.
    let views = SceneViews::new(&scene).unwrap();
    let all: Vec<usize> = (0..views.frames.len()).collect();
    let m = evaluate_depth(&gpu.ctx, &gt, &views, &all, 10.0)
        .unwrap()
        .unwrap();
    println!("GT mesh rendered vs GT depth: {m:?}");
    assert!(
        m.abs_rel < 0.01 && m.delta[0] > 0.99 && m.complete > 0.95,
        "{m:?}"
    );
    // Colour: blended vertex colours against the demo's own shading of the
    // surface point each vertex stands for.
    let images: Vec<Vec<u8>> = (0..scene.len())
        .map(|f| scene.load_rgb(f).unwrap())
        .collect();
    let cviews: Vec<ColorView> = images
        .iter()
        .enumerate()
        .map(|(f, rgb)| ColorView {
            cam: color_camera(&scene, f).unwrap(),
            rgb,
        })
        .collect();
    let (colors, unseen) = vertex_colors(&gpu.ctx, &gt, &cviews, &ColorOptions::default()).unwrap();
    let caster = Caster::new();
    let (mut sum, mut n) = (0f64, 0usize);
    for (v, c) in gt.vertices.iter().zip(&colors) {
        let p = v.map(f64::from);
        // The first camera whose ray through the vertex hits within 1 cm.
        let hit = cviews.iter().find_map(|cv| {
            let e = cv.cam.centre().map(f64::from);
            let dir = [0, 1, 2].map(|k| p[k] - e[k]);
            let h = caster.cast(e, dir)?;
            let off = (0..3)
                .map(|k| (h.point[k] - p[k]).powi(2))
                .sum::<f64>()
                .sqrt();
            (off < 0.01).then_some(h)
        });
        if let Some(h) = hit {
            let want = cvrecon_demo::render::shade(&caster, &h, cvrecon_demo::DEFAULT_SCENE_SEED);
            for k in 0..3 {
                sum += (f64::from(c[k]) - (want[k] * 255.0).round().clamp(0.0, 255.0)).abs();
            }
            n += 3;
        }
    }
    let mae = sum / n.max(1) as f64;
    println!(
        "vertex colours vs demo shading: MAE {mae:.2}/255 over {} vertices ({unseen} of {} unseen)",
        n / 3,
        gt.vertices.len()
    );
    assert!(n / 3 > gt.vertices.len() * 9 / 10, "{} compared", n / 3);
    assert!(mae < 10.0, "{mae}");
}

// ---------------------------------------------------------------------------
// Parity on compact goldens (fixtures README "Compact goldens"), built here
// from case-a's golden.
// ---------------------------------------------------------------------------

/// How a compact golden keeps a tensor of case-a's.
enum Keep {
    Full,
    /// `NAME.sample` at `n` seeded pixels (`NAME.sample_pix`), f16 if set,
    /// values scaled by the factor (1 = faithful).
    Sample {
        n: usize,
        f16: bool,
        scale: f32,
    },
}

/// Writes a compact golden with `keep` (name, how) from case-a's, plus the
/// frame tensors; returns its path.
fn compact_golden(
    dir: &std::path::Path,
    file: &str,
    keep: &[(&str, Keep)],
) -> Option<std::path::PathBuf> {
    use safetensors::{tensor::TensorView, Dtype, SafeTensors};
    let src = shared()?.join("fixtures/case-a/golden.safetensors");
    let bytes = std::fs::read(&src).ok()?;
    let st = SafeTensors::deserialize(&bytes).unwrap();
    let mut out: Vec<(String, Dtype, Vec<usize>, Vec<u8>)> = Vec::new();
    for name in ["keyframes", "sources", "cv_invalid_mask"] {
        let t = st.tensor(name).unwrap();
        out.push((
            name.into(),
            t.dtype(),
            t.shape().to_vec(),
            t.data().to_vec(),
        ));
    }
    let mut r = rng(7);
    for (name, how) in keep {
        let t = st.tensor(name).unwrap();
        match how {
            Keep::Full => out.push((
                name.to_string(),
                t.dtype(),
                t.shape().to_vec(),
                t.data().to_vec(),
            )),
            Keep::Sample { n, f16, scale } => {
                let shape = t.shape();
                let hw = shape[shape.len() - 2] * shape[shape.len() - 1];
                let lead = shape[..shape.len() - 2].to_vec();
                let vals: Vec<f32> = bytemuck::pod_collect_to_vec(t.data());
                let mut pix: Vec<i64> = (0..*n).map(|_| r.random_range(0..hw as i64)).collect();
                pix.sort_unstable();
                pix.dedup();
                let l: usize = lead.iter().product();
                let mut sample = Vec::with_capacity(l * pix.len());
                for k in 0..l {
                    sample.extend(pix.iter().map(|&p| vals[k * hw + p as usize] * scale));
                }
                let mut sshape = lead.clone();
                sshape.push(pix.len());
                let (dt, data) = if *f16 {
                    let h: Vec<half::f16> =
                        sample.iter().map(|v| half::f16::from_f32(*v)).collect();
                    (Dtype::F16, bytemuck::cast_slice(&h).to_vec())
                } else {
                    (Dtype::F32, bytemuck::cast_slice(&sample).to_vec())
                };
                out.push((format!("{name}.sample"), dt, sshape, data));
                out.push((
                    format!("{name}.sample_pix"),
                    Dtype::I64,
                    vec![pix.len()],
                    bytemuck::cast_slice(&pix).to_vec(),
                ));
            }
        }
    }
    let views: Vec<(String, TensorView)> = out
        .iter()
        .map(|(n, d, s, b)| (n.clone(), TensorView::new(*d, s.clone(), b).unwrap()))
        .collect();
    let meta = st_metadata(&bytes);
    let p = dir.join(file);
    std::fs::write(&p, safetensors::serialize(views, Some(meta)).unwrap()).unwrap();
    Some(p)
}

fn st_metadata(bytes: &[u8]) -> std::collections::HashMap<String, String> {
    let (_, m) = safetensors::SafeTensors::read_metadata(bytes).unwrap();
    m.metadata().clone().unwrap_or_default()
}

/// `cvrecon --validation parity` on case-a with `golden`: (exit ok, rows).
fn run_parity(golden: &std::path::Path) -> (bool, Vec<serde_json::Value>) {
    let case = shared().unwrap().join("fixtures/case-a");
    let out = std::process::Command::new(env!("CARGO_BIN_EXE_cvrecon"))
        .args(["--validation", "parity", "--scene"])
        .arg(&case)
        .arg("--model")
        .arg(case.join("model.ckpt"))
        .arg("--golden")
        .arg(golden)
        .arg("--json")
        .output()
        .unwrap();
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert!(!stderr.contains("panicked"), "{stderr}");
    let v: serde_json::Value = serde_json::from_slice(&out.stdout)
        .unwrap_or_else(|e| panic!("parity JSON: {e}\n{stderr}"));
    let rows = v["rows"].as_array().cloned().unwrap_or_default();
    for r in &rows {
        println!(
            "  {} pass={} skipped={} max={} note={}",
            r["stage"], r["pass"], r["skipped"], r["max_abs_rel"], r["note"]
        );
    }
    (out.status.success(), rows)
}

fn find<'a>(rows: &'a [serde_json::Value], stage: &str) -> &'a serde_json::Value {
    rows.iter()
        .find(|r| r["stage"] == stage)
        .unwrap_or_else(|| panic!("no row `{stage}`"))
}

#[test]
fn parity_on_compact_goldens() {
    if shared().is_none() {
        return;
    }
    let dir = tempfile::tempdir().unwrap();
    // 1: tensors removed (everything but matching_feats.kf0), and one whose
    // sample is wrong (must fail).
    let omitted = compact_golden(
        dir.path(),
        "omitted.safetensors",
        &[("matching_feats.kf0", Keep::Full)],
    )
    .unwrap();
    let (ok, rows) = run_parity(&omitted);
    assert!(ok, "only compared rows can fail");
    assert_eq!(find(&rows, "matching_feats.kf0")["skipped"], false);
    for s in [
        "matching_feats.kf1",
        "feats2d.coarse.kf0",
        "feats2d.fine.kf0",
        "cost_volume.kf0",
        "cost_volume.kf1",
        "rccv.medium.ctx.kf0",
        "voxel levels",
    ] {
        let r = find(&rows, s);
        assert_eq!(r["skipped"], true, "{s}");
        assert!(
            r["note"].as_str().unwrap_or("").starts_with("skipped:"),
            "{s}"
        );
    }
    let wrong = compact_golden(
        dir.path(),
        "wrong.safetensors",
        &[(
            "matching_feats.kf0",
            Keep::Sample {
                n: 300,
                f16: false,
                scale: 1.5,
            },
        )],
    )
    .unwrap();
    let (ok, rows) = run_parity(&wrong);
    assert!(!ok, "a wrong sample must fail");
    assert_eq!(find(&rows, "matching_feats.kf0")["pass"], false);
    // 2: large tensors as pixel samples (one in f16), one cost volume removed.
    let sampled = compact_golden(
        dir.path(),
        "sampled.safetensors",
        &[
            ("matching_feats.kf0", Keep::Full),
            (
                "matching_feats.kf1",
                Keep::Sample {
                    n: 400,
                    f16: true,
                    scale: 1.0,
                },
            ),
            ("feats2d.coarse.kf0", Keep::Full),
            ("feats2d.medium.kf0", Keep::Full),
            (
                "feats2d.fine.kf0",
                Keep::Sample {
                    n: 500,
                    f16: false,
                    scale: 1.0,
                },
            ),
            (
                "cost_volume.kf0",
                Keep::Sample {
                    n: 600,
                    f16: false,
                    scale: 1.0,
                },
            ),
            ("rccv.coarse.ray.kf0", Keep::Full),
            ("rccv.coarse.ctx.kf0", Keep::Full),
            (
                "rccv.fine.ray.kf0",
                Keep::Sample {
                    n: 500,
                    f16: false,
                    scale: 1.0,
                },
            ),
            (
                "rccv.fine.ctx.kf0",
                Keep::Sample {
                    n: 500,
                    f16: false,
                    scale: 1.0,
                },
            ),
        ],
    )
    .unwrap();
    let (ok, rows) = run_parity(&sampled);
    assert!(ok, "every compared row within tolerance");
    for s in [
        "matching_feats.kf1",
        "feats2d.fine.kf0",
        "cost_volume.kf0",
        "rccv.fine.ctx.kf0",
    ] {
        let r = find(&rows, s);
        assert_eq!(r["skipped"], false, "{s}");
        assert!(
            r["note"].as_str().unwrap_or("").contains("(sample)"),
            "{s}: {r}"
        );
    }
    for s in [
        "cost_volume.kf1",
        "rccv.medium.ray.kf0",
        "rccv.medium.ctx.kf0",
        "voxel levels",
    ] {
        assert_eq!(find(&rows, s)["skipped"], true, "{s}");
    }
}

// ---------------------------------------------------------------------------
// The binary: reconstruct --color to .glb, eval of its output, bad input.
// ---------------------------------------------------------------------------

/// Runs `cvrecon --validation ARGS`: (exit ok, stdout, stderr).
fn cvrecon(args: &[&std::ffi::OsStr]) -> (bool, String, String) {
    let out = std::process::Command::new(env!("CARGO_BIN_EXE_cvrecon"))
        .arg("--validation")
        .args(args)
        .output()
        .unwrap();
    let (o, e) = (
        String::from_utf8_lossy(&out.stdout).into_owned(),
        String::from_utf8_lossy(&out.stderr).into_owned(),
    );
    println!("cvrecon {:?}\n{o}{e}", args);
    (out.status.success(), o, e)
}

fn os<S: AsRef<std::ffi::OsStr> + ?Sized>(s: &S) -> &std::ffi::OsStr {
    s.as_ref()
}

#[test]
fn reconstruct_colour_glb_then_eval_untrained_output() {
    let dir = tempfile::tempdir().unwrap();
    let scene_dir = dir.path().join("scene");
    demo_scene_320x256(&scene_dir);
    let glb = dir.path().join("room.glb");
    let (ok, out, err) = cvrecon(&[
        os("reconstruct"),
        scene_dir.as_os_str(),
        os("--tiles"),
        os("1"),
        os("--color"),
        os("-o"),
        glb.as_os_str(),
    ]);
    assert!(ok, "{err}");
    assert!(out.contains("colour:"), "{out}");
    assert_valid_gltf("reconstruct -o room.glb --color", &glb);
    let back = cvrecon_engine::mesh::read_glb(&glb).unwrap();
    let line = out.lines().find(|l| l.starts_with("mesh:")).unwrap();
    assert!(
        line.contains(&format!(
            "{} vertices, {} triangles",
            back.mesh.vertices.len(),
            back.mesh.faces.len()
        )),
        "{line}"
    );
    let colors = back.colors.expect("COLOR_0");
    assert_eq!(colors.len(), back.mesh.vertices.len());
    for k in 0..3 {
        let lo = back
            .mesh
            .vertices
            .iter()
            .map(|v| v[k])
            .fold(f32::INFINITY, f32::min);
        let hi = back
            .mesh
            .vertices
            .iter()
            .map(|v| v[k])
            .fold(f32::NEG_INFINITY, f32::max);
        assert!((lo - back.bounds.0[k]).abs() < 1e-6 && (hi - back.bounds.1[k]).abs() < 1e-6);
    }
    // The untrained model's mesh, scored against the GT fused from depth.
    let pred = dir.path().join("room.ply");
    cvrecon_engine::mesh::write_ply(&pred, &back.mesh, false).unwrap();
    let (err_ply, gt_ply) = (dir.path().join("err.ply"), dir.path().join("gt.ply"));
    let (ok, out, err) = cvrecon(&[
        os("eval"),
        pred.as_os_str(),
        os("--scene"),
        scene_dir.as_os_str(),
        os("--gt-from-depth"),
        os("--samples"),
        os("50000"),
        os("--error-mesh"),
        err_ply.as_os_str(),
        os("--save-gt"),
        gt_ply.as_os_str(),
        os("--json"),
    ]);
    assert!(ok, "{err}");
    let v: serde_json::Value = serde_json::from_str(&out).unwrap();
    assert_eq!(v["protocols"].as_array().map(|a| a.len()), Some(2));
    for p in v["protocols"].as_array().unwrap() {
        let m = &p["metrics"];
        for k in [
            "accuracy",
            "completeness",
            "chamfer",
            "precision",
            "recall",
            "fscore",
        ] {
            assert!(m[k].as_f64().is_some_and(f64::is_finite), "{k}: {m}");
        }
    }
    assert!(
        v["depth"]["abs_rel"].as_f64().is_some_and(f64::is_finite),
        "{}",
        v["depth"]
    );
    let e = cvrecon_engine::mesh::read_ply_data(&err_ply).unwrap();
    assert_eq!(e.colors.map(|c| c.len()), Some(back.mesh.vertices.len()));
    assert!(
        cvrecon_engine::mesh::read_ply(&gt_ply)
            .unwrap()
            .0
            .faces
            .len()
            > 10_000
    );
}

#[test]
fn eval_bad_input_named_errors_no_files() {
    use cvrecon_engine::eval::shapes::sphere;
    use cvrecon_engine::mesh::write_ply;
    let dir = tempfile::tempdir().unwrap();
    let d = dir.path();
    let good = d.join("good.ply");
    write_ply(&good, &sphere(1.0, 16), false).unwrap();
    let no_faces = d.join("nofaces.ply");
    write_ply(
        &no_faces,
        &Mesh {
            vertices: sphere(1.0, 16).vertices,
            faces: vec![],
        },
        false,
    )
    .unwrap();
    let empty = d.join("empty.ply");
    write_ply(&empty, &Mesh::default(), false).unwrap();
    let mm = d.join("millimetres.ply");
    write_ply(&mm, &sphere(1000.0, 16), false).unwrap();
    let nan = d.join("nan.ply");
    let mut m = sphere(1.0, 16);
    m.vertices[5][2] = f32::INFINITY;
    write_ply(&nan, &m, false).unwrap();
    let scene_dir = d.join("scene");
    demo_scene_320x256(&scene_dir);
    std::fs::remove_dir_all(scene_dir.join("depth")).unwrap();
    let out = d.join("err.ply");
    let cases: [(&std::path::Path, Vec<&std::ffi::OsStr>, &[&str]); 5] = [
        (
            &no_faces,
            vec![os("--gt"), good.as_os_str()],
            &["prediction", "nofaces.ply", "no faces"],
        ),
        (
            &good,
            vec![os("--gt"), mm.as_os_str()],
            &["mismatched units"],
        ),
        (
            &good,
            vec![os("--gt"), empty.as_os_str()],
            &["GT mesh", "empty.ply", "no faces"],
        ),
        (
            &nan,
            vec![os("--gt"), good.as_os_str()],
            &["nan.ply", "vertex 5", "not finite"],
        ),
        (
            &good,
            vec![os("--gt-from-depth"), os("--scene"), scene_dir.as_os_str()],
            &["depth"],
        ),
    ];
    for (pred, extra, names) in cases {
        let mut args = vec![
            os("eval"),
            pred.as_os_str(),
            os("--error-mesh"),
            out.as_os_str(),
        ];
        args.extend(extra);
        let (ok, _, err) = cvrecon(&args);
        assert!(!ok, "must fail");
        assert!(!err.contains("panicked"), "{err}");
        let line = err
            .lines()
            .find(|l| l.starts_with("cvrecon: error:"))
            .unwrap_or_else(|| panic!("{err}"));
        for n in names {
            assert!(line.contains(n), "`{line}` should name `{n}`");
        }
        assert!(!out.exists(), "no output file after an error");
        let leftovers: Vec<_> = std::fs::read_dir(d)
            .unwrap()
            .filter_map(|e| e.ok())
            .filter(|e| e.file_name().to_string_lossy().contains(".tmp-"))
            .collect();
        assert!(leftovers.is_empty(), "no temporary files");
    }
}
