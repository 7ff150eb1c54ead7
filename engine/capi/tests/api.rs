//! The C API called from Rust: argument checks, statuses, messages, and that
//! a failed call changes nothing. Sessions run with the validation layer on;
//! any validation message fails a test.

use cvrecon_capi::cvr_status::*;
use cvrecon_capi::*;
use std::ffi::{CStr, CString};
use std::ptr::{null, null_mut};

fn last_error() -> String {
    // SAFETY: cvr_last_error returns a valid NUL-terminated string.
    unsafe { CStr::from_ptr(cvr_last_error()) }
        .to_string_lossy()
        .into_owned()
}

fn options(model: Option<&CString>) -> cvr_options {
    cvr_options {
        model_path: model.map_or(null(), |m| m.as_ptr()),
        storage: CVR_STORAGE_FP16,
        device_index: -1,
        max_tiles: 1,
        max_device_bytes: 0,
        validation: 1,
        fragment_every: 0,
        fragment_window: 0,
    }
}

/// A session on the embedded seeded model, destroyed (after checking the
/// validation log) on drop.
struct Session(*mut cvr_session);

impl Session {
    fn new() -> Session {
        let mut st = CVR_INTERNAL;
        // SAFETY: valid options and status pointer.
        let s = unsafe { cvr_session_create(&options(None), &mut st) };
        assert_eq!(st, CVR_OK, "{}", last_error());
        assert!(!s.is_null());
        Session(s)
    }

    fn stats(&self) -> cvr_stats {
        let mut out = cvr_stats::default();
        // SAFETY: a live session and a writable cvr_stats.
        assert_eq!(unsafe { cvr_get_stats(self.0, &mut out) }, CVR_OK);
        out
    }
}

impl Drop for Session {
    fn drop(&mut self) {
        let mut n = 0u32;
        // SAFETY: a live session, destroyed once.
        unsafe {
            assert_eq!(cvr_validation_messages(self.0, &mut n), CVR_OK);
            let msg = last_error();
            cvr_session_destroy(self.0);
            if !std::thread::panicking() {
                assert_eq!(n, 0, "validation messages, the last: {msg}");
            }
        }
    }
}

/// (what, rgb, w, h, pose, K, expected status, expected message part)
type Case<'a> = (
    &'a str,
    *const u8,
    u32,
    u32,
    *const f32,
    *const f32,
    cvr_status,
    &'a str,
);

const W: u32 = 64;
const H: u32 = 32;
const K: [f32; 9] = [50.0, 0.0, 32.0, 0.0, 50.0, 16.0, 0.0, 0.0, 1.0];

fn pose(x: f32) -> [f32; 16] {
    [
        1.0, 0.0, 0.0, x, 0.0, 1.0, 0.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 0.0, 1.0,
    ]
}

#[test]
fn null_arguments_and_bad_options() {
    // SAFETY: every pointer is NULL or valid.
    unsafe {
        let mut st = CVR_OK;
        assert!(cvr_session_create(null(), &mut st).is_null());
        assert_eq!(st, CVR_INVALID_ARGUMENT);
        assert!(last_error().contains("options is NULL"), "{}", last_error());
        let mut o = options(None);
        o.storage = 7;
        assert!(cvr_session_create(&o, &mut st).is_null());
        assert_eq!(st, CVR_INVALID_ARGUMENT);
        assert!(
            last_error().contains("options.storage = 7"),
            "{}",
            last_error()
        );
        let mut o = options(None);
        o.device_index = -2;
        assert!(cvr_session_create(&o, &mut st).is_null());
        assert!(
            last_error().contains("options.device_index = -2"),
            "{}",
            last_error()
        );
        let missing = CString::new("/nonexistent/model.ckpt").unwrap_or_default();
        assert!(cvr_session_create(&options(Some(&missing)), &mut st).is_null());
        assert_eq!(st, CVR_MODEL);
        assert!(
            last_error().contains("/nonexistent/model.ckpt"),
            "{}",
            last_error()
        );
        let rgb = vec![0u8; (W * H * 3) as usize];
        let p = pose(0.0);
        assert_eq!(
            cvr_add_frame(
                null_mut(),
                rgb.as_ptr(),
                W,
                H,
                p.as_ptr(),
                K.as_ptr(),
                null_mut()
            ),
            CVR_INVALID_ARGUMENT
        );
        assert!(last_error().contains("session is NULL"));
        assert_eq!(cvr_flush(null_mut()), CVR_INVALID_ARGUMENT);
        cvr_session_destroy(null_mut());
        assert!(!CStr::from_ptr(cvr_version()).to_bytes().is_empty());
    }
}

#[test]
fn bad_frames_change_nothing() {
    let s = Session::new();
    let rgb = vec![100u8; (W * H * 3) as usize];
    let mut kf = -1;
    // SAFETY: every pointer is NULL or valid; rgb holds W * H * 3 bytes.
    unsafe {
        let good = pose(0.0);
        let st = cvr_add_frame(s.0, rgb.as_ptr(), W, H, good.as_ptr(), K.as_ptr(), &mut kf);
        assert_eq!(st, CVR_OK, "{}", last_error());
        assert_eq!(kf, 0, "frame 0 is never a keyframe");
        let mut skew = pose(0.5);
        skew[1] = 0.2;
        let mut nan = pose(0.5);
        nan[7] = f32::NAN;
        let mut k_out = K;
        k_out[2] = -3.0;
        let p = pose(0.5);
        let cases: [Case; 8] = [
            (
                "null rgb",
                null(),
                W,
                H,
                p.as_ptr(),
                K.as_ptr(),
                CVR_INVALID_ARGUMENT,
                "rgb is NULL",
            ),
            (
                "null pose",
                rgb.as_ptr(),
                W,
                H,
                null(),
                K.as_ptr(),
                CVR_INVALID_ARGUMENT,
                "pose is NULL",
            ),
            (
                "null K",
                rgb.as_ptr(),
                W,
                H,
                p.as_ptr(),
                null(),
                CVR_INVALID_ARGUMENT,
                "K is NULL",
            ),
            (
                "zero width",
                rgb.as_ptr(),
                0,
                H,
                p.as_ptr(),
                K.as_ptr(),
                CVR_INVALID_ARGUMENT,
                "image size 0x32",
            ),
            (
                "other size",
                rgb.as_ptr(),
                32,
                H,
                p.as_ptr(),
                K.as_ptr(),
                CVR_BAD_FRAME,
                "frame 1: image size 32x32 differs",
            ),
            (
                "skewed pose",
                rgb.as_ptr(),
                W,
                H,
                skew.as_ptr(),
                K.as_ptr(),
                CVR_BAD_FRAME,
                "frame 1: pose is not rigid: R^T R = I",
            ),
            (
                "NaN pose",
                rgb.as_ptr(),
                W,
                H,
                nan.as_ptr(),
                K.as_ptr(),
                CVR_BAD_FRAME,
                "frame 1: pose has a non-finite entry at row 1, column 3",
            ),
            (
                "cx < 0",
                rgb.as_ptr(),
                W,
                H,
                p.as_ptr(),
                k_out.as_ptr(),
                CVR_BAD_FRAME,
                "frame 1: intrinsics are unusable: principal point",
            ),
        ];
        for (what, rgb, w, h, pose, k, want, msg) in cases {
            kf = -1;
            assert_eq!(
                cvr_add_frame(s.0, rgb, w, h, pose, k, &mut kf),
                want,
                "{what}: {}",
                last_error()
            );
            assert!(last_error().contains(msg), "{what}: {}", last_error());
            assert_eq!(kf, -1, "{what}: is_keyframe written");
            assert_eq!(s.stats().frames, 1, "{what}");
        }
        // Too few keyframes to flush, no mesh yet: refused, nothing changes.
        assert_eq!(cvr_flush(s.0), CVR_INVALID_ARGUMENT);
        assert!(last_error().contains("keyframe"), "{}", last_error());
        let (mut v, mut nv, mut f, mut nf) = (null(), 7u32, null(), 7u32);
        assert_eq!(
            cvr_mesh(s.0, &mut v, &mut nv, &mut f, &mut nf),
            CVR_INVALID_ARGUMENT
        );
        assert_eq!((nv, nf), (7, 7));
        assert_eq!(
            cvr_mesh(s.0, null_mut(), &mut nv, &mut f, &mut nf),
            CVR_INVALID_ARGUMENT
        );
        let out = std::env::temp_dir().join(format!("cvrecon-capi-{}.ply", std::process::id()));
        let path = CString::new(out.display().to_string()).unwrap_or_default();
        assert_eq!(cvr_write_mesh(s.0, path.as_ptr()), CVR_INVALID_ARGUMENT);
        assert!(!out.exists(), "no file without a mesh");
        assert_eq!(cvr_write_mesh(s.0, null()), CVR_INVALID_ARGUMENT);
        assert_eq!(cvr_get_stats(s.0, null_mut()), CVR_INVALID_ARGUMENT);
        // The good frame goes in.
        let st = cvr_add_frame(s.0, rgb.as_ptr(), W, H, p.as_ptr(), K.as_ptr(), &mut kf);
        assert_eq!(st, CVR_OK, "{}", last_error());
        assert_eq!(kf, 1);
        let stats = s.stats();
        assert_eq!((stats.frames, stats.keyframes), (2, 1));
    }
}

/// The scene reader: a small demo scene reads back frame by frame; bad
/// calls fail with a named message and write nothing.
#[test]
fn scene_reader_checks_its_arguments() {
    let dir = std::env::temp_dir().join(format!("cvrecon-capi-scene-{}", std::process::id()));
    let demo = cvrecon_demo::render_scene(&cvrecon_demo::DemoOptions {
        frames: 3,
        ..cvrecon_demo::DemoOptions::with_size(64, 32)
    })
    .expect("demo scene");
    cvrecon_demo::write_scene(&dir, &demo).expect("writing the scene");
    let path = CString::new(dir.display().to_string()).unwrap_or_default();
    let missing = CString::new(dir.join("nope").display().to_string()).unwrap_or_default();
    // SAFETY: valid C strings, writable outputs of the right sizes, and
    // handles from cvr_scene_open used until destroyed once.
    unsafe {
        let mut st = CVR_INTERNAL;
        assert!(cvr_scene_open(null(), &mut st).is_null());
        assert_eq!(st, CVR_INVALID_ARGUMENT);
        assert!(cvr_scene_open(missing.as_ptr(), &mut st).is_null());
        assert_eq!(st, CVR_INVALID_ARGUMENT);
        assert!(last_error().contains("nope"), "{}", last_error());
        let sc = cvr_scene_open(path.as_ptr(), &mut st);
        assert_eq!(st, CVR_OK, "{}", last_error());
        let (mut n, mut w, mut h) = (0u32, 0u32, 0u32);
        let mut k = [0f32; 9];
        assert_eq!(
            cvr_scene_info(sc, &mut n, &mut w, &mut h, k.as_mut_ptr()),
            CVR_OK
        );
        assert_eq!((n, w, h), (3, 64, 32));
        assert!(k[0] > 0.0 && k[8] == 1.0);
        assert_eq!(
            cvr_scene_info(null(), &mut n, null_mut(), null_mut(), null_mut()),
            CVR_INVALID_ARGUMENT
        );
        let mut rgb = vec![0u8; (w * h * 3) as usize];
        let mut pose = [0f32; 16];
        assert_eq!(
            cvr_scene_frame(sc, 2, rgb.as_mut_ptr(), rgb.len(), pose.as_mut_ptr()),
            CVR_OK
        );
        assert!(rgb.iter().any(|&b| b != 0));
        assert!((pose[15] - 1.0).abs() < 1e-6);
        let mut small = vec![7u8; rgb.len() - 1];
        assert_eq!(
            cvr_scene_frame(sc, 0, small.as_mut_ptr(), small.len(), pose.as_mut_ptr()),
            CVR_INVALID_ARGUMENT
        );
        assert!(last_error().contains("rgb_bytes"), "{}", last_error());
        assert!(small.iter().all(|&b| b == 7), "nothing written");
        assert_eq!(
            cvr_scene_frame(sc, 3, rgb.as_mut_ptr(), rgb.len(), pose.as_mut_ptr()),
            CVR_INVALID_ARGUMENT
        );
        assert!(last_error().contains("3 frames"), "{}", last_error());
        assert_eq!(
            cvr_scene_frame(sc, 0, null_mut(), rgb.len(), pose.as_mut_ptr()),
            CVR_INVALID_ARGUMENT
        );
        cvr_scene_destroy(sc);
        cvr_scene_destroy(null_mut());
    }
    let _ = std::fs::remove_dir_all(&dir);
}

/// Every `extern "C"` function of the library is declared in the header.
#[test]
fn header_declares_every_function() {
    let dir = std::path::Path::new(env!("CARGO_MANIFEST_DIR"));
    let src = std::fs::read_to_string(dir.join("src/lib.rs")).unwrap_or_default();
    let header = std::fs::read_to_string(dir.join("include/cvrecon.h")).unwrap_or_default();
    let names: Vec<&str> = src
        .split("extern \"C\" fn ")
        .skip(1)
        .filter_map(|rest| rest.split('(').next())
        .collect();
    assert!(names.len() >= 10, "{names:?}");
    for n in &names {
        assert!(
            header.contains(&format!(" {n}(")) || header.contains(&format!("*{n}(")),
            "{n} is not declared in include/cvrecon.h"
        );
    }
    let statuses = [
        ("CVR_OK", CVR_OK),
        ("CVR_INVALID_ARGUMENT", CVR_INVALID_ARGUMENT),
        ("CVR_BAD_FRAME", CVR_BAD_FRAME),
        ("CVR_DEVICE", CVR_DEVICE),
        ("CVR_MODEL", CVR_MODEL),
        ("CVR_OUT_OF_MEMORY", CVR_OUT_OF_MEMORY),
        ("CVR_INTERNAL", CVR_INTERNAL),
    ];
    let values = statuses.iter().map(|(n, v)| (*n, *v as i32)).chain([
        ("CVR_STORAGE_FP16", CVR_STORAGE_FP16),
        ("CVR_STORAGE_FP32", CVR_STORAGE_FP32),
    ]);
    for (name, v) in values {
        assert!(
            header.contains(&format!("{name} = {v}")),
            "{name} = {v} is not in the header"
        );
    }
}
