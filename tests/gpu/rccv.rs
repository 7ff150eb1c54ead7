//! RCCV (docs/design.md §4): parity with the case-a goldens of keyframe 0 from the
//! golden cost volume and 2D features, and the CPU twin on odd sizes.

use crate::common::*;
use cvrecon_engine::model::Level;
use cvrecon_engine::rccv::{self, RccvStage};
use cvrecon_engine::vk::{Graph, StorageMode, Tensor};

const SIZES: [(usize, usize); 3] = [(30, 40), (60, 80), (120, 160)];

/// `binding_limit`: descriptors that cover less, so the stores of the larger
/// levels are kept as blocks of views (`Tensor::views`).
fn parity(storage: StorageMode, binding_limit: Option<u64>) {
    let (Some(golden), Some(model)) = (case_a_golden(), case_a_model()) else {
        return;
    };
    let mut o = options(storage);
    o.binding_limit = binding_limit;
    let gpu = Gpu::with_options(&o);
    let ctx = &gpu.ctx;
    let (d, c) = (model.config().depth_planes, model.config().cv_channels);
    let dt = storage.dtype();
    let cv = golden.f32("cost_volume.kf0").unwrap().data;
    let cv_t = Tensor::from_f32(ctx, "cv", &[c, d, 60, 80], dt, &cv).unwrap();
    let feats: Vec<Tensor> = Level::ALL
        .iter()
        .zip(SIZES)
        .map(|(l, (h, w))| {
            let f = golden
                .f32(&format!("feats2d.{}.kf0", l.name()))
                .unwrap()
                .data;
            Tensor::from_f32(ctx, l.name(), &[model.config().cha(*l), h, w], dt, &f).unwrap()
        })
        .collect();
    let stage = RccvStage::new(ctx, model, 3, (60, 80), SIZES).unwrap();
    stage.set_slot(1).unwrap();
    if binding_limit.is_some() {
        let blocks = |l: Level| stage.ctx(l).blocks().map(|b| b.count);
        assert_eq!(
            Level::ALL.map(blocks),
            [None, None, Some(3)],
            "view blocks per level"
        );
        assert_eq!(
            Level::ALL.map(|l| stage.ray(l).blocks().map(|b| b.count)),
            Level::ALL.map(blocks)
        );
    }
    let mut g = Graph::new("rccv");
    stage
        .record(&mut g, &cv_t, [&feats[0], &feats[1], &feats[2]])
        .unwrap();
    g.compile(ctx).unwrap().run().unwrap();
    for (l, (h, w)) in Level::ALL.into_iter().zip(SIZES) {
        let hw = h * w;
        let ray = stage.ray(l).read_f32().unwrap();
        let ray = &ray[hw * d..2 * hw * d]; // slot 1
        let want = golden
            .f32(&format!("rccv.{}.ray.kf0", l.name()))
            .unwrap()
            .data; // [D, h, w]
        let got: Vec<f32> = (0..d * hw).map(|i| ray[(i % hw) * d + i / hw]).collect();
        let (mx, mn) = rccv::TOLERANCE;
        check_close(
            &format!("[{storage:?}] rccv.{}.ray.kf0", l.name()),
            &got,
            &want,
            mx,
            mn,
        );
        let cx = stage.ctx(l).read_f32().unwrap();
        let cx = &cx[d * hw * c..2 * d * hw * c];
        let want = golden
            .f32(&format!("rccv.{}.ctx.kf0", l.name()))
            .unwrap()
            .data; // [C, D, h, w]
        let got: Vec<f32> = (0..c * d * hw)
            .map(|i| {
                let (q, r) = (i / (d * hw), i % (d * hw));
                let (g_, p) = (r / hw, r % hw);
                cx[(g_ * hw + p) * c + q]
            })
            .collect();
        check_close(
            &format!("[{storage:?}] rccv.{}.ctx.kf0", l.name()),
            &got,
            &want,
            mx,
            mn,
        );
        let (rb, cb) = stage.bytes_per_keyframe(l);
        println!("rccv.{}: {rb} B ray + {cb} B ctx per keyframe", l.name());
    }
}

#[test]
fn rccv_parity_fp16() {
    parity(StorageMode::F16, None);
}

#[test]
fn rccv_parity_fp32() {
    parity(StorageMode::F32, None);
}

/// Stores in blocks of views: at the fine level (D=32, C=1, 120x160, 1.23 MB
/// of ctx per view in FP16) one view per block; the other levels fit one
/// descriptor. The slot still lands where the reader looks.
#[test]
fn rccv_parity_view_blocked_fp16() {
    parity(StorageMode::F16, Some(1_300_000));
}

/// Level sizes and the CV size of a twin run.
type TwinSizes = ([(usize, usize); 3], (usize, usize));

/// The stage against its CPU twin on a default context of `storage`.
fn twin(
    what: &str,
    model: &cvrecon_engine::model::HostModel,
    storage: StorageMode,
    sizes: TwinSizes,
    band_rows: Option<usize>,
) {
    twin_on(Gpu::with_storage(storage), what, model, sizes, band_rows);
}

/// The stage against its CPU twin on `gpu` (its storage mode) for one model
/// and set of level sizes, with the Winograd convs in bands of `band_rows`
/// tile rows if given.
fn twin_on(
    gpu: Gpu,
    what: &str,
    model: &cvrecon_engine::model::HostModel,
    (sizes, cv_size): TwinSizes,
    band_rows: Option<usize>,
) {
    let storage = gpu.ctx.storage();
    let tol = rccv::twin_tolerance(storage);
    let ctx = &gpu.ctx;
    let dt = storage.dtype();
    let (d, c) = (model.config().depth_planes, model.config().cv_channels);
    let mut r = rng(77);
    let q = |v: Vec<f32>| -> Vec<f32> {
        match storage {
            StorageMode::F16 => v.into_iter().map(cvrecon_engine::ops::round_f16).collect(),
            StorageMode::F32 => v,
        }
    };
    let cv = q(random_vec(&mut r, c * d * cv_size.0 * cv_size.1, -1.0, 1.0));
    let cv_t = Tensor::from_f32(ctx, "cv", &[c, d, cv_size.0, cv_size.1], dt, &cv).unwrap();
    let feats: Vec<Vec<f32>> = Level::ALL
        .iter()
        .zip(sizes)
        .map(|(l, (h, w))| {
            q(random_vec(
                &mut r,
                model.config().cha(*l) * h * w,
                -1.0,
                1.0,
            ))
        })
        .collect();
    let ft: Vec<Tensor> = Level::ALL
        .iter()
        .zip(sizes)
        .zip(&feats)
        .map(|((l, (h, w)), f)| {
            Tensor::from_f32(ctx, l.name(), &[model.config().cha(*l), h, w], dt, f).unwrap()
        })
        .collect();
    // Slot 1 of 2: the layouts' view offset is exercised too.
    let stage = RccvStage::with_band_rows(ctx, model, 2, cv_size, sizes, band_rows).unwrap();
    stage.set_slot(1).unwrap();
    let mut g = Graph::new("rccv-twin");
    stage
        .record(&mut g, &cv_t, [&ft[0], &ft[1], &ft[2]])
        .unwrap();
    g.compile(ctx).unwrap().run().unwrap();
    for ((l, (h, w)), f) in Level::ALL.into_iter().zip(sizes).zip(&feats) {
        let (ray, cx) = rccv::reference(model, l, &cv, cv_size, f, h, w).unwrap();
        let got_ray = stage.ray(l).read_f32().unwrap();
        let got_ctx = stage.ctx(l).read_f32().unwrap();
        check_close(
            &format!(
                "rccv twin [{what}, {storage:?}, bands {band_rows:?}] {} ray {h}x{w}",
                l.name()
            ),
            &got_ray[ray.len()..],
            &ray,
            tol.0,
            tol.1,
        );
        check_close(
            &format!(
                "rccv twin [{what}, {storage:?}, bands {band_rows:?}] {} ctx {h}x{w}",
                l.name()
            ),
            &got_ctx[cx.len()..],
            &cx,
            tol.0,
            tol.1,
        );
    }
}

/// Odd sizes (the scalar accesses of the Winograd kernels), FP32 and FP16,
/// with the case-a model (32 x 1).
#[test]
fn rccv_matches_cpu_twin_on_odd_sizes() {
    let Some(model) = case_a_model() else { return };
    // A fine level that is not 2x the CV: every level reads resized planes.
    let sizes = [(13, 17), (27, 37), (50, 71)];
    twin("32x1", model, StorageMode::F32, (sizes, (23, 31)), None);
    // Fine at exactly 2x the CV: its contextual taps read the CV itself
    // (31 columns: scalar reads).
    let sizes = [(13, 17), (27, 37), (46, 62)];
    twin("32x1", model, StorageMode::F32, (sizes, (23, 31)), None);
    twin("32x1", model, StorageMode::F16, (sizes, (23, 31)), None);
}

/// Under android-baseline (no shaderInt64: rccv_cat's NO_INT64 build, direct
/// convs, 128-invocation workgroups): a level resized with 4-pixel rows, one
/// with a ragged row, and a fine level at exactly 2x the CV in whole quads.
#[test]
fn rccv_matches_cpu_twin_android_baseline() {
    let Some(model) = case_a_model() else { return };
    let storage = StorageMode::F32;
    let gpu = Gpu::with_profile(storage, "android-baseline");
    assert!(!gpu.ctx.policy().int64);
    let sizes = [(13, 17), (28, 36), (48, 64)];
    twin_on(gpu, "32x1 android-baseline", model, (sizes, (24, 32)), None);
}

/// Under the desktop profile (no shaderInt64; lavapipe's 8-lane subgroups
/// with ballot): the 32-bit-pair builds of the fast conv, of Winograd and
/// its RCCV epilogues, and of rccv_cat; FP16 storage.
#[test]
fn rccv_matches_cpu_twin_desktop_profile() {
    let Some(model) = case_a_model() else { return };
    let gpu = Gpu::with_profile(StorageMode::F16, "desktop");
    {
        let k = gpu.ctx.policy();
        assert!(k.fast_conv.on, "{}", k.fast_conv.why);
        assert!(!k.conv_words64.on && k.winograd.on && !k.int64);
    }
    let sizes = [(13, 17), (28, 36), (48, 64)];
    twin_on(gpu, "32x1 desktop", model, (sizes, (24, 32)), None);
}

/// The seeded model with D = 16 and C cost-volume channels, f32 weights.
fn seeded_16(c: usize) -> cvrecon_engine::model::HostModel {
    use cvrecon_demo as demo;
    demo::seeded_model_dxc(
        demo::DEFAULT_MODEL_SEED,
        cvrecon_engine::model::StorageDtype::F32,
        16,
        c,
    )
    .unwrap()
}

/// Several cost-volume channels (C = 3, D = 16, seeded weights), on widths
/// with and without whole quads: the multi-channel CV taps and the strided
/// ctx stores.
#[test]
fn rccv_matches_cpu_twin_multichannel() {
    let model = seeded_16(3);
    // Coarse and medium resized, fine exactly 2x the CV (16 columns: quads).
    let sizes = [(10, 16), (19, 24), (24, 32)];
    twin("16x3", &model, StorageMode::F32, (sizes, (12, 16)), None);
    twin("16x3", &model, StorageMode::F16, (sizes, (12, 16)), None);
}

/// The released channel count C = 7 (D = 16, seeded weights): the
/// contextual epilogue's 7-quad ctx stores (widths of whole quads) and its
/// scalar stores and scalar CV reads (30 columns, a 15-column CV), with the
/// Winograd convs in bands of 2 tile rows (uneven last bands, every band's
/// epilogue offset by its first row).
#[test]
fn rccv_matches_cpu_twin_c7_banded() {
    let model = seeded_16(7);
    let quads = ([(10, 16), (19, 24), (24, 32)], (12, 16));
    let scalar = ([(9, 13), (19, 22), (24, 30)], (12, 15));
    twin_f32_banded("16x7", &model, [quads, scalar]);
    twin("16x7", &model, StorageMode::F16, quads, Some(2));
}

/// [`twin`] in FP32 on each set of sizes, in one band and in bands of 2
/// tile rows.
fn twin_f32_banded(what: &str, model: &cvrecon_engine::model::HostModel, runs: [TwinSizes; 2]) {
    for sizes in runs {
        for band_rows in [None, Some(2)] {
            twin(what, model, StorageMode::F32, sizes, band_rows);
        }
    }
}

/// F(6x6) Winograd at the fine level (48x48 and 50x70 choose it, the
/// coarser levels F(4x4)): C = 7 with the contextual taps on the CV itself
/// (fine exactly 2x the CV; 24 CV columns read as quads, 35 as scalars), in
/// one band and in bands of 2 tile rows, FP32 and FP16.
#[test]
fn rccv_matches_cpu_twin_f6_fine() {
    use cvrecon_engine::ops::conv2d_winograd::WinoTile;
    let model = seeded_16(7);
    let quads = ([(10, 16), (19, 24), (48, 48)], (24, 24));
    let scalar = ([(9, 13), (19, 22), (50, 70)], (25, 35));
    for (sizes, _) in [quads, scalar] {
        assert_eq!(WinoTile::by_size(sizes[2].0, sizes[2].1), WinoTile::F6);
        assert_eq!(WinoTile::by_size(sizes[1].0, sizes[1].1), WinoTile::F4);
    }
    twin_f32_banded("16x7 F6", &model, [quads, scalar]);
    twin("16x7 F6", &model, StorageMode::F16, quads, None);
    let model = seeded_16(1);
    twin("16x1 F6", &model, StorageMode::F32, quads, Some(2));
}
