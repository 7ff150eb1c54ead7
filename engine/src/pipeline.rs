//! End to end (docs/design.md §0.1, §7): posed frames in, TSDF and mesh out.
//!
//! 1. Keyframes, sources and the coarse grid from the scene (or the caller).
//! 2. Matching features of every frame a keyframe uses, each encoded once
//!    into a scene-wide cache (one recorded graph, resubmitted per frame).
//! 3. Per keyframe one recorded graph: feature pyramid → cost volume → RCCV
//!    of the three levels into keyframe slot v (resubmitted with new image,
//!    pose, parameters and slot).
//! 4. One recorded graph for the three levels: fusion → sparse UNet →
//!    pruning/upsampling (or the caller's survivor masks: teacher forcing)
//!    → … → fine TSDF → marching cubes. All counts stay on the GPU; the host
//!    reads results only after the submit.
//!
//! The engine fuses every keyframe into every voxel (the reference does so
//! whenever a scene has at most `--n-imgs` keyframes, as case-a does); at
//! most [`crate::fusion::MAX_VIEWS`] keyframes.

use crate::cost_volume::{depth_planes, CostVolume, CostVolumeConfig, CvParams, CvWeights};
use crate::error::{Error, Result};
use crate::frontend::{FeaturePyramid, MatchingEncoder};
use crate::fusion::{self, Fusion, Rccv, UnetSlot, ViewParams, Voxels};
use crate::mesh::{MarchingCubes, Mesh, MeshBudget};
use crate::model::{HostModel, Level};
use crate::ops::{pipeline as op_pipeline, registry};
use crate::rccv::RccvStage;
use crate::scene::{
    self, FrameSource, KeyframeOptions, Scene, SceneGrid, SourceOptions, SourceTuples,
};
use crate::sparse::unet::padded_width;
use crate::sparse::{PruneSource, Pruner, SparseBudget, SparseUnet, Survivors, UpsampleDest};
use crate::vk::{Access, BatchStat, Binding, Context, DType, Dispatch, Graph, NodeTiming, Tensor};
use std::sync::Arc;
use std::time::Instant;

/// What the caller may fix instead of the engine's own choices.
#[derive(Clone, Debug, Default)]
pub struct ReconstructOptions {
    /// Keyframe frame indices (ascending); default: §7.4 selection.
    pub keyframes: Option<Vec<usize>>,
    /// Sources per keyframe; default: the DVMVS rule of §7.6.
    pub sources: Option<Vec<[usize; 7]>>,
    /// Only the first N coarse tiles (a crop, for quick runs and tests).
    pub max_tiles: Option<usize>,
    /// Voxel budget per level (coarse, medium, fine); default: 8× the
    /// previous level's, capped by the device's buffer range.
    pub max_voxels: Option<[usize; 3]>,
    /// Teacher forcing: keep these coarse / medium voxels (in level order)
    /// instead of the model's `logit > 0`.
    pub survivors: Option<[Vec<bool>; 2]>,
    /// Mesh budget (vertices, faces).
    pub max_mesh: Option<(usize, usize)>,
    /// Read back each keyframe's cost volume and return its depth argmax
    /// ([`Reconstruction::depth_argmax`], for depth previews).
    pub depth_argmax: bool,
    /// Device-memory budget (bytes) for the run: an allocation that would
    /// exceed it fails with [`Error::Budget`] naming the tensor (see
    /// [`Context::set_memory_budget`]).
    pub max_device_bytes: Option<u64>,
}

/// One level's results, read back after the submit.
#[derive(Clone, Debug, Default)]
pub struct LevelResult {
    pub coords: Vec<[i32; 3]>,
    pub logits: Vec<f32>,
    /// The fused feature (the UNet input slot), `[N, cha]`.
    pub fused: Vec<f32>,
    pub cha: usize,
}

/// What `reconstruct` returns.
#[derive(Debug, Default)]
pub struct Reconstruction {
    pub keyframes: Vec<usize>,
    pub levels: Vec<LevelResult>,
    pub mesh: Mesh,
    /// Wall time per stage (ms), in order.
    pub stage_ms: Vec<(String, f64)>,
    /// GPU time of the level graph per node label prefix.
    pub level_nodes: Vec<NodeTiming>,
    /// The level graph's submissions (node batches within the context's
    /// submission budget), with their GPU times.
    pub level_batches: Vec<BatchStat>,
    pub grid_origin: [f32; 3],
    pub peak_device_bytes: u64,
    /// The fine TSDF (`1.05·tanh(logit)`, as the GPU stored it), one value
    /// per `levels[2].coords` voxel.
    pub fine_tsdf: Vec<f32>,
    /// Fine voxel size (m).
    pub fine_voxel_size: f32,
    /// Per keyframe (in order) its cost volume's depth argmax, when
    /// [`ReconstructOptions::depth_argmax`] asks for it.
    pub depth_argmax: Vec<crate::preview::DepthArgmax>,
}

#[repr(C)]
#[derive(Clone, Copy, Debug, bytemuck::Pod, bytemuck::Zeroable)]
struct TsdfPush {
    cap: u32,
    _pad: [u32; 3],
}
const _: () = assert!(std::mem::size_of::<TsdfPush>() == 16);

/// Progress callback: (stage, done, total).
pub type Progress<'a> = &'a mut dyn FnMut(&str, usize, usize);

/// Runs the whole network on `scene`.
pub fn reconstruct(
    ctx: &Arc<Context>,
    model: &HostModel,
    scene: &Scene,
    opts: &ReconstructOptions,
    progress: Progress<'_>,
) -> Result<Reconstruction> {
    reconstruct_frames(ctx, model, scene, scene, opts, progress)
}

/// [`reconstruct`] with the frames' colour from `images` instead of the
/// scene's files (a live session's frames in memory, `crate::session`).
pub fn reconstruct_frames(
    ctx: &Arc<Context>,
    model: &HostModel,
    scene: &Scene,
    images: &dyn FrameSource,
    opts: &ReconstructOptions,
    progress: Progress<'_>,
) -> Result<Reconstruction> {
    let cfg = model.config().clone();
    let mut out = Reconstruction::default();
    let (h, w) = (scene.height as usize, scene.width as usize);
    crate::frontend::check_size(h, w)?;
    let t0 = Instant::now();
    let _budget = ctx.memory_budget_scope(opts.max_device_bytes);

    // 1. Keyframes, sources, grid.
    let (keyframes, sources): (Vec<usize>, Vec<Option<[usize; 7]>>) =
        match (&opts.keyframes, &opts.sources) {
            (Some(k), Some(s)) => {
                let tuples = SourceTuples::from_lists(scene, k, s)?;
                (k.clone(), tuples.for_keyframes(k))
            }
            (k, _) => {
                let tuples = SourceTuples::generate(scene, &SourceOptions::default());
                let kfs = scene::select_keyframes(
                    scene,
                    &tuples,
                    &KeyframeOptions {
                        keyframes: k.clone(),
                        ..Default::default()
                    },
                )?;
                let src = tuples.for_keyframes(&kfs);
                (kfs, src)
            }
        };
    let n_kf = keyframes.len();
    if n_kf > fusion::MAX_VIEWS {
        return Err(Error::invalid(
            "keyframes",
            format!(
                "{n_kf} keyframes; the fusion takes at most {}",
                fusion::MAX_VIEWS
            ),
        ));
    }
    let grid = SceneGrid::new(scene, cfg.voxel_size_f64(Level::Fine));
    let (mut coarse, _) = scene::coarse_voxels(&grid);
    if let Some(t) = opts.max_tiles {
        coarse.truncate(t.max(1) * scene::grid::TILE_VOXELS);
    }
    out.keyframes = keyframes.clone();
    out.grid_origin = grid.origin_f32();
    out.stage_ms
        .push(("scene".into(), t0.elapsed().as_secs_f64() * 1e3));

    // 2. Matching features, each frame once.
    let t = Instant::now();
    let mut frames: Vec<usize> = keyframes.clone();
    for s in sources.iter().flatten() {
        frames.extend_from_slice(s);
    }
    frames.sort_unstable();
    frames.dedup();
    let slot_of = |f: usize| frames.binary_search(&f).map(|i| i as u32).unwrap_or(0);
    let mut enc = MatchingEncoder::new(ctx, model, h, w, frames.len())?;
    for (i, &f) in frames.iter().enumerate() {
        progress("matching features", i, frames.len());
        enc.encode(&images.rgb(f)?, i as u32)?;
    }
    out.stage_ms
        .push(("matching encoder".into(), t.elapsed().as_secs_f64() * 1e3));

    // 3. Per keyframe: pyramid → cost volume → RCCV into slot v.
    let t = Instant::now();
    let (ch, cw) = (h / 8, w / 8);
    let sizes = [(h / 16, w / 16), (h / 8, w / 8), (h / 4, w / 4)];
    let pyr = FeaturePyramid::new(ctx, model, h, w)?;
    let cvw = CvWeights::from_model(model)?;
    let cv = CostVolume::new(
        ctx,
        CostVolumeConfig {
            h: ch,
            w: cw,
            depth_planes: cfg.depth_planes,
            frames: frames.len(),
        },
        &cvw,
    )?;
    let cv_out = Tensor::activation(
        ctx,
        "pipeline.cost_volume",
        &[cfg.cv_channels, cfg.depth_planes, ch, cw],
    )?;
    let rccv = RccvStage::new(ctx, model, n_kf, (ch, cw), sizes)?;
    let mut g = Graph::new("keyframe");
    pyr.record(&mut g)?;
    cv.record(&mut g, enc.output(), Binding::from(&cv_out))?;
    // Depth preview: the argmax over the planes on the GPU (crate::preview).
    let argmax = match opts.depth_argmax {
        true => {
            let t = Tensor::new(ctx, "pipeline.depth_argmax", &[ch, cw], DType::U32)?;
            crate::ops::cv_argmax::record(&mut g, ctx, "keyframe.depth_argmax", &cv_out, &t)?;
            Some(t)
        }
        false => None,
    };
    rccv.record(&mut g, &cv_out, pyr.all_features())?;
    let mut kg = g.compile(ctx)?;
    let depths = depth_planes(cfg.depth_planes, cfg.depth_range[0], cfg.depth_range[1]);
    let k = scene.intrinsics_f64();
    for (v, &f) in keyframes.iter().enumerate() {
        progress("keyframes", v, n_kf);
        let kp = scene::keyframe_params(scene, f, sources[v].as_ref())?;
        let mut slots = [slot_of(f); 8];
        if let Some(s) = &sources[v] {
            for (j, &sf) in s.iter().enumerate() {
                slots[1 + j] = slot_of(sf);
            }
        }
        cv.set_params(&CvParams::from_keyframe(&kp, slots, &depths)?)?;
        pyr.set_image(&images.rgb(f)?)?;
        pyr.set_pose(&scene.frames[f].pose, &k)?;
        rccv.set_slot(v as u32)?;
        kg.run()?;
        if let Some(t) = &argmax {
            out.depth_argmax.push(crate::preview::DepthArgmax {
                frame: f,
                h: ch,
                w: cw,
                planes: cfg.depth_planes,
                index: t.read_pod()?,
            });
        }
    }
    drop(kg);
    out.stage_ms.push((
        "pyramid + cost volume + rccv".into(),
        t.elapsed().as_secs_f64() * 1e3,
    ));

    // 4. Levels.
    let t = Instant::now();
    let dims_c = [
        grid.coarse_dims[0] as u32,
        grid.coarse_dims[1] as u32,
        grid.coarse_dims[2] as u32,
    ];
    let n_c = coarse.len();
    // One descriptor covers at most `binding_limit` bytes (lavapipe: 128 MiB);
    // row tensors past it are split into at most MAX_BLOCKS column blocks
    // (`Tensor::rows`), which bounds the rows of the widest (the UNet input).
    let fit = |ch: usize| Tensor::max_rows(ctx, ch, ctx.storage().dtype());
    let caps = opts.max_voxels.unwrap_or([
        n_c,
        (8 * n_c).min(fit(padded_width(cfg.unet_in_channels(Level::Medium)))),
        (8 * 8 * n_c / 2).min(fit(padded_width(cfg.unet_in_channels(Level::Fine)))),
    ]);
    let caps = [caps[0].max(n_c), caps[1].max(1), caps[2].max(1)];
    let mats: Vec<Vec<[f32; 16]>> = Level::ALL
        .iter()
        .map(|&l| {
            keyframes
                .iter()
                .map(|&f| {
                    let kf32 = scene.intrinsics;
                    let pose = scene.frames[f].pose_f32();
                    let p32 = pose.map(|r| r.map(|v| v as f32));
                    fusion::reference::view_matrix(kf32, p32, l)
                })
                .collect::<Result<Vec<_>>>()
        })
        .collect::<Result<_>>()?;
    let origin = grid.origin_f32();
    let voxel = cfg.voxel_sizes;
    let mut g = Graph::new("levels");
    let mut keep: Vec<Tensor> = Vec::new();
    let mut level_t = Vec::new();
    // coarse coords and count are known on the host
    let mut coords_rows: Vec<i32> = Vec::with_capacity(caps[0] * 4);
    for c in &coarse {
        coords_rows.extend_from_slice(&[c[0], c[1], c[2], 0]);
    }
    coords_rows.resize(caps[0] * 4, 0);
    let mut coords = Tensor::from_i32(ctx, "coarse.coords", &[caps[0], 4], &coords_rows)?;
    let mut count = Tensor::from_u32(ctx, "coarse.count", &[1], &[n_c as u32])?;
    let mut unets = Vec::new();
    let mut pruners = Vec::new();
    let mut fusions = Vec::new();
    let mut views = Vec::new();
    let mut input = Tensor::activation_rows(
        ctx,
        "coarse.input",
        caps[0],
        padded_width(cfg.unet_in_channels(Level::Coarse)),
    )?;
    let mut masks = Vec::new();
    for (li, level) in Level::ALL.into_iter().enumerate() {
        let name = level.name();
        let cha = cfg.cha(level);
        // Row width of the UNet input: padded to a multiple of 4 (zero
        // columns) so the stem reads vec4s.
        let in_ch = padded_width(cfg.unet_in_channels(level));
        let out_ch = cfg.unet_out_channels(level);
        let col = match level.previous() {
            Some(p) => cfg.unet_out_channels(p),
            None => 0,
        };
        let vp = ViewParams::new(ctx, &format!("{name}.views"), n_kf)?;
        vp.write(origin, voxel[li], &mats[li])?;
        let fu = Fusion::new(ctx, model, level, n_kf)?;
        fu.record(
            &mut g,
            &format!("{name}.fusion"),
            &Voxels {
                coords: &coords,
                count: &count,
                count_index: 0,
            },
            &vp,
            &Rccv {
                ray: rccv.ray(level),
                ctx: rccv.ctx(level),
            },
            &UnetSlot {
                dst: &input,
                row_stride: in_ch as u32,
                col_offset: col as u32,
            },
        )?;
        let dims = [dims_c[0] << li, dims_c[1] << li, dims_c[2] << li];
        // Medium and fine voxels come in 2×2×2 blocks of children, so their
        // stride-2 (and stride-4) counts are exactly 1/8 (at most 1/8) of
        // the level's; the coarse voxels are on the host and counted exactly.
        let budget = if li == 0 {
            // The coarse voxels are known here: count their stride-2 and
            // stride-4 cells exactly.
            let cells = |s: i32| {
                coarse
                    .iter()
                    .map(|c| [c[0].div_euclid(s), c[1].div_euclid(s), c[2].div_euclid(s)])
                    .collect::<std::collections::HashSet<_>>()
                    .len()
            };
            SparseBudget::with_strides([caps[0], cells(2), cells(4)], dims)
        } else {
            let c8 = caps[li].div_ceil(8);
            SparseBudget::with_strides([caps[li], c8, c8], dims)
        };
        let unet = SparseUnet::new(ctx, model, level, &budget)?;
        let feats = Tensor::activation_rows(ctx, &format!("{name}.features"), caps[li], out_ch)?;
        let logits = Tensor::activation(ctx, &format!("{name}.logits"), &[caps[li]])?;
        unet.record(&mut g, &coords, &count, &input, &feats, &logits)?;
        level_t.push((
            coords.clone(),
            count.clone(),
            input.clone(),
            logits.clone(),
            cha,
            col,
            in_ch,
        ));
        if li < 2 {
            let next = Level::ALL[li + 1];
            let next_in = cfg.unet_in_channels(next);
            let ncoords = Tensor::new(
                ctx,
                &format!("{}.coords", next.name()),
                &[caps[li + 1], 4],
                DType::I32,
            )?;
            let ncount = Tensor::new(ctx, &format!("{}.count", next.name()), &[1], DType::U32)?;
            let ninput = Tensor::activation_rows(
                ctx,
                &format!("{}.input", next.name()),
                caps[li + 1],
                padded_width(next_in),
            )?;
            let pr = Pruner::new(ctx, out_ch, caps[li], caps[li + 1])?;
            let mask = match &opts.survivors {
                Some(s) => {
                    let m = &s[li];
                    let mut v: Vec<u32> = m.iter().map(|&b| u32::from(b)).collect();
                    v.resize(caps[li], 0);
                    Some(Tensor::from_u32(
                        ctx,
                        &format!("{name}.survivors"),
                        &[caps[li]],
                        &v,
                    )?)
                }
                None => None,
            };
            let surv = match &mask {
                Some(m) => Survivors::Mask(m),
                None => Survivors::Logits,
            };
            pr.record(
                &mut g,
                &format!("{name}.prune"),
                &PruneSource {
                    coords: &coords,
                    n_voxels: &count,
                    features: &feats,
                    logits: &logits,
                },
                surv,
                &UpsampleDest {
                    coords: &ncoords,
                    n_voxels: &ncount,
                    features: &ninput,
                    feature_col: 0,
                    logit_col: next_in - 1,
                },
            )?;
            masks.extend(mask);
            pruners.push(pr);
            coords = ncoords;
            count = ncount;
            input = ninput;
        }
        keep.push(feats);
        unets.push(unet);
        fusions.push(fu);
        views.push(vp);
    }
    // 5. Fine TSDF and marching cubes.
    let (fcoords, fcount, _, flogits, ..) = level_t[2].clone();
    let tsdf = Tensor::activation(ctx, "fine.tsdf", &[caps[2]])?;
    let tp = op_pipeline::<TsdfPush>(
        ctx,
        &registry::TSDF,
        &[Access::Read, Access::Read, Access::Write],
        &[],
    )?;
    g.dispatch(
        "fine.tsdf",
        &tp,
        &[(&fcount).into(), (&flogits).into(), (&tsdf).into()],
        &TsdfPush {
            cap: caps[2] as u32,
            _pad: [0; 3],
        },
        Dispatch::cover(caps[2] as u64, tp.workgroup_size()[0]),
    )?;
    let dims_f = [dims_c[0] << 2, dims_c[1] << 2, dims_c[2] << 2];
    let (mv, mf) = opts.max_mesh.unwrap_or((caps[2], 2 * caps[2]));
    let mut mc = MarchingCubes::new(ctx, MeshBudget::for_dims(dims_f, mv, mf))?;
    mc.record(&mut g, &fcoords, &tsdf, &fcount, dims_f, origin, voxel[2])?;
    let mut lg = g.compile(ctx)?;
    progress("levels", 0, lg.node_count());
    lg.run_with(&mut |done, total| progress("levels", done, total))?;
    out.level_batches = lg.batches().to_vec();
    for u in &unets {
        u.check()?;
    }
    for p in &pruners {
        p.check()?;
    }
    out.level_nodes = lg.timings()?.unwrap_or_default();
    out.stage_ms.push((
        "levels (fusion, UNet, pruning, TSDF, marching cubes)".into(),
        t.elapsed().as_secs_f64() * 1e3,
    ));

    // Read back.
    for (coords, count, input, logits, cha, col, in_ch) in &level_t {
        let n = (count.read_pod::<u32>()?[0] as usize).min(coords.shape()[0]);
        let c: Vec<i32> = coords.read_pod()?;
        let l = logits.read_f32()?;
        let inp = input.read_f32()?;
        let mut fused = Vec::with_capacity(n * cha);
        for r in 0..n {
            fused.extend_from_slice(&inp[r * in_ch + col..r * in_ch + col + cha]);
        }
        out.levels.push(LevelResult {
            coords: (0..n)
                .map(|i| [c[4 * i], c[4 * i + 1], c[4 * i + 2]])
                .collect(),
            logits: l[..n].to_vec(),
            fused,
            cha: *cha,
        });
    }
    out.mesh = mc.read_mesh()?;
    let n_fine = out.levels.get(2).map_or(0, |l| l.coords.len());
    out.fine_tsdf = tsdf.read_f32()?;
    out.fine_tsdf.truncate(n_fine);
    out.fine_voxel_size = voxel[2];
    out.peak_device_bytes = ctx.memory_bytes().1;
    drop(keep);
    Ok(out)
}
