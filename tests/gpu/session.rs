//! The live session (`cvrecon_engine::session`): frame validation, the
//! online keyframe and source rules, and offline as one case of it.

use crate::common::*;
use cvrecon_engine::model::{HostModel, StorageDtype};
use cvrecon_engine::pipeline::{reconstruct, ReconstructOptions};
use cvrecon_engine::scene::{
    remove_redundant, select_keyframes, KeyframeOptions, LoadOptions, Scene, SourceOptions,
    SourceTuples,
};
use cvrecon_engine::session::{Reconstructor, SessionOptions};
use cvrecon_engine::Error;
use std::collections::{HashMap, HashSet};
use std::sync::Arc;

fn identity_pose(x: f32) -> [[f32; 4]; 4] {
    [
        [1.0, 0.0, 0.0, x],
        [0.0, 1.0, 0.0, 0.0],
        [0.0, 0.0, 1.0, 0.0],
        [0.0, 0.0, 0.0, 1.0],
    ]
}

/// (what, rgb, width, height, pose, K, expected message part)
type Case = (
    &'static str,
    Vec<u8>,
    u32,
    u32,
    [[f32; 4]; 4],
    [[f32; 3]; 3],
    &'static str,
);

/// The bad variants of a good frame 1 (`rgb`, `w` x `h`, K `k`, pose
/// `identity_pose(0.5)`): one wrong field each, with the message part it
/// must give.
fn bad_frame_cases(rgb: &[u8], w: u32, h: u32, k: [[f32; 3]; 3]) -> Vec<Case> {
    let mut skew = identity_pose(0.5);
    skew[0][1] = 0.1;
    let mut mirror = identity_pose(0.5);
    mirror[2][2] = -1.0;
    let mut last_row = identity_pose(0.5);
    last_row[3][0] = 0.5;
    let mut nan = identity_pose(0.5);
    nan[1][3] = f32::NAN;
    let mut k_neg = k;
    k_neg[1][1] = -1.0;
    let mut k_out = k;
    k_out[0][2] = 70.0;
    let mut k_moved = k;
    k_moved[0][0] = 52.0;
    let good = identity_pose(0.5);
    vec![
        (
            "short rgb",
            rgb[1..].to_vec(),
            w,
            h,
            good,
            k,
            "rgb has 6143 bytes",
        ),
        (
            "other size",
            vec![0; 64 * 64 * 3],
            64,
            64,
            good,
            k,
            "image size 64x64 differs",
        ),
        (
            "skewed rotation",
            rgb.to_vec(),
            w,
            h,
            skew,
            k,
            "pose is not rigid: R^T R = I",
        ),
        (
            "mirror",
            rgb.to_vec(),
            w,
            h,
            mirror,
            k,
            "pose is not rigid: det R = +1",
        ),
        (
            "last row",
            rgb.to_vec(),
            w,
            h,
            last_row,
            k,
            "pose is not rigid: last row",
        ),
        (
            "NaN pose",
            rgb.to_vec(),
            w,
            h,
            nan,
            k,
            "pose has a non-finite entry at row 1, column 3",
        ),
        (
            "fy < 0",
            rgb.to_vec(),
            w,
            h,
            good,
            k_neg,
            "intrinsics are unusable: focal",
        ),
        (
            "cx outside",
            rgb.to_vec(),
            w,
            h,
            good,
            k_out,
            "intrinsics are unusable: principal point",
        ),
        (
            "other K",
            rgb.to_vec(),
            w,
            h,
            good,
            k_moved,
            "intrinsics differ from frame 0's",
        ),
    ]
}

/// Each bad frame is a `BadFrame` for frame 1 whose message names the
/// field, and leaves the session at its one held frame.
fn check_bad_frames_rejected(s: &mut Reconstructor, cases: Vec<Case>) {
    for (what, rgb, w, h, pose, k, msg) in cases {
        let e = s.add_frame(&rgb, w, h, pose, k).expect_err(what);
        assert!(
            matches!(e, Error::BadFrame { frame: 1, .. }),
            "{what}: {e:?}"
        );
        let text = e.to_string();
        assert!(
            text.starts_with("frame 1: ") && text.contains(msg),
            "{what}: {text}"
        );
        assert_eq!(s.frame_count(), 1, "{what}");
        assert_eq!(s.stats().held_frames, 1, "{what}");
    }
}

/// A first frame of a size the network cannot take is rejected by a fresh
/// session, which stays empty.
fn check_bad_first_frame_size(gpu: &Gpu, good: [[f32; 4]; 4], k: [[f32; 3]; 3]) {
    let mut fresh = Reconstructor::new(
        gpu.ctx.clone(),
        Arc::new(
            cvrecon_demo::seeded_model(cvrecon_demo::DEFAULT_MODEL_SEED, StorageDtype::F32)
                .expect("seeded model"),
        ),
        SessionOptions::default(),
    )
    .expect("session");
    let e = fresh
        .add_frame(&vec![0; 40 * 32 * 3], 40, 32, good, k)
        .expect_err("40x32");
    assert!(e.to_string().contains("frame 0: image size 40x32"), "{e}");
    assert_eq!(fresh.frame_count(), 0);
}

/// Every bad argument is a `BadFrame` naming the field, and changes nothing.
#[test]
fn session_rejects_bad_frames_without_changing_state() {
    let gpu = Gpu::new();
    let model = cvrecon_demo::seeded_model(cvrecon_demo::DEFAULT_MODEL_SEED, StorageDtype::F32)
        .expect("seeded model");
    let mut s = Reconstructor::new(gpu.ctx.clone(), Arc::new(model), SessionOptions::default())
        .expect("session");
    let (w, h) = (64u32, 32u32);
    let k = [[50.0, 0.0, 32.0], [0.0, 50.0, 16.0], [0.0, 0.0, 1.0]];
    let rgb = vec![128u8; (w * h * 3) as usize];
    let ev = s
        .add_frame(&rgb, w, h, identity_pose(0.0), k)
        .expect("frame 0");
    assert!(
        ev.new_view && !ev.keyframe,
        "frame 0 has no sources: {ev:?}"
    );
    let good = identity_pose(0.5);
    check_bad_frames_rejected(&mut s, bad_frame_cases(&rgb, w, h, k));
    check_bad_first_frame_size(&gpu, good, k);
    // The good frame goes in; one keyframe is too few to flush, and that changes nothing.
    let ev = s.add_frame(&rgb, w, h, good, k).expect("frame 1");
    assert!(ev.keyframe && ev.keyframes == 1, "{ev:?}");
    let e = s.flush().expect_err("one keyframe");
    assert!(e.to_string().contains("1 keyframe"), "{e}");
    assert!(s.mesh().is_none());
    assert_eq!((s.frame_count(), s.keyframes().len()), (2, 1));
}

/// case-a fed frame by frame with a one-tile crop: the online keyframes and
/// sources are the offline rules' (§7.4 steps 1–2, §7.6), and the flush
/// gives the same voxels, logits and mesh as `reconstruct` on them.
#[test]
#[ignore = "acceptance run: about 270 s on lavapipe"]
fn session_matches_offline_on_case_a_one_tile() {
    let (Some(shared), Some(model)) = (shared(), case_a_model()) else {
        return;
    };
    let mut scene = Scene::load(
        &shared.join("fixtures/case-a/scene.json"),
        &LoadOptions::default(),
    )
    .expect("case-a");
    // The session takes f32 poses; give the offline run the same values.
    for f in scene.frames.iter_mut() {
        f.pose = f.pose_f32();
    }
    let gpu = Gpu::new();
    let opts = SessionOptions {
        max_tiles: Some(1),
        ..Default::default()
    };
    let mut s = Reconstructor::new(gpu.ctx.clone(), Arc::new(model.clone()), opts).expect("new");
    let t = std::time::Instant::now();
    let mut new_views = Vec::new();
    for f in 0..scene.len() {
        let rgb = scene.load_rgb(f).expect("rgb");
        let pose = scene.frames[f].pose.map(|r| r.map(|v| v as f32));
        let ev = s
            .add_frame(&rgb, scene.width, scene.height, pose, scene.intrinsics)
            .expect("add_frame");
        assert_eq!(ev.index, f);
        if ev.new_view {
            new_views.push(f);
        }
    }
    let add_ms = t.elapsed().as_secs_f64() * 1e3;
    let ko = KeyframeOptions::default();
    let tuples = SourceTuples::generate(&scene, &SourceOptions::default());
    let offline_kf = select_keyframes(&scene, &tuples, &ko).expect("keyframes");
    assert_eq!(new_views, remove_redundant(&scene, ko.rmin_deg, ko.tmin));
    assert_eq!(s.keyframes(), offline_kf.as_slice());
    let offline_src: Vec<[usize; 7]> = tuples
        .for_keyframes(&offline_kf)
        .into_iter()
        .map(|t| t.expect("a keyframe has sources"))
        .collect();
    assert_eq!(s.sources(), offline_src.as_slice());
    let st = s.stats();
    assert_eq!(st.truncated_walks, 0);
    println!(
        "session: {} frames, {} keyframes {:?}, add_frame {add_ms:.0} ms (rules {:.2} ms), colour held for {} frames",
        st.frames, st.keyframes, s.keyframes(), st.add_frame_ms, st.held_frames
    );
    let t = std::time::Instant::now();
    s.flush().expect("flush");
    let flush_s = t.elapsed().as_secs_f64();
    let t = std::time::Instant::now();
    let ro = ReconstructOptions {
        keyframes: Some(offline_kf),
        sources: Some(offline_src),
        max_tiles: Some(1),
        ..Default::default()
    };
    let off = reconstruct(&gpu.ctx, model, &scene, &ro, &mut |_, _, _| {}).expect("offline");
    let offline_s = t.elapsed().as_secs_f64();
    let on = s.reconstruction().expect("flushed");
    println!("flush {flush_s:.1} s, offline reconstruct {offline_s:.1} s");
    compare_levels(on, &off);
    compare_meshes(&on.mesh, &off.mesh);
}

fn compare_levels(
    on: &cvrecon_engine::pipeline::Reconstruction,
    off: &cvrecon_engine::pipeline::Reconstruction,
) {
    assert_eq!(on.levels.len(), 3);
    assert_eq!(on.grid_origin, off.grid_origin);
    for (l, (a, b)) in on.levels.iter().zip(&off.levels).enumerate() {
        let sa: HashSet<[i32; 3]> = a.coords.iter().copied().collect();
        let sb: HashSet<[i32; 3]> = b.coords.iter().copied().collect();
        assert_eq!(sa.len(), a.coords.len(), "level {l}: duplicate voxels");
        assert!(
            sa == sb,
            "level {l}: voxel sets differ ({} vs {})",
            sa.len(),
            sb.len()
        );
        let by: HashMap<[i32; 3], f32> = b.coords.iter().copied().zip(b.logits.clone()).collect();
        let mut max = 0.0f32;
        for (c, x) in a.coords.iter().zip(&a.logits) {
            let y = by[c];
            max = max.max((x - y).abs() / y.abs().max(1.0));
        }
        println!(
            "level {l}: {} voxels, identical sets; logits max rel diff {max:.2e}",
            sa.len()
        );
        assert!(max <= 1e-3, "level {l}: logits differ by {max:e}");
    }
}

fn compare_meshes(a: &cvrecon_engine::mesh::Mesh, b: &cvrecon_engine::mesh::Mesh) {
    assert_eq!(a.vertices.len(), b.vertices.len(), "vertex counts");
    assert_eq!(a.faces.len(), b.faces.len(), "face counts");
    let sorted = |m: &cvrecon_engine::mesh::Mesh| {
        let mut v = m.vertices.clone();
        v.sort_by(|p, q| {
            p[0].total_cmp(&q[0])
                .then(p[1].total_cmp(&q[1]))
                .then(p[2].total_cmp(&q[2]))
        });
        v
    };
    let (va, vb) = (sorted(a), sorted(b));
    let max = va
        .iter()
        .zip(&vb)
        .flat_map(|(p, q)| (0..3).map(move |i| (p[i] - q[i]).abs()))
        .fold(0.0f32, f32::max);
    println!(
        "mesh: {} vertices, {} faces; max vertex diff {max:.2e} m",
        a.vertices.len(),
        a.faces.len()
    );
    assert!(max <= 1e-4, "mesh vertices differ by {max} m");
}

/// A device, the seeded model and a tiny camera (64x32, K) for the
/// sessions that run many frames.
fn tiny_camera() -> (Gpu, Arc<HostModel>, (u32, u32), [[f32; 3]; 3]) {
    let model = cvrecon_demo::seeded_model(cvrecon_demo::DEFAULT_MODEL_SEED, StorageDtype::F32)
        .expect("seeded model");
    let k = [[50.0, 0.0, 32.0], [0.0, 50.0, 16.0], [0.0, 0.0, 1.0]];
    (Gpu::new(), Arc::new(model), (64, 32), k)
}

/// A long sequence (300 frames, 2 cm apart: a full source walk spans 150
/// frames): the colour history stays bounded; with room for the walks the
/// online keyframes and sources are the offline ones, with less the cut
/// walks are counted.
#[test]
fn session_history_is_bounded() {
    let (gpu, model, (w, h), k) = tiny_camera();
    let rgb = vec![7u8; (w * h * 3) as usize];
    let poses: Vec<[[f32; 4]; 4]> = (0..300).map(|i| identity_pose(0.02 * i as f32)).collect();
    let scene = Scene::from_poses(
        "line",
        w,
        h,
        k,
        poses.iter().map(|p| p.map(|r| r.map(f64::from))).collect(),
    )
    .expect("scene");
    let tuples = SourceTuples::generate(&scene, &SourceOptions::default());
    let offline_kf =
        select_keyframes(&scene, &tuples, &KeyframeOptions::default()).expect("keyframes");
    let offline_src: Vec<[usize; 7]> = tuples
        .for_keyframes(&offline_kf)
        .into_iter()
        .map(|t| t.expect("sources"))
        .collect();
    for (history, exact) in [(200, true), (120, false)] {
        let opts = SessionOptions {
            max_history: history,
            ..Default::default()
        };
        let mut s = Reconstructor::new(gpu.ctx.clone(), model.clone(), opts).expect("session");
        let mut held_max = 0;
        for p in &poses {
            s.add_frame(&rgb, w, h, *p, k).expect("add_frame");
            held_max = held_max.max(s.stats().held_frames);
        }
        let st = s.stats();
        let pinned: HashSet<usize> = s
            .keyframes()
            .iter()
            .chain(s.sources().iter().flatten())
            .copied()
            .collect();
        println!(
            "max_history {history}: {} keyframes, colour held for at most {held_max} frames \
             ({} at the end, {} pinned), {} truncated walks",
            st.keyframes,
            st.held_frames,
            pinned.len(),
            st.truncated_walks
        );
        assert!(held_max <= history + pinned.len(), "{held_max}");
        assert!(st.held_frames < poses.len());
        assert_eq!(s.keyframes(), offline_kf.as_slice(), "keyframes");
        if exact {
            assert_eq!(st.truncated_walks, 0);
            assert_eq!(s.sources(), offline_src.as_slice());
        } else {
            assert!(st.truncated_walks > 0);
        }
    }
}

/// Streaming: each keyframe's front end runs in `add_frame`, every frame a
/// keyframe uses is encoded once while the feature cache has room (and
/// re-encoded only after it was evicted when it has not), colour is held
/// only within the source horizon, and bad streaming options are refused.
#[test]
fn streaming_front_ends_encode_each_frame_once() {
    let (gpu, model, (w, h), k) = tiny_camera();
    let rgb: Vec<u8> = (0..w * h * 3).map(|i| (i * 37 % 251) as u8).collect();
    let poses: Vec<[[f32; 4]; 4]> = (0..90).map(|i| identity_pose(0.05 * i as f32)).collect();
    let stream = |every, window, slots| SessionOptions {
        fragments: Some(cvrecon_engine::fragment::FragmentOptions::new(
            every, window,
        )),
        feature_slots: slots,
        ..Default::default()
    };
    for (opts, needle) in [
        (stream(2, Some(1), 32), "window"),
        (stream(0, None, 32), "every"),
        (
            stream(2, Some(cvrecon_engine::fusion::MAX_VIEWS + 1), 32),
            "window",
        ),
        (stream(2, None, 7), "feature_slots"),
    ] {
        let e = Reconstructor::new(gpu.ctx.clone(), model.clone(), opts).err();
        let msg = e.map(|e| e.to_string()).unwrap_or_default();
        assert!(
            msg.contains(needle),
            "expected an error naming {needle}: {msg:?}"
        );
    }
    let mut encoded = Vec::new();
    for slots in [256, 8] {
        // no fragment falls due: only the front ends run
        let mut s =
            Reconstructor::new(gpu.ctx.clone(), model.clone(), stream(1000, Some(3), slots))
                .expect("session");
        let mut held_max = 0;
        for p in &poses {
            let ev = s.add_frame(&rgb, w, h, *p, k).expect("add_frame");
            assert_eq!(ev.fragment, None);
            held_max = held_max.max(s.stats().held_frames);
        }
        let st = s.stats();
        let mut used: Vec<usize> = s.keyframes().to_vec();
        used.extend(s.sources().iter().flatten());
        used.sort_unstable();
        used.dedup();
        let mean = st.keyframe_ms.iter().map(|x| x.1).sum::<f64>() / st.keyframe_ms.len() as f64;
        println!(
            "{slots} feature slots: {} keyframes, {} frames used, {} encoded; front end {mean:.0} ms \
             per keyframe; colour held for at most {held_max} frames",
            st.keyframes,
            used.len(),
            st.encoded_frames
        );
        assert!(st.keyframes >= 3, "{} keyframes", st.keyframes);
        assert_eq!(st.keyframe_ms.len(), st.keyframes);
        assert_eq!(
            st.keyframe_ms.iter().map(|x| x.0).collect::<Vec<_>>(),
            s.keyframes()
        );
        assert!(
            held_max <= SessionOptions::default().max_history + 1,
            "{held_max}"
        );
        encoded.push((st.encoded_frames, used.len()));
        assert!(s.fragments().is_empty());
    }
    assert_eq!(encoded[0].0, encoded[0].1, "room for all: each frame once");
    assert!(encoded[1].0 >= encoded[1].1, "8 slots: at least once each");
}

/// The budget: none for a whole run by default, 1 GiB streaming, an
/// explicit one honoured; a streaming front end past it fails with an error
/// naming the tensor, adds nothing and leaves the context's budget as it was.
#[test]
fn streaming_session_keeps_to_its_budget() {
    use cvrecon_engine::fragment::FragmentOptions;
    use cvrecon_engine::session::DEFAULT_STREAM_BUDGET;
    let stream = Some(FragmentOptions::new(1000, Some(3)));
    let whole = SessionOptions::default();
    let streaming = SessionOptions {
        fragments: stream,
        ..Default::default()
    };
    assert_eq!(whole.budget(), None);
    assert_eq!(streaming.budget(), Some(DEFAULT_STREAM_BUDGET));
    assert_eq!(DEFAULT_STREAM_BUDGET, 1 << 30);
    let (gpu, model, (w, h), k) = tiny_camera();
    let zero = SessionOptions {
        max_device_bytes: Some(0),
        ..streaming.clone()
    };
    let e = Reconstructor::new(gpu.ctx.clone(), model.clone(), zero).err();
    assert!(e.is_some_and(|e| e.to_string().contains("max_device_bytes")));
    let rgb: Vec<u8> = (0..w * h * 3).map(|i| (i * 37 % 251) as u8).collect();
    let poses: Vec<[[f32; 4]; 4]> = (0..40).map(|i| identity_pose(0.05 * i as f32)).collect();
    let live = gpu.ctx.memory_bytes().0;
    let tight = SessionOptions {
        max_device_bytes: Some(live + (64 << 10)),
        ..streaming
    };
    let mut s = Reconstructor::new(gpu.ctx.clone(), model, tight).expect("session");
    let mut failed = None;
    for (i, p) in poses.iter().enumerate() {
        match s.add_frame(&rgb, w, h, *p, k) {
            Ok(_) => {}
            Err(e) => {
                failed = Some((i, e));
                break;
            }
        }
    }
    let (i, e) = failed.expect("a front end past a budget of 64 KiB fails");
    match &e {
        Error::Budget { what, budget, .. } => {
            assert!(what.contains("tensor"), "{what}");
            assert_eq!(*budget, live + (64 << 10));
        }
        other => panic!("expected a budget error, got {other}"),
    }
    println!("frame {i}: {e}");
    assert_eq!(s.frame_count(), i, "the failed frame was not added");
    assert_eq!(
        gpu.ctx.memory_budget(),
        None,
        "the context's budget is restored"
    );
}
