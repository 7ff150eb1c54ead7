//! Depth of a mesh from a camera, rasterised in a compute shader
//! (shaders/depth_render.comp), and its CPU f32 twin.
//!
//! One invocation per triangle: camera transform, clipping at z =
//! [`NEAR`], projection (pixel centres at integer (u, v), the fixtures'
//! convention), then every pixel centre inside the triangle (edges
//! included, with a margin of 1e-5 of its area so shared edges stay
//! watertight) takes the perspective-correct z-depth by `atomicMin` on the
//! float bits. No back-face culling: the first surface along the ray counts
//! whichever way it faces. A pixel no triangle covers reads 0 (invalid, the
//! depth PNG convention).
//!
//! A triangle loops over its pixel bounding box, so the work per
//! invocation is bounded by the image size; marching-cubes meshes have
//! triangles of a few pixels.

use super::Camera;
use crate::error::{Error, Result};
use crate::mesh::Mesh;
use crate::ops::{pipeline, registry};
use crate::vk::{Context, DType, Graph, Pipeline, Tensor};
use std::sync::Arc;

/// Near clipping plane (metres).
pub const NEAR: f32 = 0.01;

/// GPU vs CPU twin: the same f32 operations in the same order (with
/// `precise`), so depths agree to a few ulp; a pixel centre within rounding
/// of a triangle edge may be covered by the neighbour instead (that bound is
/// on the share of such pixels).
pub const TOLERANCE: f64 = 1e-5;
/// Largest share of pixels whose coverage may differ (edge ties).
pub const COVERAGE_TOLERANCE: f64 = 2e-3;

/// Edge margin, a share of the triangle's doubled area (the shader's
/// `EDGE_EPS`): a pixel centre on an edge shared by two triangles must not
/// round outside both.
const EDGE_EPS: f32 = 1e-5;

/// Workgroup size of depth_render.comp (its `local_size_x`).
const WG: u32 = 64;

/// +inf: the cleared depth target.
const FAR_BITS: u32 = 0x7f80_0000;

#[repr(C)]
#[derive(Clone, Copy, Debug, bytemuck::Pod, bytemuck::Zeroable)]
pub struct RenderPush {
    pub rows: [[f32; 4]; 3],
    pub k: [f32; 4],
    pub w: u32,
    pub h: u32,
    pub n_faces: u32,
    pub near: f32,
}
const _: () = assert!(std::mem::size_of::<RenderPush>() == 80);

fn push(cam: &Camera, n_faces: u32) -> RenderPush {
    RenderPush {
        rows: cam.world_to_cam,
        k: [cam.fx, cam.fy, cam.cx, cam.cy],
        w: cam.width,
        h: cam.height,
        n_faces,
        near: NEAR,
    }
}

/// A mesh uploaded once, rendered into any number of views.
pub struct DepthRenderer {
    ctx: Arc<Context>,
    pipeline: Arc<Pipeline>,
    vertices: Tensor,
    faces: Tensor,
    n_faces: u32,
    target: Option<(Tensor, u32, u32)>,
}

impl DepthRenderer {
    pub fn new(ctx: &Arc<Context>, mesh: &Mesh) -> Result<DepthRenderer> {
        super::metrics::check_mesh("mesh to render", mesh)?;
        let n_faces = u32::try_from(mesh.faces.len())
            .map_err(|_| Error::invalid("mesh to render", "more than 2³² faces"))?;
        let vflat: Vec<f32> = mesh.vertices.iter().flatten().copied().collect();
        let fflat: Vec<u32> = mesh.faces.iter().flatten().copied().collect();
        let vertices = Tensor::new(ctx, "render.vertices", &[vflat.len().max(3)], DType::F32)?;
        vertices.write_pod(&vflat)?;
        let faces = Tensor::new(ctx, "render.faces", &[fflat.len().max(3)], DType::U32)?;
        faces.write_pod(&fflat)?;
        Ok(DepthRenderer {
            pipeline: pipeline::<RenderPush>(ctx, &registry::DEPTH_RENDER, &[])?,
            ctx: ctx.clone(),
            vertices,
            faces,
            n_faces,
            target: None,
        })
    }

    /// The depth target of `cam`'s size (reused across views of one size).
    fn target(&mut self, cam: &Camera) -> Result<Tensor> {
        match &self.target {
            Some((t, w, h)) if (*w, *h) == (cam.width, cam.height) => Ok(t.clone()),
            _ => {
                let n = cam.width as usize * cam.height as usize;
                let t = Tensor::new(&self.ctx, "render.depth", &[n.max(1)], DType::U32)?;
                self.target = Some((t.clone(), cam.width, cam.height));
                Ok(t)
            }
        }
    }

    /// Records the render of `cam` into `g`: the target is cleared, then
    /// written; returns it (u32 float bits, +inf where nothing is seen).
    pub fn record(&mut self, g: &mut Graph, cam: &Camera) -> Result<Tensor> {
        cam.check()?;
        let t = self.target(cam)?;
        g.fill("render.clear", (&t).into(), FAR_BITS)?;
        if self.n_faces > 0 {
            g.dispatch(
                "render.depth",
                &self.pipeline,
                &[
                    ("V", (&self.vertices).into()),
                    ("F", (&self.faces).into()),
                    ("D", (&t).into()),
                ],
                &push(cam, self.n_faces),
                crate::ops::indirect::grid(u64::from(self.n_faces).div_ceil(u64::from(WG)))?,
            )?;
        }
        Ok(t)
    }

    /// Renders `cam` and reads the depth back (metres, 0 = nothing seen),
    /// row-major `[height][width]`.
    pub fn render(&mut self, cam: &Camera) -> Result<Vec<f32>> {
        let mut g = Graph::new("render");
        let t = self.record(&mut g, cam)?;
        g.compile(&self.ctx)?.run()?;
        Ok(to_depth(&t.read_pod::<u32>()?))
    }
}

/// Float bits from the target → depth with 0 for "nothing seen".
fn to_depth(bits: &[u32]) -> Vec<f32> {
    bits.iter()
        .map(|&b| {
            let z = f32::from_bits(b);
            if z.is_finite() {
                z
            } else {
                0.0
            }
        })
        .collect()
}

fn edge(a: [f32; 2], b: [f32; 2], c: [f32; 2]) -> f32 {
    (b[0] - a[0]) * (c[1] - a[1]) - (b[1] - a[1]) * (c[0] - a[0])
}

fn raster(p: &RenderPush, t: [[f32; 3]; 3], depth: &mut [f32]) {
    let pr = |a: [f32; 3]| [p.k[0] * a[0] / a[2] + p.k[2], p.k[1] * a[1] / a[2] + p.k[3]];
    let (pa, pb, pc) = (pr(t[0]), pr(t[1]), pr(t[2]));
    let area = edge(pa, pb, pc);
    if area.is_nan() || area == 0.0 {
        return;
    }
    let s = if area > 0.0 { 1.0 } else { -1.0 };
    let lo = [0, 1].map(|k| pa[k].min(pb[k].min(pc[k])));
    let hi = [0, 1].map(|k| pa[k].max(pb[k].max(pc[k])));
    let (wm, hm) = ((p.w - 1) as f32, (p.h - 1) as f32);
    if hi[0] < 0.0 || hi[1] < 0.0 || lo[0] > wm || lo[1] > hm {
        return;
    }
    let u0 = (lo[0].ceil() as i32).max(0);
    let v0 = (lo[1].ceil() as i32).max(0);
    let u1 = (hi[0].floor() as i32).min(p.w as i32 - 1);
    let v1 = (hi[1].floor() as i32).min(p.h as i32 - 1);
    let (ia, ib, ic) = (1.0 / t[0][2], 1.0 / t[1][2], 1.0 / t[2][2]);
    let tol = -EDGE_EPS * area.abs();
    for v in v0..=v1 {
        for u in u0..=u1 {
            let q = [u as f32, v as f32];
            let w0 = s * edge(pb, pc, q);
            let w1 = s * edge(pc, pa, q);
            let w2 = s * edge(pa, pb, q);
            if w0 < tol || w1 < tol || w2 < tol {
                continue;
            }
            let z = 1.0 / ((w0 * ia + w1 * ib + w2 * ic) / (s * area));
            let d = &mut depth[v as usize * p.w as usize + u as usize];
            if z > 0.0 && z < *d {
                *d = z;
            }
        }
    }
}

/// CPU twin of [`DepthRenderer::render`].
pub fn render_cpu(mesh: &Mesh, cam: &Camera) -> Result<Vec<f32>> {
    super::metrics::check_mesh("mesh to render", mesh)?;
    cam.check()?;
    let p = push(cam, mesh.faces.len() as u32);
    let mut depth = vec![f32::INFINITY; cam.width as usize * cam.height as usize];
    let to_cam = |x: [f32; 3]| {
        p.rows
            .map(|r| r[0] * x[0] + r[1] * x[1] + r[2] * x[2] + r[3])
    };
    for f in &mesh.faces {
        let t = f.map(|i| to_cam(mesh.vertices[i as usize]));
        let mut o: Vec<[f32; 3]> = Vec::with_capacity(4);
        for i in 0..3 {
            let (a, b) = (t[i], t[(i + 1) % 3]);
            let (ina, inb) = (a[2] >= p.near, b[2] >= p.near);
            if ina {
                o.push(a);
            }
            if ina != inb {
                let s = (p.near - a[2]) / (b[2] - a[2]);
                o.push([a[0] + s * (b[0] - a[0]), a[1] + s * (b[1] - a[1]), p.near]);
            }
        }
        if o.len() >= 3 {
            raster(&p, [o[0], o[1], o[2]], &mut depth);
        }
        if o.len() == 4 {
            raster(&p, [o[0], o[2], o[3]], &mut depth);
        }
    }
    Ok(depth
        .into_iter()
        .map(|z| if z.is_finite() { z } else { 0.0 })
        .collect())
}
