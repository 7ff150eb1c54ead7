//! A live session: posed camera frames pushed one at a time
//! (docs/design.md "Sessions and the C API").
//!
//! [`Reconstructor::add_frame`] validates a frame (changing nothing when it
//! is rejected), decides online whether it is a keyframe (the §7.4
//! redundancy filter against the last kept frame, [`scene::is_new_view`])
//! and computes its sources from the frames seen so far (the §7.6 rule one
//! frame at a time, [`TupleBuilder`]). [`Reconstructor::flush`] runs the
//! three-level pipeline on the keyframes with those sources.
//!
//! Two modes:
//! * **Whole** (the default): [`Reconstructor::flush`] runs the three levels
//!   on all keyframes, over the bounds of all frames. The colour of
//!   keyframes, of their sources and of the recent frames that a later
//!   keyframe may still take as a source is held; older colour is dropped
//!   (see [`SessionOptions::max_history`]). [`Reconstructor::offline`] is the
//!   same run on a scene's files with a given keyframe list and sources: the
//!   offline case of the session.
//! * **Streaming** ([`SessionOptions::fragments`]): each keyframe's front end
//!   (matching features, pyramid, cost volume, RCCV) runs in `add_frame`,
//!   when it becomes a keyframe, into a fixed set of device slots: the
//!   matching features of `feature_slots` frames (each frame is encoded once
//!   while it stays cached) and the RCCV of the `window` most recent
//!   keyframes. Every `every` keyframes (and at `flush`) a fragment runs the
//!   three levels on the region the window's keyframes see (their frusta, on
//!   the world-anchored lattice, [`SceneGrid::anchored`]) and folds its fine
//!   TSDF into the global TSDF, a GPU hash of voxel blocks ([`GpuTsdf`]).
//!   Device memory is the fixed slots plus one fragment's levels, whatever
//!   the sequence's length, plus the global TSDF, which grows with the
//!   region seen; only colour within the source rule's horizon is held.

use crate::error::{Error, Result};
use crate::fragment::{FragmentOptions, FragmentReport};
use crate::global_tsdf::GpuTsdf;
use crate::mesh::Mesh;
use crate::model::{HostModel, Level};
use crate::pipeline::{
    check_feature_slots, reconstruct_frames, reconstruct_views, FrontEnd, Progress,
    ReconstructOptions, Reconstruction,
};
use crate::preview::DepthArgmax;
use crate::scene::keyframes::NUM_SOURCES;
use crate::scene::{
    self, FrameRef, FrameSource, KeyframeOptions, Scene, SceneError, SceneGrid, SceneResult,
    SourceOptions, TupleBuilder,
};
use crate::vk::Context;
use std::borrow::Cow;
use std::collections::BTreeMap;
use std::sync::Arc;
use std::time::Instant;

/// Largest difference (pixels, per entry) between a frame's intrinsics and
/// the first frame's: the pipeline runs every frame with one camera matrix.
pub const INTRINSICS_TOLERANCE_PX: f64 = 0.5;

/// What a session may be told.
#[derive(Clone, Debug)]
pub struct SessionOptions {
    /// Scene name (meshes, messages).
    pub name: String,
    /// Only the first N coarse tiles (a crop, as [`ReconstructOptions::max_tiles`]).
    pub max_tiles: Option<usize>,
    /// Device-memory budget of the session in bytes: every engine buffer
    /// on its context, the front ends', the fragments' and the global
    /// TSDF's included, while a frame is added or a flush runs
    /// ([`Context::set_memory_budget`]). `None`: the default
    /// ([`SessionOptions::budget`]); `Some(u64::MAX)`: no budget.
    pub max_device_bytes: Option<u64>,
    /// The redundancy filter's thresholds (`rmin_deg`, `tmin`) and the
    /// fewest keyframes a flush needs (`min_keyframes`); `keyframes` is
    /// not used.
    pub keyframes: KeyframeOptions,
    /// The source rule's settings.
    pub sources: SourceOptions,
    /// The most recent frames whose colour stays in memory as possible
    /// sources of a later keyframe (keyframes and their sources are always
    /// kept). At least [`TupleBuilder::padding_reach`] + 1.
    pub max_history: usize,
    /// Streaming: a fragment every `every` keyframes over the `window` most
    /// recent ones (see the module docs); None: one run at `flush`.
    pub fragments: Option<FragmentOptions>,
    /// Streaming: matching features cached on the device (frames), at least
    /// 1 + [`NUM_SOURCES`].
    pub feature_slots: usize,
    /// Streaming: read each keyframe's depth argmax back (depth previews,
    /// [`Reconstructor::depth_previews`]).
    pub depth_argmax: bool,
}

impl Default for SessionOptions {
    fn default() -> Self {
        SessionOptions {
            name: "session".into(),
            max_tiles: None,
            max_device_bytes: None,
            keyframes: KeyframeOptions::default(),
            sources: SourceOptions::default(),
            max_history: 120,
            fragments: None,
            feature_slots: 32,
            depth_argmax: false,
        }
    }
}

/// The device-memory budget of a streaming session unless
/// [`SessionOptions::max_device_bytes`] says otherwise (a whole run has none
/// by default: its peak grows with the scene).
pub const DEFAULT_STREAM_BUDGET: u64 = 1 << 30;

impl SessionOptions {
    /// The budget in force: [`SessionOptions::max_device_bytes`], else
    /// [`DEFAULT_STREAM_BUDGET`] when streaming, else none.
    pub fn budget(&self) -> Option<u64> {
        let default = self.fragments.is_some().then_some(DEFAULT_STREAM_BUDGET);
        self.max_device_bytes.or(default)
    }
}

/// A device-memory budget error under the streaming default says so.
fn name_budget(e: Error, default: bool) -> Error {
    if !default {
        return e;
    }
    e.budget_note(
        |w| w.starts_with("device memory"),
        "; the streaming session's default budget \
         (SessionOptions::max_device_bytes, --max-device-memory)",
    )
}

/// What [`Reconstructor::add_frame`] decided about a frame.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct FrameEvent {
    /// The frame's index in the session (0, 1, …).
    pub index: usize,
    /// It passed the redundancy filter (§7.4 step 1): it is the new
    /// reference for the filter.
    pub new_view: bool,
    /// It became a keyframe: a new view that has sources (frame 0 never
    /// has any).
    pub keyframe: bool,
    /// Its sources, when it became a keyframe.
    pub sources: Option<[usize; NUM_SOURCES]>,
    /// Keyframes so far.
    pub keyframes: usize,
    /// Streaming: the number (0, 1, …) of the fragment this frame
    /// completed, if any ([`Reconstructor::fragments`] has its report).
    pub fragment: Option<usize>,
}

/// Counters of a session.
#[derive(Clone, Debug, Default)]
pub struct SessionStats {
    pub frames: usize,
    pub keyframes: usize,
    /// Frames whose colour is held in memory, and its bytes.
    pub held_frames: usize,
    pub held_bytes: u64,
    /// Source walks that the history bound cut short (their tuples may
    /// differ from the offline rule's; 0 means they all agree).
    pub truncated_walks: usize,
    /// Peak device memory of the flushes so far.
    pub peak_device_bytes: u64,
    /// The last flush's wall time per stage (ms), then the whole flush.
    pub stage_ms: Vec<(String, f64)>,
    /// Time spent in `add_frame` (validation, the online rules and, when
    /// streaming, the keyframes' front ends and the fragments), ms.
    pub add_frame_ms: f64,
    /// Streaming: per keyframe (frame index) its front end's wall time, ms.
    pub keyframe_ms: Vec<(usize, f64)>,
    /// Streaming: matching-encoder submissions (frames encoded).
    pub encoded_frames: usize,
    /// Streaming: voxels of the global TSDF and its device bytes (part of
    /// `peak_device_bytes`).
    pub global_voxels: usize,
    pub global_bytes: u64,
}

/// The colour held for each frame (`None`: dropped), and a frame not yet
/// added (`pending`: its index and colour).
struct Held<'a> {
    rgb: &'a [Option<Vec<u8>>],
    pending: Option<(usize, &'a [u8])>,
}

impl FrameSource for Held<'_> {
    fn rgb(&self, index: usize) -> SceneResult<Cow<'_, [u8]>> {
        if let Some((i, rgb)) = self.pending.filter(|(i, _)| *i == index) {
            debug_assert_eq!(i, index);
            return Ok(Cow::Borrowed(rgb));
        }
        match self.rgb.get(index) {
            Some(Some(rgb)) => Ok(Cow::Borrowed(rgb.as_slice())),
            _ => Err(SceneError::MissingFrame {
                frame: FrameRef {
                    index,
                    path: Default::default(),
                },
            }),
        }
    }
}

/// A streaming session's device state and global TSDF.
struct Stream {
    opts: FragmentOptions,
    front: FrontEnd,
    /// The keyframe (frame index) in each RCCV slot; keyframe k goes to
    /// slot `k mod window`.
    slot_frame: Vec<Option<usize>>,
    global: GpuTsdf,
    /// Keyframes since the last fragment.
    since_fragment: usize,
    reports: Vec<FragmentReport>,
    /// The last fragment's reconstruction, and the global mesh of the last
    /// flush.
    last: Option<Reconstruction>,
    mesh: Option<Mesh>,
    /// Per keyframe its depth argmax, when asked for.
    previews: BTreeMap<usize, DepthArgmax>,
}

/// Image size (width, height) and intrinsics of a session's frames.
type Camera = ((u32, u32), [[f32; 3]; 3]);

/// A live reconstruction session (see the module docs).
pub struct Reconstructor {
    ctx: Arc<Context>,
    model: Arc<HostModel>,
    opts: SessionOptions,
    /// (width, height) and K of the first frame.
    camera: Option<Camera>,
    poses: Vec<[[f64; 4]; 4]>,
    rgb: Vec<Option<Vec<u8>>>,
    /// Colour that must stay: keyframes and their sources.
    pinned: Vec<bool>,
    tuples: TupleBuilder,
    last_view: Option<usize>,
    keyframes: Vec<usize>,
    sources: Vec<[usize; NUM_SOURCES]>,
    result: Option<Reconstruction>,
    stream: Option<Stream>,
    stats: SessionStats,
}

impl Reconstructor {
    /// A session on `ctx` with `model`. Fails on unusable options.
    pub fn new(
        ctx: Arc<Context>,
        model: Arc<HostModel>,
        options: SessionOptions,
    ) -> Result<Reconstructor> {
        let reach = TupleBuilder::padding_reach();
        if options.max_history <= reach {
            return Err(Error::invalid(
                "session max_history",
                format!(
                    "{} frames; the source rule needs more than {reach}",
                    options.max_history
                ),
            ));
        }
        if options.max_tiles == Some(0) {
            return Err(Error::invalid("session max_tiles", "must be at least 1"));
        }
        if options.max_device_bytes == Some(0) {
            return Err(Error::invalid(
                "session max_device_bytes",
                "must be at least 1 byte (None: the default budget)",
            ));
        }
        if let Some(f) = &options.fragments {
            f.validate()?;
            if f.window > crate::fusion::MAX_VIEWS {
                return Err(Error::invalid(
                    "fragment window (--window)",
                    format!(
                        "{} keyframes; the fusion takes at most {}",
                        f.window,
                        crate::fusion::MAX_VIEWS
                    ),
                ));
            }
            check_feature_slots(options.feature_slots)?;
        }
        Ok(Reconstructor {
            ctx,
            model,
            tuples: TupleBuilder::new(&options.sources),
            opts: options,
            camera: None,
            poses: Vec::new(),
            rgb: Vec::new(),
            pinned: Vec::new(),
            last_view: None,
            keyframes: Vec::new(),
            sources: Vec::new(),
            result: None,
            stream: None,
            stats: SessionStats::default(),
        })
    }

    /// Adds the next frame: `rgb` is RGB8, row-major, `width`×`height`×3
    /// bytes; the pose is camera-to-world (row-major, metres, OpenCV
    /// camera); `intrinsics` is K for this image size. A rejected frame
    /// ([`Error::BadFrame`], naming the field) changes nothing.
    ///
    /// Streaming, a new keyframe's front end runs here before anything is
    /// kept (a failure changes nothing either); a fragment that falls due
    /// runs after the frame is kept: if it fails the frame stays added
    /// ([`Self::frame_count`]) and the fragment stays due.
    ///
    /// The session's budget ([`SessionOptions::budget`]) holds meanwhile.
    pub fn add_frame(
        &mut self,
        rgb: &[u8],
        width: u32,
        height: u32,
        pose_cam_to_world: [[f32; 4]; 4],
        intrinsics: [[f32; 3]; 3],
    ) -> Result<FrameEvent> {
        let ctx = self.ctx.clone();
        let _budget = ctx.memory_budget_scope(self.opts.budget());
        let size = (width, height);
        let default = self.default_budget();
        self.add_frame_in(rgb, size, pose_cam_to_world, intrinsics)
            .map_err(|e| name_budget(e, default))
    }

    /// Whether the budget in force is the default one.
    fn default_budget(&self) -> bool {
        self.opts.max_device_bytes.is_none() && self.opts.budget().is_some()
    }

    fn add_frame_in(
        &mut self,
        rgb: &[u8],
        (width, height): (u32, u32),
        pose_cam_to_world: [[f32; 4]; 4],
        intrinsics: [[f32; 3]; 3],
    ) -> Result<FrameEvent> {
        let t = Instant::now();
        let index = self.poses.len();
        let pose = pose_cam_to_world.map(|r| r.map(f64::from));
        self.check_frame(index, rgb, (width, height), &pose, &intrinsics)?;
        let ko = &self.opts.keyframes;
        let new_view = self.last_view.is_none_or(|last| {
            let l32 = self.poses[last].map(|r| r.map(|v| v as f32));
            scene::is_new_view(&l32, &pose_cam_to_world, ko.rmin_deg, ko.tmin)
        });
        let streaming = self.opts.fragments.is_some();
        // Streaming runs the keyframe's front end before anything is kept:
        // the source rule's state is restored when it fails.
        let saved = streaming.then(|| self.tuples.clone());
        let pushed = self.tuples.push(&pose);
        let sources = pushed.tuple.filter(|_| new_view).map(|t| t.sources);
        if let (Some(s), Some(saved)) = (&sources, saved) {
            let camera = ((width, height), intrinsics);
            match self.keyframe_front(index, rgb, pose, s, camera) {
                Ok(ms) => self.stats.keyframe_ms.push((index, ms)),
                Err(e) => {
                    self.tuples = saved;
                    return Err(e);
                }
            }
        }
        // Accepted: from here on nothing fails but a due fragment.
        if self.camera.is_none() {
            self.camera = Some(((width, height), intrinsics));
        }
        self.poses.push(pose);
        self.rgb.push(Some(rgb.to_vec()));
        self.pinned.push(false);
        self.stats.truncated_walks += usize::from(pushed.truncated);
        if new_view {
            self.last_view = Some(index);
        }
        if let Some(s) = sources {
            self.keyframes.push(index);
            self.sources.push(s);
            // The whole run reads keyframes and sources at the flush; a
            // streaming session has already read them.
            for f in std::iter::once(index).chain(s).filter(|_| !streaming) {
                self.pinned[f] = true;
            }
        }
        self.forget_old(index, pushed.walk_start);
        let due = match &mut self.stream {
            Some(st) if sources.is_some() => {
                st.since_fragment += 1;
                st.since_fragment >= st.opts.every && self.keyframes.len() >= 2
            }
            _ => false,
        };
        let fragment = due.then(|| self.run_fragment(&mut |_, _, _| {}));
        self.stats.add_frame_ms += t.elapsed().as_secs_f64() * 1e3;
        Ok(FrameEvent {
            index,
            new_view,
            keyframe: sources.is_some(),
            sources,
            keyframes: self.keyframes.len(),
            fragment: fragment.transpose()?,
        })
    }

    /// Streaming: runs the front end of keyframe `index` (not yet added)
    /// into its RCCV slot; returns its wall time (ms).
    fn keyframe_front(
        &mut self,
        index: usize,
        rgb: &[u8],
        pose: [[f64; 4]; 4],
        sources: &[usize; NUM_SOURCES],
        ((w, h), k): Camera,
    ) -> Result<f64> {
        let t = Instant::now();
        let mut poses = self.poses.clone();
        poses.push(pose);
        let scene = Scene::from_poses(&self.opts.name, w, h, k, poses)?;
        let stream = match &mut self.stream {
            Some(s) => s,
            None => {
                let fo = self
                    .opts
                    .fragments
                    .ok_or_else(|| Error::invalid("session", "is not streaming"))?;
                let front = FrontEnd::new(
                    &self.ctx,
                    &self.model,
                    (h as usize, w as usize),
                    self.opts.feature_slots,
                    fo.window,
                    self.opts.depth_argmax,
                )?;
                let fine = self.model.config().voxel_sizes[Level::Fine.index()];
                self.stream.insert(Stream {
                    opts: fo,
                    front,
                    slot_frame: vec![None; fo.window],
                    global: GpuTsdf::new(&self.ctx, [0.0; 3], fine)?,
                    since_fragment: 0,
                    reports: Vec::new(),
                    last: None,
                    mesh: None,
                    previews: BTreeMap::new(),
                })
            }
        };
        let slot = self.keyframes.len() % stream.opts.window;
        let held = Held {
            rgb: &self.rgb,
            pending: Some((index, rgb)),
        };
        // The slot is overwritten: until it holds the new keyframe it holds
        // none.
        stream.slot_frame[slot] = None;
        let front = &mut stream.front;
        let preview =
            front.keyframe(&scene, &held, index, Some(sources), slot, &mut |_, _, _| {})?;
        stream.slot_frame[slot] = Some(index);
        if let Some(p) = preview {
            stream.previews.insert(index, p);
        }
        Ok(t.elapsed().as_secs_f64() * 1e3)
    }

    /// Streaming: runs a fragment on the window of the most recent
    /// keyframes and folds its fine TSDF into the global TSDF; returns its
    /// number. On error the fragment stays due.
    fn run_fragment(&mut self, progress: Progress<'_>) -> Result<usize> {
        let t = Instant::now();
        let Some(((w, h), k)) = self.camera else {
            return Err(Error::invalid("fragment", "the session has no frames"));
        };
        let stream = self
            .stream
            .as_mut()
            .ok_or_else(|| Error::invalid("fragment", "the session is not streaming"))?;
        let n = stream.opts.window.min(self.keyframes.len());
        let slot_frames: Vec<usize> = stream.slot_frame[..n]
            .iter()
            .enumerate()
            .map(|(s, f)| {
                f.ok_or_else(|| {
                    Error::invalid("fragment", format!("RCCV slot {s} holds no keyframe"))
                })
            })
            .collect::<Result<_>>()?;
        let window = self.keyframes[self.keyframes.len() - n..].to_vec();
        let scene = Scene::from_poses(&self.opts.name, w, h, k, self.poses.clone())?;
        let fine = self.model.config().voxel_size_f64(Level::Fine);
        let grid = SceneGrid::anchored(&scene, &window, fine)
            .ok_or_else(|| Error::invalid("fragment", "its keyframes see no region"))?;
        let opts = ReconstructOptions {
            max_tiles: self.opts.max_tiles,
            max_device_bytes: self.opts.budget(),
            grid: Some(grid),
            ..Default::default()
        };
        // The peak so far (the front ends) is kept; the fragment's is its own.
        let s = &mut self.stats;
        s.peak_device_bytes = s.peak_device_bytes.max(self.ctx.memory_bytes().1);
        self.ctx.reset_peak();
        let ctx = &self.ctx;
        let rec = reconstruct_views(
            ctx,
            &self.model,
            &scene,
            &stream.front,
            &slot_frames,
            &opts,
            progress,
        )?;
        let pipeline_ms = t.elapsed().as_secs_f64() * 1e3;
        let ti = Instant::now();
        let fine_level = rec
            .levels
            .get(2)
            .ok_or_else(|| Error::invalid("fragment", "the pipeline returned no fine level"))?;
        stream
            .global
            .integrate(&fine_level.coords, &rec.fine_tsdf, rec.grid_origin, 1.0)?;
        let index = stream.reports.len();
        stream.reports.push(FragmentReport {
            index,
            keyframes: window,
            fine_voxels: fine_level.coords.len(),
            global_voxels: stream.global.len(),
            pipeline_ms,
            integrate_ms: ti.elapsed().as_secs_f64() * 1e3,
            total_ms: t.elapsed().as_secs_f64() * 1e3,
            stage_ms: rec.stage_ms.clone(),
            peak_device_bytes: rec.peak_device_bytes,
            peak_breakdown: rec.peak_breakdown.clone(),
        });
        s.peak_device_bytes = s.peak_device_bytes.max(rec.peak_device_bytes);
        stream.since_fragment = 0;
        stream.last = Some(rec);
        Ok(index)
    }

    /// Every check of [`Self::add_frame`], before any state changes.
    fn check_frame(
        &self,
        index: usize,
        rgb: &[u8],
        (width, height): (u32, u32),
        pose: &[[f64; 4]; 4],
        k: &[[f32; 3]; 3],
    ) -> Result<()> {
        let bad = |field, reason: String| Error::BadFrame {
            frame: index,
            field,
            reason,
        };
        match self.camera {
            Some(((w0, h0), _)) if (w0, h0) != (width, height) => {
                return Err(bad(
                    "image size",
                    format!("{width}x{height} differs from the session's {w0}x{h0}"),
                ))
            }
            Some(_) => {}
            None => crate::frontend::check_size(height as usize, width as usize).map_err(|_| {
                bad(
                    "image size",
                    format!("{width}x{height}: width and height must be non-zero multiples of 32"),
                )
            })?,
        }
        let want = (width as usize)
            .checked_mul(height as usize)
            .and_then(|n| n.checked_mul(3));
        if want != Some(rgb.len()) {
            return Err(bad(
                "rgb",
                format!(
                    "has {} bytes, expected {} ({width}x{height} RGB8)",
                    rgb.len(),
                    want.map_or("too many".to_string(), |n| n.to_string())
                ),
            ));
        }
        if let Some(d) = scene::pose_defect(pose) {
            return Err(bad("pose", d.to_string()));
        }
        let k64 = k.map(|r| r.map(f64::from));
        if let Some(reason) = scene::intrinsics_defect(&k64, width, height) {
            return Err(bad("intrinsics", format!("are unusable: {reason}")));
        }
        if let Some((_, k0)) = &self.camera {
            let diff = (0..9)
                .map(|i| (k64[i / 3][i % 3] - f64::from(k0[i / 3][i % 3])).abs())
                .fold(0.0, f64::max);
            if diff > INTRINSICS_TOLERANCE_PX {
                return Err(bad(
                    "intrinsics",
                    format!(
                        "differ from frame 0's by {diff:.3} px (at most \
                         {INTRINSICS_TOLERANCE_PX} px: one camera matrix per session)"
                    ),
                ));
            }
        }
        Ok(())
    }

    /// Raises the source rule's horizon after frame `newest` (whose walk
    /// started at `walk_start`) and drops the colour of unpinned frames
    /// below it: the horizon leaves the padding's reach below both the
    /// newest frame and its walk, and at most `max_history` frames.
    fn forget_old(&mut self, newest: usize, walk_start: usize) {
        let reach = TupleBuilder::padding_reach();
        let len = newest + 1;
        let horizon = walk_start
            .min(len)
            .saturating_sub(reach)
            .max(len.saturating_sub(self.opts.max_history));
        let old = self.tuples.horizon();
        self.tuples.raise_horizon(horizon);
        for f in old..self.tuples.horizon() {
            if !self.pinned[f] {
                self.rgb[f] = None;
            }
        }
    }

    /// Runs the pipeline on the keyframes so far (see [`Self::flush_with`]).
    pub fn flush(&mut self) -> Result<&Reconstruction> {
        self.flush_with(&mut |_, _, _| {})
    }

    /// Whole mode: runs the three-level pipeline on the session's keyframes
    /// with their online sources and keeps the result (mesh, levels,
    /// stats). Streaming: runs the due fragment (keyframes added since the
    /// last one) and meshes the global TSDF; returns the last fragment's
    /// result. Frames may be added afterwards and flushed again. On error
    /// the previous result stays.
    ///
    /// The session's budget ([`SessionOptions::budget`]) holds meanwhile.
    pub fn flush_with(&mut self, progress: Progress<'_>) -> Result<&Reconstruction> {
        let ctx = self.ctx.clone();
        let _budget = ctx.memory_budget_scope(self.opts.budget());
        let default = self.default_budget();
        self.flush_in(progress).map_err(|e| name_budget(e, default))
    }

    fn flush_in(&mut self, progress: Progress<'_>) -> Result<&Reconstruction> {
        let t = Instant::now();
        let need = self.opts.keyframes.min_keyframes;
        let Some(((w, h), k)) = self.camera.filter(|_| self.keyframes.len() >= need) else {
            return Err(SceneError::TooFewKeyframes {
                found: self.keyframes.len(),
                needed: need,
                keyframes: self.keyframes.clone(),
            }
            .into());
        };
        if self.opts.fragments.is_some() {
            return self.flush_stream(t, progress);
        }
        let scene = Scene::from_poses(&self.opts.name, w, h, k, self.poses.clone())?;
        let opts = ReconstructOptions {
            keyframes: Some(self.keyframes.clone()),
            sources: Some(self.sources.clone()),
            max_tiles: self.opts.max_tiles,
            max_device_bytes: self.opts.budget(),
            ..Default::default()
        };
        let held = Held {
            rgb: &self.rgb,
            pending: None,
        };
        let rec = reconstruct_frames(&self.ctx, &self.model, &scene, &held, &opts, progress)?;
        Ok(self.keep(rec, t))
    }

    /// Streaming flush: the due fragment, then the global mesh.
    fn flush_stream(&mut self, t: Instant, progress: Progress<'_>) -> Result<&Reconstruction> {
        let enough = self.keyframes.len() >= 2;
        if enough && self.stream.as_ref().is_some_and(|s| s.since_fragment > 0) {
            self.run_fragment(progress)?;
        }
        if self.stream.is_none() {
            return Err(Error::invalid("flush", "no keyframe has run"));
        }
        self.global_mesh()?;
        self.stats.stage_ms = vec![("flush".into(), t.elapsed().as_secs_f64() * 1e3)];
        self.reconstruction()
            .ok_or_else(|| Error::invalid("flush", "no fragment has run"))
    }

    /// Keeps a whole run's result and its figures.
    fn keep(&mut self, rec: Reconstruction, t: Instant) -> &Reconstruction {
        let s = &mut self.stats;
        s.peak_device_bytes = s.peak_device_bytes.max(rec.peak_device_bytes);
        s.stage_ms = rec.stage_ms.clone();
        s.stage_ms
            .push(("flush".into(), t.elapsed().as_secs_f64() * 1e3));
        self.result.insert(rec)
    }

    /// The offline case of a session: runs `scene` from its files with
    /// `opts` (its keyframes and sources, or the offline rules' choice, on
    /// the scene's bounds: one fragment covering everything) and keeps the
    /// result as a flush does. Only on a whole-mode session without frames.
    pub fn offline(
        &mut self,
        scene: &Scene,
        opts: &ReconstructOptions,
        progress: Progress<'_>,
    ) -> Result<&Reconstruction> {
        if !self.poses.is_empty() || self.opts.fragments.is_some() {
            return Err(Error::invalid(
                "offline run",
                "needs a whole-mode session without frames",
            ));
        }
        let t = Instant::now();
        let rec = crate::pipeline::reconstruct(&self.ctx, &self.model, scene, opts, progress)?;
        self.stats.keyframes = rec.keyframes.len();
        Ok(self.keep(rec, t))
    }

    /// The mesh: the last flush's (whole mode) or the global TSDF's as of
    /// the last flush (streaming).
    pub fn mesh(&self) -> Option<&Mesh> {
        match &self.stream {
            Some(s) => s.mesh.as_ref(),
            None => self.result.as_ref().map(|r| &r.mesh),
        }
    }

    /// The last flush's whole result (whole mode), or the last fragment's.
    pub fn reconstruction(&self) -> Option<&Reconstruction> {
        match &self.stream {
            Some(s) => s.last.as_ref(),
            None => self.result.as_ref(),
        }
    }

    /// Streaming: the global TSDF.
    pub fn global_tsdf(&self) -> Option<&GpuTsdf> {
        self.stream.as_ref().map(|s| &s.global)
    }

    /// Streaming: the global TSDF's mesh now (only the regions changed
    /// since the last mesh are meshed again, [`GpuTsdf::mesh`]); it becomes
    /// [`Self::mesh`].
    pub fn global_mesh(&mut self) -> Result<&Mesh> {
        let stream = self
            .stream
            .as_mut()
            .ok_or_else(|| Error::invalid("global mesh", "the session is not streaming"))?;
        let mesh = stream.global.mesh()?;
        Ok(stream.mesh.insert(mesh))
    }

    /// Streaming: each keyframe's depth argmax, when
    /// [`SessionOptions::depth_argmax`] asks for them.
    pub fn depth_previews(&self) -> &BTreeMap<usize, DepthArgmax> {
        static EMPTY: BTreeMap<usize, DepthArgmax> = BTreeMap::new();
        self.stream.as_ref().map_or(&EMPTY, |s| &s.previews)
    }

    /// Streaming: the reports of the fragments so far.
    pub fn fragments(&self) -> &[FragmentReport] {
        self.stream.as_ref().map_or(&[], |s| &s.reports)
    }

    /// Keyframes so far (frame indices, ascending).
    pub fn keyframes(&self) -> &[usize] {
        &self.keyframes
    }

    /// The sources of each keyframe, in [`Self::keyframes`] order.
    pub fn sources(&self) -> &[[usize; NUM_SOURCES]] {
        &self.sources
    }

    /// Frames added so far.
    pub fn frame_count(&self) -> usize {
        self.poses.len()
    }

    /// The options the session was made with.
    pub fn options(&self) -> &SessionOptions {
        &self.opts
    }

    /// The device context the session runs on.
    pub fn context(&self) -> &Arc<Context> {
        &self.ctx
    }

    pub fn stats(&self) -> SessionStats {
        let held = self.rgb.iter().flatten();
        // Streaming, the front ends since the last fragment count too.
        let live_peak = match self.stream {
            Some(_) => self.ctx.memory_bytes().1,
            None => 0,
        };
        let stream = self.stream.as_ref();
        SessionStats {
            frames: self.poses.len(),
            keyframes: self.keyframes.len().max(self.stats.keyframes),
            held_frames: held.clone().count(),
            held_bytes: held.map(|v| v.len() as u64).sum(),
            peak_device_bytes: self.stats.peak_device_bytes.max(live_peak),
            encoded_frames: stream.map_or(0, |s| s.front.encoded_frames()),
            global_voxels: stream.map_or(0, |s| s.global.len()),
            global_bytes: stream.map_or(0, |s| s.global.device_bytes()),
            ..self.stats.clone()
        }
    }
}
