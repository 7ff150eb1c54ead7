//! The embedded default of `cvrecon reconstruct`: a small synthetic room rendered in-process, and
//! deterministic, seeded, untrained weights for the reduced D = 32, C = 1 model.
//!
//! # Scene ([`render_scene`], [`write_scene`])
//!
//! A closed room of 3.8 m × 3.4 m × 2.5 m ([`geometry::ROOM_MAX`], world z up, floor at z = 0)
//! with a table (top + 4 legs), a cabinet, a bookshelf and a cardboard box rotated by 25° about +z
//! ([`geometry::FURNITURE`]). Every surface carries a procedural, seeded texture in surface
//! coordinates (striped wallpaper with diamonds and a picture, brick, tiles and a door, mottled
//! paint with dots and posters, planks and a rug, ceiling tiles, wood, books, cardboard), so it
//! looks the same from every view; shading is albedo × (ambient + Lambert from a point light with
//! furniture shadows + a fill light), also view-independent.
//!
//! Frames are ray-cast per pixel with the fixtures' conventions: the ray of pixel centre (u, v) is
//! `K⁻¹ [u, v, 1]` in the OpenCV camera (x right, y down, z forward), poses are camera-to-world,
//! depth is the z-depth of the centre ray (metres, exact: no noise, no holes), colour is the mean of
//! a 2×2 supersample at (±0.25, ±0.25) px. The camera walks [`render::camera_path`] (30 frames by
//! default, 10 keyframes under the 15° / 0.1 m filter). The default size is 640×480 with
//! fx = fy = 577.870605, cx = 319.5, cy = 239.5 (ScanNet's); smaller sizes (multiples of 32) scale
//! K per axis ([`render::intrinsics`]). Frames are rendered on scoped std threads (no extra
//! dependency); the result is the same bytes for any thread count and on every run.
//!
//! [`write_scene`] writes `color/*.png` (RGB8), `depth/*.png` (16-bit millimetres) and a
//! `scene.json` in the fixtures' format (`cvrecon-scene/1`, `depth_scale` 1000) that
//! [`cvrecon_model::scene::Scene::load`] reads.
//!
//! # Weights ([`seeded_model`])
//!
//! See [`weights`]: every tensor of [`cvrecon_model::model::expected_tensors`] filled from a
//! per-tensor SplitMix64 stream, at kaiming-uniform-like scale. The output layers have no bias, so
//! whether the pruning (logit > 0) keeps a sensible share of voxels can only be decided by running
//! the network: the end-to-end owner calibrates them with [`calibrate_output_layer`] (the fixtures'
//! `w ← a·w + δ` trick), choosing δ with [`calibration_offset`].

pub mod geometry;
pub mod render;
pub mod texture;
pub mod weights;

use std::path::{Path, PathBuf};

use cvrecon_model::HostError;

pub use render::{
    camera_path, intrinsics, look_pose, DEFAULT_FRAMES, DEFAULT_HEIGHT, DEFAULT_WIDTH,
};
pub use weights::{
    calibrate_output_layer, calibration_offset, demo_config, seeded_model, seeded_model_dxc,
    seeded_weights, DEFAULT_MODEL_SEED,
};

/// Result alias of this crate ([`HostError`] converts into the engine's error, so the CLI can use `?`).
pub type Result<T> = std::result::Result<T, HostError>;

/// Depth PNG units per metre (millimetres), as in the fixtures.
pub const DEPTH_SCALE: f64 = 1000.0;

/// The texture seed of the embedded default.
pub const DEFAULT_SCENE_SEED: u64 = 0;

/// Name written into the demo's scene.json.
pub const SCENE_NAME: &str = "cvrecon-demo";

/// What [`render_scene`] renders.
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct DemoOptions {
    /// Image width, a positive multiple of 32 (640).
    pub width: u32,
    /// Image height, a positive multiple of 32 (480).
    pub height: u32,
    /// Frames of the camera path (30); the path always spans the same walk.
    pub frames: usize,
    /// Texture seed (0).
    pub seed: u64,
    /// Colour from a 2×2 supersample (true) or from the centre ray alone.
    pub supersample: bool,
    /// Render threads; 0 = `std::thread::available_parallelism`.
    pub threads: usize,
}

impl Default for DemoOptions {
    fn default() -> Self {
        DemoOptions {
            width: DEFAULT_WIDTH,
            height: DEFAULT_HEIGHT,
            frames: DEFAULT_FRAMES,
            seed: DEFAULT_SCENE_SEED,
            supersample: true,
            threads: 0,
        }
    }
}

impl DemoOptions {
    /// The default scene at another size (multiples of 32, e.g. 320×256 for fast tests).
    pub fn with_size(width: u32, height: u32) -> Self {
        DemoOptions {
            width,
            height,
            ..Self::default()
        }
    }
}

/// A rendered demo scene in memory.
#[derive(Clone, Debug, PartialEq)]
pub struct DemoScene {
    /// RGB8 frames, row-major `[height][width][3]`.
    pub images: Vec<Vec<u8>>,
    /// z-depth in metres, row-major `[height][width]` (exact, every pixel valid).
    pub depths: Vec<Vec<f32>>,
    /// Camera-to-world poses (OpenCV camera), row-major.
    pub poses: Vec<[[f64; 4]; 4]>,
    /// Pinhole intrinsics of the images, row-major.
    pub k: [[f64; 3]; 3],
    pub width: u32,
    pub height: u32,
}

impl DemoScene {
    /// Number of frames.
    pub fn len(&self) -> usize {
        self.images.len()
    }

    pub fn is_empty(&self) -> bool {
        self.images.is_empty()
    }
}

/// Renders the demo room along its camera path.
pub fn render_scene(opts: &DemoOptions) -> Result<DemoScene> {
    let multiple = cvrecon_model::scene::SIZE_MULTIPLE;
    for (what, v) in [("width", opts.width), ("height", opts.height)] {
        if v == 0 || v % multiple != 0 || v > 8192 {
            return Err(HostError::invalid(
                format!("demo scene {what}"),
                format!("{v} is not a positive multiple of {multiple} up to 8192"),
            ));
        }
    }
    if !(2..=10_000).contains(&opts.frames) {
        return Err(HostError::invalid(
            "demo scene frames",
            format!("{} is outside 2..=10000", opts.frames),
        ));
    }
    let threads = match opts.threads {
        0 => std::thread::available_parallelism().map_or(1, usize::from),
        n => n,
    };
    let poses = camera_path(opts.frames);
    let k = intrinsics(opts.width, opts.height);
    let frames = render::render_all(
        &poses,
        &k,
        opts.width,
        opts.height,
        opts.seed,
        opts.supersample,
        threads,
    )
    .ok_or_else(|| HostError::invalid("demo scene", "a render thread panicked"))?;
    let (images, depths) = frames.into_iter().map(|f| (f.rgb, f.depth)).unzip();
    Ok(DemoScene {
        images,
        depths,
        poses,
        k,
        width: opts.width,
        height: opts.height,
    })
}

/// Writes `scene` to `dir` (created if needed): `color/NNNNNN.png` (RGB8), `depth/NNNNNN.png`
/// (16-bit, millimetres rounded to nearest, 0 = invalid) and `scene.json` (`cvrecon-scene/1`, the
/// fixtures' layout, paths relative to `dir`). Returns the path of `scene.json`.
pub fn write_scene(dir: &Path, scene: &DemoScene) -> Result<PathBuf> {
    let (w, h) = (scene.width, scene.height);
    let pixels = w as usize * h as usize;
    let n = scene.images.len();
    if scene.depths.len() != n || scene.poses.len() != n {
        return Err(HostError::invalid(
            "demo scene",
            format!(
                "{n} images, {} depth maps and {} poses",
                scene.depths.len(),
                scene.poses.len()
            ),
        ));
    }
    for sub in ["color", "depth"] {
        let p = dir.join(sub);
        std::fs::create_dir_all(&p).map_err(|e| io_err(&p, e))?;
    }
    let mut frames = Vec::with_capacity(n);
    for (i, ((rgb, depth), pose)) in scene
        .images
        .iter()
        .zip(&scene.depths)
        .zip(&scene.poses)
        .enumerate()
    {
        if rgb.len() != pixels * 3 || depth.len() != pixels {
            return Err(HostError::invalid(
                format!("demo scene frame {i}"),
                format!(
                    "{} colour bytes and {} depth values for {w}x{h}",
                    rgb.len(),
                    depth.len()
                ),
            ));
        }
        let color_rel = format!("color/{i:06}.png");
        let depth_rel = format!("depth/{i:06}.png");
        let color_path = dir.join(&color_rel);
        image::save_buffer_with_format(
            &color_path,
            rgb,
            w,
            h,
            image::ExtendedColorType::Rgb8,
            image::ImageFormat::Png,
        )
        .map_err(|e| image_err(&color_path, e))?;
        let depth_path = dir.join(&depth_rel);
        let mm: Vec<u16> = depth.iter().map(|&d| depth_to_png(d)).collect();
        let img = image::ImageBuffer::<image::Luma<u16>, Vec<u16>>::from_raw(w, h, mm)
            .ok_or_else(|| HostError::invalid(depth_path.display().to_string(), "buffer size"))?;
        img.save_with_format(&depth_path, image::ImageFormat::Png)
            .map_err(|e| image_err(&depth_path, e))?;
        frames.push(serde_json::json!({
            "color": color_rel,
            "depth": depth_rel,
            "pose_cam_to_world": pose,
        }));
    }
    let k = &scene.k;
    let doc = serde_json::json!({
        "format": cvrecon_model::scene::json::FORMAT,
        "name": SCENE_NAME,
        "width": w,
        "height": h,
        "intrinsics": {
            "fx": k[0][0], "fy": k[1][1], "cx": k[0][2], "cy": k[1][2],
            "K": k,
        },
        "depth_scale": DEPTH_SCALE,
        "frames": frames,
    });
    let file = dir.join("scene.json");
    let text = serde_json::to_string_pretty(&doc)
        .map_err(|e| HostError::invalid(file.display().to_string(), e.to_string()))?;
    std::fs::write(&file, text + "\n").map_err(|e| io_err(&file, e))?;
    Ok(file)
}

/// Metres → depth PNG value: millimetres rounded to nearest, clamped to 1..=65535; 0 for
/// non-finite or non-positive depth (invalid).
pub fn depth_to_png(d: f32) -> u16 {
    if !(d.is_finite() && d > 0.0) {
        return 0;
    }
    (f64::from(d) * DEPTH_SCALE).round().clamp(1.0, 65535.0) as u16
}

fn io_err(path: &Path, source: std::io::Error) -> HostError {
    HostError::Io {
        path: path.display().to_string(),
        source,
    }
}

fn image_err(path: &Path, e: image::ImageError) -> HostError {
    match e {
        image::ImageError::IoError(source) => io_err(path, source),
        other => HostError::invalid(path.display().to_string(), other.to_string()),
    }
}
