//! End to end on the embedded demo room (small: 320×256, 10 frames, one
//! coarse tile), with validation on: scene → mesh, and the level bookkeeping.

use crate::common::*;
use cvrecon_demo as demo;
use cvrecon_engine::mesh::{read_ply, write_ply};
use cvrecon_engine::pipeline::{reconstruct, ReconstructOptions};
use cvrecon_engine::scene::{LoadOptions, Scene};

/// The demo's seeded 32 × 1 model (FP32 weights).
fn seeded_demo_model() -> cvrecon_engine::model::HostModel {
    demo::seeded_model(
        demo::DEFAULT_MODEL_SEED,
        cvrecon_engine::model::StorageDtype::F32,
    )
    .unwrap()
}

/// One reconstruction of the demo room (1 tile), checked twice: the scene
/// → mesh path, and the level bookkeeping (one run serves both: it is most
/// of this test's time).
#[test]
fn demo_scene_to_mesh_one_tile() {
    let dir = std::env::temp_dir().join(format!("cvrecon-e2e-{}", std::process::id()));
    let scene = demo_scene_320x256(&dir);
    let model = seeded_demo_model();
    let gpu = Gpu::new();
    let ctx = gpu.ctx.clone();
    let opts = ReconstructOptions {
        max_tiles: Some(1),
        ..Default::default()
    };
    // The live allocations (name, bytes) when each level graph starts.
    let mut live: Live = Vec::new();
    let t = std::time::Instant::now();
    let rec = reconstruct(&gpu.ctx, &model, &scene, &opts, &mut |stage, done, _| {
        if done == 0 && stage.starts_with("levels (") && !live.iter().any(|(s, _)| s == stage) {
            let report = ctx.allocator_report();
            let allocs = report.allocations.iter().map(|a| (a.name.clone(), a.size));
            live.push((stage.to_string(), allocs.collect()));
        }
    })
    .unwrap();
    println!(
        "e2e demo (320x256, 1 tile): {:.1} s, keyframes {:?}",
        t.elapsed().as_secs_f64(),
        rec.keyframes
    );
    for (s, ms) in &rec.stage_ms {
        println!("    {ms:>9.1} ms  {s}");
    }
    check_scene_to_mesh(&rec, &dir);
    check_levels_sized_and_freed_in_turn(
        &rec,
        &live,
        &model,
        gpu.ctx.storage().dtype().size() as u64,
    );
    let _ = std::fs::remove_dir_all(&dir);
}

/// Live allocations (name, bytes) at the start of each named stage.
type Live = Vec<(String, Vec<(String, u64)>)>;

/// Three levels, 8 children per survivor, finite values, and a mesh that
/// survives a PLY round trip.
fn check_scene_to_mesh(rec: &cvrecon_engine::pipeline::Reconstruction, dir: &std::path::Path) {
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
}

/// The levels run one after another (docs/design.md §7.7): when a level's
/// graph starts, nothing of the levels before it is allocated any more (nor
/// a pruner, at the fine level; nor the fine UNet, at the mesh), and its UNet
/// input holds exactly its voxels (8 per survivor of the level before), not
/// a default capacity. `elem`: bytes per stored value.
fn check_levels_sized_and_freed_in_turn(
    rec: &cvrecon_engine::pipeline::Reconstruction,
    live: &Live,
    model: &cvrecon_engine::model::HostModel,
    elem: u64,
) {
    use cvrecon_engine::model::Level;
    use cvrecon_engine::sparse::unet::padded_width;
    let at = |stage: &str| -> &Vec<(String, u64)> {
        let found = live.iter().find(|(s, _)| s == &format!("levels ({stage})"));
        &found
            .unwrap_or_else(|| panic!("no level graph `{stage}` ran"))
            .1
    };
    let held = |allocs: &Vec<(String, u64)>, prefix: &str| -> Vec<String> {
        let names = allocs.iter().map(|(n, _)| n);
        names.filter(|n| n.starts_with(prefix)).cloned().collect()
    };
    for (li, level) in Level::ALL.into_iter().enumerate() {
        let allocs = at(level.name());
        for earlier in &Level::ALL[..li] {
            let left = held(allocs, &format!("{}.", earlier.name()));
            assert!(left.is_empty(), "{level:?} level runs beside {left:?}");
        }
        if li == 2 {
            let pruners = held(allocs, "prune.");
            assert!(pruners.is_empty(), "fine level runs beside {pruners:?}");
        }
        let n = rec.levels[li].coords.len() as u64;
        let width = padded_width(model.config().unet_in_channels(level)) as u64;
        let input = allocs
            .iter()
            .find(|(a, _)| *a == format!("{}.input", level.name()));
        let bytes = input.map_or(0, |(_, b)| *b);
        println!("{level:?}: {n} voxels, UNet input {bytes} bytes");
        assert!(
            (n * width * elem..n * width * elem + 4096).contains(&bytes),
            "{level:?} UNet input of {bytes} bytes for {n} voxels of {width} columns"
        );
    }
    let mesh = at("mesh");
    let fine_unet = held(mesh, "fine.hash");
    assert!(fine_unet.is_empty(), "the mesh runs beside {fine_unet:?}");
    assert!(held(mesh, "fine.input").is_empty());
}

/// case-a's scene with the golden keyframe list and source tuples, or None
/// without the shared fixtures.
fn case_a_scene_and_lists() -> Option<(Scene, Vec<usize>, Vec<[usize; 7]>)> {
    let (Some(shared), Some(golden)) = (shared(), case_a_golden()) else {
        return None;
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
    let sources: Vec<[usize; 7]> = golden
        .int("sources")
        .unwrap()
        .data
        .chunks(7)
        .map(|c| std::array::from_fn(|i| c[i] as usize))
        .collect();
    Some((scene, keyframes, sources))
}

/// case-a, teacher-forced (golden keyframes, sources and survivor sets), the
/// first coarse tile: the engine's own matching features, cost volume, RCCV
/// and fusion reproduce the golden fused samples at all three levels (the
/// crop keeps a prefix of the golden voxel orders; UNet outputs near the
/// crop border differ, so logits are compared by `cvrecon parity` on the full grid).
#[test]
#[ignore = "acceptance run: about 270 s on lavapipe"]
fn case_a_teacher_forced_one_tile() {
    use cvrecon_engine::pipeline::{reconstruct, ReconstructOptions};
    let (Some((scene, keyframes, sources)), Some(golden), Some(model)) =
        (case_a_scene_and_lists(), case_a_golden(), case_a_model())
    else {
        return;
    };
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
#[ignore = "acceptance run: about 120 s on lavapipe"]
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

/// The seeded demo model with a depth range and voxel sizes that are not the
/// released ones, written to its file format and loaded back.
fn model_with_other_geometry() -> cvrecon_engine::model::HostModel {
    use cvrecon_engine::model::{HostModel, StorageDtype};
    let seed = demo::DEFAULT_MODEL_SEED;
    let mut cfg = demo::demo_config(seed, StorageDtype::F32);
    cfg.depth_range = [0.4, 3.2];
    cfg.voxel_sizes = [0.2, 0.1, 0.05];
    let bytes = demo::seeded_weights(&cfg, seed)
        .unwrap()
        .to_bytes()
        .unwrap();
    let model = HostModel::from_bytes(&bytes).unwrap();
    assert_eq!(model.config(), &cfg);
    model
}

/// The cost volume's planes for the model: D planes from its near to its
/// far depth, in geometric progression.
fn check_plane_progression(cfg: &cvrecon_engine::model::ModelConfig) -> Vec<f32> {
    use cvrecon_engine::cost_volume::depth_planes;
    // 1. Cost volume planes: D planes from 0.4 to 3.2 m, in geometric progression.
    let [near, far] = cfg.depth_range;
    let planes = depth_planes(cfg.depth_planes, near, far);
    let d = planes.len();
    assert_eq!(d, cfg.depth_planes);
    for (i, z) in planes.iter().enumerate() {
        let want =
            f64::from(near) * (f64::from(far) / f64::from(near)).powf(i as f64 / (d - 1) as f64);
        assert!(
            (f64::from(*z) / want - 1.0).abs() < 1e-5,
            "plane {i}: {z} vs {want}"
        );
    }
    planes
}

/// The GPU cost volume of keyframe 7 on `planes` matches the CPU twin on
/// the same planes, and not the twin on the default planes.
fn check_cost_volume_on_planes(
    ctx: &std::sync::Arc<cvrecon_engine::vk::Context>,
    scene: &Scene,
    model: &cvrecon_engine::model::HostModel,
    planes: &[f32],
) {
    use cvrecon_engine::cost_volume::reference::{reference, TwinInputs};
    use cvrecon_engine::cost_volume::{
        depth_planes, CostVolumeConfig, CvParams, CvWeights, SLOTS, TOLERANCE_F16, TOLERANCE_F32,
    };
    use cvrecon_engine::scene::keyframe_params;
    use cvrecon_engine::vk::StorageMode;

    let [near, far] = model.config().depth_range;
    let d = planes.len();
    // Keyframe 7 with sources 0..7 (every frame the demo path has nearby).
    let (h, w) = (scene.height as usize, scene.width as usize);
    let frames: Vec<usize> = (0..SLOTS).collect();
    let mut enc =
        cvrecon_engine::frontend::MatchingEncoder::new(ctx, model, h, w, frames.len()).unwrap();
    for &f in &frames {
        enc.encode(&scene.load_rgb(f).unwrap(), f as u32).unwrap();
    }
    let (kf, sources) = (7, [0, 1, 2, 3, 4, 5, 6]);
    let mut slots = [kf as u32; SLOTS];
    for (j, s) in sources.iter().enumerate() {
        slots[j + 1] = *s as u32;
    }
    let kp = keyframe_params(scene, kf, Some(&sources)).unwrap();
    let wts = CvWeights::from_model(model).unwrap();
    let ccfg = CostVolumeConfig::for_image(h, w, d, frames.len());
    let (ch, cw) = ccfg.size();
    let params = CvParams::from_keyframe(&kp, slots, planes).unwrap();
    let got = crate::cost_volume::run_gpu(ctx, ccfg, &wts, enc.output(), &params);
    let stored = enc.output().read_f32().unwrap();
    let n = 16 * ch * cw;
    let twin = |depths: &[f32]| {
        let feats: [&[f32]; SLOTS] = std::array::from_fn(|i| {
            let s = slots[i] as usize;
            &stored[s * n..(s + 1) * n]
        });
        let poses = std::array::from_fn(|i| {
            let f = if i == 0 { kf } else { sources[i - 1] };
            scene.frames[f].pose
        });
        reference(
            &wts,
            &TwinInputs {
                h: ch,
                w: cw,
                features: feats,
                poses,
                intrinsics: scene.intrinsics,
                depths,
                invalid: false,
            },
        )
    };
    let (mx, mn) = match ctx.storage() {
        StorageMode::F16 => TOLERANCE_F16,
        StorageMode::F32 => TOLERANCE_F32,
    };
    check_close(
        &format!("cost volume on the planes of [{near}, {far}] m vs twin"),
        &got,
        &twin(planes),
        mx,
        mn,
    );
    let [n0, f0] = cvrecon_engine::model::ModelConfig::DEPTH_RANGE;
    let (dmax, _) = cvrecon_engine::ops::rel_error(&got, &twin(&depth_planes(d, n0, f0)));
    println!("against the twin on the default planes: max abs / rms = {dmax:.3e}");
    assert!(dmax > 10.0 * mx, "the default planes give the same volume");
}

/// The reconstruction's grids follow the model's voxel sizes: fine voxels
/// of 0.05 m, the scene grid's origin, and the first coarse tile's voxels.
fn check_level_grids(
    scene: &Scene,
    cfg: &cvrecon_engine::model::ModelConfig,
    rec: &cvrecon_engine::pipeline::Reconstruction,
) {
    use cvrecon_engine::model::Level;
    use cvrecon_engine::scene::{coarse_voxels, grid::TILE_VOXELS, SceneGrid};
    assert_eq!(rec.fine_voxel_size.to_bits(), 0.05f32.to_bits());
    let grid = SceneGrid::new(scene, cfg.voxel_size_f64(Level::Fine));
    assert_eq!(rec.grid_origin, grid.origin_f32());
    let (coarse, _) = coarse_voxels(&grid);
    assert_eq!(rec.levels[0].coords, coarse[..TILE_VOXELS]);
}

/// The coarse voxels that the CPU twin's projection (at the model's coarse
/// voxel size) says no keyframe sees are the rows the fusion finished with
/// the LayerNorm bias, and the default voxel size would change that set.
fn check_coarse_visibility(
    scene: &Scene,
    model: &cvrecon_engine::model::HostModel,
    rec: &cvrecon_engine::pipeline::Reconstruction,
) {
    use cvrecon_engine::fusion::{reference as fusion_ref, FusionWeights, LogDepth};
    use cvrecon_engine::model::Level;
    let cfg = model.config();
    let (h, w) = (scene.height as usize, scene.width as usize);
    // The twin's visibility of every coarse voxel at a given voxel size.
    let (lh, lw) = (h / 16, w / 16);
    let mats: Vec<[f32; 16]> = rec
        .keyframes
        .iter()
        .map(|&f| {
            let pose = scene.frames[f].pose_f32().map(|r| r.map(|v| v as f32));
            cvrecon_engine::fusion::view_matrix(scene.intrinsics, pose, Level::Coarse).unwrap()
        })
        .collect();
    let ld = LogDepth::of(cfg);
    let unseen_at = |voxel: f32| -> Vec<bool> {
        rec.levels[0]
            .coords
            .iter()
            .map(|c| {
                let pos = fusion_ref::voxel_position(*c, voxel, rec.grid_origin);
                !mats
                    .iter()
                    .any(|m| fusion_ref::project(pos, m, lh, lw, ld).visible)
            })
            .collect()
    };
    let unseen = unseen_at(cfg.voxel_sizes[0]);
    let beta = FusionWeights::from_model(model, Level::Coarse)
        .unwrap()
        .norm
        .1;
    let r = &rec.levels[0];
    let is_beta: Vec<bool> = (0..r.coords.len())
        .map(|i| {
            r.fused[i * r.cha..(i + 1) * r.cha]
                .iter()
                .zip(&beta)
                .all(|(f, b)| (f - b).abs() <= 1e-3 * b.abs().max(1.0))
        })
        .collect();
    let n_unseen = unseen.iter().filter(|u| **u).count();
    let mismatched = unseen.iter().zip(&is_beta).filter(|(u, b)| u != b).count();
    let with_default = unseen_at(cvrecon_engine::model::ModelConfig::VOXEL_SIZES[0]);
    let differ = unseen
        .iter()
        .zip(&with_default)
        .filter(|(a, b)| a != b)
        .count();
    println!(
        "coarse: {n_unseen} of {} voxels seen by no keyframe; {mismatched} differ from the \
         fused rows; at 0.16 m voxels {differ} would change",
        r.coords.len()
    );
    assert!(n_unseen > 0 && n_unseen < r.coords.len());
    assert!(differ > 100, "the voxel size must matter to this check");
    // Only projections exactly on an image border may flip.
    assert!(
        mismatched <= r.coords.len() / 1000,
        "{mismatched} voxels disagree"
    );
}

/// Marching-cubes vertices lie on edges of the 0.05 m fine grid: at least
/// two coordinates on grid planes.
fn check_mesh_on_fine_grid(
    cfg: &cvrecon_engine::model::ModelConfig,
    rec: &cvrecon_engine::pipeline::Reconstruction,
) {
    assert!(
        !rec.mesh.vertices.is_empty(),
        "no mesh to check the fine grid on"
    );
    let r_f = f64::from(cfg.voxel_sizes[2]);
    for v in &rec.mesh.vertices {
        let on_plane = (0..3)
            .filter(|&a| {
                let q = (f64::from(v[a]) - f64::from(rec.grid_origin[a])) / r_f;
                (q - q.round()).abs() < 1e-3
            })
            .count();
        assert!(on_plane >= 2, "vertex {v:?} is not on the 0.05 m grid");
    }
}

/// A model whose depth range and voxel sizes differ from the defaults: the
/// cost volume runs on the planes of its range (GPU against the CPU twin,
/// which the default planes do not match), and the pipeline's level grids
/// follow its voxel sizes: the coarse tile and its voxel positions (the
/// voxels that the CPU twin's projection says no keyframe sees are exactly
/// the rows the fusion finished with the LayerNorm bias), and the fine grid
/// the mesh vertices lie on.
#[test]
fn model_geometry_drives_planes_and_level_grids() {
    let dir = std::env::temp_dir().join(format!("cvrecon-e2e-geometry-{}", std::process::id()));
    let scene = demo_scene_320x256(&dir);
    let model = model_with_other_geometry();
    let cfg = model.config().clone();
    let gpu = Gpu::new();
    let ctx = &gpu.ctx;

    let planes = check_plane_progression(&cfg);
    check_cost_volume_on_planes(ctx, &scene, &model, &planes);

    // 2. Level grids: one coarse tile of 0.2 m voxels, fine voxels of 0.05 m.
    let opts = ReconstructOptions {
        max_tiles: Some(1),
        ..Default::default()
    };
    let t = std::time::Instant::now();
    let rec = reconstruct(ctx, &model, &scene, &opts, &mut |_, _, _| {}).unwrap();
    let counts: Vec<usize> = rec.levels.iter().map(|l| l.coords.len()).collect();
    println!(
        "e2e demo, voxels {:?} m (320x256, 1 tile): {:.1} s, voxels {counts:?}, {} vertices",
        cfg.voxel_sizes,
        t.elapsed().as_secs_f64(),
        rec.mesh.vertices.len()
    );
    check_level_grids(&scene, &cfg, &rec);
    check_coarse_visibility(&scene, &model, &rec);
    check_mesh_on_fine_grid(&cfg, &rec);
    let _ = std::fs::remove_dir_all(&dir);
}

/// The case-a crop (1 tile, the golden keyframes and sources, FP32 storage)
/// free-running on a context under `profile`, or the default plan.
fn case_a_crop(profile: Option<&str>) -> Option<(cvrecon_engine::pipeline::Reconstruction, f64)> {
    use cvrecon_engine::pipeline::{reconstruct, ReconstructOptions};
    let (Some((scene, keyframes, sources)), Some(model)) =
        (case_a_scene_and_lists(), case_a_model())
    else {
        return None;
    };
    let mut o = options(cvrecon_engine::vk::StorageMode::F32);
    o.profile = profile.map(String::from);
    let gpu = Gpu::with_options(&o);
    let k = gpu.ctx.policy();
    println!(
        "case-a crop [{profile:?}]: fast conv {}, winograd {}, workgroups {}, fusion lanes via subgroups {}",
        k.fast_conv.on, k.winograd.on, k.workgroup, k.fusion_subgroups.on
    );
    let opts = ReconstructOptions {
        keyframes: Some(keyframes),
        sources: Some(sources),
        max_tiles: Some(1),
        ..Default::default()
    };
    let t = std::time::Instant::now();
    let rec = reconstruct(&gpu.ctx, model, &scene, &opts, &mut |_, _, _| {}).unwrap();
    Some((rec, t.elapsed().as_secs_f64()))
}

/// The default plan's case-a crop, run once per test binary.
fn default_case_a_crop() -> Option<&'static (cvrecon_engine::pipeline::Reconstruction, f64)> {
    static R: std::sync::OnceLock<Option<(cvrecon_engine::pipeline::Reconstruction, f64)>> =
        std::sync::OnceLock::new();
    R.get_or_init(|| case_a_crop(None)).as_ref()
}

/// Profile runs against the default plan, both FP32: the kernels differ
/// (generic instead of fast / Winograd convs, other workgroup sizes and
/// reduction orders, the shared-memory fusion lanes), so logits agree to
/// f32 accumulation-order noise, bounded relative to the RMS of the default
/// run's logits: the dense conv's FP32 bound (`conv2d::TOLERANCE_F32`);
/// measured 5.6e-6 / 7.7e-7 at worst on the case-a crop.
const PROFILE_LOGIT_TOL: (f64, f64) = (1e-4, 1e-5);
/// A voxel may keep its parent on one run and not the other only where the
/// parent's logit is this close to the threshold 0 (relative to the RMS):
/// ten times the largest logit difference allowed.
const PROFILE_FLIP_BAND: f64 = 1e-3;

fn profile_parity(profile: &str) {
    // The two runs in parallel (each its own context).
    let (default, run) = std::thread::scope(|s| {
        let h = s.spawn(|| case_a_crop(Some(profile)));
        let d = default_case_a_crop();
        (d, h.join().expect("the profile run panicked"))
    });
    let (Some((want, t_default)), Some((got, t_profile))) = (default, run) else {
        return;
    };
    println!("case-a crop: default {t_default:.1} s, {profile} {t_profile:.1} s");
    let mut flipped_parents = 0usize;
    for (li, level) in ["coarse", "medium", "fine"].into_iter().enumerate() {
        let (g, w) = (&got.levels[li], &want.levels[li]);
        let at: std::collections::HashMap<[i32; 3], usize> =
            w.coords.iter().enumerate().map(|(i, c)| (*c, i)).collect();
        let (mut gl, mut wl) = (Vec::new(), Vec::new());
        // Voxels of one run only that it keeps: their children are in that run only.
        let mut kept_alone = 0usize;
        let mut matched = std::collections::HashSet::new();
        for (c, l) in g.coords.iter().zip(&g.logits) {
            if let Some(&i) = at.get(c) {
                gl.push(*l);
                wl.push(w.logits[i]);
                matched.insert(i);
            } else if *l > 0.0 {
                kept_alone += 1;
            }
        }
        kept_alone += (0..w.coords.len())
            .filter(|i| !matched.contains(i) && w.logits[*i] > 0.0)
            .count();
        let unmatched = g.coords.len() + w.coords.len() - 2 * gl.len();
        println!(
            "{profile} {level}: {} vs {} voxels, {} shared, {unmatched} in one run only ({flipped_parents} parents flipped)",
            g.coords.len(),
            w.coords.len(),
            gl.len()
        );
        assert_eq!(
            unmatched,
            8 * flipped_parents,
            "{level}: voxel sets differ beyond flips"
        );
        assert!(!gl.is_empty(), "{level}: no shared voxels");
        check_close(
            &format!("{profile} vs default, {level} logits"),
            &gl,
            &wl,
            PROFILE_LOGIT_TOL.0,
            PROFILE_LOGIT_TOL.1,
        );
        let rms = (wl.iter().map(|v| f64::from(*v).powi(2)).sum::<f64>() / wl.len() as f64).sqrt();
        let flips: Vec<f32> = gl
            .iter()
            .zip(&wl)
            .filter(|(a, b)| (**a > 0.0) != (**b > 0.0))
            .map(|(_, b)| *b)
            .collect();
        let widest = flips
            .iter()
            .map(|v| f64::from(v.abs()) / rms)
            .fold(0.0, f64::max);
        println!(
            "{profile} {level}: {} sign flips, widest |logit| {widest:.2e} x RMS",
            flips.len()
        );
        assert!(
            widest <= PROFILE_FLIP_BAND,
            "{level}: a flip far from the threshold"
        );
        flipped_parents = flips.len() + kept_alone;
    }
}

#[test]
#[ignore = "acceptance run: about 790 s on lavapipe"]
fn case_a_crop_android_baseline_matches_default() {
    profile_parity("android-baseline");
}

/// Its kernels are a subset of android-baseline's (which runs in the
/// suite); run with `--ignored` (minutes on lavapipe).
#[test]
#[ignore]
fn case_a_crop_no_subgroups_matches_default() {
    profile_parity("no-subgroups");
}
