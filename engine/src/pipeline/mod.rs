//! End to end (docs/design.md §0.1, §7): posed frames in, TSDF and mesh out.
//!
//! 1. Keyframes, sources and the coarse grid from the scene (or the caller).
//! 2. Matching features of every frame a keyframe uses, each encoded once
//!    into a cache (one recorded graph, resubmitted per frame).
//! 3. Per keyframe one recorded graph: feature pyramid → cost volume → RCCV
//!    of the three levels into keyframe slot v (resubmitted with new image,
//!    pose, parameters and slot). Steps 2 and 3 are [`FrontEnd`]
//!    (`front.rs`), which a streaming session keeps between fragments
//!    ([`reconstruct_views`] runs the levels on its slots).
//! 4. Per level one recorded graph: fusion → sparse UNet → survivor
//!    selection (or the caller's survivor masks: teacher forcing); the host
//!    reads the next level's voxel count, allocates that level at it and
//!    upsamples into it, and frees the level once its results are read
//!    (docs/design.md §7.7).
//! 5. Fine TSDF → marching cubes, after the fine UNet is freed.
//!
//! The engine fuses every keyframe into every voxel (the reference does so
//! whenever a scene has at most `--n-imgs` keyframes, as case-a does); at
//! most [`crate::fusion::MAX_VIEWS`] keyframes.

use crate::error::{Error, Result};
use crate::fusion::{self, Fusion, Rccv, UnetSlot, ViewParams, Voxels};
use crate::mesh::{MarchingCubes, Mesh, MeshBudget};
use crate::model::{HostModel, Level, ModelConfig};
use crate::ops::{record_cover, registry};
use crate::rccv::RccvStage;
use crate::scene::keyframes::NUM_SOURCES;
use crate::scene::{
    self, FrameSource, KeyframeOptions, Scene, SceneGrid, SourceOptions, SourceTuples,
};
use crate::sparse::unet::padded_width;
use crate::sparse::{PruneSource, Pruner, SparseBudget, SparseUnet, Survivors, UpsampleDest};
use crate::vk::{BatchStat, Context, DType, Graph, NodeTiming, Tensor};
use std::sync::Arc;
use std::time::Instant;

mod front;
pub use front::{check_feature_slots, FrontEnd};

/// What the caller may fix instead of the engine's own choices.
#[derive(Clone, Debug, Default)]
pub struct ReconstructOptions {
    /// Keyframe frame indices (ascending); default: §7.4 selection.
    pub keyframes: Option<Vec<usize>>,
    /// Sources per keyframe; default: the DVMVS rule of §7.6.
    pub sources: Option<Vec<[usize; 7]>>,
    /// Only the first N coarse tiles (a crop, for quick runs and tests).
    pub max_tiles: Option<usize>,
    /// The most voxels per level (coarse, medium, fine): a level with more
    /// fails the run with [`Error::Budget`]; default: as many as the
    /// device's buffer range allows. Each level is allocated at its real
    /// voxel count, once the level before it has run.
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
    /// The region to reconstruct; default: the scene's bounds (§7.2). A
    /// session's fragments pass their keyframes' frusta on the world-anchored
    /// lattice ([`scene::grid::SceneGrid::anchored`]).
    pub grid: Option<SceneGrid>,
}

/// One level's results, read back after the submit.
#[derive(Clone, Debug, Default)]
pub struct LevelResult {
    pub coords: Vec<[i32; 3]>,
    pub logits: Vec<f32>,
    /// The fused feature (the UNet input slot), `[N, cha]`.
    pub fused: Vec<f32>,
    pub cha: usize,
    /// Keyframes that see each voxel (the fusion's rows per voxel).
    pub visible: Vec<u32>,
}

/// What `reconstruct` returns.
#[derive(Debug, Default)]
pub struct Reconstruction {
    pub keyframes: Vec<usize>,
    pub levels: Vec<LevelResult>,
    pub mesh: Mesh,
    /// Wall time per stage (ms), in order.
    pub stage_ms: Vec<(String, f64)>,
    /// GPU time of the level graphs per node, in run order.
    pub level_nodes: Vec<NodeTiming>,
    /// The level graphs' submissions (node batches within the context's
    /// submission budget), with their GPU times.
    pub level_batches: Vec<BatchStat>,
    pub grid_origin: [f32; 3],
    pub peak_device_bytes: u64,
    /// The buffers live at the peak, by name, largest first
    /// ([`Context::peak_breakdown`]).
    pub peak_breakdown: Vec<(String, u64)>,
    /// The fine TSDF (`1.05·tanh(logit)`, as the GPU stored it), one value
    /// per `levels[2].coords` voxel.
    pub fine_tsdf: Vec<f32>,
    /// Fine voxel size (m).
    pub fine_voxel_size: f32,
    /// Per keyframe (in order) its cost volume's depth argmax, when
    /// [`ReconstructOptions::depth_argmax`] asks for it.
    pub depth_argmax: Vec<crate::preview::DepthArgmax>,
    /// Useful FLOPs (2·MACs) of the run's front end: the matching encoder,
    /// and the keyframes' pyramid, cost volume and RCCV (0 for a fragment,
    /// whose keyframes ran before).
    pub front_flops: [f64; 2],
}

#[repr(C)]
#[derive(Clone, Copy, Debug, bytemuck::Pod, bytemuck::Zeroable)]
struct TsdfPush {
    cap: u32,
    _pad: [u32; 3],
}
const _: () = assert!(std::mem::size_of::<TsdfPush>() == 16);

/// The front end's two stages as [`Reconstruction::stage_ms`] names them,
/// in the order of [`Reconstruction::front_flops`].
pub const FRONT_STAGES: [&str; 2] = ["matching encoder", "pyramid + cost volume + rccv"];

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
    let plan = ScenePlan::new(scene, &cfg, opts)?;
    out.keyframes = plan.keyframes.clone();
    out.grid_origin = plan.grid.origin_f32();
    out.stage_ms
        .push(("scene".into(), t0.elapsed().as_secs_f64() * 1e3));

    // 2. Matching features, each frame once; 3. per keyframe: pyramid →
    // cost volume → RCCV into slot v.
    let mut front = FrontEnd::new(
        ctx,
        model,
        (h, w),
        plan.frames().len().max(1 + NUM_SOURCES),
        plan.keyframes.len().max(1),
        opts.depth_argmax,
    )?;
    let t = Instant::now();
    front.encode(images, &plan.frames(), progress)?;
    out.stage_ms
        .push((FRONT_STAGES[0].into(), t.elapsed().as_secs_f64() * 1e3));
    let t = Instant::now();
    let n_kf = plan.keyframes.len();
    for (v, &f) in plan.keyframes.iter().enumerate() {
        progress("keyframes", v, n_kf);
        let src = plan.sources[v].as_ref();
        if let Some(a) = front.keyframe(scene, images, f, src, v, progress)? {
            out.depth_argmax.push(a);
        }
    }
    out.stage_ms
        .push((FRONT_STAGES[1].into(), t.elapsed().as_secs_f64() * 1e3));
    out.front_flops = front.useful_flops(n_kf);
    // Only the RCCV outputs are read from here on: the matching cache, the
    // pyramid and the cost volume are freed.
    front.release_2d();
    let job = Job::new(ctx, model, scene, opts);
    run_levels(&job, &plan, front.rccv(), out, progress)
}

/// The levels of the keyframes held in `front` (slot i holds keyframe
/// `slot_frames[i]` of `scene`) on the region `opts.grid` (default: the
/// scene's bounds): a streaming session's fragment. The views are fused in
/// keyframe order whatever the slots, so the result is an offline run's
/// over those keyframes. `opts.keyframes`, `opts.sources` and
/// `opts.depth_argmax` are not read.
pub fn reconstruct_views(
    ctx: &Arc<Context>,
    model: &HostModel,
    scene: &Scene,
    front: &FrontEnd,
    slot_frames: &[usize],
    opts: &ReconstructOptions,
    progress: Progress<'_>,
) -> Result<Reconstruction> {
    if slot_frames.is_empty() || slot_frames.len() > front.keyframe_slots() {
        return Err(Error::invalid(
            "fragment keyframes",
            format!(
                "{} keyframes for {} RCCV slots",
                slot_frames.len(),
                front.keyframe_slots()
            ),
        ));
    }
    let _budget = ctx.memory_budget_scope(opts.max_device_bytes);
    let t0 = Instant::now();
    let cfg = model.config();
    // Fused in keyframe order (ascending frames), as an offline run over
    // these keyframes is, each view reading its slot.
    let mut order: Vec<(usize, u32)> = (0..slot_frames.len() as u32)
        .map(|s| (slot_frames[s as usize], s))
        .collect();
    order.sort_unstable();
    let keyframes = order.iter().map(|o| o.0).collect();
    let mut plan = ScenePlan::with_keyframes(scene, cfg, keyframes, Vec::new(), opts)?;
    plan.slots = order.iter().map(|o| o.1).collect();
    let mut out = Reconstruction {
        keyframes: plan.keyframes.clone(),
        grid_origin: plan.grid.origin_f32(),
        ..Default::default()
    };
    out.stage_ms
        .push(("scene".into(), t0.elapsed().as_secs_f64() * 1e3));
    let job = Job::new(ctx, model, scene, opts);
    run_levels(&job, &plan, front.rccv(), out, progress)
}

/// What a run reads: the device, the model, the scene and the options.
struct Job<'a> {
    ctx: &'a Arc<Context>,
    model: &'a HostModel,
    scene: &'a Scene,
    opts: &'a ReconstructOptions,
}

impl<'a> Job<'a> {
    fn new(
        ctx: &'a Arc<Context>,
        model: &'a HostModel,
        scene: &'a Scene,
        opts: &'a ReconstructOptions,
    ) -> Job<'a> {
        Job {
            ctx,
            model,
            scene,
            opts,
        }
    }
}

/// Steps 4 and 5 on `plan`'s keyframes, whose RCCV `rccv` holds in slots
/// `0..n`: the levels, the fine TSDF and the mesh, added to `out`.
fn run_levels(
    job: &Job<'_>,
    plan: &ScenePlan,
    rccv: &RccvStage,
    mut out: Reconstruction,
    progress: Progress<'_>,
) -> Result<Reconstruction> {
    let Job {
        ctx,
        model,
        scene,
        opts,
    } = *job;
    let cfg = model.config();
    // 4. Levels, one after another: each is allocated at the voxel count the
    // previous level's pruner produced, and freed once its results are read.
    let t = Instant::now();
    let inputs = LevelInputs::new(ctx, model, cfg, scene, plan, rccv, opts)?;
    let mut runs = LevelRuns::default();
    let mut voxels = Some(LevelVoxels::coarse(&inputs)?);
    let mut fine = None;
    for (li, level) in Level::ALL.into_iter().enumerate() {
        let Some(v) = voxels.take() else { break };
        let (result, after) = run_level(&inputs, li, level, v, &mut runs, progress)?;
        out.levels.push(result);
        match after {
            AfterLevel::Pruned(p) => voxels = Some(upsample(&inputs, li, p, &mut runs, progress)?),
            AfterLevel::Fine(f) => fine = Some(f),
        }
    }
    let fine = fine.ok_or_else(|| Error::invalid("levels", "the fine level did not run"))?;
    // 5. Fine TSDF and marching cubes.
    let (mesh, fine_tsdf) = run_mesh(&inputs, &fine, &mut runs, progress)?;
    out.mesh = mesh;
    out.fine_tsdf = fine_tsdf;
    out.level_batches = runs.batches;
    out.level_nodes = runs.nodes;
    out.stage_ms.push((
        "levels (fusion, UNet, pruning, TSDF, marching cubes)".into(),
        t.elapsed().as_secs_f64() * 1e3,
    ));
    out.fine_voxel_size = cfg.voxel_sizes[2];
    out.peak_device_bytes = ctx.memory_bytes().1;
    out.peak_breakdown = ctx.peak_breakdown();
    Ok(out)
}

/// Step 1: the keyframes, their sources and the coarse voxels of the grid.
struct ScenePlan {
    keyframes: Vec<usize>,
    /// Per keyframe the RCCV slot its front end wrote (`0..n` offline).
    slots: Vec<u32>,
    /// Per keyframe its sources (in keyframe order).
    sources: Vec<Option<[usize; 7]>>,
    grid: SceneGrid,
    /// The coarse voxels, cropped to [`ReconstructOptions::max_tiles`].
    coarse: Vec<[i32; 3]>,
}

impl ScenePlan {
    /// The caller's keyframes and sources (or the engine's choice), checked
    /// against [`fusion::MAX_VIEWS`], and the coarse voxels of the region.
    fn new(scene: &Scene, cfg: &ModelConfig, opts: &ReconstructOptions) -> Result<ScenePlan> {
        let (keyframes, sources) = keyframes_and_sources(scene, opts)?;
        Self::with_keyframes(scene, cfg, keyframes, sources, opts)
    }

    /// The plan of given keyframes (and sources, empty when the front end
    /// has already run) on `opts.grid` or the scene's bounds.
    fn with_keyframes(
        scene: &Scene,
        cfg: &ModelConfig,
        keyframes: Vec<usize>,
        sources: Vec<Option<[usize; 7]>>,
        opts: &ReconstructOptions,
    ) -> Result<ScenePlan> {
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
        let grid = match &opts.grid {
            Some(g) => g.clone(),
            None => SceneGrid::new(scene, cfg.voxel_size_f64(Level::Fine)),
        };
        let (mut coarse, _) = scene::coarse_voxels(&grid);
        if let Some(t) = opts.max_tiles {
            coarse.truncate(t.max(1) * scene::grid::TILE_VOXELS);
        }
        Ok(ScenePlan {
            slots: (0..keyframes.len() as u32).collect(),
            keyframes,
            sources,
            grid,
            coarse,
        })
    }

    /// Every frame a keyframe uses (itself and its sources), ascending.
    fn frames(&self) -> Vec<usize> {
        let mut frames: Vec<usize> = self.keyframes.clone();
        for s in self.sources.iter().flatten() {
            frames.extend_from_slice(s);
        }
        frames.sort_unstable();
        frames.dedup();
        frames
    }
}

/// Keyframes and their sources: the caller's when it gives both, else the
/// §7.4 selection (of the caller's keyframes, if any) with the §7.6 sources.
fn keyframes_and_sources(
    scene: &Scene,
    opts: &ReconstructOptions,
) -> Result<(Vec<usize>, Vec<Option<[usize; 7]>>)> {
    match (&opts.keyframes, &opts.sources) {
        (Some(k), Some(s)) => {
            let tuples = SourceTuples::from_lists(scene, k, s)?;
            Ok((k.clone(), tuples.for_keyframes(k)))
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
            Ok((kfs, src))
        }
    }
}

/// What every level of step 4 reads: the run's inputs and the most voxels
/// each level may have.
struct LevelInputs<'a> {
    ctx: &'a Arc<Context>,
    model: &'a HostModel,
    cfg: &'a ModelConfig,
    opts: &'a ReconstructOptions,
    rccv: &'a RccvStage,
    coarse: &'a [[i32; 3]],
    n_kf: usize,
    /// The most voxels per level ([`level_bounds`]); each is allocated at
    /// its real count.
    bounds: [usize; 3],
    /// Per level, per keyframe its fusion view matrix; per keyframe its
    /// RCCV slot.
    mats: Vec<Vec<[f32; 16]>>,
    slots: &'a [u32],
    origin: [f32; 3],
    /// The coarse grid's dimensions.
    dims_c: [u32; 3],
}

impl<'a> LevelInputs<'a> {
    /// The level bounds and the view matrices of `plan`.
    fn new(
        ctx: &'a Arc<Context>,
        model: &'a HostModel,
        cfg: &'a ModelConfig,
        scene: &Scene,
        plan: &'a ScenePlan,
        rccv: &'a RccvStage,
        opts: &'a ReconstructOptions,
    ) -> Result<LevelInputs<'a>> {
        let grid = &plan.grid;
        let dims_c = [
            grid.coarse_dims[0] as u32,
            grid.coarse_dims[1] as u32,
            grid.coarse_dims[2] as u32,
        ];
        let bounds = level_bounds(ctx, cfg, plan.coarse.len(), opts)?;
        let mats = view_matrices(scene, &plan.keyframes)?;
        Ok(LevelInputs {
            ctx,
            model,
            cfg,
            opts,
            rccv,
            coarse: &plan.coarse,
            n_kf: plan.keyframes.len(),
            bounds,
            mats,
            slots: &plan.slots,
            origin: grid.origin_f32(),
            dims_c,
        })
    }
}

/// The most voxels per level: the caller's [`ReconstructOptions::max_voxels`]
/// (at least the `n_c` coarse voxels), or the most rows the level's UNet
/// input and kernel maps can hold on this device. A level past its bound
/// fails the run (`Pruner::check`); below it, each level is allocated at its
/// real count.
fn level_bounds(
    ctx: &Arc<Context>,
    cfg: &ModelConfig,
    n_c: usize,
    opts: &ReconstructOptions,
) -> Result<[usize; 3]> {
    // One descriptor covers at most `binding_limit` bytes (lavapipe: 128 MiB);
    // row tensors past it are split into at most MAX_BLOCKS (8) column blocks
    // (`Tensor::rows`), which bounds the rows of the widest (the UNet input),
    // and the sparse conv binds at most `map_blocks` blocks of a kernel map.
    let map_rows = Tensor::max_rows_in(
        ctx,
        crate::sparse::kmap::K3_VOL,
        DType::U32,
        crate::sparse::conv::map_blocks()?,
    );
    let fit = |l: Level| {
        let ch = padded_width(cfg.unet_in_channels(l));
        Tensor::max_rows(ctx, ch, ctx.storage().dtype()).min(map_rows)
    };
    let b = opts
        .max_voxels
        .unwrap_or([n_c, fit(Level::Medium), fit(Level::Fine)]);
    Ok([b[0].max(n_c), b[1].max(1), b[2].max(1)])
}

/// Per level, per keyframe the fusion's view matrix.
fn view_matrices(scene: &Scene, keyframes: &[usize]) -> Result<Vec<Vec<[f32; 16]>>> {
    Level::ALL
        .iter()
        .map(|&l| {
            keyframes
                .iter()
                .map(|&f| {
                    let kf32 = scene.intrinsics;
                    let pose = scene.frames[f].pose_f32();
                    let p32 = pose.map(|r| r.map(|v| v as f32));
                    fusion::view_matrix(kf32, p32, l)
                })
                .collect::<Result<Vec<_>>>()
        })
        .collect::<Result<_>>()
}

/// The voxels of one level before its fusion: coordinates, count and UNet
/// input (the previous level's features and logit already in their columns),
/// `rows` of each.
struct LevelVoxels {
    coords: Tensor,
    count: Tensor,
    input: Tensor,
    rows: usize,
}

impl LevelVoxels {
    /// Uploads the coarse voxels (known on the host) and their count.
    fn coarse(inp: &LevelInputs<'_>) -> Result<LevelVoxels> {
        let ctx = inp.ctx;
        let rows = inp.coarse.len().max(1);
        let mut coords_rows: Vec<i32> = Vec::with_capacity(rows * 4);
        for c in inp.coarse {
            coords_rows.extend_from_slice(&[c[0], c[1], c[2], 0]);
        }
        coords_rows.resize(rows * 4, 0);
        let coords = Tensor::from_ints(ctx, "coarse.coords", &[rows, 4], &coords_rows)?;
        let count = Tensor::from_ints(ctx, "coarse.count", &[1], &[inp.coarse.len() as u32])?;
        let input = Tensor::activation_rows(
            ctx,
            "coarse.input",
            rows,
            padded_width(inp.cfg.unet_in_channels(Level::Coarse)),
        )?;
        Ok(LevelVoxels {
            coords,
            count,
            input,
            rows,
        })
    }

    /// Reads the level's voxels, logits and the fused features (`cha`
    /// columns from `col` of the `in_ch`-wide input rows).
    fn read(
        &self,
        logits: &Tensor,
        visible: &Tensor,
        cha: usize,
        col: usize,
        in_ch: usize,
    ) -> Result<LevelResult> {
        let n = (self.count.read_pod::<u32>()?[0] as usize).min(self.rows);
        let mut visible: Vec<u32> = visible.read_pod()?;
        visible.truncate(n);
        let c: Vec<i32> = self.coords.read_pod()?;
        let l = logits.read_f32()?;
        let inp = self.input.read_f32()?;
        let mut fused = Vec::with_capacity(n * cha);
        for r in 0..n {
            fused.extend_from_slice(&inp[r * in_ch + col..r * in_ch + col + cha]);
        }
        Ok(LevelResult {
            coords: (0..n)
                .map(|i| [c[4 * i], c[4 * i + 1], c[4 * i + 2]])
                .collect(),
            logits: l[..n].to_vec(),
            fused,
            cha,
            visible,
        })
    }
}

/// What a pruned level leaves for the upsampling into the next: its voxels,
/// UNet features and logits, the pruner that selected the survivors (and
/// the caller's mask it read) and the next level's voxel count.
struct Pruned {
    coords: Tensor,
    count: Tensor,
    features: Tensor,
    logits: Tensor,
    pruner: Pruner,
    _mask: Option<Tensor>,
    next_count: Tensor,
}

/// What the fine level leaves for the TSDF and the mesh.
struct FineVoxels {
    coords: Tensor,
    count: Tensor,
    logits: Tensor,
    rows: usize,
}

/// After a level: the pruned voxels (coarse, medium) or the fine ones.
enum AfterLevel {
    Pruned(Pruned),
    Fine(FineVoxels),
}

/// The level graphs' node times and submissions, in run order.
#[derive(Default)]
struct LevelRuns {
    nodes: Vec<NodeTiming>,
    batches: Vec<BatchStat>,
}

impl LevelRuns {
    /// Compiles and runs `g`, keeps its timings and drops it: once this
    /// returns, no submission of `g` is pending and the buffers only it
    /// held are freed.
    fn run(
        &mut self,
        ctx: &Arc<Context>,
        g: Graph,
        name: &str,
        progress: Progress<'_>,
    ) -> Result<()> {
        let stage = format!("levels ({name})");
        let mut cg = g.compile(ctx)?;
        progress(&stage, 0, cg.node_count());
        cg.run_with(&mut |done, total| progress(&stage, done, total))?;
        let first = self.nodes.len();
        self.batches.extend(cg.batches().iter().map(|b| BatchStat {
            nodes: first + b.nodes.start..first + b.nodes.end,
            ..b.clone()
        }));
        self.nodes.extend(cg.timings()?.unwrap_or_default());
        Ok(())
    }
}

/// Runs level `li` on `vox`: fusion → sparse UNet, then (coarse and medium)
/// the pruner's survivor selection, in one graph; reads the level's results
/// back and frees its fusion, UNet and input.
fn run_level(
    inp: &LevelInputs<'_>,
    li: usize,
    level: Level,
    vox: LevelVoxels,
    runs: &mut LevelRuns,
    progress: Progress<'_>,
) -> Result<(LevelResult, AfterLevel)> {
    let (ctx, cfg) = (inp.ctx, inp.cfg);
    let name = level.name();
    let rows = vox.rows;
    // Row width of the UNet input: padded to a multiple of 4 (zero
    // columns) so the stem reads vec4s.
    let in_ch = padded_width(cfg.unet_in_channels(level));
    let out_ch = cfg.unet_out_channels(level);
    let col = match level.previous() {
        Some(p) => cfg.unet_out_channels(p),
        None => 0,
    };
    let mut g = Graph::new(name);
    let (_vp, _fu, visible) = record_fusion(&mut g, inp, li, level, &vox, in_ch, col)?;
    let unet = SparseUnet::new(ctx, inp.model, level, &sparse_budget(inp, li, rows))?;
    let feats = Tensor::activation_rows(ctx, &format!("{name}.features"), rows, out_ch)?;
    let logits = Tensor::activation(ctx, &format!("{name}.logits"), &[rows])?;
    unet.record(&mut g, &vox.coords, &vox.count, &vox.input, &feats, &logits)?;
    let select = match li < 2 {
        true => Some(record_select(
            &mut g, inp, li, out_ch, &vox, &feats, &logits,
        )?),
        false => None,
    };
    runs.run(ctx, g, name, progress)?;
    unet.check()?;
    if let Some((pr, _, _)) = &select {
        pr.check()?;
    }
    let result = vox.read(&logits, &visible, cfg.cha(level), col, in_ch)?;
    let after = match select {
        Some((pruner, mask, next_count)) => AfterLevel::Pruned(Pruned {
            coords: vox.coords,
            count: vox.count,
            features: feats,
            logits,
            pruner,
            _mask: mask,
            next_count,
        }),
        None => AfterLevel::Fine(FineVoxels {
            coords: vox.coords,
            count: vox.count,
            logits,
            rows,
        }),
    };
    Ok((result, after))
}

/// Records level `li`'s fusion of the keyframes' RCCV outputs into its
/// UNet input, columns `col..` of rows `in_ch` wide; returns the views, the
/// stage and its per-voxel visible-view counts.
fn record_fusion(
    g: &mut Graph,
    inp: &LevelInputs<'_>,
    li: usize,
    level: Level,
    vox: &LevelVoxels,
    in_ch: usize,
    col: usize,
) -> Result<(ViewParams, Fusion, Tensor)> {
    let ctx = inp.ctx;
    let name = level.name();
    let vp = ViewParams::new(ctx, &format!("{name}.views"), inp.n_kf)?;
    vp.write_slots(
        inp.origin,
        inp.cfg.voxel_sizes[li],
        &inp.mats[li],
        inp.slots,
    )?;
    let fu = Fusion::new(ctx, inp.model, level, inp.n_kf)?;
    let visible = fu.record(
        g,
        &format!("{name}.fusion"),
        &Voxels {
            coords: &vox.coords,
            count: &vox.count,
            count_index: 0,
        },
        &vp,
        &Rccv {
            ray: inp.rccv.ray(level),
            ctx: inp.rccv.ctx(level),
        },
        &UnetSlot {
            dst: &vox.input,
            row_stride: in_ch as u32,
            col_offset: col as u32,
        },
    )?;
    Ok((vp, fu, visible))
}

/// Records the survivor selection of level `li` (by its logits or the
/// caller's survivors) and the next level's voxel count (8 per survivor, at
/// most the next level's bound); returns the pruner, the caller's mask and
/// that count.
fn record_select(
    g: &mut Graph,
    inp: &LevelInputs<'_>,
    li: usize,
    out_ch: usize,
    vox: &LevelVoxels,
    feats: &Tensor,
    logits: &Tensor,
) -> Result<(Pruner, Option<Tensor>, Tensor)> {
    let ctx = inp.ctx;
    let name = Level::ALL[li].name();
    let next = Level::ALL[li + 1];
    let ncount = Tensor::new(ctx, &format!("{}.count", next.name()), &[1], DType::U32)?;
    let pr = Pruner::new(ctx, out_ch, vox.rows, inp.bounds[li + 1])?;
    let mask = survivor_mask(inp, li, vox.rows, name)?;
    let surv = match &mask {
        Some(m) => Survivors::Mask(m),
        None => Survivors::Logits,
    };
    pr.record_select(
        g,
        &format!("{name}.prune"),
        &PruneSource {
            coords: &vox.coords,
            n_voxels: &vox.count,
            features: feats,
            logits,
        },
        surv,
        &ncount,
    )?;
    Ok((pr, mask, ncount))
}

/// Allocates the next level at the child count the pruner of level `li`
/// produced and upsamples the survivors into it (one graph); frees what was
/// left of level `li`.
fn upsample(
    inp: &LevelInputs<'_>,
    li: usize,
    p: Pruned,
    runs: &mut LevelRuns,
    progress: Progress<'_>,
) -> Result<LevelVoxels> {
    let ctx = inp.ctx;
    let name = Level::ALL[li].name();
    let next = Level::ALL[li + 1];
    let next_in = inp.cfg.unet_in_channels(next);
    // `Pruner::check` passed: the count is 8·S ≤ the next level's bound.
    let n = p.next_count.read_pod::<u32>()?[0] as usize;
    let rows = n.max(1);
    let coords = Tensor::new(
        ctx,
        &format!("{}.coords", next.name()),
        &[rows, 4],
        DType::I32,
    )?;
    let input = Tensor::activation_rows(
        ctx,
        &format!("{}.input", next.name()),
        rows,
        padded_width(next_in),
    )?;
    let label = format!("{name}.upsample");
    let mut g = Graph::new(&label);
    p.pruner.record_upsample_into(
        &mut g,
        &format!("{name}.prune"),
        &PruneSource {
            coords: &p.coords,
            n_voxels: &p.count,
            features: &p.features,
            logits: &p.logits,
        },
        &UpsampleDest {
            coords: &coords,
            n_voxels: &p.next_count,
            features: &input,
            feature_col: 0,
            logit_col: next_in - 1,
        },
        rows,
    )?;
    runs.run(ctx, g, &label, progress)?;
    Ok(LevelVoxels {
        coords,
        count: p.next_count,
        input,
        rows,
    })
}

/// The sparse UNet's budget of level `li` (`rows` voxels) at strides 1, 2
/// and 4.
fn sparse_budget(inp: &LevelInputs<'_>, li: usize, rows: usize) -> SparseBudget {
    let dims_c = inp.dims_c;
    let dims = [dims_c[0] << li, dims_c[1] << li, dims_c[2] << li];
    // Medium and fine voxels come in 2×2×2 blocks of children, so their
    // stride-2 (and stride-4) counts are exactly 1/8 (at most 1/8) of
    // the level's; the coarse voxels are on the host and counted exactly.
    if li == 0 {
        // The coarse voxels are known here: count their stride-2 and
        // stride-4 cells exactly.
        let cells = |s: i32| {
            inp.coarse
                .iter()
                .map(|c| [c[0].div_euclid(s), c[1].div_euclid(s), c[2].div_euclid(s)])
                .collect::<std::collections::HashSet<_>>()
                .len()
        };
        SparseBudget::with_strides([rows, cells(2), cells(4)], dims)
    } else {
        let c8 = rows.div_ceil(8);
        SparseBudget::with_strides([rows, c8, c8], dims)
    }
}

/// Teacher forcing: the caller's survivors of level `li` (`cap` voxels) as
/// a mask tensor (`None`: the pruner keeps `logit > 0`).
fn survivor_mask(
    inp: &LevelInputs<'_>,
    li: usize,
    cap: usize,
    name: &str,
) -> Result<Option<Tensor>> {
    match &inp.opts.survivors {
        Some(s) => {
            let m = &s[li];
            let mut v: Vec<u32> = m.iter().map(|&b| u32::from(b)).collect();
            v.resize(cap, 0);
            Ok(Some(Tensor::from_ints(
                inp.ctx,
                &format!("{name}.survivors"),
                &[cap],
                &v,
            )?))
        }
        None => Ok(None),
    }
}

/// Step 5: the fine TSDF (`1.05·tanh(logit)`) of the fine voxels and
/// marching cubes on it, in one graph (after the fine UNet is freed);
/// returns the mesh and the TSDF of each fine voxel.
fn run_mesh(
    inp: &LevelInputs<'_>,
    fine: &FineVoxels,
    runs: &mut LevelRuns,
    progress: Progress<'_>,
) -> Result<(Mesh, Vec<f32>)> {
    let mut g = Graph::new("mesh");
    let tsdf = record_tsdf(inp.ctx, &mut g, fine)?;
    let mc = record_mesh(&mut g, inp, fine, &tsdf)?;
    runs.run(inp.ctx, g, "mesh", progress)?;
    let mesh = mc.read_mesh()?;
    let n = (fine.count.read_pod::<u32>()?[0] as usize).min(fine.rows);
    let mut t = tsdf.read_f32()?;
    t.truncate(n);
    Ok((mesh, t))
}

/// Records the fine TSDF (`1.05·tanh(logit)`) of the fine voxels.
fn record_tsdf(ctx: &Arc<Context>, g: &mut Graph, fine: &FineVoxels) -> Result<Tensor> {
    let cap = fine.rows;
    let tsdf = Tensor::activation(ctx, "fine.tsdf", &[cap])?;
    let bindings = [
        ("C", (&fine.count).into()),
        ("L", (&fine.logits).into()),
        ("T", (&tsdf).into()),
    ];
    let push = TsdfPush {
        cap: cap as u32,
        _pad: [0; 3],
    };
    record_cover(
        g,
        ctx,
        "fine.tsdf",
        &registry::TSDF,
        &bindings,
        &push,
        cap as u64,
    )?;
    Ok(tsdf)
}

/// Records marching cubes on the fine TSDF, within
/// [`ReconstructOptions::max_mesh`] (default: 2 vertices and 4 faces per
/// fine voxel).
fn record_mesh(
    g: &mut Graph,
    inp: &LevelInputs<'_>,
    fine: &FineVoxels,
    tsdf: &Tensor,
) -> Result<MarchingCubes> {
    let dims_c = inp.dims_c;
    let dims_f = [dims_c[0] << 2, dims_c[1] << 2, dims_c[2] << 2];
    let n = fine.rows;
    let (mv, mf) = inp.opts.max_mesh.unwrap_or((2 * n, 4 * n));
    let mut mc = MarchingCubes::new(inp.ctx, MeshBudget::for_dims(dims_f, mv, mf))?;
    mc.record(
        g,
        &fine.coords,
        tsdf,
        &fine.count,
        dims_f,
        inp.origin,
        inp.cfg.voxel_sizes[2],
    )?;
    Ok(mc)
}
