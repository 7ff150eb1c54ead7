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
//! Frames are held in memory: every pose (for the scene bounds), and the
//! colour of keyframes, of their sources and of the recent frames that a
//! later keyframe may still take as a source; older colour is dropped (see
//! [`SessionOptions::max_history`]).

use crate::error::{Error, Result};
use crate::mesh::Mesh;
use crate::model::HostModel;
use crate::pipeline::{reconstruct_frames, Progress, ReconstructOptions, Reconstruction};
use crate::scene::keyframes::NUM_SOURCES;
use crate::scene::{
    self, FrameRef, FrameSource, KeyframeOptions, Scene, SceneError, SceneResult, SourceOptions,
    TupleBuilder,
};
use crate::vk::Context;
use std::borrow::Cow;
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
    /// Device-memory budget of a flush ([`ReconstructOptions::max_device_bytes`]).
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
        }
    }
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
    /// Time spent in `add_frame` (validation and the online rules), ms.
    pub add_frame_ms: f64,
}

/// The colour held for each frame (`None`: dropped).
struct Held<'a>(&'a [Option<Vec<u8>>]);

impl FrameSource for Held<'_> {
    fn rgb(&self, index: usize) -> SceneResult<Cow<'_, [u8]>> {
        match self.0.get(index) {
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
            stats: SessionStats::default(),
        })
    }

    /// Adds the next frame: `rgb` is RGB8, row-major, `width`×`height`×3
    /// bytes; the pose is camera-to-world (row-major, metres, OpenCV
    /// camera); `intrinsics` is K for this image size. A rejected frame
    /// ([`Error::BadFrame`], naming the field) changes nothing.
    pub fn add_frame(
        &mut self,
        rgb: &[u8],
        width: u32,
        height: u32,
        pose_cam_to_world: [[f32; 4]; 4],
        intrinsics: [[f32; 3]; 3],
    ) -> Result<FrameEvent> {
        let t = Instant::now();
        let index = self.poses.len();
        let pose = pose_cam_to_world.map(|r| r.map(f64::from));
        self.check_frame(index, rgb, (width, height), &pose, &intrinsics)?;
        // Accepted: from here on nothing fails.
        if self.camera.is_none() {
            self.camera = Some(((width, height), intrinsics));
        }
        self.poses.push(pose);
        self.rgb.push(Some(rgb.to_vec()));
        self.pinned.push(false);
        let ko = &self.opts.keyframes;
        let new_view = self.last_view.is_none_or(|last| {
            let l32 = self.poses[last].map(|r| r.map(|v| v as f32));
            scene::is_new_view(&l32, &pose_cam_to_world, ko.rmin_deg, ko.tmin)
        });
        let pushed = self.tuples.push(&pose);
        self.stats.truncated_walks += usize::from(pushed.truncated);
        let sources = pushed.tuple.filter(|_| new_view).map(|t| t.sources);
        if new_view {
            self.last_view = Some(index);
        }
        if let Some(s) = sources {
            self.keyframes.push(index);
            self.sources.push(s);
            for f in std::iter::once(index).chain(s) {
                self.pinned[f] = true;
            }
        }
        self.forget_old(index, pushed.walk_start);
        self.stats.add_frame_ms += t.elapsed().as_secs_f64() * 1e3;
        Ok(FrameEvent {
            index,
            new_view,
            keyframe: sources.is_some(),
            sources,
            keyframes: self.keyframes.len(),
        })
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

    /// Runs the three-level pipeline on the session's keyframes with their
    /// online sources and keeps the result (mesh, levels, stats). Frames
    /// may be added afterwards and flushed again (the whole run repeats).
    /// On error the previous result stays.
    pub fn flush_with(&mut self, progress: Progress<'_>) -> Result<&Reconstruction> {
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
        let scene = Scene::from_poses(&self.opts.name, w, h, k, self.poses.clone())?;
        let opts = ReconstructOptions {
            keyframes: Some(self.keyframes.clone()),
            sources: Some(self.sources.clone()),
            max_tiles: self.opts.max_tiles,
            max_device_bytes: self.opts.max_device_bytes,
            ..Default::default()
        };
        let held = Held(&self.rgb);
        let rec = reconstruct_frames(&self.ctx, &self.model, &scene, &held, &opts, progress)?;
        let s = &mut self.stats;
        s.peak_device_bytes = s.peak_device_bytes.max(rec.peak_device_bytes);
        s.stage_ms = rec.stage_ms.clone();
        s.stage_ms
            .push(("flush".into(), t.elapsed().as_secs_f64() * 1e3));
        Ok(self.result.insert(rec))
    }

    /// The last flush's mesh.
    pub fn mesh(&self) -> Option<&Mesh> {
        self.result.as_ref().map(|r| &r.mesh)
    }

    /// The last flush's whole result.
    pub fn reconstruction(&self) -> Option<&Reconstruction> {
        self.result.as_ref()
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

    /// The device context the session runs on.
    pub fn context(&self) -> &Arc<Context> {
        &self.ctx
    }

    pub fn stats(&self) -> SessionStats {
        let held = self.rgb.iter().flatten();
        SessionStats {
            frames: self.poses.len(),
            keyframes: self.keyframes.len(),
            held_frames: held.clone().count(),
            held_bytes: held.map(|v| v.len() as u64).sum(),
            ..self.stats.clone()
        }
    }
}
