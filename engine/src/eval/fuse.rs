//! TSDF fusion of depth maps into a dense grid on the GPU
//! (shaders/tsdf_fuse.comp), its CPU f32 twin, and the GT mesh built the way
//! ScanNet-style GT builders do: fusion, then marching cubes (the engine's
//! [`MarchingCubes`], on the fused volume in place).
//!
//! Integration (Zeng's tsdf-fusion-python, used by NeuralRecon's and VoRTX's
//! GT and trimming scripts): voxel i sits at `origin + i · voxel_size`; its
//! camera point (x, y, z), z > 0, takes pixel (round(fx·(x/z) + cx),
//! round(fy·(y/z) + cy)) (half away from zero); a depth d in (0,
//! `max_depth`] gives `diff = d − z`, and `diff ≥ −trunc` adds
//! `min(1, diff / trunc)` to the voxel's running average with weight 1.
//! Unobserved voxels (weight 0) become NaN, so marching cubes emits no
//! surface next to them (VoRTX's `tsdf[weight == 0] = nan`); the sign
//! convention is the engine's (T < 0 behind the surface).

use super::Camera;
use crate::error::{Error, Result};
use crate::mesh::{MarchingCubes, Mesh, MeshBudget};
use crate::ops::{pipeline, registry};
use crate::vk::{Binding, CompiledGraph, Context, DType, Graph, Pipeline, SpecValue, Tensor};
use std::sync::Arc;

/// GPU vs CPU twin: the same f32 operations (with `precise`); a voxel whose
/// projection rounds to a different pixel (a tie at .5) takes another depth,
/// so the bound is on the share of voxels that differ by more than
/// [`TOLERANCE`] (absolute, in TSDF units of ±1).
pub const TOLERANCE: f64 = 1e-5;
/// Largest share of voxels outside [`TOLERANCE`].
pub const TIE_SHARE: f64 = 1e-3;

/// Workgroup size of tsdf_fuse.comp.
const WG: u32 = 64;
/// Floats per camera in the camera buffer (3 rows of (R | t), fx, fy, cx, cy).
const CAM_FLOATS: usize = 16;
/// Most frames folded per dispatch.
const MAX_CHUNK: usize = 8;

/// The fusion grid and its parameters.
#[derive(Clone, Copy, Debug, PartialEq, serde::Serialize)]
pub struct FusionGrid {
    /// World position of voxel (0, 0, 0).
    pub origin: [f32; 3],
    pub dims: [u32; 3],
    pub voxel_size: f32,
    /// Truncation distance (metres).
    pub trunc: f32,
    /// Depths above this are ignored (metres).
    pub max_depth: f32,
}

impl FusionGrid {
    /// A grid covering the box `lo..hi` with a margin of `trunc` + one
    /// voxel on every side.
    pub fn around(
        lo: [f32; 3],
        hi: [f32; 3],
        voxel_size: f32,
        trunc: f32,
        max_depth: f32,
    ) -> Result<FusionGrid> {
        let pad = trunc + voxel_size;
        let origin = std::array::from_fn(|k| lo[k] - pad);
        let dims = std::array::from_fn(|k| {
            let n = ((hi[k] - lo[k] + 2.0 * pad) / voxel_size).ceil() + 1.0;
            if n.is_finite() && n >= 1.0 && n < u32::MAX as f32 {
                n as u32
            } else {
                0
            }
        });
        let g = FusionGrid {
            origin,
            dims,
            voxel_size,
            trunc,
            max_depth,
        };
        g.check()?;
        Ok(g)
    }

    pub fn points(&self) -> u64 {
        self.dims.iter().map(|&d| u64::from(d)).product()
    }

    pub fn check(&self) -> Result<()> {
        let ok = self.voxel_size.is_finite()
            && self.voxel_size > 0.0
            && self.trunc.is_finite()
            && self.trunc > 0.0
            && self.max_depth.is_finite()
            && self.max_depth > 0.0
            && self.origin.iter().all(|o| o.is_finite())
            && !self.dims.contains(&0)
            && self.points() <= u64::from(u32::MAX);
        if !ok {
            return Err(Error::invalid(
                "fusion grid",
                format!(
                    "{self:?}: needs a finite origin, positive finite voxel size, truncation and max depth, and 1 ≤ points < 2³²"
                ),
            ));
        }
        Ok(())
    }
}

#[repr(C)]
#[derive(Clone, Copy, Debug, bytemuck::Pod, bytemuck::Zeroable)]
pub struct FusePush {
    pub dims: [u32; 3],
    pub frames: u32,
    pub origin: [f32; 3],
    pub voxel_size: f32,
    pub trunc: f32,
    pub max_depth: f32,
    pub w: u32,
    pub h: u32,
}
const _: () = assert!(std::mem::size_of::<FusePush>() == 48);

fn cam_floats(c: &Camera) -> [f32; CAM_FLOATS] {
    let m = &c.world_to_cam;
    let mut out = [0f32; CAM_FLOATS];
    for r in 0..3 {
        out[4 * r..4 * r + 4].copy_from_slice(&m[r]);
    }
    out[12..].copy_from_slice(&[c.fx, c.fy, c.cx, c.cy]);
    out
}

fn check_frame(i: usize, cam: &Camera, depth: &[f32], w: u32, h: u32) -> Result<()> {
    cam.check()?;
    if (cam.width, cam.height) != (w, h) || depth.len() != w as usize * h as usize {
        return Err(Error::invalid(
            format!("fusion frame {i}"),
            format!(
                "camera {}x{} with {} depth values; the fusion takes {w}x{h}",
                cam.width,
                cam.height,
                depth.len()
            ),
        ));
    }
    Ok(())
}

/// TSDF fusion into a caller-given f32 target (e.g. the volume of a
/// [`MarchingCubes`]), in chunks of frames.
pub struct TsdfFusion {
    ctx: Arc<Context>,
    grid: FusionGrid,
    size: (u32, u32),
    chunk: usize,
    depth: Tensor,
    cams: Tensor,
    weight: Tensor,
    target: Binding,
    integrate: CompiledGraph,
    finalize: Arc<Pipeline>,
    frames: usize,
}

impl TsdfFusion {
    /// Zeroes `target` (f32, at least `grid.points()` values) and the
    /// weights; depth maps are `width`×`height`.
    pub fn new(
        ctx: &Arc<Context>,
        grid: FusionGrid,
        width: u32,
        height: u32,
        target: &Tensor,
    ) -> Result<TsdfFusion> {
        grid.check()?;
        let points = grid.points() as usize;
        if target.dtype() != DType::F32 || target.numel() < points {
            return Err(Error::tensor(
                target.name(),
                format!("the fusion target needs {points} f32 values"),
            ));
        }
        let hw = width as usize * height as usize;
        if hw == 0 {
            return Err(Error::invalid("fusion", "empty depth maps"));
        }
        let per_frame = (hw * 4) as u64;
        let chunk = ((ctx.binding_limit() / per_frame) as usize).clamp(1, MAX_CHUNK);
        if per_frame > ctx.binding_limit() {
            return Err(Error::Budget {
                what: format!("one {width}x{height} depth map in a storage binding"),
                needed: per_frame,
                budget: ctx.binding_limit(),
            });
        }
        let depth = Tensor::new(ctx, "fusion.depth", &[chunk * hw], DType::F32)?;
        let cams = Tensor::new(ctx, "fusion.cams", &[chunk * CAM_FLOATS], DType::F32)?;
        let weight = Tensor::new(ctx, "fusion.weight", &[points], DType::F32)?;
        let target = Binding::range(target.buffer(), 0, points as u64 * 4);
        let spec = |m: u32| [(0, SpecValue::U32(m))];
        let integrate = pipeline::<FusePush>(ctx, &registry::TSDF_FUSE, &spec(0))?;
        let finalize = pipeline::<FusePush>(ctx, &registry::TSDF_FUSE, &spec(1))?;
        let push = FusePush {
            dims: grid.dims,
            frames: chunk as u32,
            origin: grid.origin,
            voxel_size: grid.voxel_size,
            trunc: grid.trunc,
            max_depth: grid.max_depth,
            w: width,
            h: height,
        };
        let dispatch = crate::ops::indirect::grid((points as u64).div_ceil(u64::from(WG)))?;
        let binds = [
            ("D", (&depth).into()),
            ("C", (&cams).into()),
            ("T", target.clone().into()),
            ("W", (&weight).into()),
        ];
        let mut reset = Graph::new("fusion.reset");
        reset.fill("fusion.zero_tsdf", target.clone(), 0)?;
        reset.fill("fusion.zero_weight", (&weight).into(), 0)?;
        reset.compile(ctx)?.run()?;
        let mut g = Graph::new("fusion.integrate");
        g.dispatch("fusion.integrate", &integrate, &binds, &push, dispatch)?;
        Ok(TsdfFusion {
            integrate: g.compile(ctx)?,
            ctx: ctx.clone(),
            grid,
            size: (width, height),
            chunk,
            depth,
            cams,
            weight,
            target,
            finalize,
            frames: 0,
        })
    }

    pub fn grid(&self) -> &FusionGrid {
        &self.grid
    }

    /// Frames integrated so far.
    pub fn frames(&self) -> usize {
        self.frames
    }

    /// Integrates frames (camera at the depth size, depth in metres, 0 =
    /// invalid), in order.
    pub fn integrate(&mut self, frames: &[(Camera, &[f32])]) -> Result<()> {
        let (w, h) = self.size;
        let hw = w as usize * h as usize;
        for (i, (cam, d)) in frames.iter().enumerate() {
            check_frame(self.frames + i, cam, d, w, h)?;
        }
        for chunk in frames.chunks(self.chunk) {
            // A short last chunk is padded with empty depth maps (skipped).
            let mut depth = vec![0f32; self.chunk * hw];
            let mut cams = vec![0f32; self.chunk * CAM_FLOATS];
            for (k, (cam, d)) in chunk.iter().enumerate() {
                depth[k * hw..(k + 1) * hw].copy_from_slice(d);
                cams[k * CAM_FLOATS..(k + 1) * CAM_FLOATS].copy_from_slice(&cam_floats(cam));
            }
            self.depth.write_pod(&depth)?;
            self.cams.write_pod(&cams)?;
            self.integrate.run()?;
            self.frames += chunk.len();
        }
        Ok(())
    }

    /// Records the finalisation (NaN where unobserved) into `g`.
    pub fn record_finalize(&self, g: &mut Graph) -> Result<()> {
        let push = FusePush {
            dims: self.grid.dims,
            frames: 0,
            origin: self.grid.origin,
            voxel_size: self.grid.voxel_size,
            trunc: self.grid.trunc,
            max_depth: self.grid.max_depth,
            w: self.size.0,
            h: self.size.1,
        };
        g.dispatch(
            "fusion.finalize",
            &self.finalize,
            &[
                ("D", (&self.depth).into()),
                ("C", (&self.cams).into()),
                ("T", self.target.clone().into()),
                ("W", (&self.weight).into()),
            ],
            &push,
            crate::ops::indirect::grid(self.grid.points().div_ceil(u64::from(WG)))?,
        )?;
        Ok(())
    }

    /// Finalises and reads back (TSDF with NaN where unobserved, weights).
    pub fn read(&self) -> Result<(Vec<f32>, Vec<f32>)> {
        let mut g = Graph::new("fusion.read");
        self.record_finalize(&mut g)?;
        g.compile(&self.ctx)?.run()?;
        let n = self.grid.points() as usize;
        let t = self.target.buffer.read_bytes(0, n * 4)?;
        Ok((bytemuck::pod_collect_to_vec(&t), self.weight.read_f32()?))
    }
}

/// CPU twin of [`TsdfFusion`] (integrate all frames, then finalise).
pub fn fuse_cpu(grid: &FusionGrid, frames: &[(Camera, &[f32])]) -> Result<(Vec<f32>, Vec<f32>)> {
    grid.check()?;
    let n = grid.points() as usize;
    let (mut t, mut wt) = (vec![0f32; n], vec![0f32; n]);
    let [_, ny, nz] = grid.dims.map(|d| d as usize);
    for (fi, (cam, depth)) in frames.iter().enumerate() {
        check_frame(fi, cam, depth, cam.width, cam.height)?;
        let c = cam_floats(cam);
        let (w, h) = (cam.width as usize, cam.height as usize);
        for i in 0..n {
            let idx = [i / (ny * nz), (i / nz) % ny, i % nz];
            let x: [f32; 3] =
                std::array::from_fn(|k| grid.origin[k] + idx[k] as f32 * grid.voxel_size);
            let row = |r: usize| {
                c[4 * r] * x[0] + c[4 * r + 1] * x[1] + c[4 * r + 2] * x[2] + c[4 * r + 3]
            };
            let cz = row(2);
            if cz.is_nan() || cz <= 0.0 {
                continue;
            }
            let (cx, cy) = (row(0), row(1));
            let u = (c[12] * (cx / cz) + c[14]).round();
            let v = (c[13] * (cy / cz) + c[15]).round();
            if !(u >= 0.0 && v >= 0.0 && u < w as f32 && v < h as f32) {
                continue;
            }
            let d = depth[v as usize * w + u as usize];
            if !(d > 0.0 && d <= grid.max_depth) {
                continue;
            }
            let diff = d - cz;
            if diff < -grid.trunc {
                continue;
            }
            let dist = (diff / grid.trunc).min(1.0);
            let wn = wt[i] + 1.0;
            t[i] = (t[i] * wt[i] + dist) / wn;
            wt[i] = wn;
        }
    }
    for (v, w) in t.iter_mut().zip(&wt) {
        if w.is_nan() || *w <= 0.0 {
            *v = f32::NAN;
        }
    }
    Ok((t, wt))
}

/// Mesh of fused depth maps, all on the GPU: fusion into the volume of a
/// [`MarchingCubes`], finalisation and marching cubes in one graph.
/// `frame(i)` loads frame i of `count` (camera at its depth size, depth in
/// metres); frames are loaded and integrated a chunk at a time.
pub fn mesh_from_depth(
    ctx: &Arc<Context>,
    grid: FusionGrid,
    count: usize,
    size: (u32, u32),
    frame: &mut dyn FnMut(usize) -> Result<(Camera, Vec<f32>)>,
) -> Result<Mesh> {
    grid.check()?;
    if count == 0 {
        return Err(Error::invalid("depth fusion", "no depth frames"));
    }
    let points = grid.points() as usize;
    // First try a budget for a few surface voxels per column; a Budget
    // error retries once with room for every point.
    let mut mesh = None;
    for (v, f) in [(points / 8, points / 4), (points, 2 * points)] {
        let budget = MeshBudget::for_dims(grid.dims, v.max(1024), f.max(2048));
        let mut mc = MarchingCubes::new(ctx, budget)?;
        let mut fusion = TsdfFusion::new(ctx, grid, size.0, size.1, mc.volume())?;
        let mut i = 0;
        while i < count {
            let n = (count - i).min(MAX_CHUNK);
            let loaded = (i..i + n).map(&mut *frame).collect::<Result<Vec<_>>>()?;
            let refs: Vec<(Camera, &[f32])> =
                loaded.iter().map(|(c, d)| (*c, d.as_slice())).collect();
            fusion.integrate(&refs)?;
            i += n;
        }
        let mut g = Graph::new("gt_mesh");
        fusion.record_finalize(&mut g)?;
        mc.record_dense(&mut g, grid.dims, grid.origin, grid.voxel_size)?;
        g.compile(ctx)?.run()?;
        match mc.read_mesh() {
            Err(Error::Budget { what, .. })
                if what.starts_with("mesh") || what.contains("active") =>
            {
                continue
            }
            r => {
                mesh = Some(r?);
                break;
            }
        }
    }
    mesh.ok_or_else(|| Error::invalid("depth fusion", "the mesh exceeds every vertex budget"))
}
