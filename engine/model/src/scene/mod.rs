//! Scene input and the host side of scene-level inference (docs/design.md §7, §2 poses).
//!
//! Pure host code, no Vulkan. The pieces, in pipeline order:
//!
//! 1. [`Scene::load`] reads a scene in one of three formats (detected from the
//!    path, or forced with [`LoadOptions::format`]) and validates it:
//!    * the native `scene.json` ([`json`], format `cvrecon-scene/1`, the
//!      fixtures' format: intrinsics, width/height, frames with colour/depth
//!      paths and `pose_cam_to_world`);
//!    * a ScanNet-style export folder ([`scannet`]: `color/*.jpg`,
//!      `pose/*.txt`, `intrinsic/intrinsic_color.txt`, optional `depth/*.png`);
//!    * an ARKit capture made with ios_logger ([`arkit`]: `ARposes.txt`,
//!      `Frames.txt`, and the video frames extracted to `frames/` or `images/`),
//!      read the way NeuralRecon's and SimpleRecon's preprocessing reads it.
//!
//!    Validation rejects, with a [`SceneError`] that names the frame (index and
//!    path): missing or undecodable frames, mixed image sizes, sizes that are
//!    not multiples of 32 (use [`LoadOptions::resize`], bilinear, intrinsics
//!    scaled), NaN or non-rigid poses ([`POSE_TOLERANCE`]), intrinsics that do
//!    not fit the image, and scenes with fewer than 2 frames.
//! 2. [`Scene::load_rgb`] decodes one colour frame to RGB8 (HWC, resized if
//!    requested); normalisation (§0.3) is left to the GPU.
//! 3. [`SourceTuples::generate`] builds the 7-source tuple of every frame with
//!    SimpleRecon's "dense" DeepVideoMVS rule (§7.6), including its quirks and,
//!    by default, its CPython-`random` padding, so the case-a tuples come out
//!    exactly as in the goldens; [`SourceTuples::from_lists`] takes tuples
//!    from the caller instead.
//! 4. [`select_keyframes`]: the 15°/0.1 m redundancy filter, then only frames
//!    with a tuple (§7.4); or the caller's list. A live session applies both
//!    rules frame by frame ([`is_new_view`], [`TupleBuilder`]) and builds its
//!    scene from the poses it holds ([`Scene::from_poses`], colour from a
//!    [`FrameSource`]).
//! 5. [`SceneGrid::new`]: scene bounds from the 4 m frustum corners (float64,
//!    origin not snapped), tiles of 24×24×12 coarse voxels of the model's
//!    coarse voxel size (§7.2, §7.3);
//!    [`coarse_voxels`] enumerates the dense coarse grid in the reference's
//!    tile-major order with the exact float positions.
//! 6. [`keyframe_params`]: per-keyframe pose data for the cost volume and the
//!    per-level projections, as one `#[repr(C)]` [`KeyframeParams`] block.
//!
//! Frame indices everywhere are positions in [`Scene::frames`] (for the
//! fixtures: the scene.json frame index, as in golden `keyframes`/`sources`).
//!
//! Numerics follow the reference: it holds poses and K in float32, so every
//! computation that must match it bit for bit first rounds them to f32
//! ([`Frame::pose_f32`]); the stored [`Frame::pose`] keeps the file's f64.

pub mod arkit;
mod error;
pub mod grid;
pub mod json;
pub mod keyframes;
pub mod poses;
mod pyrandom;
pub mod scannet;
#[cfg(test)]
mod tests;

pub use error::{FrameRef, SceneError};
pub use grid::{coarse_voxels, SceneGrid};
pub use keyframes::{
    is_new_view, remove_redundant, select_keyframes, select_sources, KeyframeOptions, PushedTuple,
    SourceOptions, SourcePadding, SourceTuple, SourceTuples, TupleBuilder,
};
pub use poses::{keyframe_params, KeyframeParams};

use std::path::{Path, PathBuf};

/// Result alias of this module.
pub type SceneResult<T> = std::result::Result<T, SceneError>;

/// Tolerance of the rigidity checks on every pose: max |RᵀR − I| (per
/// element) and |det R − 1| must not exceed it, and the last row must be
/// `0 0 0 1` within [`LAST_ROW_TOLERANCE`]. Poses written with 6 decimals
/// (ScanNet) are off by ~1e-6; a rotation scaled by 1 % is off by 2e-2.
pub const POSE_TOLERANCE: f64 = 1e-3;

/// Tolerance on the last pose row `0 0 0 1`.
pub const LAST_ROW_TOLERANCE: f64 = 1e-6;

/// Image width and height must be multiples of this (the 2D networks
/// downsample by 32).
pub const SIZE_MULTIPLE: u32 = 32;

/// The input formats [`Scene::load`] understands.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum SceneFormat {
    /// `scene.json` (`cvrecon-scene/1`).
    Json,
    /// ScanNet-style export folder.
    ScanNet,
    /// ios_logger ARKit capture.
    IosLogger,
    /// Frames handed over by the caller ([`Scene::from_poses`]): poses only,
    /// no files; the colour comes from a [`FrameSource`] of the caller's.
    InMemory,
}

/// Options of [`Scene::load`].
#[derive(Clone, Debug)]
pub struct LoadOptions {
    /// Resample every colour frame to (width, height) at load, bilinear
    /// (triangle filter, which also antialiases when shrinking), and scale
    /// the intrinsics: rows 0 and 1 of K by width/W and height/H (plain
    /// scaling, no half-pixel shift, the convention of §0.3 and of
    /// NeuralRecon/SimpleRecon).
    pub resize: Option<(u32, u32)>,
    /// Force a format instead of detecting it.
    pub format: Option<SceneFormat>,
    /// Drop frames whose pose is not finite (ScanNet marks lost tracking with
    /// `-inf`; the reference drops them in preprocessing) instead of failing.
    /// Frame indices then count the kept frames only.
    pub drop_nonfinite_poses: bool,
    /// ios_logger: the resolution the intrinsics in `Frames.txt` refer to
    /// (the video's, 1920×1440 on the devices ios_logger supports).
    /// Intrinsics are scaled from it to the extracted frames' size.
    pub arkit_video_size: (u32, u32),
}

impl Default for LoadOptions {
    fn default() -> Self {
        LoadOptions {
            resize: None,
            format: None,
            drop_nonfinite_poses: false,
            arkit_video_size: (1920, 1440),
        }
    }
}

/// One posed colour frame.
#[derive(Clone, Debug)]
pub struct Frame {
    /// Position in [`Scene::frames`].
    pub index: usize,
    /// The frame's id in its source (file stem, or the scene.json index).
    pub id: String,
    pub color_path: PathBuf,
    pub depth_path: Option<PathBuf>,
    /// Camera-to-world, row-major, OpenCV camera (x right, y down, z forward),
    /// as read (f64).
    pub pose: [[f64; 4]; 4],
}

impl Frame {
    /// The pose rounded to f32 and widened back, as the reference holds it.
    pub fn pose_f32(&self) -> [[f64; 4]; 4] {
        let mut p = self.pose;
        for row in p.iter_mut() {
            for v in row.iter_mut() {
                *v = f64::from(*v as f32);
            }
        }
        p
    }

    fn frame_ref(&self) -> FrameRef {
        FrameRef {
            index: self.index,
            path: self.color_path.clone(),
        }
    }
}

/// A loaded, validated scene.
#[derive(Clone, Debug)]
pub struct Scene {
    pub name: String,
    /// The scene file or folder it was loaded from.
    pub root: PathBuf,
    pub format: SceneFormat,
    /// Image size the engine sees (after [`LoadOptions::resize`]).
    pub width: u32,
    pub height: u32,
    /// Size of the colour files on disk.
    pub source_size: (u32, u32),
    /// 3×3 pinhole intrinsics for `width`×`height`, row-major, f32 as the
    /// reference holds them.
    pub intrinsics: [[f32; 3]; 3],
    /// Depth PNG units per metre, where the format states it.
    pub depth_scale: Option<f32>,
    pub frames: Vec<Frame>,
}

/// What a format reader hands to validation: frames in order, intrinsics at
/// the source size, and the declared size if the format has one.
pub(crate) struct RawScene {
    pub name: String,
    pub format: SceneFormat,
    pub declared_size: Option<(u32, u32)>,
    /// Intrinsics at the source image size (f64 as read).
    pub intrinsics: [[f64; 3]; 3],
    pub depth_scale: Option<f32>,
    pub frames: Vec<RawFrame>,
}

pub(crate) struct RawFrame {
    pub id: String,
    pub color_path: PathBuf,
    pub depth_path: Option<PathBuf>,
    pub pose: [[f64; 4]; 4],
    /// Where the pose came from, for error messages.
    pub pose_source: String,
}

impl Scene {
    /// Loads and validates a scene: a `scene.json` file (or a folder holding
    /// one), a ScanNet export folder or an ios_logger capture folder.
    pub fn load(path: &Path, opts: &LoadOptions) -> SceneResult<Scene> {
        let format = match opts.format {
            Some(f) => f,
            None => detect_format(path)?,
        };
        let raw = match format {
            SceneFormat::Json => {
                let file = if path.is_dir() {
                    path.join("scene.json")
                } else {
                    path.to_path_buf()
                };
                json::read(&file)?
            }
            SceneFormat::ScanNet => scannet::read(path)?,
            SceneFormat::IosLogger => arkit::read(path, opts)?,
            SceneFormat::InMemory => {
                return Err(SceneError::NotAScene {
                    path: path.to_path_buf(),
                    reason: "an in-memory scene is built with Scene::from_poses, not loaded".into(),
                })
            }
        };
        validate(path, raw, opts)
    }

    /// A scene of frames held by the caller (a live session): `poses[i]` is
    /// frame i's camera-to-world pose, all frames are `width`×`height` with
    /// intrinsics `k`. Validated like a loaded scene (size, K, rigid poses);
    /// frames have no files, so their colour comes from a [`FrameSource`].
    pub fn from_poses(
        name: &str,
        width: u32,
        height: u32,
        k: [[f32; 3]; 3],
        poses: Vec<[[f64; 4]; 4]>,
    ) -> SceneResult<Scene> {
        let frames: Vec<Frame> = poses
            .into_iter()
            .enumerate()
            .map(|(index, pose)| Frame {
                index,
                id: index.to_string(),
                color_path: PathBuf::new(),
                depth_path: None,
                pose,
            })
            .collect();
        for f in &frames {
            check_pose(&f.pose, &f.frame_ref(), "the caller")?;
        }
        if width % SIZE_MULTIPLE != 0 || height % SIZE_MULTIPLE != 0 || width == 0 || height == 0 {
            return Err(SceneError::SizeNotMultiple {
                frame: FrameRef {
                    index: 0,
                    path: PathBuf::new(),
                },
                width,
                height,
                multiple: SIZE_MULTIPLE,
            });
        }
        check_intrinsics(&k.map(|r| r.map(f64::from)), width, height, None)?;
        Ok(Scene {
            name: name.to_string(),
            root: PathBuf::new(),
            format: SceneFormat::InMemory,
            width,
            height,
            source_size: (width, height),
            intrinsics: k,
            depth_scale: None,
            frames,
        })
    }

    /// Number of frames.
    pub fn len(&self) -> usize {
        self.frames.len()
    }

    pub fn is_empty(&self) -> bool {
        self.frames.is_empty()
    }

    /// The frame at `index`, or [`SceneError::FrameIndex`].
    pub fn frame(&self, index: usize) -> SceneResult<&Frame> {
        self.frames.get(index).ok_or(SceneError::FrameIndex {
            index,
            count: self.frames.len(),
        })
    }

    /// Intrinsics as f64 (the f32 values widened).
    pub fn intrinsics_f64(&self) -> [[f64; 3]; 3] {
        let k = &self.intrinsics;
        let mut out = [[0.0; 3]; 3];
        for r in 0..3 {
            for c in 0..3 {
                out[r][c] = f64::from(k[r][c]);
            }
        }
        out
    }

    /// Decodes colour frame `index` to RGB8, row-major `[height][width][3]`,
    /// resampled to `width`×`height` if the scene was loaded with a resize.
    pub fn load_rgb(&self, index: usize) -> SceneResult<Vec<u8>> {
        let frame = self.frame(index)?;
        let fr = frame.frame_ref();
        if !frame.color_path.is_file() {
            return Err(SceneError::MissingFrame { frame: fr });
        }
        let img = image::ImageReader::open(&frame.color_path)
            .map_err(|e| SceneError::UnreadableFrame {
                frame: fr.clone(),
                reason: e.to_string(),
            })?
            .with_guessed_format()
            .map_err(|e| SceneError::UnreadableFrame {
                frame: fr.clone(),
                reason: e.to_string(),
            })?
            .decode()
            .map_err(|e| SceneError::UnreadableFrame {
                frame: fr.clone(),
                reason: e.to_string(),
            })?
            .to_rgb8();
        let found = img.dimensions();
        if found != self.source_size {
            return Err(SceneError::SizeMismatch {
                frame: fr,
                expected: self.source_size,
                found,
            });
        }
        let img = if found != (self.width, self.height) {
            image::imageops::resize(
                &img,
                self.width,
                self.height,
                image::imageops::FilterType::Triangle,
            )
        } else {
            img
        };
        Ok(img.into_raw())
    }
}

/// Where the pipeline gets a frame's colour: RGB8, row-major
/// `[height][width][3]`. A [`Scene`] decodes its files ([`Scene::load_rgb`]);
/// a live session hands over the bytes it holds.
pub trait FrameSource {
    fn rgb(&self, index: usize) -> SceneResult<std::borrow::Cow<'_, [u8]>>;
}

impl FrameSource for Scene {
    fn rgb(&self, index: usize) -> SceneResult<std::borrow::Cow<'_, [u8]>> {
        self.load_rgb(index).map(std::borrow::Cow::Owned)
    }
}

/// Picks the format of `path` from what it contains.
pub fn detect_format(path: &Path) -> SceneResult<SceneFormat> {
    if path.is_file() {
        if path
            .extension()
            .is_some_and(|e| e.eq_ignore_ascii_case("json"))
        {
            return Ok(SceneFormat::Json);
        }
        return Err(SceneError::NotAScene {
            path: path.to_path_buf(),
            reason: "a scene file must be a .json (cvrecon-scene/1); other formats are folders"
                .into(),
        });
    }
    if !path.is_dir() {
        return Err(SceneError::NotAScene {
            path: path.to_path_buf(),
            reason: "no such file or folder".into(),
        });
    }
    if path.join("scene.json").is_file() {
        return Ok(SceneFormat::Json);
    }
    if path.join("ARposes.txt").is_file() && path.join("Frames.txt").is_file() {
        return Ok(SceneFormat::IosLogger);
    }
    if path.join("color").is_dir() && path.join("pose").is_dir() {
        return Ok(SceneFormat::ScanNet);
    }
    Err(SceneError::NotAScene {
        path: path.to_path_buf(),
        reason: "found neither scene.json, nor ARposes.txt + Frames.txt (ios_logger), \
                 nor color/ + pose/ (ScanNet export)"
            .into(),
    })
}

/// Reads an image header and returns its size.
fn image_size(fr: &FrameRef) -> SceneResult<(u32, u32)> {
    let unreadable = |reason: String| SceneError::UnreadableFrame {
        frame: fr.clone(),
        reason,
    };
    image::ImageReader::open(&fr.path)
        .map_err(|e| unreadable(e.to_string()))?
        .with_guessed_format()
        .map_err(|e| unreadable(e.to_string()))?
        .into_dimensions()
        .map_err(|e| unreadable(e.to_string()))
}

/// What is wrong with a pose ([`pose_defect`]); the scene errors and the
/// engine's per-frame errors are made from it.
#[derive(Clone, Debug, PartialEq)]
pub enum PoseDefect {
    /// A NaN or infinite entry.
    NonFinite { row: usize, col: usize, value: f64 },
    /// A rigidity check failed: `check` is `R^T R = I` (rotation not
    /// orthonormal), `det R = +1` or `last row = 0 0 0 1`.
    NonRigid {
        check: &'static str,
        error: f64,
        tolerance: f64,
    },
}

impl std::fmt::Display for PoseDefect {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        match self {
            PoseDefect::NonFinite { row, col, value } => {
                write!(
                    f,
                    "has a non-finite entry at row {row}, column {col} ({value})"
                )
            }
            PoseDefect::NonRigid {
                check,
                error,
                tolerance,
            } => write!(
                f,
                "is not rigid: {check} is off by {error:.3e} (tolerance {tolerance:.0e})"
            ),
        }
    }
}

/// Checks a camera-to-world pose: finite, rotation orthonormal with det +1,
/// last row 0 0 0 1 (tolerances [`POSE_TOLERANCE`], [`LAST_ROW_TOLERANCE`]).
pub fn pose_defect(pose: &[[f64; 4]; 4]) -> Option<PoseDefect> {
    for (row, r) in pose.iter().enumerate() {
        for (col, &value) in r.iter().enumerate() {
            if !value.is_finite() {
                return Some(PoseDefect::NonFinite { row, col, value });
            }
        }
    }
    let rigid = |check: &'static str, error: f64, tolerance: f64| {
        Some(PoseDefect::NonRigid {
            check,
            error,
            tolerance,
        })
    };
    let last = [0.0, 0.0, 0.0, 1.0];
    let last_err = (0..4)
        .map(|c| (pose[3][c] - last[c]).abs())
        .fold(0.0, f64::max);
    if last_err > LAST_ROW_TOLERANCE {
        return rigid("last row = 0 0 0 1", last_err, LAST_ROW_TOLERANCE);
    }
    let mut ortho = 0.0f64;
    for i in 0..3 {
        for j in 0..3 {
            let dot: f64 = (0..3).map(|k| pose[k][i] * pose[k][j]).sum();
            let want = if i == j { 1.0 } else { 0.0 };
            ortho = ortho.max((dot - want).abs());
        }
    }
    if ortho > POSE_TOLERANCE {
        return rigid("R^T R = I", ortho, POSE_TOLERANCE);
    }
    let m = pose;
    let det = m[0][0] * (m[1][1] * m[2][2] - m[1][2] * m[2][1])
        - m[0][1] * (m[1][0] * m[2][2] - m[1][2] * m[2][0])
        + m[0][2] * (m[1][0] * m[2][1] - m[1][1] * m[2][0]);
    if (det - 1.0).abs() > POSE_TOLERANCE {
        return rigid("det R = +1", (det - 1.0).abs(), POSE_TOLERANCE);
    }
    None
}

/// Checks a pose (see [`pose_defect`]); the error names the frame.
pub(crate) fn check_pose(pose: &[[f64; 4]; 4], fr: &FrameRef, source: &str) -> SceneResult<()> {
    match pose_defect(pose) {
        None => Ok(()),
        Some(PoseDefect::NonFinite { row, col, value }) => Err(SceneError::NonFinitePose {
            frame: fr.clone(),
            source_desc: source.to_string(),
            row,
            col,
            value,
        }),
        Some(PoseDefect::NonRigid {
            check,
            error,
            tolerance,
        }) => Err(SceneError::NonRigidPose {
            frame: fr.clone(),
            source_desc: source.to_string(),
            check,
            error,
            tolerance,
        }),
    }
}

/// Checks that `k` is a pinhole camera matrix `[[fx, s, cx], [0, fy, cy],
/// [0, 0, 1]]` with positive focal lengths and the principal point inside a
/// `width`×`height` image; returns what is wrong.
pub fn intrinsics_defect(k: &[[f64; 3]; 3], width: u32, height: u32) -> Option<&'static str> {
    let (fx, fy, cx, cy) = (k[0][0], k[1][1], k[0][2], k[1][2]);
    let bad = Some;
    if k.iter().flatten().any(|v| !v.is_finite()) {
        return bad("non-finite entry");
    }
    if k[1][0] != 0.0 || k[2][0] != 0.0 || k[2][1] != 0.0 || k[2][2] != 1.0 {
        return bad("not of the form [[fx, s, cx], [0, fy, cy], [0, 0, 1]]");
    }
    if fx <= 0.0 || fy <= 0.0 {
        return bad("focal lengths must be positive");
    }
    if !(0.0..=f64::from(width)).contains(&cx) || !(0.0..=f64::from(height)).contains(&cy) {
        return bad("principal point lies outside the image");
    }
    None
}

/// Checks `k` against the image size (see [`intrinsics_defect`]).
pub(crate) fn check_intrinsics(
    k: &[[f64; 3]; 3],
    width: u32,
    height: u32,
    frame: Option<FrameRef>,
) -> SceneResult<()> {
    match intrinsics_defect(k, width, height) {
        None => Ok(()),
        Some(reason) => Err(SceneError::InvalidIntrinsics {
            frame,
            fx: k[0][0],
            fy: k[1][1],
            cx: k[0][2],
            cy: k[1][2],
            width,
            height,
            reason: reason.to_string(),
        }),
    }
}

/// Scales rows 0 and 1 of K by (sx, sy).
pub(crate) fn scale_intrinsics(k: &[[f64; 3]; 3], sx: f64, sy: f64) -> [[f64; 3]; 3] {
    let mut out = *k;
    for v in out[0].iter_mut() {
        *v *= sx;
    }
    for v in out[1].iter_mut() {
        *v *= sy;
    }
    out
}

fn validate(path: &Path, raw: RawScene, opts: &LoadOptions) -> SceneResult<Scene> {
    let mut frames = Vec::with_capacity(raw.frames.len());
    for rf in raw.frames {
        let fr = FrameRef {
            index: frames.len(),
            path: rf.color_path.clone(),
        };
        if opts.drop_nonfinite_poses && rf.pose.iter().flatten().any(|v| !v.is_finite()) {
            continue;
        }
        check_pose(&rf.pose, &fr, &rf.pose_source)?;
        frames.push(Frame {
            index: fr.index,
            id: rf.id,
            color_path: rf.color_path,
            depth_path: rf.depth_path,
            pose: rf.pose,
        });
    }
    if frames.len() < 2 {
        return Err(SceneError::TooFewFrames {
            path: path.to_path_buf(),
            found: frames.len(),
            needed: 2,
        });
    }
    // Image sizes: every file must exist, decode its header and match the first.
    let mut source_size = None;
    for f in &frames {
        let fr = f.frame_ref();
        if !f.color_path.is_file() {
            return Err(SceneError::MissingFrame { frame: fr });
        }
        let size = image_size(&fr)?;
        let expected = *source_size.get_or_insert(raw.declared_size.unwrap_or(size));
        if size != expected {
            return Err(SceneError::SizeMismatch {
                frame: fr,
                expected,
                found: size,
            });
        }
    }
    let (sw, sh) = source_size.unwrap_or((0, 0));
    let (width, height) = match opts.resize {
        Some((w, h)) => {
            if w == 0 || h == 0 {
                return Err(SceneError::InvalidResize {
                    width: w,
                    height: h,
                    reason: "width and height must be positive".into(),
                });
            }
            (w, h)
        }
        None => (sw, sh),
    };
    if width % SIZE_MULTIPLE != 0 || height % SIZE_MULTIPLE != 0 {
        return Err(SceneError::SizeNotMultiple {
            frame: frames[0].frame_ref(),
            width,
            height,
            multiple: SIZE_MULTIPLE,
        });
    }
    check_intrinsics(&raw.intrinsics, sw, sh, None)?;
    let k = scale_intrinsics(
        &raw.intrinsics,
        f64::from(width) / f64::from(sw),
        f64::from(height) / f64::from(sh),
    );
    let mut intrinsics = [[0.0f32; 3]; 3];
    for r in 0..3 {
        for c in 0..3 {
            intrinsics[r][c] = k[r][c] as f32;
        }
    }
    Ok(Scene {
        name: raw.name,
        root: path.to_path_buf(),
        format: raw.format,
        width,
        height,
        source_size: (sw, sh),
        intrinsics,
        depth_scale: raw.depth_scale,
        frames,
    })
}

/// Sorts file names by the number in their stem (`frame_12` before
/// `frame_100`), falling back to the name; used by the folder formats.
pub(crate) fn numeric_sort(paths: &mut [PathBuf]) {
    fn key(p: &Path) -> (Option<u64>, String) {
        let stem = p
            .file_stem()
            .map(|s| s.to_string_lossy().into_owned())
            .unwrap_or_default();
        let digits: String = stem.chars().filter(|c| c.is_ascii_digit()).collect();
        (digits.parse().ok(), stem)
    }
    paths.sort_by_key(|p| key(p));
}

/// Lists the image files (png/jpg/jpeg) of a folder.
pub(crate) fn list_images(dir: &Path) -> SceneResult<Vec<PathBuf>> {
    let rd = std::fs::read_dir(dir).map_err(|e| SceneError::io(dir, e))?;
    let mut out = Vec::new();
    for entry in rd {
        let entry = entry.map_err(|e| SceneError::io(dir, e))?;
        let p = entry.path();
        let is_img = p
            .extension()
            .map(|e| {
                let e = e.to_string_lossy().to_ascii_lowercase();
                e == "png" || e == "jpg" || e == "jpeg"
            })
            .unwrap_or(false);
        if is_img && p.is_file() {
            out.push(p);
        }
    }
    numeric_sort(&mut out);
    Ok(out)
}

/// Reads a whitespace-separated matrix of `rows`×`cols` numbers from a text
/// file (ScanNet pose and intrinsic files). Extra rows are an error; values
/// like `-inf`/`nan` parse as non-finite floats.
pub(crate) fn read_matrix<const R: usize, const C: usize>(
    path: &Path,
) -> SceneResult<[[f64; C]; R]> {
    let text = std::fs::read_to_string(path).map_err(|e| SceneError::io(path, e))?;
    let mut out = [[0.0; C]; R];
    let mut r = 0;
    for (ln, line) in text.lines().enumerate() {
        let vals: Vec<&str> = line
            .split(|c: char| c.is_whitespace() || c == ',')
            .filter(|s| !s.is_empty())
            .collect();
        if vals.is_empty() {
            continue;
        }
        if r >= R {
            return Err(SceneError::parse(
                path,
                Some(ln + 1),
                format!("expected {R} rows"),
            ));
        }
        if vals.len() != C {
            return Err(SceneError::parse(
                path,
                Some(ln + 1),
                format!("expected {C} numbers, found {}", vals.len()),
            ));
        }
        for (c, v) in vals.iter().enumerate() {
            out[r][c] = parse_f64(v).ok_or_else(|| {
                SceneError::parse(path, Some(ln + 1), format!("`{v}` is not a number"))
            })?;
        }
        r += 1;
    }
    if r != R {
        return Err(SceneError::parse(
            path,
            None,
            format!("expected {R} rows of {C} numbers, found {r} rows"),
        ));
    }
    Ok(out)
}

/// Parses a float, accepting `inf`, `-inf`, `nan` in any case.
pub(crate) fn parse_f64(s: &str) -> Option<f64> {
    s.trim()
        .parse::<f64>()
        .ok()
        .or_else(|| match s.trim().to_ascii_lowercase().as_str() {
            "inf" | "+inf" | "infinity" => Some(f64::INFINITY),
            "-inf" | "-infinity" => Some(f64::NEG_INFINITY),
            "nan" | "-nan" => Some(f64::NAN),
            _ => None,
        })
}

#[cfg(test)]
pub(crate) mod testutil {
    //! Small synthetic scenes written to the temp dir for the tests.

    use std::path::Path;

    /// A fresh, empty temp folder for one test, removed when dropped.
    pub fn temp_dir(name: &str) -> tempfile::TempDir {
        tempfile::Builder::new()
            .prefix(&format!("cvrecon-scene-test-{name}-"))
            .tempdir()
            .unwrap_or_else(|e| panic!("create a temp folder: {e}"))
    }

    /// Writes a w×h RGB PNG with a simple pattern.
    pub fn write_png(path: &Path, w: u32, h: u32, seed: u8) {
        if let Some(p) = path.parent() {
            std::fs::create_dir_all(p).unwrap_or_else(|e| panic!("{e}"));
        }
        let img = image::RgbImage::from_fn(w, h, |x, y| {
            image::Rgb([
                (x as u8).wrapping_mul(3).wrapping_add(seed),
                (y as u8).wrapping_mul(5),
                seed,
            ])
        });
        img.save(path)
            .unwrap_or_else(|e| panic!("save {}: {e}", path.display()));
    }

    /// A camera-to-world pose looking along +y from `t`, rotated by `yaw` deg about z.
    pub fn pose(t: [f64; 3], yaw_deg: f64) -> [[f64; 4]; 4] {
        let (s, c) = yaw_deg.to_radians().sin_cos();
        // Base: camera x → world x, camera y (down) → world -z, camera z → world y.
        let base = [[1.0, 0.0, 0.0], [0.0, 0.0, 1.0], [0.0, -1.0, 0.0]];
        let rz = [[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]];
        let mut p = [[0.0; 4]; 4];
        for r in 0..3 {
            for col in 0..3 {
                p[r][col] = (0..3).map(|k| rz[r][k] * base[k][col]).sum();
            }
            p[r][3] = t[r];
        }
        p[3][3] = 1.0;
        p
    }
}
