//! Depth preview per keyframe: the argmax over the D depth planes of the
//! keyframe's cost volume, colour-mapped (turbo) and written as a PNG.
//!
//! The cost volume `CV[C, D, h, w]` (docs/design.md §2, `h, w` = 1/8 of the input;
//! plane i at depth `d_i = 0.25 · 20^{i/(D−1)}` m, near → far) is scored by
//! its last channel `C − 1`, the channel the RCCV ray compensation reads
//! (§4.2; the only channel of the C = 1 configurations). Per pixel the plane
//! with the largest score wins (the first one on ties; NaN never wins).
//!
//! **On the GPU.** The pipeline records [`crate::ops::cv_argmax`] (one tiny
//! shader, both storage modes through `STORE_T`) into the keyframe graph
//! when a preview is asked for, so only the `[h, w]` plane indices are read
//! back per keyframe instead of the `[C, D, h, w]` volume (4 MiB at 640×480
//! for D64C7). [`argmax_planes`] is its CPU twin and
//! [`DepthArgmax::from_cv`] the host path for a CV already on the host.
//!
//! Colours: the plane index `i / (D − 1)` (log depth, as the planes are
//! log-spaced) through Google's turbo colormap (polynomial approximation):
//! near = (dark) blue, far = (dark) red.

use crate::error::{Error, Result};
use std::io::Write;
use std::path::Path;

/// One keyframe's depth argmax.
#[derive(Clone, Debug, Default, PartialEq)]
pub struct DepthArgmax {
    /// The keyframe's frame index.
    pub frame: usize,
    /// Cost-volume size (1/8 of the input).
    pub h: usize,
    pub w: usize,
    /// Depth planes D.
    pub planes: usize,
    /// Winning plane per pixel, row-major `[h, w]`.
    pub index: Vec<u32>,
}

impl DepthArgmax {
    /// The argmax of `cv` (`[c, d, h, w]`, row-major) over the planes of its
    /// last channel.
    pub fn from_cv(frame: usize, cv: &[f32], [c, d, h, w]: [usize; 4]) -> Result<DepthArgmax> {
        if c == 0 || d == 0 || cv.len() != c * d * h * w {
            return Err(Error::invalid(
                "depth preview",
                format!(
                    "{} cost-volume values for shape [{c}, {d}, {h}, {w}]",
                    cv.len()
                ),
            ));
        }
        Ok(DepthArgmax {
            frame,
            h,
            w,
            planes: d,
            index: argmax_planes(&cv[(c - 1) * d * h * w..], d, h * w),
        })
    }

    /// Depth of each pixel's winning plane (metres), from the plane depths.
    pub fn depths(&self, planes: &[f32]) -> Vec<f32> {
        self.index
            .iter()
            .map(|&i| planes.get(i as usize).copied().unwrap_or(f32::NAN))
            .collect()
    }

    /// The colour-mapped image, RGB8 row-major `[h, w, 3]`.
    pub fn rgb(&self) -> Vec<u8> {
        let scale = 1.0 / (self.planes.max(2) - 1) as f32;
        self.index
            .iter()
            .flat_map(|&i| turbo(i as f32 * scale))
            .collect()
    }

    /// Writes the colour-mapped preview as an RGB PNG of the CV's size,
    /// atomically (temporary file + rename).
    pub fn write_png(&self, path: impl AsRef<Path>) -> Result<()> {
        use image::ImageEncoder;
        let path = path.as_ref();
        let (w, h) = (
            u32::try_from(self.w).map_err(|_| Error::invalid("depth preview", "too wide"))?,
            u32::try_from(self.h).map_err(|_| Error::invalid("depth preview", "too tall"))?,
        );
        let mut bytes = Vec::new();
        image::codecs::png::PngEncoder::new(&mut bytes)
            .write_image(&self.rgb(), w, h, image::ExtendedColorType::Rgb8)
            .map_err(|e| Error::invalid(path.display().to_string(), e.to_string()))?;
        crate::mesh::ply::write_atomic(path, |f| f.write_all(&bytes))
    }
}

/// Per pixel, the plane (0..d) of the largest value of `planes` (`[d, n]`,
/// row-major); the first on ties, NaN ignored (0 when all are NaN). The CPU
/// reference of the depth preview.
pub fn argmax_planes(planes: &[f32], d: usize, n: usize) -> Vec<u32> {
    (0..n)
        .map(|p| {
            let mut best = (0u32, f32::NEG_INFINITY);
            for i in 0..d {
                let v = planes[i * n + p];
                if v > best.1 {
                    best = (i as u32, v);
                }
            }
            best.0
        })
        .collect()
}

/// Turbo colormap (Google, 2019; polynomial approximation), `t` in [0, 1].
pub fn turbo(t: f32) -> [u8; 3] {
    let t = if t.is_finite() {
        t.clamp(0.0, 1.0)
    } else {
        0.0
    };
    let poly = |c: [f32; 6]| {
        let v = c[0] + t * (c[1] + t * (c[2] + t * (c[3] + t * (c[4] + t * c[5]))));
        (v.clamp(0.0, 1.0) * 255.0).round() as u8
    };
    [
        poly([
            0.135_721_38,
            4.615_392_6,
            -42.660_324,
            132.131_08,
            -152.942_39,
            59.286_38,
        ]),
        poly([
            0.091_402_61,
            2.194_188_4,
            4.842_966_6,
            -14.185_033,
            4.277_298_6,
            2.829_566,
        ]),
        poly([
            0.106_673_3,
            12.641_946,
            -60.582_05,
            110.362_77,
            -89.903_11,
            27.348_25,
        ]),
    ]
}

/// The file name of a keyframe's preview in the preview folder.
pub fn preview_name(frame: usize) -> String {
    format!("depth_{frame:06}.png")
}

#[cfg(test)]
mod tests {
    use super::*;

    type TestResult = std::result::Result<(), Box<dyn std::error::Error>>;

    #[test]
    fn argmax_of_a_known_cost_volume() -> TestResult {
        // [C = 2, D = 5, h = 3, w = 4]: channel 1 peaks at plane (x + y) % 5;
        // channel 0 peaks elsewhere and must be ignored.
        let (c, d, h, w) = (2, 5, 3, 4);
        let mut cv = vec![0f32; c * d * h * w];
        for i in 0..d {
            for y in 0..h {
                for x in 0..w {
                    let p = y * w + x;
                    cv[i * h * w + p] = if i == 4 - (x + y) % 5 { 9.0 } else { 0.0 };
                    cv[(d + i) * h * w + p] = if i == (x + y) % 5 { 1.0 } else { -1.0 };
                }
            }
        }
        // a NaN never wins; ties keep the first plane
        cv[d * h * w] = f32::NAN;
        cv[(d + 3) * h * w + 1] = 1.0;
        let a = DepthArgmax::from_cv(7, &cv, [c, d, h, w])?;
        assert_eq!((a.h, a.w, a.planes, a.frame), (3, 4, 5, 7));
        let want: Vec<u32> = (0..h * w).map(|p| ((p % w + p / w) % 5) as u32).collect();
        let mut want0 = want.clone();
        want0[0] = 1; // plane 0 is NaN: the next best (-1.0) is plane 1
        assert_eq!(a.index, want0);
        let [near, far] = crate::model::ModelConfig::DEPTH_RANGE;
        let depths = crate::cost_volume::depth_planes(d, near, far);
        let z = a.depths(&depths);
        assert!((z[5] - depths[2]).abs() < 1e-6);
        assert!(DepthArgmax::from_cv(0, &cv[1..], [c, d, h, w]).is_err());
        Ok(())
    }

    #[test]
    fn png_has_the_cv_size_and_the_colormap() -> TestResult {
        let a = DepthArgmax {
            frame: 3,
            h: 5,
            w: 7,
            planes: 8,
            index: (0..35).map(|i| (i % 8) as u32).collect(),
        };
        let tmp = tempfile::tempdir()?;
        let dir = tmp.path();
        let p = dir.join(preview_name(a.frame));
        a.write_png(&p)?;
        let img = image::open(&p)?.to_rgb8();
        assert_eq!(img.dimensions(), (7, 5));
        for (i, px) in img.pixels().enumerate() {
            assert_eq!(px.0, turbo((i % 8) as f32 / 7.0), "pixel {i}");
        }
        // blue near, red far
        let (near, far) = (turbo(0.1), turbo(0.9));
        assert!(near[2] > near[0] && far[0] > far[2]);
        assert!(a.write_png(dir.join("missing/x.png")).is_err());
        Ok(())
    }
}
