//! ScanNet-style export folders, as written by ScanNet's `SensReader`
//! (`reader.py --export_color_images --export_poses --export_intrinsics`)
//! and read by NeuralRecon/SimpleRecon:
//!
//! ```text
//! <scene>/color/<id>.jpg                  colour frames (png accepted too)
//! <scene>/pose/<id>.txt                   4x4 camera-to-world, whitespace-separated
//! <scene>/intrinsic/intrinsic_color.txt   4x4 (or 3x3); top-left 3x3 = K of the colour images
//! <scene>/depth/<id>.png                  optional, 16-bit millimetres
//! ```
//!
//! Frames are ordered by the number in `<id>` (`SensReader` writes `0.jpg`,
//! `1.jpg`, ...); frame index `i` is the `i`-th of them. ScanNet colour is
//! 1296×968, not a multiple of 32: load with `resize: Some((640, 480))`.
//! ScanNet marks lost tracking with `-inf` poses; such frames are an error
//! unless [`LoadOptions::drop_nonfinite_poses`](super::LoadOptions) is set.

use super::{
    list_images, read_matrix, FrameRef, RawFrame, RawScene, SceneError, SceneFormat, SceneResult,
};
use std::path::Path;

/// Reads a ScanNet export folder.
pub(crate) fn read(dir: &Path) -> SceneResult<RawScene> {
    let color_dir = dir.join("color");
    let images = list_images(&color_dir)?;
    let intr_file = dir.join("intrinsic").join("intrinsic_color.txt");
    if !intr_file.is_file() {
        return Err(SceneError::NotAScene {
            path: dir.to_path_buf(),
            reason: format!("missing {}", intr_file.display()),
        });
    }
    let k = read_k(&intr_file)?;
    let mut frames = Vec::with_capacity(images.len());
    for (i, color) in images.into_iter().enumerate() {
        let id = color
            .file_stem()
            .map(|s| s.to_string_lossy().into_owned())
            .unwrap_or_default();
        let pose_file = dir.join("pose").join(format!("{id}.txt"));
        if !pose_file.is_file() {
            return Err(SceneError::MissingFrame {
                frame: FrameRef {
                    index: i,
                    path: pose_file,
                },
            });
        }
        let pose = read_matrix::<4, 4>(&pose_file)?;
        let depth = dir.join("depth").join(format!("{id}.png"));
        frames.push(RawFrame {
            id,
            color_path: color,
            depth_path: depth.is_file().then_some(depth),
            pose,
            pose_source: format!("`{}`", pose_file.display()),
        });
    }
    Ok(RawScene {
        name: dir
            .file_name()
            .map(|s| s.to_string_lossy().into_owned())
            .unwrap_or_default(),
        format: SceneFormat::ScanNet,
        declared_size: None,
        intrinsics: k,
        depth_scale: Some(1000.0),
        frames,
    })
}

/// Reads a 4×4 or 3×3 intrinsic file and returns its top-left 3×3.
fn read_k(path: &Path) -> SceneResult<[[f64; 3]; 3]> {
    match read_matrix::<4, 4>(path) {
        Ok(m) => {
            let mut k = [[0.0; 3]; 3];
            for r in 0..3 {
                k[r].copy_from_slice(&m[r][..3]);
            }
            Ok(k)
        }
        Err(e4) => read_matrix::<3, 3>(path).map_err(|_| e4),
    }
}
