//! End to end on the embedded demo room (small: 320×256, 10 frames, one
//! coarse tile), with validation on: scene → mesh, and the level bookkeeping.

use crate::common::*;
use cvrecon_demo as demo;
use cvrecon_engine::mesh::{read_ply, write_ply};
use cvrecon_engine::pipeline::{reconstruct, ReconstructOptions};
use cvrecon_engine::scene::{LoadOptions, Scene};

#[test]
fn demo_scene_to_mesh_one_tile() {
    let dir = std::env::temp_dir().join(format!("cvrecon-e2e-{}", std::process::id()));
    let scene = demo_scene_320x256(&dir);
    let model = demo::seeded_model(
        demo::DEFAULT_MODEL_SEED,
        cvrecon_engine::model::StorageDtype::F32,
    )
    .unwrap();
    let gpu = Gpu::new();
    let opts = ReconstructOptions {
        max_tiles: Some(1),
        ..Default::default()
    };
    let t = std::time::Instant::now();
    let rec = reconstruct(&gpu.ctx, &model, &scene, &opts, &mut |_, _, _| {}).unwrap();
    println!(
        "e2e demo (320x256, 1 tile): {:.1} s, keyframes {:?}",
        t.elapsed().as_secs_f64(),
        rec.keyframes
    );
    for (s, ms) in &rec.stage_ms {
        println!("    {ms:>9.1} ms  {s}");
    }
    assert!(rec.keyframes.len() >= 2);
    assert_eq!(rec.levels.len(), 3);
    assert_eq!(rec.levels[0].coords.len(), 24 * 24 * 12, "one coarse tile");
    for l in 0..2 {
        let kept = rec.levels[l].logits.iter().filter(|v| **v > 0.0).count();
        assert_eq!(
            rec.levels[l + 1].coords.len(),
            8 * kept,
            "level {l}: 8 children per survivor"
        );
        // children are 2·parent + offset, parent-major
        let kept_coords: Vec<[i32; 3]> = rec.levels[l]
            .coords
            .iter()
            .zip(&rec.levels[l].logits)
            .filter(|(_, v)| **v > 0.0)
            .map(|(c, _)| *c)
            .collect();
        for (i, c) in rec.levels[l + 1].coords.iter().enumerate().step_by(97) {
            let p = kept_coords[i / 8];
            assert!(
                (0..3).all(|a| c[a] >> 1 == p[a]),
                "child {c:?} of parent {p:?}"
            );
        }
    }
    for r in &rec.levels {
        assert!(r.logits.iter().all(|v| v.is_finite()));
        assert!(r.fused.iter().all(|v| v.is_finite()));
        assert_eq!(r.fused.len(), r.coords.len() * r.cha);
    }
    assert!(rec
        .mesh
        .vertices
        .iter()
        .all(|v| v.iter().all(|x| x.is_finite())));
    assert!(rec
        .mesh
        .faces
        .iter()
        .all(|f| f.iter().all(|&i| (i as usize) < rec.mesh.vertices.len())));
    let ply = dir.join("demo.ply");
    write_ply(&ply, &rec.mesh, true).unwrap();
    let (back, normals) = read_ply(&ply).unwrap();
    assert_eq!(back.vertices.len(), rec.mesh.vertices.len());
    assert_eq!(back.faces, rec.mesh.faces);
    assert!(normals.is_some());
    println!(
        "mesh: {} vertices, {} faces; peak device memory {:.1} MiB",
        rec.mesh.vertices.len(),
        rec.mesh.faces.len(),
        rec.peak_device_bytes as f64 / 1048576.0
    );
    let _ = std::fs::remove_dir_all(&dir);
}

/// case-a, teacher-forced (golden keyframes, sources and survivor sets), the
/// first coarse tile: the engine's own matching features, cost volume, RCCV
/// and fusion reproduce the golden fused samples at all three levels (the
/// crop keeps a prefix of the golden voxel orders; UNet outputs near the
/// crop border differ, so logits are compared by `cvrecon parity` on the full grid).
#[test]
fn case_a_teacher_forced_one_tile() {
    use cvrecon_engine::pipeline::{reconstruct, ReconstructOptions};
    let (Some(shared), Some(golden), Some(model)) = (shared(), case_a_golden(), case_a_model())
    else {
        return;
    };
    let scene = Scene::load(
        &shared.join("fixtures/case-a/scene.json"),
        &LoadOptions::default(),
    )
    .unwrap();
    let keyframes: Vec<usize> = golden
        .int("keyframes")
        .unwrap()
        .data
        .iter()
        .map(|v| *v as usize)
        .collect();
    let src = golden.int("sources").unwrap().data;
    let sources: Vec<[usize; 7]> = src
        .chunks(7)
        .map(|c| std::array::from_fn(|i| c[i] as usize))
        .collect();
    let n = |name: &str| golden.int(name).unwrap().data[0] as usize;
    let survivors = [
        golden
            .bits("coarse.logit_pos_bits", n("coarse.n_voxels"))
            .unwrap(),
        golden
            .bits("medium.logit_pos_bits", n("medium.n_voxels"))
            .unwrap(),
    ];
    // Descriptors of at most 9 MiB: the medium (55 296 × 137) and fine
    // (221 184 × 73) UNet inputs, the fine kernel maps and concats are
    // column-blocked (2–4 blocks), so fusion, upsampling, kernel maps, convs
    // and the output layer run their `SEGMENTED` builds here.
    let gpu = Gpu::with_binding_limit(cvrecon_engine::vk::StorageMode::F16, 9 << 20);
    let opts = ReconstructOptions {
        keyframes: Some(keyframes),
        sources: Some(sources),
        max_tiles: Some(1),
        survivors: Some(survivors),
        ..Default::default()
    };
    let rec = reconstruct(&gpu.ctx, model, &scene, &opts, &mut |_, _, _| {}).unwrap();
    for (li, level) in ["coarse", "medium", "fine"].into_iter().enumerate() {
        let r = &rec.levels[li];
        let idx = golden
            .int(&format!("fused.{level}.sample_idx"))
            .unwrap()
            .data;
        let want_all = golden.f32(&format!("fused.{level}.sample")).unwrap().data;
        let (mut got, mut want) = (Vec::new(), Vec::new());
        for (j, &i) in idx.iter().enumerate() {
            let i = i as usize;
            if i < r.coords.len() {
                got.extend_from_slice(&r.fused[i * r.cha..(i + 1) * r.cha]);
                want.extend_from_slice(&want_all[j * r.cha..(j + 1) * r.cha]);
                if li > 0 {
                    let sc = golden.int(&format!("{level}.sample_coords")).unwrap().data;
                    assert_eq!(
                        r.coords[i].map(i64::from),
                        [sc[3 * j], sc[3 * j + 1], sc[3 * j + 2]],
                        "{level} voxel {i}"
                    );
                }
            }
        }
        assert!(
            got.len() >= 10 * r.cha,
            "{level}: too few samples in the crop ({})",
            got.len() / r.cha
        );
        check_close(
            &format!(
                "case-a fused.{level}.sample ({} samples, teacher-forced, 1 tile)",
                got.len() / r.cha
            ),
            &got,
            &want,
            5e-2,
            5e-3,
        );
    }
}

/// The released 64 × 7 configuration end to end (seeded weights, the 1-tile
/// 320×256 demo, FP16, validation on): the path `cvrecon parity` and
/// `reconstruct` run, with D = 64 depth planes and C = 7 cost-volume
/// channels through the cost volume, RCCV, fusion, UNet and mesh.
#[test]
fn demo_one_tile_released_64x7() {
    let dir = std::env::temp_dir().join(format!("cvrecon-e2e-64x7-{}", std::process::id()));
    let scene = demo_scene_320x256(&dir);
    let model = demo::seeded_model_dxc(
        demo::DEFAULT_MODEL_SEED,
        cvrecon_engine::model::StorageDtype::F32,
        64,
        7,
    )
    .unwrap();
    let gpu = Gpu::new();
    // The worst case of one tile (every voxel kept), whatever these weights keep.
    let n_c = 24 * 24 * 12;
    let opts = ReconstructOptions {
        max_tiles: Some(1),
        max_voxels: Some([n_c, 8 * n_c, 64 * n_c]),
        ..Default::default()
    };
    let t = std::time::Instant::now();
    let rec = reconstruct(&gpu.ctx, &model, &scene, &opts, &mut |_, _, _| {}).unwrap();
    let counts: Vec<usize> = rec.levels.iter().map(|l| l.coords.len()).collect();
    println!(
        "e2e demo 64x7 (320x256, 1 tile): {:.1} s, voxels {counts:?}, {} vertices",
        t.elapsed().as_secs_f64(),
        rec.mesh.vertices.len()
    );
    assert_eq!(counts[0], 24 * 24 * 12, "one coarse tile");
    for l in 0..2 {
        let kept = rec.levels[l].logits.iter().filter(|v| **v > 0.0).count();
        assert_eq!(
            counts[l + 1],
            8 * kept,
            "level {l}: 8 children per survivor"
        );
    }
    for r in &rec.levels {
        assert!(r.logits.iter().all(|v| v.is_finite()));
        assert!(r.fused.iter().all(|v| v.is_finite()));
        // the fused features are a LayerNorm output: not all equal
        let (lo, hi) = r
            .fused
            .iter()
            .fold((f32::MAX, f32::MIN), |(a, b), &v| (a.min(v), b.max(v)));
        assert!(hi - lo > 1e-3, "fused features are constant");
    }
    assert!(rec
        .mesh
        .vertices
        .iter()
        .all(|v| v.iter().all(|x| x.is_finite())));
    let _ = std::fs::remove_dir_all(&dir);
}
