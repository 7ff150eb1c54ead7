//! The embedded demo: renderer, scene files and seeded weights (pure host code).

use std::path::Path;

use cvrecon_demo::geometry::{Caster, FURNITURE, ROOM_MAX};
use cvrecon_demo::render::{render_frame, LIGHT};
use cvrecon_demo::{self as demo, DemoOptions, DemoScene};
use cvrecon_model::model::{HostModel, Level, StorageDtype, TensorKind};
use cvrecon_model::scene::{
    remove_redundant, select_keyframes, KeyframeOptions, LoadOptions, Scene, SceneFormat,
    SourceOptions, SourceTuples,
};

fn small(width: u32, height: u32, frames: usize) -> DemoOptions {
    DemoOptions {
        frames,
        ..DemoOptions::with_size(width, height)
    }
}

fn render(opts: &DemoOptions) -> DemoScene {
    let t = std::time::Instant::now();
    let s = demo::render_scene(opts).unwrap_or_else(|e| panic!("render: {e}"));
    println!(
        "rendered {} frames at {}x{} in {:.2?} ({} threads)",
        s.len(),
        s.width,
        s.height,
        t.elapsed(),
        opts.threads
    );
    s
}

fn temp_dir(name: &str) -> tempfile::TempDir {
    tempfile::Builder::new()
        .prefix(&format!("cvrecon-demo-{name}-"))
        .tempdir()
        .unwrap_or_else(|e| panic!("tempdir: {e}"))
}

#[test]
fn render_is_deterministic_for_any_thread_count() {
    let one = render(&DemoOptions {
        threads: 1,
        ..small(96, 64, 5)
    });
    let two = render(&DemoOptions {
        threads: 2,
        ..small(96, 64, 5)
    });
    let again = render(&DemoOptions {
        threads: 3,
        ..small(96, 64, 5)
    });
    assert_eq!(one, two);
    assert_eq!(one, again);
    let other_seed = render(&DemoOptions {
        seed: 7,
        ..small(96, 64, 5)
    });
    assert_eq!(
        other_seed.depths, one.depths,
        "the seed only changes textures"
    );
    assert_ne!(other_seed.images, one.images);
    // PNG bytes are deterministic too.
    let (a, b) = (temp_dir("det-a"), temp_dir("det-b"));
    demo::write_scene(a.path(), &one).unwrap_or_else(|e| panic!("{e}"));
    demo::write_scene(b.path(), &two).unwrap_or_else(|e| panic!("{e}"));
    for f in ["scene.json", "color/000003.png", "depth/000004.png"] {
        let read = |d: &Path| std::fs::read(d.join(f)).unwrap_or_else(|e| panic!("{f}: {e}"));
        assert_eq!(read(a.path()), read(b.path()), "{f}");
    }
}

#[test]
fn options_are_validated() {
    for (w, h, frames) in [(100, 64, 4), (64, 0, 4), (64, 64, 1)] {
        let e = demo::render_scene(&small(w, h, frames));
        assert!(e.is_err(), "{w}x{h}, {frames} frames should be refused");
        println!(
            "expected error: {}",
            e.err().map(|e| e.to_string()).unwrap_or_default()
        );
    }
}

#[test]
fn default_intrinsics_and_scaling() {
    let k = demo::intrinsics(640, 480);
    assert_eq!(
        k,
        [
            [577.870605, 0.0, 319.5],
            [0.0, 577.870605, 239.5],
            [0.0, 0.0, 1.0]
        ]
    );
    let k = demo::intrinsics(320, 256);
    assert_eq!(k[0][0], 577.870605 * 0.5);
    assert_eq!(k[1][1], 577.870605 * 256.0 / 480.0);
    assert_eq!(k[0][2], 319.5 * 0.5);
    assert_eq!(k[1][2], 239.5 * 256.0 / 480.0);
    let d = DemoOptions::default();
    assert_eq!((d.width, d.height, d.frames), (640, 480, 30));
}

/// Analytic first hit of the empty room (the six inner planes).
fn room_exit(o: [f64; 3], d: [f64; 3]) -> f64 {
    let mut t = f64::INFINITY;
    for a in 0..3 {
        if d[a] > 0.0 {
            t = t.min((ROOM_MAX[a] - o[a]) / d[a]);
        } else if d[a] < 0.0 {
            t = t.min(-o[a] / d[a]);
        }
    }
    t
}

#[test]
fn depth_matches_the_analytic_room() {
    let (w, h) = (160u32, 128u32);
    let k = demo::intrinsics(w, h);
    let caster = Caster::new();
    // Facing the west wall square-on from x = 1.9: the wall's z-depth is 1.9 everywhere.
    let pose = demo::look_pose([1.9, 1.2, 1.5], 180.0, 0.0, 0.0);
    let f = render_frame(&caster, &pose, &k, w, h, 0, true);
    let mut checked = 0;
    for v in 30..100usize {
        for u in 40..120usize {
            let d = f.depth[v * w as usize + u];
            assert!((f64::from(d) - 1.9).abs() < 1e-6, "({u}, {v}): {d}");
            checked += 1;
        }
    }
    // The bookshelf's front face (x = 0.32) is in the lower right corner: nearer than the wall.
    let d_right = f.depth[120 * w as usize + (w as usize - 1)];
    assert!(
        (f64::from(d_right) - (1.9 - 0.32)).abs() < 1e-6,
        "right edge {d_right}"
    );

    // Looking south and down (no furniture there): every pixel hits a room plane, and its depth
    // is the analytic exit distance of the pixel-centre ray K⁻¹ [u, v, 1] rotated into the world.
    let pose = demo::look_pose([1.7, 1.2, 1.45], -80.0, 40.0, 3.0);
    let f = render_frame(&caster, &pose, &k, w, h, 0, false);
    let o = [pose[0][3], pose[1][3], pose[2][3]];
    let mut max_err = 0.0f64;
    for v in 0..h as usize {
        for u in 0..w as usize {
            let xc = (u as f64 - k[0][2]) / k[0][0];
            let yc = (v as f64 - k[1][2]) / k[1][1];
            let d: [f64; 3] =
                std::array::from_fn(|r| pose[r][0] * xc + pose[r][1] * yc + pose[r][2]);
            let want = room_exit(o, d);
            let got = f64::from(f.depth[v * w as usize + u]);
            max_err = max_err.max((got - want).abs() / want);
            checked += 1;
        }
    }
    println!("checked {checked} pixels, max relative depth error {max_err:.2e}");
    assert!(max_err < 1e-6);
}

#[test]
fn camera_path_keeps_clearance_and_depths_are_in_range() {
    let poses = demo::camera_path(demo::DEFAULT_FRAMES);
    let clearance = poses
        .iter()
        .map(|p| Caster::clearance([p[0][3], p[1][3], p[2][3]]))
        .fold(f64::INFINITY, f64::min);
    println!("minimum camera clearance {clearance:.3} m");
    assert!(clearance >= 0.8, "{clearance}");
    // The light is inside the room, clear of the furniture.
    assert!(Caster::clearance(LIGHT) > 0.1);
    assert!(FURNITURE.iter().any(|b| b.yaw_deg != 0.0));

    let s = render(&small(128, 96, demo::DEFAULT_FRAMES));
    let (mut lo, mut hi) = (f32::INFINITY, 0.0f32);
    for (i, (d, rgb)) in s.depths.iter().zip(&s.images).enumerate() {
        for &z in d {
            lo = lo.min(z);
            hi = hi.max(z);
        }
        // Textured: the grey level varies a lot in every frame.
        let grey: Vec<f64> = rgb
            .chunks_exact(3)
            .map(|p| (f64::from(p[0]) + f64::from(p[1]) + f64::from(p[2])) / 3.0)
            .collect();
        let mean = grey.iter().sum::<f64>() / grey.len() as f64;
        let std = (grey.iter().map(|g| (g - mean).powi(2)).sum::<f64>() / grey.len() as f64).sqrt();
        assert!(std > 15.0, "frame {i}: grey std {std:.1}");
    }
    println!("depth range {lo:.3} .. {hi:.3} m");
    // Every pixel is valid and inside the cost volume's 0.25–5 m.
    assert!(lo > 0.5 && hi < 5.0, "{lo} .. {hi}");
}

/// Back-projects frame `a`'s depth into frame `b`: median |z_b(projected) − depth_b| (m) over the
/// pixels that land inside b and are visible there, and the median colour difference (0–255).
fn reprojection(s: &DemoScene, a: usize, b: usize, invert: bool) -> (f64, f64) {
    let (w, h) = (s.width as usize, s.height as usize);
    let k = s.k;
    let (pa, pb) = (s.poses[a], s.poses[b]);
    let mut depth_err = Vec::new();
    let mut colour_err = Vec::new();
    for v in 0..h {
        for u in 0..w {
            let z = f64::from(s.depths[a][v * w + u]);
            let xc = [
                (u as f64 - k[0][2]) / k[0][0] * z,
                (v as f64 - k[1][2]) / k[1][1] * z,
                z,
            ];
            let world: [f64; 3] = if invert {
                // The wrong convention: treat the pose as world-to-camera.
                let d: [f64; 3] = std::array::from_fn(|r| xc[r] - pa[r][3]);
                std::array::from_fn(|c| (0..3).map(|r| pa[r][c] * d[r]).sum())
            } else {
                std::array::from_fn(|r| (0..3).map(|c| pa[r][c] * xc[c]).sum::<f64>() + pa[r][3])
            };
            let d: [f64; 3] = std::array::from_fn(|r| world[r] - pb[r][3]);
            let cb: [f64; 3] = std::array::from_fn(|c| (0..3).map(|r| pb[r][c] * d[r]).sum());
            if cb[2] <= 0.1 {
                continue;
            }
            let ub = (k[0][0] * cb[0] / cb[2] + k[0][2]).round();
            let vb = (k[1][1] * cb[1] / cb[2] + k[1][2]).round();
            if !(0.0..w as f64).contains(&ub) || !(0.0..h as f64).contains(&vb) {
                continue;
            }
            let j = vb as usize * w + ub as usize;
            let zb = f64::from(s.depths[b][j]);
            let e = (zb - cb[2]).abs();
            depth_err.push(e);
            if e < 0.02 {
                let diff: f64 = (0..3)
                    .map(|c| {
                        (f64::from(s.images[a][(v * w + u) * 3 + c])
                            - f64::from(s.images[b][j * 3 + c]))
                        .abs()
                    })
                    .sum::<f64>()
                    / 3.0;
                colour_err.push(diff);
            }
        }
    }
    println!(
        "  {a}->{b}{}: {} of {} pixels land in front of camera {b} inside its image",
        if invert { " (wrong convention)" } else { "" },
        depth_err.len(),
        w * h
    );
    let median = |v: &mut Vec<f64>| {
        if v.is_empty() {
            return f64::INFINITY;
        }
        v.sort_by(f64::total_cmp);
        v[v.len() / 2]
    };
    (median(&mut depth_err), median(&mut colour_err))
}

#[test]
fn frames_are_consistent_across_views() {
    let s = render(&small(320, 256, 10));
    for (a, b) in [(0, 1), (5, 6), (8, 9)] {
        let (dz, dc) = reprojection(&s, a, b, false);
        let (dz_wrong, _) = reprojection(&s, a, b, true);
        println!(
            "frames {a}->{b}: median depth error {:.2} mm (wrong convention: {}), \
             median colour error {dc:.2}/255",
            dz * 1e3,
            if dz_wrong.is_finite() {
                format!("{:.0} mm", dz_wrong * 1e3)
            } else {
                "no overlap".into()
            }
        );
        assert!(dz < 0.01, "{dz}");
        assert!(dz_wrong > 0.05, "{dz_wrong}");
        assert!(dc < 12.0, "{dc}");
    }
}

#[test]
fn scene_json_round_trip_through_scene_load() {
    let s = render(&small(128, 96, demo::DEFAULT_FRAMES));
    let dir = temp_dir("roundtrip");
    let file = demo::write_scene(dir.path(), &s).unwrap_or_else(|e| panic!("write: {e}"));
    assert_eq!(file, dir.path().join("scene.json"));
    let text = std::fs::read_to_string(&file).unwrap_or_else(|e| panic!("{e}"));
    let json: serde_json::Value = serde_json::from_str(&text).unwrap_or_else(|e| panic!("{e}"));
    assert_eq!(json["format"], "cvrecon-scene/1");
    assert_eq!(json["depth_scale"], 1000.0);
    assert_eq!(json["frames"][0]["color"], "color/000000.png");
    assert_eq!(json["frames"][0]["depth"], "depth/000000.png");

    for path in [file.as_path(), dir.path()] {
        let scene =
            Scene::load(path, &LoadOptions::default()).unwrap_or_else(|e| panic!("load: {e}"));
        assert_eq!(scene.format, SceneFormat::Json);
        assert_eq!(scene.name, demo::SCENE_NAME);
        assert_eq!((scene.width, scene.height), (128, 96));
        assert_eq!(scene.len(), s.len());
        assert_eq!(scene.depth_scale, Some(1000.0));
        for r in 0..3 {
            for c in 0..3 {
                assert_eq!(scene.intrinsics[r][c], s.k[r][c] as f32);
            }
        }
        for (f, pose) in scene.frames.iter().zip(&s.poses) {
            // serde_json (without `float_roundtrip`) may parse the shortest repr 1 ulp off.
            for (got, want) in f.pose.iter().flatten().zip(pose.iter().flatten()) {
                assert!(
                    (got - want).abs() <= 1e-15,
                    "frame {}: pose {got} vs {want}",
                    f.index
                );
            }
            assert!(f.depth_path.as_ref().is_some_and(|p| p.is_file()));
        }
    }
    let scene = Scene::load(&file, &LoadOptions::default()).unwrap_or_else(|e| panic!("{e}"));
    let mut max_depth_err = 0.0f64;
    for i in [0, 13, s.len() - 1] {
        let rgb = scene.load_rgb(i).unwrap_or_else(|e| panic!("rgb {i}: {e}"));
        assert_eq!(rgb, s.images[i], "frame {i}: PNG colour is lossless");
        let depth_path = scene.frames[i].depth_path.clone().unwrap_or_default();
        let png = image::open(&depth_path)
            .unwrap_or_else(|e| panic!("{}: {e}", depth_path.display()))
            .into_luma16();
        assert_eq!(png.dimensions(), (128, 96));
        for (&mm, &d) in png.as_raw().iter().zip(&s.depths[i]) {
            assert_eq!(mm, demo::depth_to_png(d));
            assert!(mm > 0);
            max_depth_err = max_depth_err.max((f64::from(mm) / 1000.0 - f64::from(d)).abs());
        }
    }
    println!("depth PNG max error {:.3} mm", max_depth_err * 1e3);
    assert!(max_depth_err <= 0.0005 + 1e-9);

    // The scene runs through keyframe and source selection.
    let kf = remove_redundant(&scene, 15.0, 0.1);
    let tuples = SourceTuples::generate(&scene, &SourceOptions::default());
    let selected = select_keyframes(&scene, &tuples, &KeyframeOptions::default())
        .unwrap_or_else(|e| panic!("select_keyframes: {e}"));
    println!("remove_redundant: {kf:?}; keyframes with tuples: {selected:?}");
    assert!((6..=16).contains(&kf.len()), "{kf:?}");
    assert!(
        selected.len() + 1 >= kf.len() && selected.len() >= 5,
        "{selected:?}"
    );
}

#[test]
fn keyframe_selection_is_robust_on_the_demo_path() {
    let poses = demo::camera_path(demo::DEFAULT_FRAMES);
    // The rule of remove_redundant, with margins: every comparison stays clear of both thresholds.
    let axis = |p: &[[f64; 4]; 4]| [p[0][2], p[1][2], p[2][2]];
    let mut kept = vec![0usize];
    let (mut t_margin, mut r_margin) = (f64::INFINITY, f64::INFINITY);
    for (i, p) in poses.iter().enumerate().skip(1) {
        let q = &poses[kept[kept.len() - 1]];
        let (a, b) = (axis(p), axis(q));
        let cos: f64 = (0..3).map(|r| a[r] * b[r]).sum();
        let angle = cos.clamp(-1.0, 1.0).acos().to_degrees();
        let t = (0..3)
            .map(|r| (p[r][3] - q[r][3]).powi(2))
            .sum::<f64>()
            .sqrt();
        t_margin = t_margin.min((t / 0.1 - 1.0).abs());
        r_margin = r_margin.min((angle / 15.0 - 1.0).abs());
        if t > 0.1 || angle > 15.0 {
            kept.push(i);
        }
    }
    println!(
        "demo path keyframes {kept:?}; closest approach to the thresholds: \
         translation {:.1} %, angle {:.1} %",
        t_margin * 100.0,
        r_margin * 100.0
    );
    assert!((6..=16).contains(&kept.len()), "{kept:?}");
    assert!(t_margin > 0.1 && r_margin > 0.1);

    // remove_redundant itself (f32 poses) agrees.
    let scene = Scene {
        name: "demo".into(),
        root: Default::default(),
        format: SceneFormat::Json,
        width: 640,
        height: 480,
        source_size: (640, 480),
        intrinsics: [[577.87, 0.0, 319.5], [0.0, 577.87, 239.5], [0.0, 0.0, 1.0]],
        depth_scale: Some(1000.0),
        frames: poses
            .iter()
            .enumerate()
            .map(|(i, p)| cvrecon_model::scene::Frame {
                index: i,
                id: i.to_string(),
                color_path: Default::default(),
                depth_path: None,
                pose: *p,
            })
            .collect(),
    };
    assert_eq!(remove_redundant(&scene, 15.0, 0.1), kept);
}

#[test]
fn seeded_model_is_deterministic_and_validates() {
    let t = std::time::Instant::now();
    let a = demo::seeded_model(demo::DEFAULT_MODEL_SEED, StorageDtype::F16)
        .unwrap_or_else(|e| panic!("{e}"));
    println!("seeded model in {:.2?}", t.elapsed());
    let b = demo::seeded_model(demo::DEFAULT_MODEL_SEED, StorageDtype::F16)
        .unwrap_or_else(|e| panic!("{e}"));
    assert_eq!(a, b);
    let c = demo::seeded_model(1, StorageDtype::F16).unwrap_or_else(|e| panic!("{e}"));
    assert_ne!(a.tensors(), c.tensors());
    assert_ne!(a.config().provenance, c.config().provenance);

    let config = a.config();
    assert_eq!((config.depth_planes, config.cv_channels), (32, 1));
    assert_eq!(
        a.tensors().len(),
        cvrecon_model::model::expected_tensors(config).len()
    );

    // Scales by kind.
    for (name, t) in a.tensors() {
        assert!(t.data.iter().all(|v| v.is_finite()), "{name}");
        let max = t.data.iter().fold(0.0f32, |m, v| m.max(v.abs()));
        let fan_in = match t.kind {
            TensorKind::Conv2dWeight {
                cin_per_group,
                kh,
                kw,
                ..
            } => Some(cin_per_group * kh * kw),
            TensorKind::LinearWeight { inp, .. } => Some(inp),
            TensorKind::SparseKernel { volume, cin, .. } => Some(volume * cin),
            _ => None,
        };
        match (t.kind, fan_in) {
            (_, Some(fan)) => {
                let b = (3.0 / fan as f64).sqrt() as f32;
                assert!(max <= b * 1.0001, "{name}: {max} > {b}");
                let rms = (t.data.iter().map(|v| v * v).sum::<f32>() / t.numel() as f32).sqrt();
                if t.numel() >= 64 {
                    let want = b / 3f32.sqrt();
                    assert!(
                        (rms / want - 1.0).abs() < 0.35,
                        "{name}: rms {rms}, want {want}"
                    );
                }
            }
            (TensorKind::BnScale, _) | (TensorKind::NormWeight, _) => {
                assert!(t.data.iter().all(|v| (0.79..=1.21).contains(v)), "{name}");
            }
            _ => assert!(max <= 0.0501, "{name}: {max}"),
        }
    }

    // Serialisation round trip (F32 exact).
    let m32 = demo::seeded_model(3, StorageDtype::F32).unwrap_or_else(|e| panic!("{e}"));
    let bytes = m32.to_bytes().unwrap_or_else(|e| panic!("{e}"));
    let back = HostModel::from_bytes(&bytes).unwrap_or_else(|e| panic!("{e}"));
    assert_eq!(back, m32);
}

#[test]
fn output_layer_calibration() {
    let mut m = demo::seeded_model(5, StorageDtype::F32).unwrap_or_else(|e| panic!("{e}"));
    let before = m.clone();
    demo::calibrate_output_layer(&mut m, Level::Medium, -1.0, 0.25)
        .unwrap_or_else(|e| panic!("{e}"));
    for (name, t) in m.tensors() {
        let old = &before.tensors()[name];
        if name == "output_layers.medium.kernel" {
            assert_eq!(t.shape, vec![48, 1]);
            for (n, o) in t.data.iter().zip(&old.data) {
                assert_eq!(*n, -*o + 0.25);
            }
        } else {
            assert_eq!(t, old, "{name} unchanged");
        }
    }
    assert!(demo::calibrate_output_layer(&mut m, Level::Fine, f32::NAN, 0.0).is_err());

    // δ: logit' = a·logit + δ·Σf keeps voxel i iff δ > −a·logitᵢ/Σfᵢ.
    let n = 1000;
    let logits: Vec<f32> = (0..n)
        .map(|i| ((i * 37 % 101) as f32 - 20.0) * 0.01)
        .collect();
    let mut sums: Vec<f32> = (0..n).map(|i| 0.5 + (i % 7) as f32 * 0.1).collect();
    sums[3] = 0.0; // never kept
    for a in [1.0f32, -1.0] {
        let delta = demo::calibration_offset(&logits, &sums, a, 0.40..=0.46)
            .unwrap_or_else(|| panic!("no offset for a = {a}"));
        let kept = logits
            .iter()
            .zip(&sums)
            .filter(|(l, s)| a * **l + delta * **s > 0.0)
            .count();
        let share = kept as f64 / n as f64;
        let margin = logits
            .iter()
            .zip(&sums)
            .filter(|(_, s)| **s > 0.0)
            .map(|(l, s)| ((a * l + delta * s) / s).abs())
            .fold(f32::INFINITY, f32::min);
        println!(
            "a = {a}: δ = {delta:.5}, kept {:.1} %, min |logit'|/Σf {margin:.2e}",
            share * 100.0
        );
        assert!((0.40..=0.46).contains(&share), "{share}");
        assert!(margin > 0.0);
    }
    assert_eq!(
        demo::calibration_offset(&logits, &sums[1..], 1.0, 0.4..=0.46),
        None
    );
    assert_eq!(
        demo::calibration_offset(&logits, &sums, 1.0, 0.999..=1.0),
        None
    );
}

/// The full default scene (640×480, 30 frames, 2×2 supersampling); slow in debug builds.
#[test]
#[ignore = "renders the full 640x480 default; run with --ignored for the timing"]
fn default_scene_timing() {
    let s = render(&DemoOptions::default());
    assert_eq!((s.width, s.height, s.len()), (640, 480, 30));
    let dir = temp_dir("default");
    let t = std::time::Instant::now();
    demo::write_scene(dir.path(), &s).unwrap_or_else(|e| panic!("{e}"));
    println!("wrote the PNGs and scene.json in {:.2?}", t.elapsed());
    let scene = Scene::load(dir.path(), &LoadOptions::default()).unwrap_or_else(|e| panic!("{e}"));
    assert_eq!(remove_redundant(&scene, 15.0, 0.1).len(), 10);
}
