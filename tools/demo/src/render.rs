//! The demo renderer: camera path, intrinsics and the per-pixel ray caster (std only).
//!
//! Conventions (the fixtures' and the engine's): the ray of pixel centre
//! (u, v) is `K⁻¹ [u, v, 1]` in the OpenCV camera (x right, y down, z
//! forward); poses are camera-to-world, `X_world = R · X_cam + t`; depth is
//! the camera z of the first hit of the pixel's centre ray, in metres.
//! Colour is the mean of a 2×2 supersample at (±0.25, ±0.25) px (or the
//! centre ray alone), shaded as albedo × (ambient + Lambert from a point light
//! with a soft fall-off and hard furniture shadows + Lambert from a fill
//! direction), which does not depend on the view.

use super::geometry::{add, cross, dot, normalize, scale, sub, Caster, Surface};
use super::texture;

/// Image width of the default demo (ScanNet-like 640×480).
pub const DEFAULT_WIDTH: u32 = 640;
/// Image height of the default demo.
pub const DEFAULT_HEIGHT: u32 = 480;
/// Frames of the default camera path.
pub const DEFAULT_FRAMES: usize = 30;
/// Focal length (px) at 640×480: ScanNet's colour intrinsics resized to 640×480.
pub const FOCAL_640: f64 = 577.870605;
/// Principal point at 640×480 (pixel centres are integers).
pub const PRINCIPAL_640: [f64; 2] = [319.5, 239.5];

/// Point light position (world, metres).
pub const LIGHT: [f64; 3] = [1.85, 1.75, 2.30];
const AMBIENT: f64 = 0.30;
const DIRECT: f64 = 0.70;
const FALLOFF: f64 = 0.22;
const FILL: f64 = 0.22;

/// The intrinsics for a `width`×`height` render: the 640×480 values scaled
/// per axis (rows 0 and 1 of K by width/640 and height/480, no half-pixel
/// shift: the engine's convention for resized scenes).
pub fn intrinsics(width: u32, height: u32) -> [[f64; 3]; 3] {
    let sx = f64::from(width) / f64::from(DEFAULT_WIDTH);
    let sy = f64::from(height) / f64::from(DEFAULT_HEIGHT);
    [
        [FOCAL_640 * sx, 0.0, PRINCIPAL_640[0] * sx],
        [0.0, FOCAL_640 * sy, PRINCIPAL_640[1] * sy],
        [0.0, 0.0, 1.0],
    ]
}

/// Camera-to-world pose from a camera centre and yaw / pitch / roll in
/// degrees: yaw 0 looks along +x, 90 along +y; positive pitch looks down;
/// roll rotates the camera about its optical axis (positive: camera x
/// towards the unrolled camera y).
pub fn look_pose(center: [f64; 3], yaw_deg: f64, pitch_deg: f64, roll_deg: f64) -> [[f64; 4]; 4] {
    let (sy, cy) = yaw_deg.to_radians().sin_cos();
    let (sp, cp) = pitch_deg.to_radians().sin_cos();
    let forward = [cp * cy, cp * sy, -sp];
    let right0 = normalize(cross(forward, [0.0, 0.0, 1.0]));
    let down0 = cross(forward, right0);
    let (sr, cr) = roll_deg.to_radians().sin_cos();
    let right = add(scale(right0, cr), scale(down0, sr));
    let down = cross(forward, right);
    [
        [right[0], down[0], forward[0], center[0]],
        [right[1], down[1], forward[1], center[1]],
        [right[2], down[2], forward[2], center[2]],
        [0.0, 0.0, 0.0, 1.0],
    ]
}

/// The demo camera path with `frames` poses: a hand-held walk along the
/// south half of the room from (1.00, 0.95, 1.47) to (2.10, 0.95, 1.47),
/// bulging to y ≈ 1.07, panning from yaw 160° (west-north-west) through north
/// to yaw 45° (north-east), looking 14°–22° down, with a little roll and
/// wobble. At the default 30 frames the 15° / 0.1 m redundancy filter keeps
/// every third frame, [0, 3, …, 27] (translation decides, ~3.9 cm per frame;
/// every comparison stays ≥ 12 % from both thresholds, so f32 rounding cannot
/// change the set); the camera stays ≥ 0.95 m from every surface and sees
/// depths of 0.83–3.04 m.
pub fn camera_path(frames: usize) -> Vec<[[f64; 4]; 4]> {
    use std::f64::consts::TAU;
    (0..frames)
        .map(|i| {
            let s = if frames > 1 {
                i as f64 / (frames - 1) as f64
            } else {
                0.0
            };
            let center = [
                1.0 + 1.1 * s + 0.004 * (TAU * 2.0 * s).sin(),
                0.95 + 0.12 * (std::f64::consts::PI * s).sin() + 0.006 * (TAU * 3.0 * s).sin(),
                1.47 + 0.02 * (TAU * 1.5 * s + 0.5).sin(),
            ];
            let yaw = 160.0 - 115.0 * s + 1.0 * (TAU * 2.5 * s).sin();
            let pitch = 18.0 + 4.0 * (TAU * s + 0.3).sin();
            let roll = 2.0 * (TAU * 1.3 * s).sin();
            look_pose(center, yaw, pitch, roll)
        })
        .collect()
}

/// One rendered frame: RGB8 HWC and z-depth (metres), row-major.
pub struct RenderedFrame {
    pub rgb: Vec<u8>,
    pub depth: Vec<f32>,
}

/// Renders one frame from camera-to-world `pose` with intrinsics `k`.
pub fn render_frame(
    caster: &Caster,
    pose: &[[f64; 4]; 4],
    k: &[[f64; 3]; 3],
    width: u32,
    height: u32,
    seed: u64,
    supersample: bool,
) -> RenderedFrame {
    let (w, h) = (width as usize, height as usize);
    let mut rgb = vec![0u8; w * h * 3];
    let mut depth = vec![0f32; w * h];
    let origin = [pose[0][3], pose[1][3], pose[2][3]];
    let (fx, fy, cx, cy, skew) = (k[0][0], k[1][1], k[0][2], k[1][2], k[0][1]);
    // World direction of the camera ray through (u, v): R · K⁻¹ [u, v, 1].
    let ray = |u: f64, v: f64| -> [f64; 3] {
        let yc = (v - cy) / fy;
        let xc = (u - cx - skew * yc) / fx;
        let mut d = [0.0; 3];
        for (r, dr) in d.iter_mut().enumerate() {
            *dr = pose[r][0] * xc + pose[r][1] * yc + pose[r][2];
        }
        d
    };
    const OFFSETS: [(f64, f64); 4] = [(-0.25, -0.25), (0.25, -0.25), (-0.25, 0.25), (0.25, 0.25)];
    for v in 0..h {
        for u in 0..w {
            let (uf, vf) = (u as f64, v as f64);
            let centre = caster.cast(origin, ray(uf, vf));
            // d_cam has z = 1, so the ray parameter is the z-depth.
            depth[v * w + u] = centre.map_or(0.0, |hit| hit.t as f32);
            let mut c = [0.0f64; 3];
            if supersample {
                for (du, dv) in OFFSETS {
                    if let Some(hit) = caster.cast(origin, ray(uf + du, vf + dv)) {
                        let s = shade(caster, &hit, seed);
                        for ch in 0..3 {
                            c[ch] += 0.25 * s[ch];
                        }
                    }
                }
            } else if let Some(hit) = centre {
                c = shade(caster, &hit, seed);
            }
            let o = (v * w + u) * 3;
            for ch in 0..3 {
                rgb[o + ch] = (c[ch] * 255.0).round().clamp(0.0, 255.0) as u8;
            }
        }
    }
    RenderedFrame { rgb, depth }
}

/// Shaded colour (0..1) of a hit.
pub fn shade(caster: &Caster, hit: &super::geometry::Hit, seed: u64) -> [f64; 3] {
    let (s, t) = match hit.surface {
        Surface::Room(face) => texture::room_coords(face, hit.point),
        Surface::Furniture { face, .. } => texture::box_coords(face, hit.local),
    };
    let albedo = texture::albedo(hit.surface, s, t, seed);
    let n = hit.normal;
    let to_light = sub(LIGHT, hit.point);
    let r2 = dot(to_light, to_light);
    let ndl = dot(n, to_light) / r2.sqrt();
    let mut light = AMBIENT;
    if ndl > 0.0 {
        let from = add(hit.point, scale(n, 1e-6));
        if !caster.occluded(from, to_light) {
            light += DIRECT * ndl / (1.0 + FALLOFF * r2);
        }
    }
    let fill = normalize([0.45, 0.55, 0.70]);
    light += FILL * dot(n, fill).max(0.0);
    [albedo[0] * light, albedo[1] * light, albedo[2] * light]
}

/// Renders every pose, frames split over up to `threads` scoped threads
/// (results do not depend on the split). `None` if a render thread panicked.
pub fn render_all(
    poses: &[[[f64; 4]; 4]],
    k: &[[f64; 3]; 3],
    width: u32,
    height: u32,
    seed: u64,
    supersample: bool,
    threads: usize,
) -> Option<Vec<RenderedFrame>> {
    let caster = Caster::new();
    let threads = threads.clamp(1, poses.len().max(1));
    let mut slots: Vec<Option<RenderedFrame>> = (0..poses.len()).map(|_| None).collect();
    // Thread `tid` renders frames tid, tid + threads, ...
    let work = |tid: usize| -> Vec<(usize, RenderedFrame)> {
        (tid..poses.len())
            .step_by(threads)
            .map(|i| {
                let f = render_frame(&caster, &poses[i], k, width, height, seed, supersample);
                (i, f)
            })
            .collect()
    };
    let ok = std::thread::scope(|scope| {
        let handles: Vec<_> = (1..threads)
            .map(|tid| {
                let work = &work;
                std::thread::Builder::new()
                    .name(format!("cvrecon-demo-render-{tid}"))
                    .spawn_scoped(scope, move || work(tid))
                    .map_err(|_| tid)
            })
            .collect();
        let mut ok = true;
        let mut store = |done: Vec<(usize, RenderedFrame)>| {
            for (i, f) in done {
                slots[i] = Some(f);
            }
        };
        store(work(0));
        for h in handles {
            match h {
                Ok(h) => match h.join() {
                    Ok(done) => store(done),
                    Err(_) => ok = false,
                },
                // No thread could be started: render its share here.
                Err(tid) => store(work(tid)),
            }
        }
        ok
    });
    if !ok {
        return None;
    }
    slots.into_iter().collect()
}
