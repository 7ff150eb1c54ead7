//! Per-vertex colour from posed images: each vertex is projected into every
//! view; a view counts where the vertex is visible (its camera depth within
//! a tolerance of the mesh's own depth rendered there on the GPU,
//! [`super::render`]) and faces the camera; the visible views' colours
//! (bilinear) are blended with weight cos²θ, θ the angle between the
//! vertex normal and the ray to the camera. The blend itself runs on the
//! host: one pass over vertices × views.

use super::render::DepthRenderer;
use super::Camera;
use crate::error::{Error, Result};
use crate::mesh::{vertex_normals, Mesh};
use crate::vk::Context;
use std::sync::Arc;

/// Visibility tolerance: |z − rendered depth| ≤ `abs + rel · z` (metres).
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct ColorOptions {
    pub abs: f32,
    pub rel: f32,
    /// Views with cos θ below this are not used (grazing).
    pub min_cos: f32,
    /// Colour of a vertex that no view sees.
    pub unseen: [u8; 3],
}

impl Default for ColorOptions {
    fn default() -> Self {
        ColorOptions {
            abs: 0.02,
            rel: 0.01,
            min_cos: 0.1,
            unseen: [128, 128, 128],
        }
    }
}

/// One colour view: a camera at the image's size and its RGB8 pixels
/// (row-major `[h][w][3]`).
pub struct ColorView<'a> {
    pub cam: Camera,
    pub rgb: &'a [u8],
}

/// Bilinear RGB at (u, v) (pixel centres at integers), clamped to the image.
fn bilinear(rgb: &[u8], w: usize, h: usize, u: f32, v: f32) -> [f32; 3] {
    let (u, v) = (u.clamp(0.0, (w - 1) as f32), v.clamp(0.0, (h - 1) as f32));
    let (u0, v0) = (u.floor() as usize, v.floor() as usize);
    let (u1, v1) = ((u0 + 1).min(w - 1), (v0 + 1).min(h - 1));
    let (fu, fv) = (u - u0 as f32, v - v0 as f32);
    let px = |x: usize, y: usize, c: usize| f32::from(rgb[(y * w + x) * 3 + c]);
    std::array::from_fn(|c| {
        let top = px(u0, v0, c) * (1.0 - fu) + px(u1, v0, c) * fu;
        let bot = px(u0, v1, c) * (1.0 - fu) + px(u1, v1, c) * fu;
        top * (1.0 - fv) + bot * fv
    })
}

/// Vertex colours of `mesh` from `views` (see the module docs). Returns the
/// colours and the number of vertices no view saw.
pub fn vertex_colors(
    ctx: &Arc<Context>,
    mesh: &Mesh,
    views: &[ColorView<'_>],
    opts: &ColorOptions,
) -> Result<(Vec<[u8; 3]>, usize)> {
    let n = mesh.vertices.len();
    let normals = vertex_normals(mesh);
    let mut acc = vec![[0f64; 4]; n];
    let mut renderer = DepthRenderer::new(ctx, mesh)?;
    for (vi, view) in views.iter().enumerate() {
        let (w, h) = (view.cam.width as usize, view.cam.height as usize);
        if view.rgb.len() != w * h * 3 {
            return Err(Error::invalid(
                format!("colour view {vi}"),
                format!("{} bytes for a {w}x{h} RGB image", view.rgb.len()),
            ));
        }
        let depth = renderer.render(&view.cam)?;
        let eye = view.cam.centre();
        for (i, p) in mesh.vertices.iter().enumerate() {
            let c = view.cam.to_cam(*p);
            if c[2].is_nan() || c[2] <= 0.0 {
                continue;
            }
            let [u, v] = view.cam.to_pixel(c);
            if !(u >= -0.5 && v >= -0.5 && u < w as f32 - 0.5 && v < h as f32 - 0.5) {
                continue;
            }
            let d = depth[(v.round() as usize).min(h - 1) * w + (u.round() as usize).min(w - 1)];
            if !(d > 0.0 && (c[2] - d).abs() <= opts.abs + opts.rel * c[2]) {
                continue;
            }
            let ray: [f32; 3] = std::array::from_fn(|k| eye[k] - p[k]);
            let len = (ray[0] * ray[0] + ray[1] * ray[1] + ray[2] * ray[2]).sqrt();
            let nr = normals[i];
            // |cos|: marching-cubes normals point into the solid.
            let cos = ((nr[0] * ray[0] + nr[1] * ray[1] + nr[2] * ray[2]) / len).abs();
            if cos.is_nan() || cos < opts.min_cos {
                continue;
            }
            let wgt = f64::from(cos * cos);
            let rgb = bilinear(view.rgb, w, h, u, v);
            for k in 0..3 {
                acc[i][k] += wgt * f64::from(rgb[k]);
            }
            acc[i][3] += wgt;
        }
    }
    let mut unseen = 0;
    let colors = acc
        .iter()
        .map(|a| {
            if a[3] > 0.0 {
                std::array::from_fn(|k| (a[k] / a[3]).round().clamp(0.0, 255.0) as u8)
            } else {
                unseen += 1;
                opts.unseen
            }
        })
        .collect();
    Ok((colors, unseen))
}
