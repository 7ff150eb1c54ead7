//! Voxel projection, RCCV sampling and multi-view fusion (docs/design.md §5):
//! GPU kernels against their CPU twins on random data, visibility counts
//! against the case-a goldens, the (ignored) case-a fusion parity and the
//! (ignored) benchmark.

use crate::common::*;
use cvrecon_engine::fusion::{
    self, reference, FusionWeights, LogDepth, Rccv, RccvDims, SamplePairs, UnetSlot, ViewParams,
    Voxels,
};
use cvrecon_engine::model::{
    expected_tensors, HostModel, HostTensor, Level, ModelConfig, Provenance, StorageDtype,
    TensorKind,
};
use cvrecon_engine::vk::{DType, Graph, StorageMode, Tensor};
use rand::Rng;
use std::collections::BTreeMap;
use std::sync::Arc;

/// A full random model for `config` (every tensor of the layer table).
fn random_model(config: ModelConfig, seed: u64) -> HostModel {
    let mut r = rng(seed);
    let mut tensors = BTreeMap::new();
    for spec in expected_tensors(&config) {
        let n = spec.numel();
        let (lo, hi) = match spec.kind {
            TensorKind::LinearWeight { inp, .. } => {
                let b = (3.0 / inp as f32).sqrt();
                (-b, b)
            }
            TensorKind::NormWeight => (0.8, 1.2),
            TensorKind::NormBias | TensorKind::Bias => (-0.1, 0.1),
            _ => (-0.05, 0.05),
        };
        let data = random_vec(&mut r, n, lo, hi);
        tensors.insert(
            spec.name.clone(),
            HostTensor {
                shape: spec.shape.clone(),
                data,
                kind: spec.kind,
            },
        );
    }
    HostModel::new(config, tensors).expect("random model")
}

fn config(d: usize, c: usize, cha: [usize; 3]) -> ModelConfig {
    ModelConfig {
        depth_planes: d,
        cv_channels: c,
        source_views: 7,
        matching_channels: 16,
        attn_heads: 2,
        attn_layers: 2,
        feature_channels: cha,
        unet_base: [8, 8, 8],
        // Not the released range: the fused kernels must take it from the model.
        depth_range: [0.3, 4.5],
        pixel_mean: ModelConfig::PIXEL_MEAN,
        pixel_std: ModelConfig::PIXEL_STD,
        voxel_sizes: ModelConfig::VOXEL_SIZES,
        dtype: StorageDtype::F32,
        provenance: Provenance {
            source_file: "random".into(),
            source_sha256: "0".repeat(64),
            converter: "tests/gpu/fusion.rs".into(),
        },
    }
}

fn storage_dtype(mode: StorageMode) -> DType {
    match mode {
        StorageMode::F16 => DType::F16,
        StorageMode::F32 => DType::F32,
    }
}

/// A random scene: `n` voxels in and around a box seen by `views` cameras
/// (one camera sits inside the box, so voxels behind it exist; some voxels
/// lie outside every frustum), and random RCCVs.
struct Scene {
    coords: Vec<[i32; 3]>,
    voxel_size: f32,
    origin: [f32; 3],
    mats: Vec<[f32; 16]>,
    dims: RccvDims,
    ray: Vec<f32>,
    ctx: Vec<f32>,
}

fn look_at(eye: [f64; 3], target: [f64; 3]) -> [[f32; 4]; 4] {
    let sub = |a: [f64; 3], b: [f64; 3]| [a[0] - b[0], a[1] - b[1], a[2] - b[2]];
    let norm = |a: [f64; 3]| {
        let l = (a[0] * a[0] + a[1] * a[1] + a[2] * a[2]).sqrt();
        [a[0] / l, a[1] / l, a[2] / l]
    };
    let cross = |a: [f64; 3], b: [f64; 3]| {
        [
            a[1] * b[2] - a[2] * b[1],
            a[2] * b[0] - a[0] * b[2],
            a[0] * b[1] - a[1] * b[0],
        ]
    };
    let z = norm(sub(target, eye));
    let x = norm(cross(z, [0.0, 0.0, 1.0]));
    let y = cross(z, x);
    let mut m = [[0f32; 4]; 4];
    for r in 0..3 {
        m[r] = [x[r] as f32, y[r] as f32, z[r] as f32, eye[r] as f32];
    }
    m[3] = [0.0, 0.0, 0.0, 1.0];
    m
}

fn random_scene(seed: u64, n: usize, views: usize, dims: RccvDims) -> Scene {
    let mut r = rng(seed);
    let (h, w) = (dims.h, dims.w);
    // Full-resolution intrinsics whose 1/4 scaling gives an h x w map.
    let k = [
        [4.0 * 0.9 * w as f32, 0.0, 4.0 * (w as f32 - 1.0) / 2.0],
        [0.0, 4.0 * 0.9 * w as f32, 4.0 * (h as f32 - 1.0) / 2.0],
        [0.0, 0.0, 1.0],
    ];
    let mut mats = Vec::new();
    for v in 0..views {
        let eye = if v == 0 {
            [0.2, -0.1, 0.3] // inside the box: many voxels behind it
        } else {
            let a = r.random_range(0.0..std::f64::consts::TAU);
            let d = r.random_range(1.8..3.5);
            [d * a.cos(), d * a.sin(), r.random_range(-0.5..1.5)]
        };
        let target = [
            r.random_range(-0.3..0.3),
            r.random_range(-0.3..0.3),
            r.random_range(-0.3..0.3),
        ];
        let m = cvrecon_engine::fusion::view_matrix(k, look_at(eye, target), Level::Fine)
            .expect("pose");
        mats.push(m);
    }
    let coords = (0..n)
        .map(|_| {
            if r.random::<f32>() < 0.15 {
                // far outside every frustum
                [
                    r.random_range(60..90),
                    r.random_range(-90..-60),
                    r.random_range(0..10),
                ]
            } else {
                [
                    r.random_range(-4..24),
                    r.random_range(-4..24),
                    r.random_range(-4..24),
                ]
            }
        })
        .collect();
    let ray = random_vec(&mut r, views * h * w * dims.depth, -1.0, 1.0);
    let ctx = random_vec(
        &mut r,
        views * dims.depth * h * w * dims.cv_channels,
        -1.0,
        1.0,
    );
    Scene {
        coords,
        voxel_size: 0.1,
        origin: [-1.0, -1.0, -1.0],
        mats,
        dims,
        ray,
        ctx,
    }
}

/// Device copies of a scene; the RCCV values are read back (FP16-rounded
/// in FP16 storage) so the CPU twins see exactly what the GPU reads.
struct DeviceScene {
    coords: Tensor,
    count: Tensor,
    views: ViewParams,
    ray: Tensor,
    ctx: Tensor,
    ray_host: Vec<f32>,
    ctx_host: Vec<f32>,
}

fn upload(ctx: &Arc<cvrecon_engine::vk::Context>, s: &Scene, coord_cols: usize) -> DeviceScene {
    let n = s.coords.len();
    let d = s.dims;
    let v = s.mats.len();
    let flat: Vec<i32> = s
        .coords
        .iter()
        .flat_map(|c| {
            let mut row = c.to_vec();
            row.resize(coord_cols, 0);
            row
        })
        .collect();
    let coords = Tensor::from_ints(ctx, "coords", &[n, coord_cols], &flat).unwrap();
    let count = Tensor::from_ints(ctx, "count", &[2], &[7, n as u32]).unwrap();
    let views = ViewParams::new(ctx, "views", v).unwrap();
    views.write(s.origin, s.voxel_size, &s.mats).unwrap();
    let st = storage_dtype(ctx.storage());
    let ray = Tensor::from_f32(ctx, "ray", &[v, d.h, d.w, d.depth], st, &s.ray).unwrap();
    let cvx = Tensor::from_f32(
        ctx,
        "ctx",
        &[v, d.depth, d.h, d.w, d.cv_channels],
        st,
        &s.ctx,
    )
    .unwrap();
    let ray_host = ray.read_f32().unwrap();
    let ctx_host = cvx.read_f32().unwrap();
    DeviceScene {
        coords,
        count,
        views,
        ray,
        ctx: cvx,
        ray_host,
        ctx_host,
    }
}

/// Stores view v's RCCV in slot (v + r) mod views on the device and tells
/// the kernels so (`ViewParams::write_slots`), as a streaming session's
/// rotating slots do; the host copies (the twins' input) stay in view order.
fn rotate_slots(ds: &mut DeviceScene, s: &Scene, r: usize) {
    let nv = s.mats.len();
    let slots: Vec<u32> = (0..nv).map(|v| ((v + r) % nv) as u32).collect();
    let permute = |host: &[f32]| {
        let per = host.len() / nv;
        let mut out = vec![0.0; host.len()];
        for (v, &sl) in slots.iter().enumerate() {
            let sl = sl as usize;
            out[sl * per..(sl + 1) * per].copy_from_slice(&host[v * per..(v + 1) * per]);
        }
        out
    };
    ds.ray.write_f32(&permute(&ds.ray_host)).unwrap();
    ds.ctx.write_f32(&permute(&ds.ctx_host)).unwrap();
    ds.views
        .write_slots(s.origin, s.voxel_size, &s.mats, &slots)
        .unwrap();
}

fn sample_pieces(storage: StorageMode, rotate: usize) {
    let gpu = Gpu::with_storage(storage);
    let ctx = &gpu.ctx;
    let dims = RccvDims {
        h: 11,
        w: 15,
        depth: 8,
        cv_channels: 3,
    };
    let (n, nv) = (1000, 5);
    let s = random_scene(11, n, nv, dims);
    let mut ds = upload(ctx, &s, 4);
    if rotate > 0 {
        rotate_slots(&mut ds, &s, rotate);
    }
    let nc = dims.depth + dims.cv_channels;
    let vis = Tensor::new(ctx, "vis", &[n], DType::U32).unwrap();
    let geo = Tensor::new(ctx, "geo", &[n, nv, 5], DType::F32).unwrap();
    let phi = Tensor::new(ctx, "phi", &[n, nv, nc], DType::F32).unwrap();
    // Not the released depth range: the push constants must carry it.
    let sample_log_depth = LogDepth::new([0.35, 6.0]);
    let mut g = Graph::new("fusion.sample");
    fusion::record_sample(
        &mut g,
        ctx,
        "sample",
        &Voxels {
            coords: &ds.coords,
            count: &ds.count,
            count_index: 1,
        },
        &ds.views,
        &Rccv {
            ray: &ds.ray,
            ctx: &ds.ctx,
        },
        sample_log_depth,
        &vis,
        Some(&SamplePairs {
            geo: &geo,
            phi: &phi,
        }),
    )
    .unwrap();
    g.compile(ctx).unwrap().run().unwrap();
    let vis_gpu = vis.read_pod::<u32>().unwrap();
    let geo_gpu = geo.read_f32().unwrap();
    let phi_gpu = phi.read_f32().unwrap();

    let (mut want_phi, mut got_phi) = (Vec::new(), Vec::new());
    let (mut want_g, mut got_g) = (Vec::new(), Vec::new());
    let (mut behind, mut none_visible, mut visible_pairs, mut vis_mismatch) = (0, 0, 0, 0);
    for (i, c) in s.coords.iter().enumerate() {
        let pos = reference::voxel_position(*c, s.voxel_size, s.origin);
        let mut seen = 0;
        for v in 0..nv {
            let pr = reference::project(pos, &s.mats[v], dims.h, dims.w, sample_log_depth);
            let pair = i * nv + v;
            let gv = &geo_gpu[pair * 5..pair * 5 + 5];
            if pr.z <= 0.0 {
                behind += 1;
                assert_eq!(
                    gv[2],
                    if pr.z == 0.0 { f32::MIN } else { -1.0 },
                    "log-depth behind the camera"
                );
            }
            if (gv[4] == 1.0) != pr.visible {
                vis_mismatch += 1;
                // Only a projection exactly on the image border may flip.
                let edge = pr.g[0].abs().max(pr.g[1].abs());
                assert!(
                    (edge - 1.0).abs() < 1e-5,
                    "visibility differs away from the border: {pr:?} vs {gv:?}"
                );
            }
            seen += u32::from(pr.visible);
            visible_pairs += usize::from(pr.visible);
            for (want, got) in pr.g.iter().zip(gv) {
                if want.is_finite() && want.abs() < 1e6 {
                    want_g.push(*want);
                    got_g.push(*got);
                }
            }
            if pr.z.is_finite() {
                want_g.push(pr.z);
                got_g.push(gv[3]);
            }
            let want = reference::sample(&ds.ray_host, &ds.ctx_host, v, pr.g, dims);
            want_phi.extend_from_slice(&want);
            got_phi.extend_from_slice(&phi_gpu[pair * nc..(pair + 1) * nc]);
        }
        none_visible += usize::from(seen == 0);
        if vis_mismatch == 0 {
            assert_eq!(vis_gpu[i], seen, "visible count of voxel {i}");
        }
    }
    println!(
        "sample[{storage:?}]: {n} voxels x {nv} views: {visible_pairs} visible pairs, {behind} behind a camera, \
         {none_visible} voxels seen by no view, {vis_mismatch} border flips"
    );
    assert!(
        behind > 100 && none_visible > 100 && visible_pairs > 1000,
        "the scene must exercise every case"
    );
    check_close(
        &format!("projection[{storage:?}] g, z"),
        &got_g,
        &want_g,
        1e-5,
        1e-6,
    );
    check_close(
        &format!("sample[{storage:?}] phi"),
        &got_phi,
        &want_phi,
        fusion::SAMPLE_TOLERANCE,
        fusion::SAMPLE_TOLERANCE,
    );
}

#[test]
fn fusion_projection_and_sampling_fp16() {
    sample_pieces(StorageMode::F16, 0);
}

#[test]
fn fusion_projection_and_sampling_fp32() {
    sample_pieces(StorageMode::F32, 0);
}

/// The per-pair sampler with the views reading rotated RCCV slots.
#[test]
fn fusion_projection_and_sampling_rotated_slots() {
    sample_pieces(StorageMode::F32, 3);
}

/// The fused kernel against the CPU twin (every view, masks, raw weights).
struct FusedCase {
    storage: StorageMode,
    slots: u32,
    level: Level,
    coord_cols: usize,
    n: usize,
    views: usize,
    d: usize,
    c: usize,
    cha: [usize; 3],
    /// Use these weights instead of a random model of (d, c, cha).
    model: Option<&'static HostModel>,
    /// A submission budget so small that the tiles run as chunks of one
    /// tile per dispatch.
    chunked: bool,
    /// A device profile for the context (its plan picks the kernels).
    profile: Option<&'static str>,
    /// The planning passes in workgroups of 128.
    workgroup_128: bool,
    /// Keep the RCCV stores as blocks of this many views (`Tensor::views`,
    /// with a binding limit of that many ctx views).
    view_blocks: Option<usize>,
    /// The linear weights from the storage buffer instead of uniform
    /// windows (`KernelOverrides::no_uniform_windows`).
    storage_weights: bool,
    /// Store view v's RCCV in slot (v + r) mod views and tell the kernel
    /// so (`ViewParams::write_slots`), as a streaming session's rotating
    /// slots do; 0 keeps view v in slot v.
    rotate_slots: usize,
}

/// A context for the case (submission budget, device profile, workgroup,
/// a binding limit of `view_blocks` ctx views of `ctx_view` bytes each);
/// prints its plan and checks the choices the case forces on it.
fn fused_gpu(fc: &FusedCase, ctx_view: u64) -> Gpu {
    let &FusedCase {
        storage,
        chunked,
        profile,
        workgroup_128,
        view_blocks,
        storage_weights,
        ..
    } = fc;
    let mut o = options(storage);
    o.kernels.no_uniform_windows = storage_weights;
    if chunked {
        o.submit_budget = Some(std::time::Duration::from_micros(10));
    }
    o.profile = profile.map(String::from);
    if workgroup_128 {
        o.kernels.workgroup = Some(128);
    }
    if let Some(b) = view_blocks {
        o.binding_limit = Some(b as u64 * ctx_view);
    }
    let gpu = Gpu::with_options(&o);
    let plan = gpu.ctx.policy();
    println!(
        "fused[{profile:?}]: workgroups of {}, tile lanes through subgroups: {}",
        plan.workgroup, plan.fusion_subgroups.on
    );
    if profile.is_some() {
        assert!(!plan.fusion_subgroups.on, "{}", plan.fusion_subgroups.why);
    }
    if workgroup_128 || profile == Some("android-baseline") {
        assert_eq!(plan.workgroup, 128, "{}", plan.workgroup_why);
    }
    gpu
}

/// What a fused case runs on: the model, the random scene and its device
/// copies.
struct FusedInputs {
    model: HostModel,
    s: Scene,
    ds: DeviceScene,
}

/// The case's model (fixed or random), scene and device copies, with the
/// RCCV stores as blocks of views when the case asks for them.
fn fused_inputs(
    ctx: &Arc<cvrecon_engine::vk::Context>,
    fc: &FusedCase,
    dims: RccvDims,
    ctx_view: u64,
) -> FusedInputs {
    let &FusedCase {
        storage,
        coord_cols,
        n,
        views: nv,
        d,
        c,
        cha,
        model: fixed,
        view_blocks,
        ..
    } = fc;
    let model = fixed
        .cloned()
        .unwrap_or_else(|| random_model(config(d, c, cha), 5));
    let s = random_scene(12, n, nv, dims);
    let mut ds = upload(ctx, &s, coord_cols);
    if let Some(b) = view_blocks {
        let st = storage_dtype(storage);
        let per_block = Tensor::views_per_block(ctx, ctx_view);
        assert_eq!(per_block, b);
        let store = |name: &str, shape: &[usize], data: &[f32]| {
            let t = Tensor::views(ctx, name, shape, st, per_block).unwrap();
            t.write_f32(data).unwrap();
            assert_eq!(t.blocks().map(|b| b.count), Some(nv.div_ceil(per_block)));
            t
        };
        ds.ray = store("ray", &[nv, dims.h, dims.w, d], &ds.ray_host);
        ds.ctx = store("ctx", &[nv, d, dims.h, dims.w, c], &ds.ctx_host);
    }
    if fc.rotate_slots > 0 {
        rotate_slots(&mut ds, &s, fc.rotate_slots);
    }
    FusedInputs { model, s, ds }
}

/// UNet-input-like destination: rows of cha + 13, the fused slot at column
/// 9, every other column a sentinel the kernel must not touch.
struct FusedSlot {
    cha: usize,
    stride: usize,
    col: usize,
    sentinel: f32,
}

impl FusedSlot {
    /// The destination layout for a fused slot of `cha` channels.
    fn new(cha: usize) -> Self {
        FusedSlot {
            cha,
            stride: cha + 13,
            col: 9,
            sentinel: 7.25,
        }
    }
}

/// Records the fused kernel into the destination, checks the node count of
/// a chunked graph, runs it once (timed, with JIT) and reads the rows back.
fn run_fused(
    ctx: &Arc<cvrecon_engine::vk::Context>,
    fc: &FusedCase,
    f: &fusion::Fusion,
    ds: &DeviceScene,
    slot: &FusedSlot,
) -> Vec<f32> {
    let &FusedCase {
        storage,
        slots,
        level,
        n,
        views: nv,
        chunked,
        ..
    } = fc;
    let (stride, col, sentinel) = (slot.stride, slot.col, slot.sentinel);
    let dst = Tensor::from_f32(
        ctx,
        "dst",
        &[n, stride],
        storage_dtype(storage),
        &vec![sentinel; n * stride],
    )
    .unwrap();
    let mut g = Graph::new("fusion.tile");
    f.record(
        &mut g,
        "fusion",
        &Voxels {
            coords: &ds.coords,
            count: &ds.count,
            count_index: 1,
        },
        &ds.views,
        &Rccv {
            ray: &ds.ray,
            ctx: &ds.ctx,
        },
        &UnetSlot {
            dst: &dst,
            row_stride: stride as u32,
            col_offset: col as u32,
        },
    )
    .unwrap();
    let mut cg = g.compile(ctx).unwrap();
    if chunked {
        // plan args, count, scan, place, the zero fills of the two
        // transients (row list and starts), then one node per tile chunk
        let tile_rows = 8 * slots as usize - nv;
        assert_eq!(cg.node_count(), 6 + (n * nv).div_ceil(tile_rows));
    }
    let t = std::time::Instant::now();
    cg.run().unwrap();
    println!(
        "fused[{storage:?}, {level}, RB={slots}]: first run (with JIT) {:.1} s",
        t.elapsed().as_secs_f64()
    );
    dst.read_f32().unwrap()
}

/// The read-back rows against the CPU twin: nothing outside the slot
/// written, both unseen and fully seen voxels present, the slot within the
/// storage's tolerance.
fn check_fused(fc: &FusedCase, inp: &FusedInputs, slot: &FusedSlot, out: &[f32]) {
    let &FusedCase {
        storage,
        level,
        n,
        views: nv,
        ..
    } = fc;
    let FusedInputs { model, s, ds } = inp;
    let (cha, stride, col, sentinel) = (slot.cha, slot.stride, slot.col, slot.sentinel);
    let wts = FusionWeights::from_model(model, level).unwrap();
    let (counts, want) = reference::fuse(
        &wts,
        &s.coords,
        s.voxel_size,
        s.origin,
        &s.mats,
        &ds.ray_host,
        &ds.ctx_host,
        s.dims,
        LogDepth::of(model.config()),
    );
    let mut got = Vec::with_capacity(n * cha);
    for i in 0..n {
        let row = &out[i * stride..(i + 1) * stride];
        got.extend_from_slice(&row[col..col + cha]);
        assert!(
            row[..col]
                .iter()
                .chain(&row[col + cha..])
                .all(|v| *v == sentinel),
            "row {i}: columns outside the fused slot were written"
        );
    }
    let hist = (0..=nv)
        .map(|k| counts.iter().filter(|c| **c as usize == k).count())
        .collect::<Vec<_>>();
    println!("fused[{storage:?}, {level}]: visible-view histogram {hist:?}");
    assert!(
        hist[0] > 0 && hist[nv] > 0,
        "need unseen and fully seen voxels: {hist:?}"
    );
    let tol = match storage {
        StorageMode::F16 => fusion::TOLERANCE_F16,
        StorageMode::F32 => fusion::TOLERANCE_F32,
    };
    check_close(
        &format!("fused[{storage:?}, {level}, cha {cha}]"),
        &got,
        &want,
        tol.0,
        tol.1,
    );
}

/// Runs one fused case: context, inputs, the fused kernel, the twin check.
fn fused_vs_twin(fc: FusedCase) {
    let dims = RccvDims {
        h: 11,
        w: 15,
        depth: fc.d,
        cv_channels: fc.c,
    };
    let elem = storage_dtype(fc.storage).size() as u64;
    let ctx_view = (fc.d * dims.h * dims.w * fc.c) as u64 * elem;
    let gpu = fused_gpu(&fc, ctx_view);
    let ctx = &gpu.ctx;
    let inp = fused_inputs(ctx, &fc, dims, ctx_view);
    let f = fusion::Fusion::with_slots(ctx, &inp.model, fc.level, fc.views, fc.slots).unwrap();
    let weights_in = f.weights_in();
    println!("fused: weights from {weights_in}");
    let want = if fc.storage_weights {
        "storage"
    } else {
        "uniform"
    };
    assert!(weights_in.contains(want), "{weights_in}");
    let slot = FusedSlot::new(f.channels());
    let out = run_fused(ctx, &fc, &f, &inp.ds, &slot);
    check_fused(&fc, &inp, &slot, &out);
}

/// 1000 voxels x 5 views, D=8, C=3, cha=24, tiles of 8 slots.
fn small(storage: StorageMode, coord_cols: usize) -> FusedCase {
    FusedCase {
        storage,
        slots: 8,
        level: Level::Coarse,
        coord_cols,
        n: 1000,
        views: 5,
        d: 8,
        c: 3,
        cha: [24, 16, 24],
        model: None,
        chunked: false,
        profile: None,
        workgroup_128: false,
        view_blocks: None,
        storage_weights: false,
        rotate_slots: 0,
    }
}

#[test]
fn fusion_fused_fp32() {
    fused_vs_twin(small(StorageMode::F32, 3));
}

#[test]
fn fusion_fused_fp16() {
    fused_vs_twin(small(StorageMode::F16, 4));
}

/// The linear weights from the storage buffer (one weight per lane and 8
/// broadcasts) instead of uniform windows.
#[test]
fn fusion_fused_storage_weights_fp16() {
    fused_vs_twin(FusedCase {
        storage_weights: true,
        ..small(StorageMode::F16, 4)
    });
}

/// The production tile in FP32: the Q/K/V weights (240 outputs × 80
/// inputs, 75 KiB) are wider than one 64 KiB uniform window, so that step
/// runs as two runs of its outputs in two windows.
#[test]
fn fusion_fused_wide_fp32() {
    fused_vs_twin(FusedCase {
        storage: StorageMode::F32,
        ..wide()
    });
}

/// The tiles as one dispatch per tile (chunks at every tile boundary).
#[test]
fn fusion_fused_in_tile_chunks_fp16() {
    fused_vs_twin(FusedCase {
        chunked: true,
        ..small(StorageMode::F16, 4)
    });
}

/// The shared-memory lane exchange (NO_SUBGROUPS build) under the
/// no-subgroups profile.
#[test]
fn fusion_fused_no_subgroups_fp16() {
    fused_vs_twin(FusedCase {
        profile: Some("no-subgroups"),
        ..small(StorageMode::F16, 4)
    });
}

/// Under android-baseline: FP32 storage, planning passes in workgroups of
/// 128, the shared-memory lane exchange.
#[test]
fn fusion_fused_android_baseline_fp32() {
    fused_vs_twin(FusedCase {
        profile: Some("android-baseline"),
        ..small(StorageMode::F32, 3)
    });
}

/// The subgroup tile with the planning passes in workgroups of 128.
#[test]
fn fusion_fused_workgroup_128_fp16() {
    fused_vs_twin(FusedCase {
        workgroup_128: true,
        ..small(StorageMode::F16, 3)
    });
}

/// The production tile (16 slots, 20 views, cha 80) through shared memory.
#[test]
fn fusion_fused_wide_no_subgroups_fp16() {
    fused_vs_twin(FusedCase {
        profile: Some("no-subgroups"),
        ..wide()
    });
}

/// RCCV stores in blocks of 2 views (5 views: 3 blocks), FP16 and FP32.
#[test]
fn fusion_fused_view_blocked_stores() {
    for storage in [StorageMode::F16, StorageMode::F32] {
        fused_vs_twin(FusedCase {
            view_blocks: Some(2),
            ..small(storage, 4)
        });
    }
}

/// Views read rotated RCCV slots (a streaming session's), in stores of one
/// block and of blocks of 2 views: the same fusion as views in order.
#[test]
fn fusion_fused_rotated_slots() {
    for (storage, blocks) in [(StorageMode::F16, Some(2)), (StorageMode::F32, None)] {
        fused_vs_twin(FusedCase {
            view_blocks: blocks,
            rotate_slots: 2,
            ..small(storage, 4)
        });
    }
}

/// The production tile (16 slots) with 20 views, cha = 80 and several
/// voxels per tile, D=32, C=1.
#[test]
fn fusion_fused_wide_fp16() {
    fused_vs_twin(wide());
}

fn wide() -> FusedCase {
    FusedCase {
        storage: StorageMode::F16,
        slots: fusion::DEFAULT_SLOTS,
        level: Level::Coarse,
        coord_cols: 4,
        n: 300,
        views: 20,
        d: 32,
        c: 1,
        cha: [80, 40, 24],
        model: None,
        chunked: false,
        profile: None,
        workgroup_128: false,
        view_blocks: None,
        storage_weights: false,
        rotate_slots: 0,
    }
}

/// The case-a checkpoint's medium weights (D=32, C=1, cha 40) on random
/// RCCVs and 11 views, FP32 storage.
#[test]
fn fusion_fused_case_a_weights() {
    let Some(model) = case_a_model() else {
        println!("SKIPPED: no case-a model");
        return;
    };
    fused_vs_twin(FusedCase {
        storage: StorageMode::F32,
        slots: fusion::DEFAULT_SLOTS,
        level: Level::Medium,
        coord_cols: 3,
        n: 400,
        views: 11,
        d: 32,
        c: 1,
        cha: [80, 40, 24],
        model: Some(model),
        chunked: false,
        profile: None,
        workgroup_128: false,
        view_blocks: None,
        storage_weights: false,
        rotate_slots: 0,
    });
}

#[test]
fn fusion_errors_are_typed() {
    let gpu = Gpu::new();
    let ctx = &gpu.ctx;
    let model = random_model(config(8, 3, [24, 16, 24]), 5);
    let e = fusion::Fusion::new(ctx, &model, Level::Coarse, 65)
        .err()
        .expect("65 views");
    assert!(e.to_string().contains("1..=64"), "{e}");
    let views = ViewParams::new(ctx, "v", 3).unwrap();
    let e = views
        .write([0.0; 3], 0.1, &[[0.0; 16]; 4])
        .expect_err("too many matrices");
    assert!(e.to_string().contains("4 keyframes"), "{e}");
    for slots in [&[1u32, 1][..], &[0, 3], &[0]] {
        let e = views
            .write_slots([0.0; 3], 0.1, &[[0.0; 16]; 2], slots)
            .expect_err("bad slots");
        assert!(e.to_string().contains("slots"), "{e}");
    }
    let e = fusion::Fusion::with_slots(ctx, &model, Level::Coarse, 20, 2)
        .err()
        .expect("slots too few");
    assert!(e.to_string().contains("row slots"), "{e}");
}

// ---------------------------------------------------------------------------
// case-a goldens

/// Intrinsics and keyframe poses of case-a, read from scene.json directly.
struct CaseA {
    k: [[f32; 3]; 3],
    poses: Vec<[[f32; 4]; 4]>,
    origin: [f32; 3],
}

fn case_a(gold: &cvrecon_engine::golden::Golden) -> Option<CaseA> {
    let path = shared()?.join("fixtures/case-a/scene.json");
    let text = std::fs::read_to_string(&path).expect("scene.json");
    let json: serde_json::Value = serde_json::from_str(&text).expect("scene.json is JSON");
    let num = |v: &serde_json::Value| v.as_f64().expect("a number") as f32;
    let kj = &json["intrinsics"]["K"];
    let k = [0, 1, 2].map(|r| [0, 1, 2].map(|c| num(&kj[r][c])));
    let frames = json["frames"].as_array().expect("frames");
    let poses = gold
        .int("keyframes")
        .unwrap()
        .data
        .iter()
        .map(|&f| {
            let p = &frames[f as usize]["pose_cam_to_world"];
            [0, 1, 2, 3].map(|r| [0, 1, 2, 3].map(|c| num(&p[r][c])))
        })
        .collect();
    let o = gold.f32("grid.origin").unwrap().data;
    Some(CaseA {
        k,
        poses,
        origin: [o[0], o[1], o[2]],
    })
}

/// The 8 children of every kept voxel, parent-major (docs/design.md §6.7).
fn children(parents: &[[i32; 3]], kept: &[bool]) -> Vec<[i32; 3]> {
    const OFF: [[i32; 3]; 8] = [
        [0, 0, 0],
        [1, 0, 0],
        [0, 1, 0],
        [0, 0, 1],
        [1, 1, 0],
        [0, 1, 1],
        [1, 0, 1],
        [1, 1, 1],
    ];
    let mut out = Vec::new();
    for (p, k) in parents.iter().zip(kept) {
        if *k {
            for o in OFF {
                out.push([2 * p[0] + o[0], 2 * p[1] + o[1], 2 * p[2] + o[2]]);
            }
        }
    }
    out
}

/// Voxel coordinates of a case-a level in the goldens' order.
fn case_a_coords(gold: &cvrecon_engine::golden::Golden, level: Level) -> Vec<[i32; 3]> {
    let coarse: Vec<[i32; 3]> = gold
        .int("coarse.coords")
        .unwrap()
        .data
        .chunks(3)
        .map(|c| [c[0] as i32, c[1] as i32, c[2] as i32])
        .collect();
    if level == Level::Coarse {
        return coarse;
    }
    let bits = gold.bits("coarse.logit_pos_bits", coarse.len()).unwrap();
    let medium = children(&coarse, &bits);
    if level == Level::Medium {
        return medium;
    }
    let bits = gold.bits("medium.logit_pos_bits", medium.len()).unwrap();
    children(&medium, &bits)
}

fn level_hw(level: Level) -> (usize, usize) {
    match level {
        Level::Coarse => (30, 40),
        Level::Medium => (60, 80),
        Level::Fine => (120, 160),
    }
}

fn coords_tensor(ctx: &Arc<cvrecon_engine::vk::Context>, c: &[[i32; 3]]) -> Tensor {
    let flat: Vec<i32> = c.iter().flat_map(|v| v.to_vec()).collect();
    Tensor::from_ints(ctx, "coords", &[c.len(), 3], &flat).unwrap()
}

/// Visibility depends only on geometry: compare the GPU's per-voxel visible
/// view counts with `fused.{coarse,medium}.visible_count` exactly.
#[test]
fn fusion_visible_counts_case_a() {
    let Some(gold) = case_a_golden() else {
        println!("SKIPPED: no case-a goldens");
        return;
    };
    let Some(scene) = case_a(gold) else { return };
    let gpu = Gpu::new();
    let ctx = &gpu.ctx;
    let nv = scene.poses.len();
    for level in [Level::Coarse, Level::Medium] {
        let coords = case_a_coords(gold, level);
        let n = coords.len();
        let want = gold
            .int(&format!("fused.{level}.visible_count"))
            .unwrap()
            .data;
        assert_eq!(want.len(), n, "{level} voxel count");
        let (h, w) = level_hw(level);
        let mats: Vec<[f32; 16]> = scene
            .poses
            .iter()
            .map(|p| cvrecon_engine::fusion::view_matrix(scene.k, *p, level).unwrap())
            .collect();
        let views = ViewParams::new(ctx, "views", nv).unwrap();
        let voxel = ModelConfig::VOXEL_SIZES[level.index()];
        views.write(scene.origin, voxel, &mats).unwrap();
        // Geometry only: a minimal RCCV of the level's map size (never read).
        let ray = Tensor::activation(ctx, "ray", &[nv, h, w, 4]).unwrap();
        let cvx = Tensor::activation(ctx, "ctx", &[nv, 4, h, w, 1]).unwrap();
        let ct = coords_tensor(ctx, &coords);
        let count = Tensor::from_ints(ctx, "count", &[1], &[n as u32]).unwrap();
        let vis = Tensor::new(ctx, "vis", &[n], DType::U32).unwrap();
        let mut g = Graph::new("fusion.visibility");
        fusion::record_sample(
            &mut g,
            ctx,
            "visibility",
            &Voxels {
                coords: &ct,
                count: &count,
                count_index: 0,
            },
            &views,
            &Rccv {
                ray: &ray,
                ctx: &cvx,
            },
            LogDepth::new(ModelConfig::DEPTH_RANGE),
            &vis,
            None,
        )
        .unwrap();
        g.compile(ctx).unwrap().run().unwrap();
        let got = vis.read_pod::<u32>().unwrap();
        let bad: Vec<usize> = (0..n).filter(|&i| i64::from(got[i]) != want[i]).collect();
        let seen = got.iter().filter(|c| **c > 0).count();
        println!(
            "case-a {level}: {n} voxels, {seen} seen by >= 1 view ({:.1} %), {} visible-count mismatches{}",
            100.0 * seen as f64 / n as f64,
            bad.len(),
            bad.first()
                .map(|&i| format!(" (first: voxel {i} {:?}: gpu {} golden {})", coords[i], got[i], want[i]))
                .unwrap_or_default()
        );
        assert!(
            bad.is_empty(),
            "{level}: {} visible-count mismatches",
            bad.len()
        );
    }
}

// Full-fusion parity on the whole case-a grid, fed by the engine's own
// matching → cost volume → RCCV, is `cli::case_a_parity_full_grid_*`
// (`cvrecon parity`: the fused samples of all three levels).

// ---------------------------------------------------------------------------
// benchmark

/// Voxel-view pairs per second of the fused kernel, N = 8192 voxels x V = 20
/// views per level, D=32 C=1 and D=64 C=7, like BASELINES.md §5.
/// `cargo test --test gpu fusion_bench -- --ignored --nocapture`
#[test]
#[ignore = "benchmark"]
fn fusion_bench() {
    // BASELINES.md §5, total pairs/s of the PyTorch CPU reference.
    let baseline = |d: usize, level: Level| match (d, level) {
        (32, Level::Coarse) => 1.21e5,
        (32, Level::Medium) => 1.46e5,
        (32, Level::Fine) => 1.35e5,
        (_, Level::Coarse) => 6.7e4,
        (_, Level::Medium) => 6.96e4,
        (_, Level::Fine) => 7.1e4,
    };
    let gpu = Gpu::new();
    let ctx = &gpu.ctx;
    let peak = cvrecon_engine::ops::peak::measure_standard(ctx).unwrap();
    println!(
        "fusion_bench: weights from uniform windows {}, FMA peak {}",
        ctx.policy().uniform_windows.on,
        peak.map_or("?".into(), |p| format!("{p:.1} GFLOP/s"))
    );
    let (n, nv) = (8192usize, 20usize);
    for (d, c) in [(32usize, 1usize), (64, 7)] {
        let model = match (d, case_a_model()) {
            (32, Some(m)) => m.clone(),
            _ => random_model(config(d, c, [80, 40, 24]), 9),
        };
        for level in Level::ALL {
            let (h, w) = level_hw(level);
            let dims = RccvDims {
                h,
                w,
                depth: d,
                cv_channels: c,
            };
            let ctx_bytes = nv * d * h * w * c * storage_dtype(ctx.storage()).size();
            if ctx_bytes as u64 > u64::from(ctx.info().limits.max_storage_buffer_range) {
                println!(
                    "fusion_bench D={d} C={c} {level}: SKIPPED: the ctx RCCV of {nv} keyframes is {} MiB, more than \
                     one storage binding may hold on this device ({} MiB)",
                    ctx_bytes >> 20,
                    ctx.info().limits.max_storage_buffer_range >> 20
                );
                continue;
            }
            let s = bench_scene(n, nv, dims);
            let ds = upload(ctx, &s, 4);
            // `FUSION_SLOTS=8|16`: row slots per tile (tuning).
            let slots = std::env::var("FUSION_SLOTS")
                .ok()
                .and_then(|v| v.parse().ok())
                .unwrap_or(fusion::DEFAULT_SLOTS);
            let f = fusion::Fusion::with_slots(ctx, &model, level, nv, slots).unwrap();
            let cha = f.channels();
            let dst = Tensor::activation(ctx, "dst", &[n, cha]).unwrap();
            let vis = Tensor::new(ctx, "vis", &[n], DType::U32).unwrap();
            let mut g = Graph::new("fusion.bench");
            let vox = Voxels {
                coords: &ds.coords,
                count: &ds.count,
                count_index: 1,
            };
            let rccv = Rccv {
                ray: &ds.ray,
                ctx: &ds.ctx,
            };
            f.record(
                &mut g,
                "fusion",
                &vox,
                &ds.views,
                &rccv,
                &UnetSlot {
                    dst: &dst,
                    row_stride: cha as u32,
                    col_offset: 0,
                },
            )
            .unwrap();
            let mut cg = g.compile(ctx).unwrap();
            let t = std::time::Instant::now();
            cg.run().unwrap();
            let first = t.elapsed().as_secs_f64();
            let mut best = f64::MAX;
            let cpu0 = process_cpu_seconds();
            for _ in 0..3 {
                let t = std::time::Instant::now();
                cg.run().unwrap();
                best = best.min(t.elapsed().as_secs_f64());
            }
            let cpu = process_cpu_seconds().zip(cpu0).map(|(b, a)| (b - a) / 3.0);
            // Visible share of the pairs (from the sampling kernel).
            let mut gv = Graph::new("fusion.bench.vis");
            let ld = LogDepth::of(model.config());
            fusion::record_sample(&mut gv, ctx, "vis", &vox, &ds.views, &rccv, ld, &vis, None)
                .unwrap();
            gv.compile(ctx).unwrap().run().unwrap();
            let counts = vis.read_pod::<u32>().unwrap();
            let visible: u64 = counts.iter().map(|v| u64::from(*v)).sum();
            let gflops = 2.0 * fusion::useful_macs(model.config(), level, &counts) / best / 1e9;
            let pairs = (n * nv) as f64;
            let rate = pairs / best;
            println!(
                "fusion_bench D={d} C={c} {level} (cha {cha}): {n} voxels x {nv} views, {:.0} % visible: \
                 {:.1} ms, {gflops:.2} useful GFLOP/s ({} of the FMA peak), {rate:.3e} pairs/s ({:.3e} visible \
                 pairs/s), {:.2}x the PyTorch CPU total {:.3e} (first run incl. JIT {first:.1} s; {} CPU per run)",
                100.0 * visible as f64 / pairs,
                best * 1e3,
                peak.map_or("?".into(), |p| format!("{:.0} %", 100.0 * gflops / p)),
                visible as f64 / best,
                rate / baseline(d, level),
                baseline(d, level),
                cpu.map(|c| format!("{:.0} ms", c * 1e3)).unwrap_or_else(|| "?".into()),
            );
        }
    }
}

/// CPU time of this process (all threads, lavapipe's included), where the
/// OS tells it (Linux); wall time is noisy on a shared machine.
fn process_cpu_seconds() -> Option<f64> {
    let st = std::fs::read_to_string("/proc/self/stat").ok()?;
    let rest = st.get(st.rfind(')')? + 2..)?;
    let f: Vec<&str> = rest.split_whitespace().collect();
    let ticks = f.get(11)?.parse::<f64>().ok()? + f.get(12)?.parse::<f64>().ok()?;
    Some(ticks / 100.0)
}

/// A benchmark scene: voxels in a 3 m box 2.6 m in front of 20 cameras on
/// an arc, about 80 % of the (voxel, view) pairs visible.
fn bench_scene(n: usize, views: usize, dims: RccvDims) -> Scene {
    let mut r = rng(77);
    let (h, w) = (dims.h as f32, dims.w as f32);
    let k = [
        [4.0 * 0.9 * w, 0.0, 4.0 * (w - 1.0) / 2.0],
        [0.0, 4.0 * 0.9 * w, 4.0 * (h - 1.0) / 2.0],
        [0.0, 0.0, 1.0],
    ];
    let mats = (0..views)
        .map(|v| {
            let a = -0.6 + 1.2 * v as f64 / (views - 1) as f64;
            let eye = [2.6 * a.cos(), 2.6 * a.sin(), 0.3];
            cvrecon_engine::fusion::view_matrix(k, look_at(eye, [0.0, 0.0, 0.0]), Level::Fine)
                .unwrap()
        })
        .collect();
    let coords = (0..n)
        .map(|_| {
            [
                r.random_range(0..30),
                r.random_range(0..30),
                r.random_range(0..18),
            ]
        })
        .collect();
    let ray = random_vec(&mut r, views * dims.h * dims.w * dims.depth, -1.0, 1.0);
    let ctx = random_vec(
        &mut r,
        views * dims.depth * dims.h * dims.w * dims.cv_channels,
        -1.0,
        1.0,
    );
    Scene {
        coords,
        voxel_size: 0.1,
        origin: [-1.5, -1.5, -0.9],
        mats,
        dims,
        ray,
        ctx,
    }
}
