//! Tests of the scene layer: bad inputs on small temp scenes, the three
//! readers, and case-a against the goldens (skipped without the fixtures).

use super::testutil::{pose, temp_dir, write_png};
use super::*;
use crate::golden::Golden;

type PoseEdit = fn(&mut [[f64; 4]; 4]);
type KEdit = fn(&mut [[f64; 3]; 3]);

const K64: [[f64; 3]; 3] = [[50.0, 0.0, 31.5], [0.0, 50.0, 31.5], [0.0, 0.0, 1.0]];

/// A valid 64x64 two-frame scene.json in a fresh temp folder; `edit` may
/// change the frames (color path, depth, pose) and K before it is written.
fn json_scene(
    name: &str,
    edit: impl FnOnce(&Path, &mut Vec<json::FrameSpec>, &mut [[f64; 3]; 3], &mut (u32, u32)),
) -> (tempfile::TempDir, PathBuf) {
    let tmp = temp_dir(name);
    let dir = tmp.path();
    for i in 0..2 {
        write_png(&dir.join(format!("color/{i:06}.png")), 64, 64, i as u8 * 40);
    }
    let mut frames = vec![
        (
            "color/000000.png".to_string(),
            None,
            pose([1.0, 1.0, 1.5], 0.0),
        ),
        (
            "color/000001.png".to_string(),
            None,
            pose([1.2, 1.0, 1.5], 10.0),
        ),
    ];
    let mut k = K64;
    let mut size = (64, 64);
    edit(dir, &mut frames, &mut k, &mut size);
    let file = dir.join("scene.json");
    json::write(&file, name, size, &k, &frames).unwrap_or_else(|e| panic!("{e}"));
    (tmp, file)
}

fn load_err(path: &Path, opts: &LoadOptions) -> SceneError {
    match Scene::load(path, opts) {
        Ok(_) => panic!("{} loaded but should fail", path.display()),
        Err(e) => {
            println!("expected error: {e}");
            e
        }
    }
}

fn assert_names_frame(e: &SceneError, index: usize, path_part: &str) {
    let msg = e.to_string();
    assert!(
        msg.contains(&format!("frame {index}")),
        "`{msg}` does not name frame {index}"
    );
    assert!(
        msg.contains(path_part),
        "`{msg}` does not name `{path_part}`"
    );
    assert_eq!(e.frame().map(|f| f.index), Some(index), "{e:?}");
}

#[test]
fn valid_json_scene_loads() {
    let (_tmp, file) = json_scene("valid", |_, _, _, _| {});
    let s = Scene::load(&file, &LoadOptions::default()).unwrap_or_else(|e| panic!("{e}"));
    assert_eq!(
        (s.width, s.height, s.len(), s.format),
        (64, 64, 2, SceneFormat::Json)
    );
    assert_eq!(s.intrinsics[0][2], 31.5);
    // Folder path finds scene.json too.
    let parent = file.parent().unwrap_or_else(|| panic!("no parent"));
    assert_eq!(
        Scene::load(parent, &LoadOptions::default())
            .map(|s| s.len())
            .ok(),
        Some(2)
    );
    let rgb = s.load_rgb(1).unwrap_or_else(|e| panic!("{e}"));
    assert_eq!(rgb.len(), 64 * 64 * 3);
    assert_eq!(&rgb[..3], &[40, 0, 40]);
    assert!(matches!(
        s.load_rgb(2),
        Err(SceneError::FrameIndex { index: 2, count: 2 })
    ));
}

#[test]
fn missing_frame_is_named() {
    let (_tmp, file) = json_scene("missing", |dir, _, _, _| {
        std::fs::remove_file(dir.join("color/000001.png")).unwrap_or_else(|e| panic!("{e}"));
    });
    let e = load_err(&file, &LoadOptions::default());
    assert!(matches!(e, SceneError::MissingFrame { .. }), "{e:?}");
    assert_names_frame(&e, 1, "000001.png");
}

#[test]
fn unreadable_frame_is_named() {
    let (_tmp, file) = json_scene("unreadable", |dir, _, _, _| {
        std::fs::write(dir.join("color/000001.png"), b"not an image")
            .unwrap_or_else(|e| panic!("{e}"));
    });
    let e = load_err(&file, &LoadOptions::default());
    assert!(matches!(e, SceneError::UnreadableFrame { .. }), "{e:?}");
    assert_names_frame(&e, 1, "000001.png");
}

#[test]
fn mixed_sizes_are_rejected() {
    let (_tmp, file) = json_scene("mixed", |dir, _, _, _| {
        write_png(&dir.join("color/000001.png"), 96, 64, 1)
    });
    let e = load_err(&file, &LoadOptions::default());
    assert!(
        matches!(
            e,
            SceneError::SizeMismatch {
                found: (96, 64),
                expected: (64, 64),
                ..
            }
        ),
        "{e:?}"
    );
    assert_names_frame(&e, 1, "000001.png");
    // A declared size that the images do not have is caught at frame 0.
    let (_tmp, file) = json_scene("declared", |_, _, _, size| *size = (640, 480));
    let e = load_err(&file, &LoadOptions::default());
    assert!(matches!(e, SceneError::SizeMismatch { .. }), "{e:?}");
    assert_names_frame(&e, 0, "000000.png");
}

#[test]
fn odd_size_needs_resize() {
    let (_tmp, file) = json_scene("odd", |dir, _, k, size| {
        for i in 0..2 {
            write_png(&dir.join(format!("color/{i:06}.png")), 100, 75, i as u8);
        }
        *k = [[80.0, 0.0, 50.0], [0.0, 80.0, 37.5], [0.0, 0.0, 1.0]];
        *size = (100, 75);
    });
    let e = load_err(&file, &LoadOptions::default());
    assert!(
        matches!(
            e,
            SceneError::SizeNotMultiple {
                width: 100,
                height: 75,
                multiple: 32,
                ..
            }
        ),
        "{e:?}"
    );
    assert_names_frame(&e, 0, "000000.png");
    assert!(e.to_string().contains("resize"));
    let opts = LoadOptions {
        resize: Some((64, 64)),
        ..Default::default()
    };
    let s = Scene::load(&file, &opts).unwrap_or_else(|e| panic!("{e}"));
    assert_eq!((s.width, s.height, s.source_size), (64, 64, (100, 75)));
    assert_eq!(
        s.intrinsics[0],
        [80.0 * 0.64, 0.0, 50.0 * 0.64].map(|v| v as f32)
    );
    assert_eq!(
        s.intrinsics[1],
        [0.0, 80.0 * 64.0 / 75.0, 37.5 * 64.0 / 75.0].map(|v| v as f32)
    );
    assert_eq!(s.load_rgb(0).map(|v| v.len()).ok(), Some(64 * 64 * 3));
    let bad = LoadOptions {
        resize: Some((0, 64)),
        ..Default::default()
    };
    assert!(matches!(
        load_err(&file, &bad),
        SceneError::InvalidResize { .. }
    ));
}

#[test]
fn nan_pose_is_named() {
    let (_tmp, file) = json_scene("nan", |_, frames, _, _| frames[1].2[1][3] = f64::NAN);
    let e = load_err(&file, &LoadOptions::default());
    assert!(
        matches!(e, SceneError::NonFinitePose { row: 1, col: 3, .. }),
        "{e:?}"
    );
    assert_names_frame(&e, 1, "000001.png");
    assert!(e.to_string().contains("frames[1].pose_cam_to_world"));
    // Python's json.dump writes bare NaN / Infinity tokens.
    let text = std::fs::read_to_string(&file).unwrap_or_else(|e| panic!("{e}"));
    std::fs::write(&file, text.replacen("null", "Infinity", 1)).unwrap_or_else(|e| panic!("{e}"));
    let e = load_err(&file, &LoadOptions::default());
    assert!(matches!(e, SceneError::NonFinitePose { .. }), "{e:?}");
}

#[test]
fn non_rigid_poses_are_rejected() {
    let cases: [(&str, PoseEdit, &str); 3] = [
        (
            "scaled",
            |p| {
                for r in p.iter_mut().take(3) {
                    for v in r.iter_mut().take(3) {
                        *v *= 1.01;
                    }
                }
            },
            "R^T R",
        ),
        (
            "mirror",
            |p| {
                for r in p.iter_mut().take(3) {
                    r[0] = -r[0];
                }
            },
            "det",
        ),
        ("lastrow", |p| p[3][0] = 0.5, "last row"),
    ];
    for (name, edit, check) in cases {
        let (_tmp, file) = json_scene(name, |_, frames, _, _| edit(&mut frames[1].2));
        let e = load_err(&file, &LoadOptions::default());
        assert!(
            matches!(e, SceneError::NonRigidPose { .. }),
            "{name}: {e:?}"
        );
        assert!(e.to_string().contains(check), "{name}: {e}");
        assert_names_frame(&e, 1, "000001.png");
    }
    // Within tolerance (6-decimal rounding like ScanNet's pose files) is fine.
    let (_tmp, file) = json_scene("rounded", |_, frames, _, _| {
        for r in frames[1].2.iter_mut() {
            for v in r.iter_mut() {
                *v = (*v * 1e6).round() / 1e6;
            }
        }
    });
    assert!(Scene::load(&file, &LoadOptions::default()).is_ok());
}

#[test]
fn bad_intrinsics_are_rejected() {
    let edits: [(&str, KEdit); 4] = [
        ("cx-outside", |k| k[0][2] = 70.0),
        ("cy-negative", |k| k[1][2] = -1.0),
        ("fx-zero", |k| k[0][0] = 0.0),
        ("not-pinhole", |k| k[2][0] = 0.1),
    ];
    for (name, edit) in edits {
        let (_tmp, file) = json_scene(name, |_, _, k, _| edit(k));
        let e = load_err(&file, &LoadOptions::default());
        assert!(
            matches!(e, SceneError::InvalidIntrinsics { .. }),
            "{name}: {e:?}"
        );
    }
}

#[test]
fn single_frame_is_too_few() {
    let (_tmp, file) = json_scene("single", |_, frames, _, _| {
        frames.truncate(1);
    });
    let e = load_err(&file, &LoadOptions::default());
    assert!(
        matches!(
            e,
            SceneError::TooFewFrames {
                found: 1,
                needed: 2,
                ..
            }
        ),
        "{e:?}"
    );
}

#[test]
fn not_a_scene() {
    let tmp = temp_dir("empty");
    let dir = tmp.path();
    assert!(matches!(
        load_err(dir, &LoadOptions::default()),
        SceneError::NotAScene { .. }
    ));
    let file = dir.join("scene.json");
    std::fs::write(&file, "{\"format\": \"cvrecon-scene/9\"}").unwrap_or_else(|e| panic!("{e}"));
    assert!(matches!(
        load_err(&file, &LoadOptions::default()),
        SceneError::Parse { .. }
    ));
}

fn write_text(path: &Path, text: &str) {
    if let Some(p) = path.parent() {
        std::fs::create_dir_all(p).unwrap_or_else(|e| panic!("{e}"));
    }
    std::fs::write(path, text).unwrap_or_else(|e| panic!("{e}"));
}

fn pose_text(p: &[[f64; 4]; 4]) -> String {
    p.iter()
        .map(|r| {
            r.iter()
                .map(|v| format!("{v:.6}"))
                .collect::<Vec<_>>()
                .join(" ")
        })
        .collect::<Vec<_>>()
        .join("\n")
}

#[test]
fn scannet_folder() {
    let tmp = temp_dir("scannet");
    let dir = tmp.path();
    for i in 0..3u32 {
        let img = image::RgbImage::from_pixel(96, 64, image::Rgb([10 * i as u8, 20, 30]));
        let p = dir.join(format!("color/{i}.jpg"));
        std::fs::create_dir_all(dir.join("color")).unwrap_or_else(|e| panic!("{e}"));
        img.save(&p).unwrap_or_else(|e| panic!("{e}"));
        write_text(
            &dir.join(format!("pose/{i}.txt")),
            &pose_text(&pose([0.1 * f64::from(i), 0.0, 1.5], 0.0)),
        );
    }
    // Frame 10 sorts after 2 (numeric order).
    image::RgbImage::from_pixel(96, 64, image::Rgb([1, 2, 3]))
        .save(dir.join("color/10.jpg"))
        .unwrap_or_else(|e| panic!("{e}"));
    write_text(
        &dir.join("pose/10.txt"),
        "-inf -inf -inf -inf\n-inf -inf -inf -inf\n-inf -inf -inf -inf\n-inf -inf -inf -inf\n",
    );
    write_text(
        &dir.join("intrinsic/intrinsic_color.txt"),
        "60 0 47.5 0\n0 60 31.5 0\n0 0 1 0\n0 0 0 1\n",
    );
    let e = load_err(dir, &LoadOptions::default());
    assert!(matches!(e, SceneError::NonFinitePose { .. }), "{e:?}");
    assert_names_frame(&e, 3, "10.jpg");
    assert!(e.to_string().contains("10.txt"));
    let opts = LoadOptions {
        drop_nonfinite_poses: true,
        ..Default::default()
    };
    let s = Scene::load(dir, &opts).unwrap_or_else(|e| panic!("{e}"));
    assert_eq!(s.format, SceneFormat::ScanNet);
    assert_eq!(
        s.frames.iter().map(|f| f.id.as_str()).collect::<Vec<_>>(),
        ["0", "1", "2"]
    );
    assert_eq!(s.intrinsics[0], [60.0, 0.0, 47.5]);
    assert!((s.frames[2].pose[0][3] - 0.2).abs() < 1e-9);
    assert_eq!(s.load_rgb(2).map(|v| v.len()).ok(), Some(96 * 64 * 3));
    // A missing pose file names the frame and the pose file.
    std::fs::remove_file(dir.join("pose/1.txt")).unwrap_or_else(|e| panic!("{e}"));
    let e = load_err(dir, &opts);
    assert!(matches!(e, SceneError::MissingFrame { .. }), "{e:?}");
    assert_names_frame(&e, 1, "1.txt");
}

#[test]
fn ios_logger_capture() {
    let tmp = temp_dir("arkit");
    let dir = tmp.path();
    // 3 frames at 30 Hz, poses at 60 Hz; Frames.txt intrinsics at 1920x1440.
    let mut frames_txt = String::new();
    for i in 0..3 {
        frames_txt += &format!(
            "{:.6},{i},1440.0,1440.0,960.0,720.0\n",
            10.0 + f64::from(i) / 30.0
        );
        write_png(&dir.join(format!("frames/{i:05}.png")), 64, 64, i as u8);
    }
    write_png(&dir.join("frames/00000_512.png"), 32, 32, 0); // SimpleRecon cache copy: ignored
    write_text(&dir.join("Frames.txt"), &frames_txt);
    let (c, s) = (
        std::f64::consts::FRAC_PI_4.cos(),
        std::f64::consts::FRAC_PI_4.sin(),
    );
    let mut poses_txt = String::new();
    for j in 0..8 {
        let ts = 10.0 + f64::from(j) / 60.0 - 0.001;
        // Frame 1 (j = 2): 90° about ARKit's up axis (y); the others identity.
        let q = if j == 2 {
            [c, 0.0, s, 0.0]
        } else {
            [1.0, 0.0, 0.0, 0.0]
        };
        poses_txt += &format!(
            "{ts:.6},{},{},{},{},{},{},{}\n",
            0.1 * f64::from(j),
            1.6,
            -0.3,
            q[0],
            q[1],
            q[2],
            q[3]
        );
    }
    write_text(&dir.join("ARposes.txt"), &poses_txt);
    let sc = Scene::load(dir, &LoadOptions::default()).unwrap_or_else(|e| panic!("{e}"));
    assert_eq!(
        (sc.format, sc.len(), sc.width),
        (SceneFormat::IosLogger, 3, 64)
    );
    // K scaled from 1920x1440 to 64x64.
    let k = sc.intrinsics;
    assert!(
        (f64::from(k[0][0]) - 1440.0 * 64.0 / 1920.0).abs() < 1e-4
            && (f64::from(k[1][2]) - 32.0).abs() < 1e-4
    );
    let axis = |f: usize, col: usize| [0, 1, 2].map(|r| sc.frames[f].pose[r][col]);
    let close = |a: [f64; 3], b: [f64; 3]| a.iter().zip(b).all(|(x, y)| (x - y).abs() < 1e-9);
    // Identity ARKit pose: camera looks along ARKit −z = world +y (z up), image down = world −z.
    assert!(close(axis(0, 2), [0.0, 1.0, 0.0]), "{:?}", axis(0, 2));
    assert!(close(axis(0, 1), [0.0, 0.0, -1.0]), "{:?}", axis(0, 1));
    // ARKit translation (x, y_up, z) → (x, −z, y_up); frame 0 took pose j = 0.
    assert!(close(axis(0, 3), [0.0, 0.3, 1.6]), "{:?}", axis(0, 3));
    // Frame 1 took pose j = 2 (nearest timestamp): yaw 90° left → looks along world −x.
    assert!(close(axis(1, 2), [-1.0, 0.0, 0.0]), "{:?}", axis(1, 2));
    assert!(close(axis(1, 3), [0.2, 0.3, 1.6]), "{:?}", axis(1, 3));

    // Varying intrinsics name the frame.
    write_text(
        &dir.join("Frames.txt"),
        &frames_txt.replacen(
            ",1440.0,1440.0,960.0,720.0\n10.033333,1,1440.0",
            ",1440.0,1440.0,960.0,720.0\n10.033333,1,1600.0",
            1,
        ),
    );
    let e = load_err(dir, &LoadOptions::default());
    assert!(matches!(e, SceneError::InvalidIntrinsics { .. }), "{e:?}");
    assert_names_frame(&e, 1, "00001.png");
    write_text(&dir.join("Frames.txt"), &frames_txt);

    // Count mismatch and the unextracted video.
    std::fs::remove_file(dir.join("frames/00002.png")).unwrap_or_else(|e| panic!("{e}"));
    assert!(matches!(
        load_err(dir, &LoadOptions::default()),
        SceneError::FrameCountMismatch {
            expected: 3,
            found: 2,
            ..
        }
    ));
    std::fs::remove_dir_all(dir.join("frames")).unwrap_or_else(|e| panic!("{e}"));
    write_text(&dir.join("Frames.m4v"), "");
    let e = load_err(dir, &LoadOptions::default());
    assert!(matches!(e, SceneError::VideoNotExtracted { .. }), "{e:?}");
    assert!(e.to_string().contains("ffmpeg"));
}

#[test]
fn keyframe_params_are_consistent() {
    let (_tmp, file) = json_scene("params", |_, _, _, _| {});
    let s = Scene::load(&file, &LoadOptions::default()).unwrap_or_else(|e| panic!("{e}"));
    let p = keyframe_params(&s, 1, Some(&[0; 7])).unwrap_or_else(|e| panic!("{e}"));
    check_params(&s, &p, 1, &[0; 7]);
    let inv = keyframe_params(&s, 1, None).unwrap_or_else(|e| panic!("{e}"));
    assert_eq!(inv.info, [1, 1, 0, 0]);
    assert!(
        inv.pose_dist.iter().all(|d| d[0].abs() < 1e-3),
        "{:?}",
        inv.pose_dist
    );
    assert_eq!(bytemuck::bytes_of(&p).len(), 2032);
    assert!(keyframe_params(&s, 5, None).is_err());
}

/// Checks a KeyframeParams block against an independent f64 computation.
fn check_params(s: &Scene, p: &KeyframeParams, kf: usize, srcs: &[usize; 7]) {
    type M = [[f64; 4]; 4];
    let mul = |a: &M, b: &M| {
        let mut c = [[0.0; 4]; 4];
        for i in 0..4 {
            for j in 0..4 {
                c[i][j] = (0..4).map(|k| a[i][k] * b[k][j]).sum();
            }
        }
        c
    };
    // Rigid inverse in f64.
    let inv = |a: &M| {
        let mut c = [[0.0; 4]; 4];
        for i in 0..3 {
            for j in 0..3 {
                c[i][j] = a[j][i];
            }
            c[i][3] = -(0..3).map(|k| a[k][i] * a[k][3]).sum::<f64>();
        }
        c[3][3] = 1.0;
        c
    };
    let widen = |r: &poses::Rows4| r.map(|row| row.map(f64::from));
    let mut worst = 0.0f64;
    let mut cmp = |what: &str, got: &poses::Rows4, want: &M, tol: f64| {
        for i in 0..4 {
            for j in 0..4 {
                let d = (f64::from(got[i][j]) - want[i][j]).abs();
                worst = worst.max(d / (tol * (1.0 + want[i][j].abs())));
                assert!(
                    d <= tol * (1.0 + want[i][j].abs()),
                    "{what}[{i}][{j}]: {} vs {}",
                    got[i][j],
                    want[i][j]
                );
            }
        }
    };
    let pt = s.frames[kf].pose_f32();
    let k = s.intrinsics_f64();
    let k4 = |sc: f64| {
        let mut m = [[0.0; 4]; 4];
        for i in 0..3 {
            for j in 0..3 {
                m[i][j] = k[i][j] * if i < 2 { sc } else { 1.0 };
            }
        }
        m[3][3] = 1.0;
        m
    };
    cmp("cam_to_world", &p.cam_to_world, &pt, 1e-7);
    cmp("world_to_cam", &p.world_to_cam, &inv(&pt), 1e-6);
    cmp("k8", &p.k8, &k4(0.125), 1e-7);
    let eye = mul(&widen(&p.k8), &widen(&p.k8_inv));
    // Entries are sums of f32 products of magnitude ~40: ulp-level error ~5e-6.
    cmp("k8·k8_inv", &rows_f32(&eye), &identity(), 2e-5);
    for (l, sc) in [1.0 / 16.0, 1.0 / 8.0, 0.25].iter().enumerate() {
        cmp("proj", &p.proj[l], &mul(&k4(*sc), &inv(&pt)), 1e-5);
    }
    for (i, &src) in srcs.iter().enumerate() {
        let ps = s.frames[src].pose_f32();
        let e = mul(&inv(&ps), &pt);
        let q = mul(&inv(&pt), &ps);
        cmp("src_from_cur", &p.src_from_cur[i], &e, 1e-6);
        cmp("cur_from_src", &p.cur_from_src[i], &q, 1e-6);
        cmp("src_proj", &p.src_proj[i], &mul(&k4(0.125), &e), 1e-5);
        let t = [q[0][3], q[1][3], q[2][3]];
        for (a, ta) in t.iter().enumerate() {
            assert!((f64::from(p.src_center[i][a]) - ta).abs() < 1e-6);
        }
        let tr = q[0][0] + q[1][1] + q[2][2];
        let r = (2.0 * (1.0 - tr.min(3.0) / 3.0)).sqrt();
        let tn = (t[0] * t[0] + t[1] * t[1] + t[2] * t[2]).sqrt();
        let want = [(r * r + tn * tn).sqrt(), r, tn];
        for a in 0..3 {
            // ρR of nearly equal rotations is a square root of a small difference: 1e-3 abs.
            assert!(
                (f64::from(p.pose_dist[i][a]) - want[a]).abs() < 1e-3,
                "pose_dist {a}: {:?} vs {want:?}",
                p.pose_dist[i]
            );
        }
    }
    println!("keyframe {kf}: worst matrix error vs f64 = {worst:.3} of the tolerance");
}

fn identity() -> [[f64; 4]; 4] {
    let mut m = [[0.0; 4]; 4];
    for (i, r) in m.iter_mut().enumerate() {
        r[i] = 1.0;
    }
    m
}

fn rows_f32(m: &[[f64; 4]; 4]) -> poses::Rows4 {
    m.map(|r| r.map(|v| v as f32))
}

// ---------------------------------------------------------------- case-a

struct CaseA {
    scene: Scene,
    golden: Golden,
}

fn case_a() -> Option<CaseA> {
    // This crate lives in `engine/model`; the repository root is two levels up.
    let root = Path::new(env!("CARGO_MANIFEST_DIR")).parent()?.parent()?;
    let Some(shared) = crate::golden::shared_dir(root) else {
        println!("SKIPPED: shared fixtures not found (set CVRECON_SHARED)");
        return None;
    };
    let dir = shared.join("fixtures").join("case-a");
    let golden = dir.join("golden.safetensors");
    if !golden.is_file() {
        println!("SKIPPED: {} missing", golden.display());
        return None;
    }
    let scene =
        Scene::load(&dir, &LoadOptions::default()).unwrap_or_else(|e| panic!("case-a: {e}"));
    let golden = Golden::open(&golden).unwrap_or_else(|e| panic!("{e}"));
    Some(CaseA { scene, golden })
}

fn ints(g: &Golden, name: &str) -> Vec<i64> {
    g.int(name).unwrap_or_else(|e| panic!("{e}")).data
}

#[test]
fn case_a_keyframes_and_sources() {
    let Some(c) = case_a() else { return };
    assert_eq!(c.scene.len(), 36);
    assert_eq!(
        remove_redundant(&c.scene, 15.0, 0.1),
        vec![0, 3, 6, 9, 12, 16, 20, 23, 26, 29, 32, 35]
    );
    let tuples = SourceTuples::generate(&c.scene, &SourceOptions::default());
    assert!(!tuples.has(0) && (1..36).all(|f| tuples.has(f)));
    let kf = select_keyframes(&c.scene, &tuples, &KeyframeOptions::default())
        .unwrap_or_else(|e| panic!("{e}"));
    let want_kf: Vec<usize> = ints(&c.golden, "keyframes")
        .into_iter()
        .map(|v| v as usize)
        .collect();
    assert_eq!(kf, want_kf);
    let want_src: Vec<usize> = ints(&c.golden, "sources")
        .into_iter()
        .map(|v| v as usize)
        .collect();
    let report = |name: &str, t: &SourceTuples| {
        let (mut exact, mut same_set, mut slots) = (0, 0, 0);
        for (i, &k) in kf.iter().enumerate() {
            let got = t
                .get(k)
                .map(|x| x.sources)
                .unwrap_or_else(|| panic!("no tuple for {k}"));
            let want = &want_src[i * 7..(i + 1) * 7];
            exact += usize::from(got == want);
            let (mut a, mut b) = (got.to_vec(), want.to_vec());
            a.sort_unstable();
            b.sort_unstable();
            same_set += usize::from(a == b);
            slots += got.iter().zip(want).filter(|(x, y)| x == y).count();
        }
        println!(
            "sources ({name}): {exact}/{} tuples exact, {same_set} same multiset, {slots}/{} slots equal",
            kf.len(),
            kf.len() * 7
        );
        exact
    };
    assert_eq!(report("python-random padding", &tuples), kf.len());
    let recent = SourceTuples::generate(
        &c.scene,
        &SourceOptions {
            padding: SourcePadding::Recent,
            ..Default::default()
        },
    );
    report("recent padding", &recent);
    // The pose rule alone (no padding) is deterministic and must match golden's
    // leading entries.
    for (i, &k) in kf.iter().enumerate() {
        let t = recent
            .get(k)
            .copied()
            .unwrap_or_else(|| panic!("no tuple for {k}"));
        assert_eq!(
            &t.sources[..t.n_selected],
            &want_src[i * 7..i * 7 + t.n_selected],
            "keyframe {k}"
        );
    }
    // Golden overrides round-trip.
    let arr: Vec<[usize; 7]> = want_src
        .chunks(7)
        .map(|c| c.try_into().unwrap_or([0; 7]))
        .collect();
    let over = SourceTuples::from_lists(&c.scene, &want_kf, &arr).unwrap_or_else(|e| panic!("{e}"));
    assert_eq!(
        over.for_keyframes(&kf),
        arr.iter().map(|a| Some(*a)).collect::<Vec<_>>()
    );
}

#[test]
fn case_a_grid_and_coarse_voxels() {
    let Some(c) = case_a() else { return };
    let fine = crate::model::decimal_f64(crate::model::ModelConfig::VOXEL_SIZES[2]);
    let g = SceneGrid::new(&c.scene, fine);
    // The float64 minimum of fixtures/README.md §3, bit for bit.
    assert_eq!(
        g.origin,
        [-3.7098818221502867, -0.4331550598671843, -1.926265853485976]
    );
    let f = |n: &str| c.golden.f32(n).unwrap_or_else(|e| panic!("{e}")).data;
    assert_eq!(g.origin_f32().to_vec(), f("grid.origin"));
    assert_eq!(g.maxbound.map(|v| v as f32).to_vec(), f("grid.maxbound"));
    assert_eq!(
        g.coarse_dims.map(i64::from).to_vec(),
        ints(&c.golden, "grid.coarse_dims")
    );
    let tiles: Vec<i64> = g.tiles.iter().flatten().map(|&v| i64::from(v)).collect();
    assert_eq!(tiles, ints(&c.golden, "tiles.origin_ind"));
    let (idx, pos) = coarse_voxels(&g);
    let want: Vec<i64> = ints(&c.golden, "coarse.coords");
    assert_eq!(idx.len() * 3, want.len());
    let got: Vec<i64> = idx.iter().flatten().map(|&v| i64::from(v)).collect();
    assert_eq!(got, want, "coarse coords differ from golden order");
    // Exact positions (bits from NumPy: float32(l*0.16 + (t*0.16 + o64))).
    let at = |t: usize, l: [usize; 3]| {
        pos[t * grid::TILE_VOXELS + (l[0] * 24 + l[1]) * 12 + l[2]].map(f32::to_bits)
    };
    assert_eq!(at(0, [0, 0, 0]), [3228397236, 3202205312, 3220606945]);
    let t = g.tiles.iter().position(|t| *t == [24, 24, 12]).unwrap_or(0);
    assert_eq!(at(t, [23, 5, 11]), [1081334010, 1082564217, 1071675996]);
    let t = g.tiles.iter().position(|t| *t == [48, 0, 24]).unwrap_or(0);
    assert_eq!(at(t, [7, 19, 3]), [1084416576, 1076287116, 1075393265]);
    // Views per tile with V = 11 (every keyframe), as golden tiles.frame_inds.
    let kf: Vec<usize> = ints(&c.golden, "keyframes")
        .into_iter()
        .map(|v| v as usize)
        .collect();
    let views = grid::tile_views(&c.scene, &g, &kf, 11).unwrap_or_else(|e| panic!("{e}"));
    let got: Vec<i64> = views.iter().flatten().map(|&v| v as i64).collect();
    assert_eq!(got, ints(&c.golden, "tiles.frame_inds"));
    // With fewer views than keyframes each tile takes V distinct keyframes that see it.
    let views = grid::tile_views(&c.scene, &g, &kf, 4).unwrap_or_else(|e| panic!("{e}"));
    assert!(grid::tile_views(&c.scene, &g, &[99], 4).is_err());
    assert!(views
        .iter()
        .all(|v| v.len() == 4 && v.iter().all(|&i| i < kf.len())));
}

#[test]
fn case_a_keyframe_params_and_rgb() {
    let Some(c) = case_a() else { return };
    let kf: Vec<usize> = ints(&c.golden, "keyframes")
        .into_iter()
        .map(|v| v as usize)
        .collect();
    let src: Vec<usize> = ints(&c.golden, "sources")
        .into_iter()
        .map(|v| v as usize)
        .collect();
    for (i, &k) in kf.iter().enumerate().step_by(5) {
        let s: [usize; 7] = src[i * 7..i * 7 + 7].try_into().unwrap_or([0; 7]);
        let p = keyframe_params(&c.scene, k, Some(&s)).unwrap_or_else(|e| panic!("{e}"));
        check_params(&c.scene, &p, k, &s);
        // K8⁻¹ of case-a: 1/(fx/8) and −cx/fx.
        assert!(
            (f64::from(p.k8_inv[0][0]) - 8.0 / 577.870605).abs() < 1e-9
                && (f64::from(p.k8_inv[0][2]) + 319.5 / 577.870605).abs() < 1e-6
        );
    }
    let rgb = c.scene.load_rgb(3).unwrap_or_else(|e| panic!("{e}"));
    assert_eq!(rgb.len(), 640 * 480 * 3);
    let img = image::open(&c.scene.frames[3].color_path)
        .unwrap_or_else(|e| panic!("{e}"))
        .to_rgb8();
    assert_eq!(rgb, img.into_raw());
}

#[test]
fn in_memory_scene_from_poses() {
    let k = [[50.0, 0.0, 32.0], [0.0, 50.0, 16.0], [0.0, 0.0, 1.0]];
    let poses = vec![pose([0.0, 0.0, 1.5], 0.0), pose([0.2, 0.0, 1.5], 0.0)];
    let s = Scene::from_poses("live", 64, 32, k, poses.clone()).unwrap_or_else(|e| panic!("{e}"));
    assert_eq!(
        (s.len(), s.format, s.width, s.height),
        (2, SceneFormat::InMemory, 64, 32)
    );
    assert_eq!(s.frames[1].pose, poses[1]);
    // No files: the colour comes from a FrameSource; the error names the frame without a path.
    let e = s
        .load_rgb(1)
        .err()
        .map(|e| e.to_string())
        .unwrap_or_default();
    assert!(e.starts_with("frame 1: "), "{e}");
    let mut bad = poses.clone();
    bad[1][0][1] = 0.3;
    let e = Scene::from_poses("live", 64, 32, k, bad).err();
    assert!(matches!(e, Some(SceneError::NonRigidPose { .. })), "{e:?}");
    assert!(Scene::from_poses("live", 60, 32, k, poses.clone()).is_err());
    let mut k_out = k;
    k_out[1][2] = 40.0;
    assert!(Scene::from_poses("live", 64, 32, k_out, poses).is_err());
}
