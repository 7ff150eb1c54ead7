//! Issue #8 CLI features on the GPU: the device-memory budget, and the
//! incremental fragment mode on the 1-tile demo (2 fragments) together with
//! the outputs it shares with `reconstruct` (fine sparse TSDF file, depth
//! argmax previews, meshing a global TSDF).

use crate::common::*;
use cvrecon_demo as demo;
use cvrecon_engine::fragment::{reconstruct_fragments, FragmentOptions, FragmentRun, GlobalTsdf};
use cvrecon_engine::mesh::Mesh;
use cvrecon_engine::model::HostModel;
use cvrecon_engine::pipeline::{ReconstructOptions, Reconstruction};
use cvrecon_engine::preview::preview_name;
use cvrecon_engine::scene::{self, KeyframeOptions, Scene, SourceOptions};
use cvrecon_engine::sparse_tsdf::SparseTsdf;
use cvrecon_engine::vk::{Context, DType, Graph, StorageMode, Tensor};
use cvrecon_engine::Error;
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

fn close_meshes(what: &str, got: &Mesh, want: &Mesh, tol: f32) {
    assert_eq!(got.faces.len(), want.faces.len(), "{what}: faces");
    assert_eq!(got.vertices.len(), want.vertices.len(), "{what}: vertices");
    assert_eq!(got.faces, want.faces, "{what}: face indices");
    let worst = got
        .vertices
        .iter()
        .zip(&want.vertices)
        .map(|(a, b)| (0..3).map(|i| (a[i] - b[i]).abs()).fold(0f32, f32::max))
        .fold(0f32, f32::max);
    println!(
        "{what}: {} vertices, {} faces, max vertex difference {worst:.2e} m",
        got.vertices.len(),
        got.faces.len()
    );
    assert!(worst <= tol, "{what}: vertex difference {worst}");
}

/// Reconstructs the scene fragment by fragment, printing each fragment's
/// figures; after fragment 1 it meshes the global TSDF (GPU marching cubes
/// against the CPU twin) and keeps a copy of it, returned with the run.
fn run_fragments(
    ctx: &Arc<Context>,
    model: &HostModel,
    scene: &Scene,
    frag: &FragmentOptions,
) -> (FragmentRun, Option<GlobalTsdf>) {
    let base = ReconstructOptions {
        max_tiles: Some(1),
        depth_argmax: true,
        ..Default::default()
    };
    let mut first: Option<GlobalTsdf> = None;
    let mut on_fragment = |r: &cvrecon_engine::fragment::FragmentReport, g: &GlobalTsdf| {
        println!(
            "fragment {}/{}: keyframes {:?}, {} fine voxels, global {}: {:.0} ms (pipeline {:.0} ms, integrate {:.1} ms)",
            r.index + 1,
            r.count,
            r.keyframes,
            r.fine_voxels,
            r.global_voxels,
            r.total_ms,
            r.pipeline_ms,
            r.integrate_ms
        );
        if r.index == 0 {
            // meshed at any time: GPU marching cubes = CPU twin
            let t = std::time::Instant::now();
            let m = g.mesh(ctx)?;
            println!(
                "    global mesh after fragment 1: {:.0} ms",
                t.elapsed().as_secs_f64() * 1e3
            );
            // FP16 storage rounds the averaged TSDF on the GPU
            close_meshes("mesh after fragment 1", &m, &g.mesh_cpu()?, 2e-3);
            first = Some(g.clone());
        }
        Ok(())
    };
    let run = reconstruct_fragments(
        ctx,
        model,
        scene,
        &base,
        frag,
        &mut |_, _, _| {},
        &mut on_fragment,
    )
    .unwrap();
    (run, first)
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
    let last_t: HashMap<[i32; 3], f32> = fine
        .coords
        .iter()
        .copied()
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
    let mut one = GlobalTsdf::new(last.grid_origin, last.fine_voxel_size);
    one.integrate(&fine.coords, &last.fine_tsdf, last.grid_origin, 1.0)
        .unwrap();
    close_meshes(
        "global path vs pipeline mesh",
        &one.mesh(ctx).unwrap(),
        &last.mesh,
        1e-5,
    );
    let m = run.global.mesh(ctx).unwrap();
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
#[ignore = "acceptance run: about 135 s on lavapipe"]
fn demo_two_fragments_one_tile() {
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
    let (run, first) = run_fragments(ctx, &model, &scene, &frag);
    assert_eq!(run.reports.len(), 2);
    assert_eq!(run.keyframes, kfs);
    let first = first.unwrap();
    check_fine_tsdf(&run.last);
    let s = run.global.to_sparse();
    check_running_average(&run, &first, &s);
    check_tsdf_files(&dir, &run.last, &s);
    check_global_meshes(ctx, &run);
    check_depth_previews(&dir, &run, &kfs, &model);
    let _ = std::fs::remove_dir_all(&dir);
}
