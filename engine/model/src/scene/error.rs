//! [`SceneError`]: everything that can go wrong reading and validating a scene.
//!
//! Every variant that concerns one frame carries a [`FrameRef`] (its index in
//! [`Scene::frames`](super::Scene::frames) and the file that identifies it),
//! so a CLI can print the error as one self-explanatory line.

use std::fmt;
use std::path::PathBuf;

/// Which frame an error is about: its index in the scene's frame list and the
/// file at fault (the colour image unless the variant says otherwise).
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct FrameRef {
    pub index: usize,
    pub path: PathBuf,
}

impl fmt::Display for FrameRef {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self.path.as_os_str().is_empty() {
            // in-memory frames have no file
            true => write!(f, "frame {}", self.index),
            false => write!(f, "frame {} (`{}`)", self.index, self.path.display()),
        }
    }
}

/// An error of the scene layer (input formats, validation, keyframe and
/// source selection).
#[derive(Debug, thiserror::Error)]
pub enum SceneError {
    /// A file or folder could not be read.
    #[error("I/O on `{}`: {source}", path.display())]
    Io {
        path: PathBuf,
        #[source]
        source: std::io::Error,
    },

    /// The path is not a scene in any supported format.
    #[error("`{}` is not a scene: {reason}", path.display())]
    NotAScene { path: PathBuf, reason: String },

    /// A scene, pose or intrinsics file has a syntax or content error.
    #[error("`{}`{}: {reason}", path.display(), line.map(|l| format!(" line {l}")).unwrap_or_default())]
    Parse {
        path: PathBuf,
        /// 1-based line number, where the format is line-oriented.
        line: Option<usize>,
        reason: String,
    },

    /// A file that a frame needs (colour image, pose file) does not exist.
    #[error("{frame}: file is missing")]
    MissingFrame { frame: FrameRef },

    /// A frame's image exists but cannot be decoded.
    #[error("{frame}: cannot read image: {reason}")]
    UnreadableFrame { frame: FrameRef, reason: String },

    /// An ios_logger capture whose video has not been extracted to images.
    #[error(
        "`{}`: the frames are only in the video; extract them first, e.g. \
         `ffmpeg -i {} -start_number 0 {}/%05d.png`",
        video.display(), video.display(), frames_dir.display()
    )]
    VideoNotExtracted { video: PathBuf, frames_dir: PathBuf },

    /// Two listings that must match one to one do not (e.g. extracted video
    /// frames against Frames.txt rows).
    #[error("{what}: expected {expected}, found {found}")]
    FrameCountMismatch {
        what: String,
        expected: usize,
        found: usize,
    },

    /// A frame's image size differs from the scene's (mixed sizes, or a size
    /// other than the one scene.json declares).
    #[error(
        "{frame}: image is {}x{}, but the scene's frames are {}x{} (all frames must have one size)",
        found.0, found.1, expected.0, expected.1
    )]
    SizeMismatch {
        frame: FrameRef,
        expected: (u32, u32),
        found: (u32, u32),
    },

    /// The (possibly resized) image size is not a multiple of what the
    /// network needs.
    #[error(
        "{frame}: image size {width}x{height} is not a multiple of {multiple}; \
         resample it with `--resize WxH` (e.g. 640x480; `LoadOptions::resize` in the API)"
    )]
    SizeNotMultiple {
        frame: FrameRef,
        width: u32,
        height: u32,
        multiple: u32,
    },

    /// The requested resize target is unusable.
    #[error("resize to {width}x{height}: {reason}")]
    InvalidResize {
        width: u32,
        height: u32,
        reason: String,
    },

    /// A pose has a NaN or infinite entry.
    #[error("{frame}: pose from {source_desc} has a non-finite entry at row {row}, column {col} ({value})")]
    NonFinitePose {
        frame: FrameRef,
        /// Where the pose came from (a file, or a field of scene.json).
        source_desc: String,
        row: usize,
        col: usize,
        value: f64,
    },

    /// A pose is not a rigid camera-to-world transform.
    #[error(
        "{frame}: pose from {source_desc} is not rigid: {check} is off by {error:.3e} \
         (tolerance {tolerance:.0e})"
    )]
    NonRigidPose {
        frame: FrameRef,
        source_desc: String,
        /// Which check failed: `R^T R = I`, `det R = +1` or `last row = 0 0 0 1`.
        check: &'static str,
        error: f64,
        tolerance: f64,
    },

    /// Intrinsics that cannot belong to the images.
    #[error(
        "intrinsics{} (fx {fx}, fy {fy}, cx {cx}, cy {cy}) do not fit {width}x{height} images: {reason}",
        frame.as_ref().map(|f| format!(" of {f}")).unwrap_or_default()
    )]
    InvalidIntrinsics {
        /// The frame whose intrinsics are at fault (per-frame formats), if any.
        frame: Option<FrameRef>,
        fx: f64,
        fy: f64,
        cx: f64,
        cy: f64,
        width: u32,
        height: u32,
        reason: String,
    },

    /// Too few frames to reconstruct anything.
    #[error("scene `{}` has {found} frame(s); at least {needed} are needed", path.display())]
    TooFewFrames {
        path: PathBuf,
        found: usize,
        needed: usize,
    },

    /// Keyframe selection left too few keyframes.
    #[error(
        "keyframe selection left {found} keyframe(s) {keyframes:?}; at least {needed} are needed \
         (the camera barely moves, or the first frame is the only one without sources)"
    )]
    TooFewKeyframes {
        found: usize,
        needed: usize,
        keyframes: Vec<usize>,
    },

    /// A frame index given to the API is out of range.
    #[error("frame index {index} is out of range (the scene has {count} frames)")]
    FrameIndex { index: usize, count: usize },

    /// Caller-supplied keyframes or source tuples are unusable.
    #[error("{what}: {reason}")]
    InvalidSelection { what: String, reason: String },
}

impl SceneError {
    pub(crate) fn io(path: impl Into<PathBuf>, source: std::io::Error) -> Self {
        SceneError::Io {
            path: path.into(),
            source,
        }
    }

    pub(crate) fn parse(
        path: impl Into<PathBuf>,
        line: Option<usize>,
        reason: impl Into<String>,
    ) -> Self {
        SceneError::Parse {
            path: path.into(),
            line,
            reason: reason.into(),
        }
    }

    /// The frame this error names, if it names one.
    pub fn frame(&self) -> Option<&FrameRef> {
        match self {
            SceneError::MissingFrame { frame }
            | SceneError::UnreadableFrame { frame, .. }
            | SceneError::SizeMismatch { frame, .. }
            | SceneError::SizeNotMultiple { frame, .. }
            | SceneError::NonFinitePose { frame, .. }
            | SceneError::NonRigidPose { frame, .. } => Some(frame),
            SceneError::InvalidIntrinsics { frame, .. } => frame.as_ref(),
            _ => None,
        }
    }
}
