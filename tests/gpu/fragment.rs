//! Issue #8 CLI features on the GPU: the device-memory budget, and the
//! incremental fragment mode on the 1-tile demo (2 fragments) together with
//! the outputs it shares with `reconstruct` (fine sparse TSDF file, depth
//! argmax previews, meshing a global TSDF).

use crate::common::*;
use cvrecon_demo as demo;
use cvrecon_engine::fragment::{FragmentOptions, FragmentReport, GlobalTsdf};
use cvrecon_engine::global_tsdf::GpuTsdf;
use cvrecon_engine::mesh::Mesh;
use cvrecon_engine::model::HostModel;
use cvrecon_engine::pipeline::{ReconstructOptions, Reconstruction};
use cvrecon_engine::preview::{preview_name, DepthArgmax};
use cvrecon_engine::scene::{self, KeyframeOptions, Scene, SceneGrid, SourceOptions};
use cvrecon_engine::session::{Reconstructor, SessionOptions};
use cvrecon_engine::sparse_tsdf::SparseTsdf;
use cvrecon_engine::vk::{Context, DType, Graph, StorageMode, Tensor};
use cvrecon_engine::Error;
use std::collections::BTreeMap;
use std::collections::HashMap;
use std::sync::Arc;

#[test]
fn memory_budget_names_the_tensor_before_allocating() {
    let gpu = Gpu::new();
    let ctx = &gpu.ctx;
    let _keep = Tensor::new(ctx, "budget.first", &[1024], DType::F32).unwrap();
    let (live, _) = ctx.memory_bytes();
    {
        let _scope = ctx.memory_budget_scope(Some(live + 64 * 1024));
        let small = Tensor::new(ctx, "budget.small", &[1024], DType::F32);
        assert!(small.is_ok());
        drop(small);
        match Tensor::new(ctx, "budget.big", &[1 << 20], DType::F32) {
            Err(Error::Budget {
                what,
                needed,
                budget,
            }) => {
                assert!(what.contains("budget.big"), "{what}");
                assert_eq!(budget, live + 64 * 1024);
                assert!(needed > budget);
            }
            other => panic!("expected a budget error, got {:?}", other.map(|_| ())),
        }
        assert_eq!(ctx.memory_bytes().0, live, "nothing was allocated");
    }
    {
        // the tensor fits, its (larger) staging upload does not: the error
        // names the staging buffer and the tensor it was for
        let (live, _) = ctx.memory_bytes();
        let _scope = ctx.memory_budget_scope(Some(live + (256 + 4) * 1024));
        match Tensor::new(ctx, "budget.staged", &[1 << 16], DType::F32) {
            Err(Error::Budget { what, .. }) => {
                assert!(what.contains("cvrecon.staging.upload"), "{what}");
                assert!(what.contains("budget.staged"), "{what}");
            }
            other => panic!("expected a budget error, got {:?}", other.map(|_| ())),
        }
    }
    assert_eq!(ctx.memory_budget(), None, "the scope restores no budget");
    Tensor::new(ctx, "budget.big", &[1 << 20], DType::F32).unwrap();
}

/// The GPU depth argmax equals its CPU twin on a known cost volume (random
/// scores, planted ties and a NaN), in both storage modes.
#[test]
fn depth_argmax_matches_the_cpu_twin() {
    for storage in [StorageMode::F16, StorageMode::F32] {
        let gpu = Gpu::with_storage(storage);
        let ctx = &gpu.ctx;
        let (c, d, h, w) = (3, 32, 13, 21);
        let n = h * w;
        let mut cv = random_vec(&mut rng(7), c * d * n, -2.0, 2.0);
        let last = (c - 1) * d * n;
        // ties: pixel 5 has the same maximum at planes 3 and 9; pixel 6 a
        // NaN at plane 0 above everything else; channel 0 peaks elsewhere
        cv[last + 3 * n + 5] = 10.0;
        cv[last + 9 * n + 5] = 10.0;
        cv[last + 6] = f32::NAN;
        cv[7] = 100.0;
        let t = Tensor::from_f32(ctx, "test.cv", &[c, d, h, w], storage.dtype(), &cv).unwrap();
        let out = Tensor::new(ctx, "test.argmax", &[h, w], DType::U32).unwrap();
        let mut g = Graph::new("argmax");
        cvrecon_engine::ops::cv_argmax::record(&mut g, ctx, "argmax", &t, &out).unwrap();
        g.compile(ctx).unwrap().run().unwrap();
        let got: Vec<u32> = out.read_pod().unwrap();
        // the twin on the values as stored (FP16 rounds them)
        let stored = t.read_f32().unwrap();
        let want = cvrecon_engine::preview::argmax_planes(&stored[last..], d, n);
        assert_eq!(got, want, "{storage:?}");
        assert_eq!(got[5], 3, "first plane on ties");
        assert_ne!(got[6], 0, "NaN never wins");
        let host = cvrecon_engine::preview::DepthArgmax::from_cv(0, &stored, [c, d, h, w]).unwrap();
        assert_eq!(host.index, got);
        // shape errors name the tensor
        let bad = Tensor::new(ctx, "test.bad", &[h * w + 1], DType::U32).unwrap();
        let e = cvrecon_engine::ops::cv_argmax::record(&mut Graph::new("x"), ctx, "x", &t, &bad)
            .unwrap_err();
        assert!(e.to_string().contains("test.bad"), "{e}");
    }
}

/// What a streamed run leaves.
pub struct FragmentRun {
    /// A host copy of the global TSDF, and the session's final mesh.
    pub global: GlobalTsdf,
    pub mesh: Mesh,
    pub keyframes: Vec<usize>,
    pub reports: Vec<FragmentReport>,
    pub last: Reconstruction,
    pub depth_argmax: BTreeMap<usize, DepthArgmax>,
    /// The session's matching-encoder submissions.
    pub encoded_frames: usize,
}

/// Streams `frames` of the scene (indices, in order; frames may repeat) into
/// a session with `frag`, printing each fragment's figures; after fragment 1
/// it meshes the global TSDF (GPU marching cubes against the CPU twin) and
/// keeps a copy of it, returned with the run.
pub fn stream_frames(
    ctx: &Arc<Context>,
    model: &HostModel,
    scene: &Scene,
    frames: &[usize],
    frag: &FragmentOptions,
) -> (FragmentRun, Option<GlobalTsdf>, Reconstructor) {
    let opts = SessionOptions {
        max_tiles: Some(1),
        fragments: Some(*frag),
        depth_argmax: true,
        ..Default::default()
    };
    let mut s = Reconstructor::new(ctx.clone(), Arc::new(model.clone()), opts).unwrap();
    let mut first: Option<GlobalTsdf> = None;
    for &f in frames {
        let rgb = scene.load_rgb(f).unwrap();
        let pose = scene.frames[f].pose.map(|r| r.map(|v| v as f32));
        let ev = s
            .add_frame(&rgb, scene.width, scene.height, pose, scene.intrinsics)
            .unwrap();
        let Some(i) = ev.fragment else { continue };
        println!("{}", s.fragments()[i]);
        if i == 0 {
            // meshed at any time: GPU marching cubes = CPU twin
            let g = GlobalTsdf::from_sparse(&s.global_tsdf().unwrap().to_sparse().unwrap());
            let t = std::time::Instant::now();
            let m = s.global_mesh().unwrap().clone();
            println!(
                "    global mesh after fragment 1: {:.0} ms",
                t.elapsed().as_secs_f64() * 1e3
            );
            // FP16 storage rounds the averaged TSDF on the GPU
            same_surface(
                "mesh after fragment 1",
                &m,
                &twin_mesh(&g, ctx.storage()),
                1e-5,
            );
            first = Some(g);
        }
    }
    let last = s.flush().unwrap();
    let last = Reconstruction {
        keyframes: last.keyframes.clone(),
        levels: last.levels.clone(),
        mesh: last.mesh.clone(),
        grid_origin: last.grid_origin,
        peak_device_bytes: last.peak_device_bytes,
        fine_tsdf: last.fine_tsdf.clone(),
        fine_voxel_size: last.fine_voxel_size,
        ..Default::default()
    };
    let run = FragmentRun {
        global: GlobalTsdf::from_sparse(&s.global_tsdf().unwrap().to_sparse().unwrap()),
        mesh: s.mesh().unwrap().clone(),
        keyframes: s.keyframes().to_vec(),
        reports: s.fragments().to_vec(),
        last,
        depth_argmax: s.depth_previews().clone(),
        encoded_frames: s.stats().encoded_frames,
    };
    (run, first, s)
}

/// The last fragment's fine TSDF is 1.05·tanh(logit) of its fine level.
fn check_fine_tsdf(last: &Reconstruction) {
    let fine = &last.levels[2];
    assert_eq!(last.fine_tsdf.len(), fine.coords.len());
    // the fine TSDF is 1.05·tanh(logit) (FP16 storage)
    let want: Vec<f32> = fine.logits.iter().map(|l| 1.05 * l.tanh()).collect();
    check_close("fine TSDF", &last.fine_tsdf, &want, 5e-3, 1e-3);
}

/// Running average, voxel by voxel: the global TSDF `s` is fragment 1
/// (weight 1 each) + the last fragment, and the two overlap.
fn check_running_average(run: &FragmentRun, first: &GlobalTsdf, s: &SparseTsdf) {
    let last = &run.last;
    let fine = &last.levels[2];
    // The fragment's grid is whole voxels from the global origin.
    let r = f64::from(run.global.voxel_size());
    let off = [0, 1, 2].map(|a| {
        let d = f64::from(last.grid_origin[a] - run.global.origin()[a]) / r;
        assert!((d - d.round()).abs() < 1e-3, "origin off the lattice: {d}");
        d.round() as i32
    });
    let last_t: HashMap<[i32; 3], f32> = fine
        .coords
        .iter()
        .map(|c| [0, 1, 2].map(|a| c[a] + off[a]))
        .zip(last.fine_tsdf.iter().copied())
        .collect();
    let weights = s.weight.clone().unwrap();
    let mut both = 0;
    for ((c, &t), &w) in s.coords.iter().zip(&s.tsdf).zip(&weights) {
        let a = first.get(*c);
        let b = last_t.get(c).copied();
        let (want_t, want_w) = match (a, b) {
            (Some((ta, wa)), Some(tb)) => {
                both += 1;
                ((ta * wa + tb) / (wa + 1.0), wa + 1.0)
            }
            (Some((ta, wa)), None) => (ta, wa),
            (None, Some(tb)) => (tb, 1.0),
            (None, None) => panic!("voxel {c:?} in neither fragment"),
        };
        assert_eq!(w, want_w, "weight at {c:?}");
        assert!((t - want_t).abs() <= 1e-6, "tsdf at {c:?}: {t} vs {want_t}");
    }
    assert!(both > 0, "the fragments overlap");
    assert_eq!(s.coords.len(), run.global.len());
    println!(
        "global: {} voxels, {both} in both fragments",
        run.global.len()
    );
}

/// --tsdf: the last fragment's sparse file reads back with the
/// reconstruction's values, and the global TSDF `s` round-trips too.
fn check_tsdf_files(dir: &std::path::Path, last: &Reconstruction, s: &SparseTsdf) {
    let fine = &last.levels[2];
    let p = dir.join("fine.safetensors");
    SparseTsdf {
        coords: fine.coords.clone(),
        tsdf: last.fine_tsdf.clone(),
        weight: None,
        origin: last.grid_origin,
        voxel_size: last.fine_voxel_size,
    }
    .write(&p)
    .unwrap();
    let back = SparseTsdf::read(&p).unwrap();
    assert_eq!(back.coords, fine.coords);
    assert_eq!(back.tsdf, last.fine_tsdf);
    assert_eq!(back.origin, last.grid_origin);
    assert!((back.voxel_size - 0.04).abs() < 1e-7);
    let pg = dir.join("global.safetensors");
    s.write(&pg).unwrap();
    assert_eq!(SparseTsdf::read(&pg).unwrap(), *s);
}

/// One fragment's TSDF meshed through the global path = the pipeline's mesh;
/// the final global mesh has finite vertices.
fn check_global_meshes(ctx: &Arc<Context>, run: &FragmentRun) {
    let last = &run.last;
    let fine = &last.levels[2];
    let mut one = GpuTsdf::new(ctx, last.grid_origin, last.fine_voxel_size).unwrap();
    one.integrate(&fine.coords, &last.fine_tsdf, last.grid_origin, 1.0)
        .unwrap();
    same_surface(
        "global path vs pipeline mesh",
        &one.mesh().unwrap(),
        &last.mesh,
        1e-5,
    );
    let m = &run.mesh;
    same_surface(
        "final global mesh vs the twin",
        m,
        &twin_mesh(&run.global, ctx.storage()),
        1e-5,
    );
    assert!(m.vertices.iter().all(|v| v.iter().all(|x| x.is_finite())));
    println!(
        "final global mesh: {} vertices, {} faces",
        m.vertices.len(),
        m.faces.len()
    );
}

/// Depth previews: one per keyframe, at the cost volume's size, written as
/// PNGs of that size.
fn check_depth_previews(
    dir: &std::path::Path,
    run: &FragmentRun,
    kfs: &[usize],
    model: &HostModel,
) {
    let cfg = model.config();
    assert_eq!(
        run.depth_argmax.keys().copied().collect::<Vec<_>>(),
        kfs,
        "a preview per keyframe"
    );
    for a in run.depth_argmax.values() {
        assert_eq!((a.h, a.w, a.planes), (256 / 8, 320 / 8, cfg.depth_planes));
        assert!(a.index.iter().all(|&i| (i as usize) < cfg.depth_planes));
        let png = dir.join(preview_name(a.frame));
        a.write_png(&png).unwrap();
        let img = image::open(&png).unwrap().to_rgb8();
        assert_eq!(img.dimensions(), (a.w as u32, a.h as u32));
    }
    let a = run.depth_argmax.values().next().unwrap();
    let distinct: std::collections::BTreeSet<u32> = a.index.iter().copied().collect();
    println!(
        "preview of frame {}: {} distinct planes",
        a.frame,
        distinct.len()
    );
}

#[test]
#[ignore = "acceptance run: about 150 s on lavapipe"]
fn demo_streams_two_fragments_one_tile() {
    let dir = std::env::temp_dir().join(format!("cvrecon-frag-{}", std::process::id()));
    let scene = demo_scene_320x256(&dir);
    let model = demo::seeded_model(
        demo::DEFAULT_MODEL_SEED,
        cvrecon_engine::model::StorageDtype::F32,
    )
    .unwrap();
    let tuples = scene::SourceTuples::generate(&scene, &SourceOptions::default());
    let kfs = scene::select_keyframes(&scene, &tuples, &KeyframeOptions::default()).unwrap();
    assert!(kfs.len() >= 3, "keyframes {kfs:?}: too few for 2 fragments");
    // two fragments: every ceil(K/2) new keyframes
    let frag = FragmentOptions::new(kfs.len().div_ceil(2), None);
    let gpu = Gpu::new();
    let ctx = &gpu.ctx;
    let frames: Vec<usize> = (0..scene.len()).collect();
    let (run, first, _session) = stream_frames(ctx, &model, &scene, &frames, &frag);
    assert_eq!(run.reports.len(), 2);
    assert_eq!(run.keyframes, kfs);
    // the schedule is fragment_windows' (fragments after every N keyframes
    // and at the flush, over the last `window`)
    let want = cvrecon_engine::fragment::fragment_windows(kfs.len(), &frag).unwrap();
    for (r, w) in run.reports.iter().zip(&want) {
        assert_eq!(r.keyframes, kfs[w.clone()].to_vec());
    }
    // keyframe k is in RCCV slot k mod window: the last window wraps around
    let last = want.last().unwrap();
    assert_ne!(
        last.start % frag.window,
        0,
        "the last fragment's slots rotate"
    );
    // each frame a keyframe uses is encoded once
    let mut used: Vec<usize> = kfs.clone();
    for t in tuples.for_keyframes(&kfs).into_iter().flatten() {
        used.extend_from_slice(&t);
    }
    used.sort_unstable();
    used.dedup();
    assert_eq!(
        run.encoded_frames,
        used.len(),
        "matching encoder submissions"
    );
    let first = first.unwrap();
    check_fine_tsdf(&run.last);
    let s = run.global.to_sparse();
    check_running_average(&run, &first, &s);
    check_tsdf_files(&dir, &run.last, &s);
    check_global_meshes(ctx, &run);
    check_depth_previews(&dir, &run, &kfs, &model);
    check_fragment_matches_offline(ctx, &model, &scene, &run, &tuples);
    let _ = std::fs::remove_dir_all(&dir);
}

/// The last fragment's levels equal an offline run over its keyframes, with
/// their sources, on the same region (its views read rotated RCCV slots).
fn check_fragment_matches_offline(
    ctx: &Arc<Context>,
    model: &HostModel,
    scene: &Scene,
    run: &FragmentRun,
    tuples: &scene::SourceTuples,
) {
    let kfs = run.reports.last().unwrap().keyframes.clone();
    let sources: Vec<[usize; 7]> = tuples
        .for_keyframes(&kfs)
        .into_iter()
        .map(|t| t.unwrap())
        .collect();
    let fine = model
        .config()
        .voxel_size_f64(cvrecon_engine::model::Level::Fine);
    // the session got the poses as f32 (as add_frame takes them)
    let mut scene = scene.clone();
    for f in &mut scene.frames {
        f.pose = f.pose.map(|r| r.map(|v| f64::from(v as f32)));
    }
    let opts = ReconstructOptions {
        keyframes: Some(kfs.clone()),
        sources: Some(sources),
        max_tiles: Some(1),
        grid: SceneGrid::anchored(&scene, &kfs, fine),
        ..Default::default()
    };
    let off = cvrecon_engine::pipeline::reconstruct(ctx, model, &scene, &opts, &mut |_, _, _| {})
        .unwrap();
    assert_eq!(off.grid_origin, run.last.grid_origin);
    let on: HashMap<[i32; 3], f32> = run.last.levels[2]
        .coords
        .iter()
        .copied()
        .zip(run.last.fine_tsdf.iter().copied())
        .collect();
    let mut diffs = Vec::new();
    for (c, t) in off.levels[2].coords.iter().zip(&off.fine_tsdf) {
        if let Some(o) = on.get(c) {
            diffs.push((o - t).abs());
        }
    }
    let shared = diffs.len();
    diffs.sort_by(f32::total_cmp);
    let q = |p: f64| diffs[((shared - 1) as f64 * p) as usize];
    let mean = diffs.iter().map(|&d| f64::from(d)).sum::<f64>() / shared as f64;
    let n_off = off.levels[2].coords.len();
    let only = (on.len() - shared) + (n_off - shared);
    println!(
        "last fragment vs offline over its keyframes: {} / {n_off} fine voxels, {only} in one \
         only; fine TSDF |diff| on the {shared} shared: mean {mean:.2e}, median {:.2e}, \
         99.9 % {:.2e}, max {:.2e}",
        on.len(),
        q(0.5),
        q(0.999),
        q(1.0)
    );
    // The fragment fuses its views in keyframe order whatever their RCCV
    // slots (rotated here: the last window wraps around the slots), so it
    // is the offline run: the same voxels and values
    assert_eq!(only, 0, "{only} of {n_off} fine voxels differ");
    assert_eq!(shared, n_off);
    assert!(q(1.0) <= 1e-6, "fine TSDF differs by up to {}", q(1.0));
}

/// The demo path walked back and forth `loops` times (frame indices).
fn ping_pong(n: usize, loops: usize) -> Vec<usize> {
    let there: Vec<usize> = (0..n).collect();
    let back: Vec<usize> = (1..n - 1).rev().collect();
    let mut out = Vec::new();
    for _ in 0..loops {
        out.extend_from_slice(&there);
        out.extend_from_slice(&back);
    }
    out
}

/// Flat memory: streaming the demo path 5× as long keeps the session's
/// peak device memory, less the global TSDF (on the device, the one part
/// that may grow), within 10 % of the short run's.
#[test]
#[ignore = "acceptance run: about 10 min on lavapipe"]
fn streaming_memory_stays_flat() {
    let dir = std::env::temp_dir().join(format!("cvrecon-flat-{}", std::process::id()));
    let scene = demo_scene_320x256(&dir);
    let model = demo::seeded_model(
        demo::DEFAULT_MODEL_SEED,
        cvrecon_engine::model::StorageDtype::F32,
    )
    .unwrap();
    let frag = FragmentOptions::new(2, Some(3));
    let gpu = Gpu::new();
    let mut peaks = Vec::new();
    for loops in [1, 5] {
        let frames = ping_pong(scene.len(), loops);
        let t = std::time::Instant::now();
        let (run, _, session) = stream_frames(&gpu.ctx, &model, &scene, &frames, &frag);
        let st = session.stats();
        println!(
            "{loops} loop(s): {} frames, {} keyframes, {} fragments, {} frames encoded, peak \
             device memory {:.1} MiB, global TSDF {} voxels ({:.1} MiB device), {:.0} s",
            frames.len(),
            run.keyframes.len(),
            run.reports.len(),
            run.encoded_frames,
            st.peak_device_bytes as f64 / 1048576.0,
            st.global_voxels,
            st.global_bytes as f64 / 1048576.0,
            t.elapsed().as_secs_f64()
        );
        assert!(st.held_frames <= SessionOptions::default().max_history + 1);
        peaks.push((st.peak_device_bytes - st.global_bytes) as f64);
        drop(session);
    }
    let ratio = peaks[1] / peaks[0];
    println!("peak device memory less the global TSDF, 5x as long / short: {ratio:.3}");
    assert!((0.9..=1.1).contains(&ratio), "peak grew by {ratio}");
    let _ = std::fs::remove_dir_all(&dir);
}
