//! ARKit captures made with the ios_logger app, read the way NeuralRecon's
//! `tools/process_arkit_data.py` and SimpleRecon's `ios_logger_preprocessing`
//! read them.
//!
//! ```text
//! <capture>/Frames.m4v      the video (1920x1440); not decoded here
//! <capture>/Frames.txt      one line per video frame: timestamp, frame_number, fx, fy, cx, cy
//!                           (comma-separated; intrinsics at the video resolution)
//! <capture>/ARposes.txt     one line per ARKit pose: timestamp, tx, ty, tz, qw, qx, qy, qz
//! <capture>/frames/ or images/   the video frames extracted to images, in order
//!                           (e.g. `ffmpeg -i Frames.m4v -start_number 0 frames/%05d.png`)
//! ```
//!
//! * Frame `i` is the `i`-th line of Frames.txt and the `i`-th extracted
//!   image (ordered by the number in the file name; names whose stem is all
//!   digits are preferred, so SimpleRecon's cached `00000_512.png` copies
//!   are ignored). The counts must match.
//! * Each frame takes the pose with the nearest timestamp, searched forward
//!   monotonically as NeuralRecon's `sync_intrinsics_and_poses` does.
//! * Pose: R = quat(qw, qx, qy, qz) (normalised) · diag(1, −1, −1) (ARKit's
//!   camera looks down −z, y up → OpenCV), then both R and t are rotated by
//!   Rx(90°) (ARKit's y-up world → z-up). NeuralRecon's extra `+1.5` m on z
//!   is applied only to its fragment files, not to the poses SimpleRecon
//!   reads, and is not applied here (the reconstruction is translation
//!   invariant apart from the grid origin).
//! * Intrinsics are scaled from [`LoadOptions::arkit_video_size`](super::LoadOptions)
//!   to the extracted images' size (rows 0 and 1 of K, as NeuralRecon does).
//!   The engine uses one K per scene: frame 0's; every other frame's must
//!   agree within 1 % (focal lengths relative, principal point relative to
//!   the image size), else the frame is named in an error.

use super::{
    check_intrinsics, image_size, list_images, parse_f64, scale_intrinsics, FrameRef, LoadOptions,
    RawFrame, RawScene, SceneError, SceneFormat, SceneResult,
};
use std::path::{Path, PathBuf};

/// Relative tolerance for per-frame intrinsics against frame 0's.
pub const INTRINSICS_TOLERANCE: f64 = 0.01;

fn read_rows(path: &Path, min_cols: usize) -> SceneResult<Vec<(usize, Vec<f64>)>> {
    let text = std::fs::read_to_string(path).map_err(|e| SceneError::io(path, e))?;
    let mut rows = Vec::new();
    for (ln, line) in text.lines().enumerate() {
        let line = line.trim();
        if line.is_empty() {
            continue;
        }
        let vals: Option<Vec<f64>> = line
            .split(|c: char| c == ',' || c.is_whitespace())
            .filter(|s| !s.is_empty())
            .map(parse_f64)
            .collect();
        let vals =
            vals.ok_or_else(|| SceneError::parse(path, Some(ln + 1), "not a list of numbers"))?;
        if vals.len() < min_cols {
            return Err(SceneError::parse(
                path,
                Some(ln + 1),
                format!("expected at least {min_cols} numbers, found {}", vals.len()),
            ));
        }
        rows.push((ln + 1, vals));
    }
    Ok(rows)
}

/// transforms3d's `quat2mat(w, x, y, z)`: normalising, identity for a zero quaternion.
pub fn quat_to_matrix(w: f64, x: f64, y: f64, z: f64) -> [[f64; 3]; 3] {
    let nq = w * w + x * x + y * y + z * z;
    if nq < f64::EPSILON {
        return [[1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]];
    }
    let s = 2.0 / nq;
    let (xs, ys, zs) = (x * s, y * s, z * s);
    let (wx, wy, wz) = (w * xs, w * ys, w * zs);
    let (xx, xy, xz) = (x * xs, x * ys, x * zs);
    let (yy, yz, zz) = (y * ys, y * zs, z * zs);
    [
        [1.0 - (yy + zz), xy - wz, xz + wy],
        [xy + wz, 1.0 - (xx + zz), yz - wx],
        [xz - wy, yz + wx, 1.0 - (xx + yy)],
    ]
}

/// An ARPoses line (translation, quaternion w x y z) → OpenCV camera-to-world
/// in the z-up world.
pub fn arkit_pose(t: [f64; 3], q: [f64; 4]) -> [[f64; 4]; 4] {
    let r = quat_to_matrix(q[0], q[1], q[2], q[3]);
    // R · diag(1, -1, -1)
    let mut rc = r;
    for row in rc.iter_mut() {
        row[1] = -row[1];
        row[2] = -row[2];
    }
    let (s, c) = std::f64::consts::FRAC_PI_2.sin_cos();
    let rx = [[1.0, 0.0, 0.0], [0.0, c, -s], [0.0, s, c]];
    let mut p = [[0.0; 4]; 4];
    for i in 0..3 {
        for j in 0..3 {
            p[i][j] = (0..3).map(|k| rx[i][k] * rc[k][j]).sum();
        }
        p[i][3] = (0..3).map(|k| rx[i][k] * t[k]).sum();
    }
    p[3][3] = 1.0;
    p
}

fn frames_dir(dir: &Path) -> SceneResult<PathBuf> {
    for name in ["frames", "images"] {
        let d = dir.join(name);
        if d.is_dir() {
            return Ok(d);
        }
    }
    let video = dir.join("Frames.m4v");
    if video.is_file() {
        return Err(SceneError::VideoNotExtracted {
            video,
            frames_dir: dir.join("frames"),
        });
    }
    Err(SceneError::NotAScene {
        path: dir.to_path_buf(),
        reason: "ios_logger capture without frames/ or images/ (nor Frames.m4v)".into(),
    })
}

/// Reads an ios_logger capture folder.
pub(crate) fn read(dir: &Path, opts: &LoadOptions) -> SceneResult<RawScene> {
    let frames_txt = dir.join("Frames.txt");
    let poses_txt = dir.join("ARposes.txt");
    let intr_rows = read_rows(&frames_txt, 6)?;
    let pose_rows = read_rows(&poses_txt, 8)?;
    if pose_rows.is_empty() {
        return Err(SceneError::parse(&poses_txt, None, "no poses"));
    }
    let fdir = frames_dir(dir)?;
    let mut images = list_images(&fdir)?;
    let digit_stem = |p: &PathBuf| {
        p.file_stem().is_some_and(|s| {
            !s.is_empty() && s.to_string_lossy().chars().all(|c| c.is_ascii_digit())
        })
    };
    if images.iter().any(digit_stem) {
        images.retain(digit_stem);
    }
    if images.len() != intr_rows.len() {
        return Err(SceneError::FrameCountMismatch {
            what: format!(
                "images in `{}` against lines of `{}`",
                fdir.display(),
                frames_txt.display()
            ),
            expected: intr_rows.len(),
            found: images.len(),
        });
    }
    let first = images
        .first()
        .cloned()
        .ok_or_else(|| SceneError::parse(&frames_txt, None, "no frames"))?;
    let (iw, ih) = image_size(&FrameRef {
        index: 0,
        path: first.clone(),
    })?;
    let (vw, vh) = opts.arkit_video_size;
    let (sx, sy) = (f64::from(iw) / f64::from(vw), f64::from(ih) / f64::from(vh));
    let k_of = |v: &[f64]| {
        scale_intrinsics(
            &[[v[2], 0.0, v[4]], [0.0, v[3], v[5]], [0.0, 0.0, 1.0]],
            sx,
            sy,
        )
    };
    let k0 = k_of(&intr_rows[0].1);

    let mut frames = Vec::with_capacity(images.len());
    let mut ip = 0usize;
    for (i, ((line, row), color)) in intr_rows.iter().zip(images).enumerate() {
        let fr = FrameRef {
            index: i,
            path: color.clone(),
        };
        let k = k_of(row);
        check_intrinsics(&k, iw, ih, Some(fr.clone()))?;
        let rel = |a: f64, b: f64, scale: f64| (a - b).abs() / scale;
        let dev = rel(k[0][0], k0[0][0], k0[0][0])
            .max(rel(k[1][1], k0[1][1], k0[1][1]))
            .max(rel(k[0][2], k0[0][2], f64::from(iw)))
            .max(rel(k[1][2], k0[1][2], f64::from(ih)));
        if dev > INTRINSICS_TOLERANCE {
            return Err(SceneError::InvalidIntrinsics {
                frame: Some(fr),
                fx: k[0][0],
                fy: k[1][1],
                cx: k[0][2],
                cy: k[1][2],
                width: iw,
                height: ih,
                reason: format!(
                    "they differ from frame 0's by {:.1} % (`{}` line {line}); the engine needs one K per scene",
                    dev * 100.0,
                    frames_txt.display()
                ),
            });
        }
        let ts = row[0];
        while ip + 1 < pose_rows.len()
            && (pose_rows[ip + 1].1[0] - ts).abs() < (pose_rows[ip].1[0] - ts).abs()
        {
            ip += 1;
        }
        let (pline, p) = &pose_rows[ip];
        frames.push(RawFrame {
            id: format!("{i:05}"),
            color_path: color,
            depth_path: None,
            pose: arkit_pose([p[1], p[2], p[3]], [p[4], p[5], p[6], p[7]]),
            pose_source: format!("`{}` line {pline}", poses_txt.display()),
        });
    }
    Ok(RawScene {
        name: dir
            .file_name()
            .map(|s| s.to_string_lossy().into_owned())
            .unwrap_or_default(),
        format: SceneFormat::IosLogger,
        declared_size: Some((iw, ih)),
        intrinsics: k0,
        depth_scale: None,
        frames,
    })
}
