//! Marching cubes on the GPU (shaders/mc_*.comp) and its CPU twin; the
//! semantics and the pipeline are described in the [`crate::mesh`] docs.

use super::tables::{
    self, case_table, edge_axis, edge_corners, interior_vertex, lewiner_table, lewiner_tiling,
    Real, Tiling,
};
use super::Mesh;
use crate::error::{Error, Result};
use crate::ops::{check_storage, indirect, pipeline, registry};
use crate::vk::{Binding, Buffer, Context, DType, Dispatch, Graph, Pipeline, SpecValue, Tensor};
use std::sync::Arc;

/// Buffer sizes of a [`MarchingCubes`].
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct MeshBudget {
    /// Largest dense volume (nx·ny·nz grid points) a recording may use.
    pub max_points: usize,
    /// Vertex capacity; more is reported as [`Error::Budget`].
    pub max_vertices: usize,
    /// Face capacity; more is reported as [`Error::Budget`].
    pub max_faces: usize,
}

impl MeshBudget {
    /// A budget for volumes up to `dims`.
    pub fn for_dims(dims: [u32; 3], max_vertices: usize, max_faces: usize) -> MeshBudget {
        MeshBudget {
            max_points: dims.iter().map(|&d| d as usize).product(),
            max_vertices,
            max_faces,
        }
    }

    /// Active-point capacity: an active point owns a vertex or a triangle, so
    /// within the vertex and face budgets there are at most their sum.
    pub fn max_active(&self) -> usize {
        (self.max_vertices + self.max_faces)
            .min(self.max_points)
            .max(1)
    }
}

#[repr(C)]
#[derive(Clone, Copy, Debug, bytemuck::Pod, bytemuck::Zeroable)]
pub struct ArgsPush {
    pub per_group: u32,
    pub count_index: u32,
    pub cap: u32,
}
const _: () = assert!(std::mem::size_of::<ArgsPush>() == 12);

#[repr(C)]
#[derive(Clone, Copy, Debug, bytemuck::Pod, bytemuck::Zeroable)]
pub struct ScatterPush {
    pub nx: u32,
    pub ny: u32,
    pub nz: u32,
    pub cap: u32,
    pub stride: u32,
}
const _: () = assert!(std::mem::size_of::<ScatterPush>() == 20);

#[repr(C)]
#[derive(Clone, Copy, Debug, bytemuck::Pod, bytemuck::Zeroable)]
pub struct ClassifyPush {
    pub nx: u32,
    pub ny: u32,
    pub nz: u32,
    pub n: u32,
    /// Capacity of the Lewiner cell list.
    pub cap: u32,
}
const _: () = assert!(std::mem::size_of::<ClassifyPush>() == 20);

#[repr(C)]
#[derive(Clone, Copy, Debug, bytemuck::Pod, bytemuck::Zeroable)]
pub struct ReducePush {
    pub n: u32,
    pub n_blocks: u32,
}
const _: () = assert!(std::mem::size_of::<ReducePush>() == 8);

#[repr(C)]
#[derive(Clone, Copy, Debug, bytemuck::Pod, bytemuck::Zeroable)]
pub struct BlocksPush {
    pub n_blocks: u32,
    pub max_verts: u32,
    pub max_faces: u32,
    pub max_active: u32,
}
const _: () = assert!(std::mem::size_of::<BlocksPush>() == 16);

#[repr(C)]
#[derive(Clone, Copy, Debug, bytemuck::Pod, bytemuck::Zeroable)]
pub struct CompactPush {
    pub n: u32,
    pub n_blocks: u32,
    pub max_active: u32,
}
const _: () = assert!(std::mem::size_of::<CompactPush>() == 12);

#[repr(C)]
#[derive(Clone, Copy, Debug, bytemuck::Pod, bytemuck::Zeroable)]
pub struct VertsPush {
    pub nx: u32,
    pub ny: u32,
    pub nz: u32,
    pub max_active: u32,
    pub max_verts: u32,
    pub origin: [f32; 3],
    pub voxel_size: f32,
}
const _: () = assert!(std::mem::size_of::<VertsPush>() == 36);

#[repr(C)]
#[derive(Clone, Copy, Debug, bytemuck::Pod, bytemuck::Zeroable)]
pub struct FacesPush {
    pub nx: u32,
    pub ny: u32,
    pub nz: u32,
    pub max_active: u32,
    pub max_faces: u32,
}
const _: () = assert!(std::mem::size_of::<FacesPush>() == 20);

/// GPU vs CPU twin: counts and faces are exact; vertex coordinates agree to
/// f32 rounding of `origin + size·(p + t)` and of the GPU division (this
/// bound is on max |gpu − cpu| relative to the RMS of the coordinates).
pub const TOLERANCE: f64 = 2e-6;

/// Items per thread of the scan passes (specialization constant 0).
const SCAN_ITEMS: u32 = 4;

/// Counter words written by `mc_scan_blocks`: active points, vertices,
/// faces, overflow flags.
const COUNTERS: usize = 4;
/// Status words written by `mc_scatter`: coordinate flags, max coordinate + 1
/// per axis of the out-of-box voxels, raw voxel count (see the shader).
const STATUS: usize = 8;

/// The canonical f32 NaN the volume is filled with.
const NAN_BITS: u32 = 0x7fc0_0000;

/// What the stages of one recording share: the sizes of its dense volume
/// and scan, the budget's capacities, and the bindings of the per-point
/// buffers.
struct StageShared {
    dims: [u32; 3],
    /// Grid points.
    n: u32,
    /// Scan blocks, and their bytes (16 per block).
    n_blocks: u32,
    blk_bytes: u64,
    max_active: u32,
    max_verts: u32,
    max_faces: u32,
    vol: Binding,
    code: Binding,
    /// Per grid point, its first vertex (the compaction's output).
    vbase: Binding,
}

struct Recorded {
    dims: [u32; 3],
    cap: u32,
}

struct Pipelines {
    args: Arc<Pipeline>,
    scatter: Arc<Pipeline>,
    /// mc_classify specialized per MODE.
    classify: [Arc<Pipeline>; 3],
    reduce: Arc<Pipeline>,
    blocks: Arc<Pipeline>,
    compact: Arc<Pipeline>,
    /// mc_emit_verts: edge vertices, interior vertices.
    verts: [Arc<Pipeline>; 2],
    faces: Arc<Pipeline>,
}

/// GPU marching cubes with buffers sized by a [`MeshBudget`].
pub struct MarchingCubes {
    ctx: Arc<Context>,
    budget: MeshBudget,
    p: Pipelines,
    volume: Tensor,
    code: Tensor,
    vbase: Tensor,
    blocks: Tensor,
    offs: Tensor,
    active: Tensor,
    vertices: Tensor,
    faces: Tensor,
    table: Tensor,
    counters: Tensor,
    status: Tensor,
    /// Processed cells whose case needs Lewiner's tests (points), and their
    /// count (element 0, unclamped).
    lewiner_cells: Tensor,
    lewiner_count: Tensor,
    args: [Arc<Buffer>; 4],
    recorded: Option<Recorded>,
}

fn to_u32(what: &str, v: usize) -> Result<u32> {
    u32::try_from(v).map_err(|_| Error::invalid(what, format!("{v} does not fit in 32 bits")))
}

/// A 2D grid of `groups` workgroups (the shaders linearise it: group
/// (x, y) is number `y · gl_NumWorkGroups.x + x`).
pub(crate) fn grid(groups: u64) -> Result<Dispatch> {
    let groups = groups.max(1);
    let gy = groups.div_ceil(65535);
    if gy > 65535 {
        return Err(Error::invalid(
            "2D dispatch",
            format!("{groups} workgroups exceed 65535²"),
        ));
    }
    Ok(Dispatch::Fixed([groups.div_ceil(gy) as u32, gy as u32, 1]))
}

impl MarchingCubes {
    pub fn new(ctx: &Arc<Context>, budget: MeshBudget) -> Result<MarchingCubes> {
        let items = [(0, SpecValue::U32(SCAN_ITEMS))];
        let mode = |m: u32| [(0, SpecValue::U32(m))];
        let classify = |m: u32| pipeline::<ClassifyPush>(ctx, &registry::MC_CLASSIFY, &mode(m));
        let verts = |m: u32| pipeline::<VertsPush>(ctx, &registry::MC_EMIT_VERTS, &mode(m));
        let p = Pipelines {
            args: pipeline::<ArgsPush>(ctx, &registry::MC_ARGS, &[])?,
            scatter: pipeline::<ScatterPush>(ctx, &registry::MC_SCATTER, &[])?,
            classify: [classify(0)?, classify(1)?, classify(2)?],
            reduce: pipeline::<ReducePush>(ctx, &registry::MC_SCAN_REDUCE, &items)?,
            blocks: pipeline::<BlocksPush>(ctx, &registry::MC_SCAN_BLOCKS, &[])?,
            compact: pipeline::<CompactPush>(ctx, &registry::MC_COMPACT, &items)?,
            verts: [verts(0)?, verts(1)?],
            faces: pipeline::<FacesPush>(ctx, &registry::MC_EMIT_FACES, &[])?,
        };
        let points = budget.max_points.max(1);
        to_u32("mesh budget max_points", points)?;
        to_u32("mesh budget max_vertices", budget.max_vertices)?;
        to_u32("mesh budget max_faces", budget.max_faces)?;
        let block = p.reduce.workgroup_size()[0] as usize * SCAN_ITEMS as usize;
        let n_blocks = points.div_ceil(block);
        let table_words = case_table().gpu_words();
        let table = Tensor::from_u32(ctx, "mc.table", &[table_words.len()], &table_words)?;
        Ok(MarchingCubes {
            volume: Tensor::new(ctx, "mc.volume", &[points], DType::F32)?,
            code: Tensor::new(ctx, "mc.code", &[points], DType::U32)?,
            vbase: Tensor::new(ctx, "mc.vbase", &[points], DType::U32)?,
            blocks: Tensor::new(ctx, "mc.blocks", &[n_blocks, 4], DType::U32)?,
            offs: Tensor::new(ctx, "mc.block_offsets", &[n_blocks, 4], DType::U32)?,
            active: Tensor::new(ctx, "mc.active", &[budget.max_active(), 2], DType::U32)?,
            vertices: Tensor::new(
                ctx,
                "mc.vertices",
                &[budget.max_vertices.max(1), 3],
                DType::F32,
            )?,
            faces: Tensor::new(ctx, "mc.faces", &[budget.max_faces.max(1), 3], DType::U32)?,
            table,
            counters: Tensor::new(ctx, "mc.counters", &[COUNTERS], DType::U32)?,
            status: Tensor::new(ctx, "mc.status", &[STATUS], DType::U32)?,
            lewiner_cells: Tensor::new(
                ctx,
                "mc.lewiner_cells",
                &[budget.max_active()],
                DType::U32,
            )?,
            lewiner_count: Tensor::new(ctx, "mc.lewiner_count", &[4], DType::U32)?,
            args: [
                indirect::args_buffer(ctx, "mc.scatter_args")?,
                indirect::args_buffer(ctx, "mc.verts_args")?,
                indirect::args_buffer(ctx, "mc.faces_args")?,
                indirect::args_buffer(ctx, "mc.lewiner_args")?,
            ],
            ctx: ctx.clone(),
            budget,
            p,
            recorded: None,
        })
    }

    pub fn budget(&self) -> MeshBudget {
        self.budget
    }

    /// Records the whole pipeline into `g`.
    ///
    /// * `coords`: I32 (or U32) `[cap, 3]` or `[cap, 4]` (x, y, z[, batch]) fine
    ///   voxel coordinates, ≥ 0 and inside `dims` (others are skipped and
    ///   reported by [`MarchingCubes::read_mesh`]);
    /// * `tsdf`: storage dtype, `cap` values (`[cap]` or `[cap, 1]`);
    /// * `count`: U32 tensor, element 0 = number of live rows (GPU-written);
    /// * `dims`: the dense volume (reference: max index + 1 per axis), at most
    ///   the budget's `max_points` grid points;
    /// * world vertex = `origin + voxel_size · index`.
    #[allow(clippy::too_many_arguments)]
    pub fn record(
        &mut self,
        g: &mut Graph,
        coords: &Tensor,
        tsdf: &Tensor,
        count: &Tensor,
        dims: [u32; 3],
        origin: [f32; 3],
        voxel_size: f32,
    ) -> Result<()> {
        let s = coords.shape();
        if !matches!(coords.dtype(), DType::I32 | DType::U32)
            || s.len() != 2
            || !(s[1] == 3 || s[1] == 4)
        {
            return Err(Error::tensor(
                coords.name(),
                format!(
                    "voxel coordinates must be i32 [N, 3] or [N, 4]; got {} {s:?}",
                    coords.dtype().name()
                ),
            ));
        }
        let cap = s[0];
        check_storage(&self.ctx, tsdf)?;
        if tsdf.numel() < cap {
            return Err(Error::tensor(
                tsdf.name(),
                format!("has {} values for {cap} voxels", tsdf.numel()),
            ));
        }
        if count.dtype() != DType::U32 || count.numel() < 1 {
            return Err(Error::tensor(
                count.name(),
                "the voxel count must be a u32 tensor",
            ));
        }
        let points = self.check_volume(dims, origin, voxel_size)?;
        let cap32 = to_u32("marching-cubes voxel capacity", cap)?;
        let [nx, ny, nz] = dims;
        let vol = Binding::range(self.volume.buffer(), 0, points * 4);

        self.record_zero_counts(g)?;
        g.fill("mc.fill_nan", vol.clone(), NAN_BITS)?;

        let wg_scatter = self.p.scatter.workgroup_size()[0];
        g.dispatch(
            "mc.scatter_args",
            &self.p.args,
            &[("C", count.into()), ("A", self.args_at(0).into())],
            &ArgsPush {
                per_group: wg_scatter,
                count_index: 0,
                cap: cap32,
            },
            Dispatch::Fixed([1, 1, 1]),
        )?;
        g.dispatch(
            "mc.scatter",
            &self.p.scatter,
            &[
                ("C", count.into()),
                ("X", coords.into()),
                ("S", tsdf.into()),
                ("V", vol.clone().into()),
                ("St", (&self.status).into()),
            ],
            &ScatterPush {
                nx,
                ny,
                nz,
                cap: cap32,
                stride: s[1] as u32,
            },
            self.indirect_at(0),
        )?;
        self.record_stages(g, dims, origin, voxel_size)?;
        self.recorded = Some(Recorded { dims, cap: cap32 });
        Ok(())
    }

    /// Records marching cubes on a dense volume the caller wrote into
    /// [`MarchingCubes::volume`] (f32, `[nx, ny, nz]` with x slowest, NaN
    /// where undefined) by earlier nodes of `g` (e.g. TSDF fusion). Same
    /// output as [`MarchingCubes::record`].
    pub fn record_dense(
        &mut self,
        g: &mut Graph,
        dims: [u32; 3],
        origin: [f32; 3],
        voxel_size: f32,
    ) -> Result<()> {
        self.check_volume(dims, origin, voxel_size)?;
        self.record_zero_counts(g)?;
        self.record_stages(g, dims, origin, voxel_size)?;
        self.recorded = Some(Recorded { dims, cap: 0 });
        Ok(())
    }

    /// Zeroes the status words and the Lewiner cell count.
    fn record_zero_counts(&self, g: &mut Graph) -> Result<()> {
        g.fill("mc.zero_status", (&self.status).into(), 0)?;
        g.fill("mc.zero_lewiner_count", (&self.lewiner_count).into(), 0)?;
        Ok(())
    }

    /// The dense volume buffer (f32, `max_points` values), for
    /// [`MarchingCubes::record_dense`].
    pub fn volume(&self) -> &Tensor {
        &self.volume
    }

    /// Checks the dims against the budget and the world mapping.
    fn check_volume(&self, dims: [u32; 3], origin: [f32; 3], voxel_size: f32) -> Result<u64> {
        if dims.contains(&0) {
            return Err(Error::invalid(
                "marching cubes dims",
                format!("{dims:?} has a zero extent"),
            ));
        }
        let points: u64 = dims.iter().map(|&d| u64::from(d)).product();
        if points > self.budget.max_points as u64 {
            return Err(Error::Budget {
                what: format!("marching-cubes volume points (dims {dims:?})"),
                needed: points,
                budget: self.budget.max_points as u64,
            });
        }
        if !(voxel_size.is_finite() && voxel_size > 0.0) || origin.iter().any(|o| !o.is_finite()) {
            return Err(Error::invalid(
                "marching cubes",
                format!("origin {origin:?} / voxel size {voxel_size} must be finite, size > 0"),
            ));
        }
        Ok(points)
    }

    /// Args buffer `i` as a binding.
    fn args_at(&self, i: usize) -> Binding {
        Binding::whole(&self.args[i])
    }

    /// An indirect dispatch with the workgroup counts of args buffer `i`.
    fn indirect_at(&self, i: usize) -> Dispatch {
        Dispatch::Indirect {
            buffer: self.args[i].clone(),
            offset: 0,
        }
    }

    /// Classification, scans, compaction and emission on the dense volume.
    fn record_stages(
        &mut self,
        g: &mut Graph,
        dims: [u32; 3],
        origin: [f32; 3],
        voxel_size: f32,
    ) -> Result<()> {
        let st = self.stage_shared(dims);
        self.record_classify(g, &st)?;
        self.record_scan(g, &st)?;
        self.record_emit(g, &st, origin, voxel_size)
    }

    /// The sizes and bindings the stages of a `dims` volume share.
    fn stage_shared(&self, dims: [u32; 3]) -> StageShared {
        let points: u64 = dims.iter().map(|&d| u64::from(d)).product();
        let n = points as u32;
        let vol_bytes = points * 4;
        let block = self.p.reduce.workgroup_size()[0] * SCAN_ITEMS;
        let n_blocks = n.div_ceil(block).max(1);
        StageShared {
            dims,
            n,
            n_blocks,
            blk_bytes: u64::from(n_blocks) * 16,
            max_active: self.budget.max_active() as u32,
            max_verts: self.budget.max_vertices as u32,
            max_faces: self.budget.max_faces as u32,
            vol: Binding::range(self.volume.buffer(), 0, vol_bytes),
            code: Binding::range(self.code.buffer(), 0, vol_bytes),
            vbase: Binding::range(self.vbase.buffer(), 0, vol_bytes),
        }
    }

    /// Classifies every cell (case codes, the cells needing Lewiner's
    /// tests), then runs those tests and the empty-edge pass on them.
    fn record_classify(&self, g: &mut Graph, st: &StageShared) -> Result<()> {
        let [nx, ny, nz] = st.dims;
        let wg_classify = self.p.classify[0].workgroup_size()[0];
        let classify_push = ClassifyPush {
            nx,
            ny,
            nz,
            n: st.n,
            cap: st.max_active,
        };
        let classify_bind = [
            ("V", st.vol.clone().into()),
            ("Tab", (&self.table).into()),
            ("Code", st.code.clone().into()),
            ("L", (&self.lewiner_cells).into()),
            ("LC", (&self.lewiner_count).into()),
        ];
        g.dispatch(
            "mc.classify",
            &self.p.classify[0],
            &classify_bind,
            &classify_push,
            grid(u64::from(st.n.div_ceil(wg_classify)))?,
        )?;
        g.dispatch(
            "mc.lewiner_args",
            &self.p.args,
            &[
                ("C", (&self.lewiner_count).into()),
                ("A", self.args_at(3).into()),
            ],
            &ArgsPush {
                per_group: wg_classify,
                count_index: 0,
                cap: st.max_active,
            },
            Dispatch::Fixed([1, 1, 1]),
        )?;
        for (m, label) in [(1, "mc.lewiner_tests"), (2, "mc.lewiner_empty_edges")] {
            g.dispatch(
                label,
                &self.p.classify[m],
                &classify_bind,
                &classify_push,
                self.indirect_at(3),
            )?;
        }
        Ok(())
    }

    /// The block scan of the case codes (per-block sums, block offsets and
    /// totals) and the compaction of the active points.
    fn record_scan(&self, g: &mut Graph, st: &StageShared) -> Result<()> {
        let (n, n_blocks, blk_bytes) = (st.n, st.n_blocks, st.blk_bytes);
        g.dispatch(
            "mc.scan_reduce",
            &self.p.reduce,
            &[
                ("Code", st.code.clone().into()),
                (
                    "B",
                    Binding::range(self.blocks.buffer(), 0, blk_bytes).into(),
                ),
            ],
            &ReducePush { n, n_blocks },
            grid(u64::from(n_blocks))?,
        )?;
        g.dispatch(
            "mc.scan_blocks",
            &self.p.blocks,
            &[
                (
                    "B",
                    Binding::range(self.blocks.buffer(), 0, blk_bytes).into(),
                ),
                ("O", Binding::range(self.offs.buffer(), 0, blk_bytes).into()),
                ("T", (&self.counters).into()),
            ],
            &BlocksPush {
                n_blocks,
                max_verts: st.max_verts,
                max_faces: st.max_faces,
                max_active: st.max_active,
            },
            Dispatch::Fixed([1, 1, 1]),
        )?;
        g.dispatch(
            "mc.compact",
            &self.p.compact,
            &[
                ("Code", st.code.clone().into()),
                ("O", Binding::range(self.offs.buffer(), 0, blk_bytes).into()),
                ("A", (&self.active).into()),
                ("VB", st.vbase.clone().into()),
            ],
            &CompactPush {
                n,
                n_blocks,
                max_active: st.max_active,
            },
            grid(u64::from(n_blocks))?,
        )?;
        Ok(())
    }

    /// The indirect arguments of the emission passes, then the edge
    /// vertices, the interior vertices and the faces.
    fn record_emit(
        &self,
        g: &mut Graph,
        st: &StageShared,
        origin: [f32; 3],
        voxel_size: f32,
    ) -> Result<()> {
        let [nx, ny, nz] = st.dims;
        let (max_active, max_verts, max_faces) = (st.max_active, st.max_verts, st.max_faces);
        let totals = Binding::from(&self.counters);
        let wg_verts = self.p.verts[0].workgroup_size()[0];
        let wg_faces = self.p.faces.workgroup_size()[0];
        for (i, (label, wg)) in [
            (1, ("mc.verts_args", wg_verts)),
            (2, ("mc.faces_args", wg_faces)),
        ] {
            g.dispatch(
                label,
                &self.p.args,
                &[("C", totals.clone().into()), ("A", self.args_at(i).into())],
                &ArgsPush {
                    per_group: wg,
                    count_index: 0,
                    cap: max_active,
                },
                Dispatch::Fixed([1, 1, 1]),
            )?;
        }
        let verts_push = VertsPush {
            nx,
            ny,
            nz,
            max_active,
            max_verts,
            origin,
            voxel_size,
        };
        g.dispatch(
            "mc.emit_verts",
            &self.p.verts[0],
            &[
                ("T", totals.clone().into()),
                ("A", (&self.active).into()),
                ("Code", st.code.clone().into()),
                ("VB", st.vbase.clone().into()),
                ("V", st.vol.clone().into()),
                ("Out", (&self.vertices).into()),
            ],
            &verts_push,
            self.indirect_at(1),
        )?;
        g.dispatch(
            "mc.emit_interior_verts",
            &self.p.verts[1],
            &[
                ("T", (&self.lewiner_count).into()),
                ("A", (&self.lewiner_cells).into()),
                ("Code", st.code.clone().into()),
                ("VB", st.vbase.clone().into()),
                ("V", st.vol.clone().into()),
                ("Out", (&self.vertices).into()),
            ],
            &verts_push,
            self.indirect_at(3),
        )?;
        g.dispatch(
            "mc.emit_faces",
            &self.p.faces,
            &[
                ("T", totals.into()),
                ("A", (&self.active).into()),
                ("Code", st.code.clone().into()),
                ("VB", st.vbase.clone().into()),
                ("Tab", (&self.table).into()),
                ("Out", (&self.faces).into()),
            ],
            &FacesPush {
                nx,
                ny,
                nz,
                max_active,
                max_faces,
            },
            self.indirect_at(2),
        )?;
        Ok(())
    }

    fn recorded(&self) -> Result<&Recorded> {
        self.recorded
            .as_ref()
            .ok_or_else(|| Error::invalid("marching cubes", "read before record"))
    }

    /// The counts of the last run: (vertices, faces), after the checks of
    /// [`MarchingCubes::read_mesh`].
    pub fn counts(&self) -> Result<(usize, usize)> {
        let rec = self.recorded()?;
        let c = self.counters.read_pod::<u32>()?;
        let s = self.status.read_pod::<u32>()?;
        if s[0] & 2 != 0 {
            return Err(Error::invalid(
                "marching-cubes voxels",
                "a voxel coordinate is negative",
            ));
        }
        if s[0] & 1 != 0 {
            for (axis, name) in ["x", "y", "z"].iter().enumerate() {
                if s[1 + axis] > rec.dims[axis] {
                    return Err(Error::Budget {
                        what: format!("marching-cubes volume extent along {name}"),
                        needed: u64::from(s[1 + axis]),
                        budget: u64::from(rec.dims[axis]),
                    });
                }
            }
        }
        if s[0] & 4 != 0 {
            return Err(Error::Budget {
                what: "marching-cubes voxels (coordinate rows)".into(),
                needed: u64::from(s[4]),
                budget: u64::from(rec.cap),
            });
        }
        let lc = self.lewiner_count.read_pod::<u32>()?;
        if lc[0] as usize > self.budget.max_active() {
            return Err(Error::Budget {
                what: "marching-cubes cells needing Lewiner's tests".into(),
                needed: u64::from(lc[0]),
                budget: self.budget.max_active() as u64,
            });
        }
        let flags = c[3];
        if flags & 1 != 0 {
            return Err(Error::Budget {
                what: "mesh vertices".into(),
                needed: u64::from(c[1]),
                budget: self.budget.max_vertices as u64,
            });
        }
        if flags & 2 != 0 {
            return Err(Error::Budget {
                what: "mesh faces".into(),
                needed: u64::from(c[2]),
                budget: self.budget.max_faces as u64,
            });
        }
        if flags & 4 != 0 {
            return Err(Error::Budget {
                what: "marching-cubes active points".into(),
                needed: u64::from(c[0]),
                budget: self.budget.max_active() as u64,
            });
        }
        Ok((c[1] as usize, c[2] as usize))
    }

    /// Reads the mesh of the last run (counts, overflow checks, then only the
    /// used part of the vertex and face buffers).
    pub fn read_mesh(&self) -> Result<Mesh> {
        let (nv, nf) = self.counts()?;
        let vb = self.vertices.buffer().read_bytes(0, nv * 12)?;
        let fb = self.faces.buffer().read_bytes(0, nf * 12)?;
        Ok(Mesh {
            vertices: bytemuck::pod_collect_to_vec(&vb),
            faces: bytemuck::pod_collect_to_vec(&fb),
        })
    }

    /// The dense TSDF volume T of the last run (`[nx, ny, nz]`, x slowest,
    /// NaN where no voxel), e.g. for [`super::write_tsdf`].
    pub fn read_volume(&self) -> Result<Vec<f32>> {
        let rec = self.recorded()?;
        let n: usize = rec.dims.iter().map(|&d| d as usize).product();
        let b = self.volume.buffer().read_bytes(0, n * 4)?;
        Ok(bytemuck::pod_collect_to_vec(&b))
    }

    /// The GPU output buffers (vertices f32 `[max_vertices, 3]`, faces u32
    /// `[max_faces, 3]`) and the counters (element 1 = vertices, 2 = faces,
    /// unclamped; 3 = overflow flags),
    /// for consumers that stay on the GPU.
    pub fn outputs(&self) -> (&Tensor, &Tensor, &Tensor) {
        (&self.vertices, &self.faces, &self.counters)
    }
}

// ---------------------------------------------------------------------------
// CPU twin
// ---------------------------------------------------------------------------

fn finite(v: f32) -> bool {
    !v.is_nan()
}

fn inside(t: f32) -> bool {
    -t > 0.0
}

/// A processed cell: case, finite mask of its corners and Lewiner tiling.
#[derive(Clone, Copy)]
struct Cell {
    case: u32,
    fin: u32,
    tiling: Tiling,
    /// Lewiner's joined ambiguous faces, compressed (bit i = i-th one).
    joined: u32,
}

/// Code bit of a point whose cell has the interior vertex (mc_common.glsl).
const CODE_INTERIOR: u32 = 1 << 24;
/// Code bits of the compressed joined ambiguous faces (mc_common.glsl).
const CODE_JOINED_SHIFT: u32 = 26;

fn point_of(lin: usize, dims: [usize; 3]) -> [usize; 3] {
    let [_, ny, nz] = dims;
    [lin / (ny * nz), (lin / nz) % ny, lin % nz]
}

/// The cell at minimum corner `lin` if it is processed (far corner finite).
fn cell_at<F: Real>(vol: &[f32], dims: [usize; 3], lin: usize) -> Option<Cell> {
    let [nx, ny, nz] = dims;
    let st = [ny * nz, nz, 1];
    let pt = point_of(lin, dims);
    if pt[0] + 1 >= nx
        || pt[1] + 1 >= ny
        || pt[2] + 1 >= nz
        || !finite(vol[lin + st[0] + st[1] + st[2]])
    {
        return None;
    }
    let mut case = 0u32;
    let mut fin = 0u32;
    let mut v = [F::ZERO; 8];
    for (k, vk) in v.iter_mut().enumerate() {
        let o = tables::corner_offset(k);
        let t = vol[lin + o[0] as usize * st[0] + o[1] as usize * st[1] + o[2] as usize];
        if inside(t) {
            case |= 1 << k;
        }
        if finite(t) {
            fin |= 1 << k;
        }
        *vk = F::of(-t);
    }
    let tiling = lewiner_tiling(case as usize, &v);
    let lc = &lewiner_table()[case as usize];
    // The variant: joined ambiguous faces, or for case 4 the tube.
    let joined = if lc.kind == tables::LewinerKind::Case4 {
        u32::from(tables::case4_tunnel(case as usize, &v))
    } else if tables::case10_tunnel(case as usize, &v) {
        4
    } else {
        u32::from(tables::compress_joined(
            lc.ambiguous,
            tables::lewiner_joined(case as usize, &v),
        ))
    };
    Some(Cell {
        case,
        fin,
        tiling,
        joined,
    })
}

/// The per-point code of `mc_classify` (layout in shaders/mc_common.glsl).
fn classify(
    vol: &[f32],
    dims: [usize; 3],
    lin: usize,
    cells: &[Option<Cell>],
    words: &[u32],
) -> u32 {
    let st = [dims[1] * dims[2], dims[2], 1];
    let pt = point_of(lin, dims);
    // A cell contributes its edges unless Lewiner emits nothing there.
    let emits = |c: [usize; 3]| {
        cells[c[0] * st[0] + c[1] * st[1] + c[2]].is_some_and(|c| c.tiling != Tiling::Empty)
    };
    let t0 = vol[lin];
    let mut code = 0u32;
    for a in 0..3 {
        if !finite(t0) || pt[a] + 1 >= dims[a] {
            continue;
        }
        let t1 = vol[lin + st[a]];
        if !finite(t1) || inside(t0) == inside(t1) {
            continue;
        }
        let [u, v] = tables::OTHER_AXES[a];
        let any = (0..4).any(|d| {
            let (du, dv) = (d & 1, d >> 1);
            if pt[u] < du || pt[v] < dv {
                return false;
            }
            let mut c = pt;
            c[u] -= du;
            c[v] -= dv;
            emits(c)
        });
        if any {
            code |= 1 << a;
        }
    }
    if let Some(c) = cells[lin] {
        code |= c.joined << CODE_JOINED_SHIFT;
        if c.tiling == Tiling::Interior {
            code |= CODE_INTERIOR;
        }
        let emitted = match c.tiling {
            Tiling::Empty => 0,
            _ => valid_triangles(c.case as usize, c.fin, code, words).count() as u32,
        };
        code |= (c.case << 3) | (emitted << 11) | (c.fin << 16);
    }
    code
}

/// Vertices emitted by the point with this code (owned edges, then the
/// interior vertex of its cell).
fn code_verts(c: u32) -> u32 {
    (c & 7).count_ones() + (c >> 24 & 1)
}

/// The cell's triangles (GPU table layout) whose edges all have finite
/// corners: the classic ones, or for a case with an ambiguous face its
/// variant for the joined faces in `code`, with the interior vertex (edge
/// index [`tables::CENTRE`]; all corners are finite then) if `code` says so.
fn valid_triangles(
    case: usize,
    fin: u32,
    code: u32,
    words: &[u32],
) -> impl Iterator<Item = [usize; 3]> + '_ {
    let base = case * tables::GPU_WORDS_PER_CASE;
    let vi = words[base + tables::GPU_VARIANT_WORD];
    let (first, nt) = if vi == u32::MAX {
        (base + tables::GPU_TRIS_WORD, (words[base] & 255) as usize)
    } else {
        let vb = 256 * tables::GPU_WORDS_PER_CASE
            + (vi + (code >> CODE_JOINED_SHIFT)) as usize * tables::GPU_WORDS_PER_VARIANT;
        if code & CODE_INTERIOR != 0 {
            (vb + 6, ((words[vb] >> 8) & 255) as usize)
        } else {
            (vb + 1, (words[vb] & 255) as usize)
        }
    };
    (0..nt).filter_map(move |t| {
        let mut tri = [0usize; 3];
        for (j, e) in tri.iter_mut().enumerate() {
            let n = 3 * t + j;
            *e = ((words[first + n / 8] >> (4 * (n % 8))) & 15) as usize;
            if *e == usize::from(tables::CENTRE) {
                continue;
            }
            let (lo, hi) = edge_corners(*e);
            if (fin >> lo) & 1 == 0 || (fin >> hi) & 1 == 0 {
                return None;
            }
        }
        Some(tri)
    })
}

/// Arithmetic of the CPU twin's Lewiner tests and vertex positions.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Default)]
pub enum Precision {
    /// f32, as the GPU (the twin of [`MarchingCubes`]).
    #[default]
    F32,
    /// f64, as scikit-image (which reads the f32 volume into doubles).
    F64,
}

/// CPU twin on a dense volume T (`[nx, ny, nz]`, x slowest, NaN = undefined).
/// Same output (order included) as [`MarchingCubes`].
pub fn marching_cubes_volume_cpu(
    volume: &[f32],
    dims: [u32; 3],
    origin: [f32; 3],
    voxel_size: f32,
) -> Result<Mesh> {
    marching_cubes_volume_cpu_with(volume, dims, origin, voxel_size, Precision::F32)
}

/// [`marching_cubes_volume_cpu`] in a chosen [`Precision`] (F64 follows the
/// reference's doubles; it may differ from the GPU in near-tie decisions and
/// in the last bits of positions).
pub fn marching_cubes_volume_cpu_with(
    volume: &[f32],
    dims: [u32; 3],
    origin: [f32; 3],
    voxel_size: f32,
    precision: Precision,
) -> Result<Mesh> {
    match precision {
        Precision::F32 => mc_volume::<f32>(volume, dims, origin, voxel_size),
        Precision::F64 => mc_volume::<f64>(volume, dims, origin, voxel_size),
    }
}

fn mc_volume<F: Real>(
    volume: &[f32],
    dims: [u32; 3],
    origin: [f32; 3],
    voxel_size: f32,
) -> Result<Mesh> {
    let d = dims.map(|v| v as usize);
    let n: usize = d.iter().product();
    if volume.len() != n {
        return Err(Error::invalid(
            "marching cubes volume",
            format!("{} values for dims {dims:?}", volume.len()),
        ));
    }
    let words = case_table().gpu_words();
    let cells: Vec<Option<Cell>> = (0..n).map(|lin| cell_at::<F>(volume, d, lin)).collect();
    let codes: Vec<u32> = (0..n)
        .map(|lin| classify(volume, d, lin, &cells, &words))
        .collect();
    let mut vbase = vec![0u32; n];
    let mut nv = 0u32;
    for (lin, &c) in codes.iter().enumerate() {
        vbase[lin] = nv;
        nv += code_verts(c);
    }
    let st = [d[1] * d[2], d[2], 1];
    let world = |q: [F; 3]| {
        let q = q.map(|x| x.to_f32());
        [0, 1, 2].map(|i| origin[i] + voxel_size * q[i])
    };
    let corners = |lin: usize| {
        let mut v = [F::ZERO; 8];
        for (k, vk) in v.iter_mut().enumerate() {
            let o = tables::corner_offset(k);
            *vk =
                F::of(-volume[lin + o[0] as usize * st[0] + o[1] as usize * st[1] + o[2] as usize]);
        }
        v
    };
    let mut mesh = Mesh::default();
    for (lin, &c) in codes.iter().enumerate() {
        let pt = point_of(lin, d).map(|x| F::of(x as f32));
        let v0 = F::of(volume[lin]).abs();
        for a in 0..3 {
            if c & (1 << a) == 0 {
                continue;
            }
            let v1 = F::of(volume[lin + st[a]]).abs();
            let mut q = pt;
            q[a] = q[a] + v0 / (v0 + v1);
            mesh.vertices.push(world(q));
        }
        if c & CODE_INTERIOR != 0 {
            let o = interior_vertex(&corners(lin));
            mesh.vertices.push(world([0, 1, 2].map(|i| pt[i] + o[i])));
        }
    }
    let edge_vertex = |lin: usize, e: usize| {
        let (lo, _) = edge_corners(e);
        let a = edge_axis(e);
        let o = tables::corner_offset(lo);
        let owner = lin + o[0] as usize * st[0] + o[1] as usize * st[1] + o[2] as usize;
        vbase[owner] + (codes[owner] & ((1 << a) - 1)).count_ones()
    };
    for (lin, &c) in codes.iter().enumerate() {
        if (c >> 11) & 31 == 0 {
            continue;
        }
        let case = ((c >> 3) & 255) as usize;
        let fin = (c >> 16) & 255;
        let centre = vbase[lin] + (c & 7).count_ones();
        for tri in valid_triangles(case, fin, c, &words) {
            mesh.faces.push(tri.map(|e| {
                if e == usize::from(tables::CENTRE) {
                    centre
                } else {
                    edge_vertex(lin, e)
                }
            }));
        }
    }
    Ok(mesh)
}

/// Number of processed cells per Lewiner tiling class (plain, interior
/// vertex, empty) and per [`tables::LewinerKind`] with all corners finite,
/// for reports: `(tilings, kinds)`.
pub fn lewiner_census(
    volume: &[f32],
    dims: [u32; 3],
    precision: Precision,
) -> ([usize; 3], [usize; 6]) {
    let d = dims.map(|v| v as usize);
    let n: usize = d.iter().product();
    let mut tilings = [0usize; 3];
    let mut kinds = [0usize; 6];
    for lin in 0..n.min(volume.len()) {
        let c = match precision {
            Precision::F32 => cell_at::<f32>(volume, d, lin),
            Precision::F64 => cell_at::<f64>(volume, d, lin),
        };
        if let Some(c) = c {
            tilings[c.tiling as usize] += 1;
            if c.fin == 255 {
                kinds[lewiner_table()[c.case as usize].kind as usize] += 1;
            }
        }
    }
    (tilings, kinds)
}

/// Scatters sparse voxels into the dense volume T (NaN elsewhere), with the
/// GPU's coordinate checks.
pub fn dense_volume(coords: &[[i32; 3]], tsdf: &[f32], dims: [u32; 3]) -> Result<Vec<f32>> {
    if coords.len() != tsdf.len() {
        return Err(Error::invalid(
            "marching cubes voxels",
            format!(
                "{} coordinates for {} TSDF values",
                coords.len(),
                tsdf.len()
            ),
        ));
    }
    let d = dims.map(|v| v as usize);
    let mut vol = vec![f32::NAN; d.iter().product()];
    for (c, &t) in coords.iter().zip(tsdf) {
        if c.iter().any(|&v| v < 0) {
            return Err(Error::invalid(
                "marching-cubes voxels",
                "a voxel coordinate is negative",
            ));
        }
        for (axis, name) in ["x", "y", "z"].iter().enumerate() {
            if c[axis] as u32 >= dims[axis] {
                let needed = coords.iter().map(|c| c[axis] as i64 + 1).max().unwrap_or(0);
                return Err(Error::Budget {
                    what: format!("marching-cubes volume extent along {name}"),
                    needed: needed as u64,
                    budget: u64::from(dims[axis]),
                });
            }
        }
        vol[(c[0] as usize * d[1] + c[1] as usize) * d[2] + c[2] as usize] = t;
    }
    Ok(vol)
}

/// CPU twin of [`MarchingCubes`] on sparse voxels.
pub fn marching_cubes_cpu(
    coords: &[[i32; 3]],
    tsdf: &[f32],
    dims: [u32; 3],
    origin: [f32; 3],
    voxel_size: f32,
) -> Result<Mesh> {
    let vol = dense_volume(coords, tsdf, dims)?;
    marching_cubes_volume_cpu(&vol, dims, origin, voxel_size)
}

/// Dims of the reference's dense volume: max coordinate + 1 per axis.
pub fn bounding_dims(coords: &[[i32; 3]]) -> [u32; 3] {
    let mut d = [0u32; 3];
    for c in coords {
        for a in 0..3 {
            d[a] = d[a].max(c[a].max(-1).wrapping_add(1) as u32);
        }
    }
    d
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A single 2×2×2 cell with corner values v = −T (our corner order).
    fn cell(v: [f32; 8]) -> Vec<f32> {
        let mut vol = vec![0f32; 8];
        for (k, &x) in v.iter().enumerate() {
            let o = tables::corner_offset(k);
            vol[(o[0] * 2 + o[1]) as usize * 2 + o[2] as usize] = -x;
        }
        vol
    }

    fn both(vol: &[f32], dims: [u32; 3]) -> Mesh {
        let a = marching_cubes_volume_cpu(vol, dims, [0.0; 3], 1.0)
            .unwrap_or_else(|e| panic!("f32 twin: {e}"));
        let b = marching_cubes_volume_cpu_with(vol, dims, [0.0; 3], 1.0, Precision::F64)
            .unwrap_or_else(|e| panic!("f64 twin: {e}"));
        assert_eq!(a.vertices.len(), b.vertices.len());
        assert_eq!(a.faces, b.faces);
        a
    }

    fn off_grid(m: &Mesh) -> Vec<[f32; 3]> {
        m.vertices
            .iter()
            .copied()
            .filter(|p| p.iter().filter(|x| (*x - x.round()).abs() > 1e-6).count() >= 2)
            .collect()
    }

    fn close(a: [f32; 3], b: [f64; 3]) -> bool {
        (0..3).all(|k| (f64::from(a[k]) - b[k]).abs() < 1e-6)
    }

    #[test]
    fn mesh_lewiner_case10() {
        // Case 10: inside corners 0, 1, 6, 7 (two opposite x edges); the
        // ambiguous faces are x = 0 (inside 0, 6) and x = 1 (inside 1, 7).
        // Face x = 0: 0.8·0.8 − 0.2·0.2 > 0, inside joined. Face x = 1 with
        // the magnitudes swapped: 0.2·0.2 − 0.8·0.8 < 0, separated. The tests
        // disagree: tiling 10.2, 8 edge vertices + 1 interior vertex, which
        // is the centre of mass with weights 1/|v|: per axis, half the weight
        // (5 + 1.25 of 25) sits at 1, so (0.5, 0.5, 0.5).
        let (hi, lo) = (0.8f32, 0.2f32);
        let v = [hi, lo, -lo, -hi, -lo, -hi, hi, lo];
        assert_eq!(
            lewiner_table()[0b1100_0011].kind,
            tables::LewinerKind::TwoFaces
        );
        let m = both(&cell(v), [2, 2, 2]);
        assert_eq!(m.vertices.len(), 9);
        let g = off_grid(&m);
        assert_eq!(g.len(), 1);
        assert!(close(g[0], [0.5, 0.5, 0.5]), "{g:?}");
        // The fan: one triangle per intersected edge, all using the centre.
        // Vertex order: point 0's own edges (y, z), then its cell's centre.
        assert_eq!(m.faces.len(), 8);
        assert!(close(m.vertices[2], [0.5, 0.5, 0.5]));
        assert!(m.faces.iter().all(|f| f[2] == 2));
        // Both faces joined (10.1.1'), or both separated (10.1.1 / 10.1.2,
        // whose tunnel has no interior vertex): edge vertices only.
        for v in [
            [hi, hi, -lo, -lo, -lo, -lo, hi, hi],
            [lo, lo, -hi, -hi, -hi, -hi, lo, lo],
        ] {
            let m = both(&cell(v), [2, 2, 2]);
            assert_eq!(m.vertices.len(), 8);
            assert!(off_grid(&m).is_empty());
        }
    }

    #[test]
    fn mesh_lewiner_case13() {
        // Case 13: inside corners 0, 3, 5, 6 (a tetrahedron); every face is
        // ambiguous, 12 edge vertices.
        let c13 = (1 << 0) | (1 << 3) | (1 << 5) | (1 << 6);
        assert_eq!(lewiner_table()[c13].kind, tables::LewinerKind::Case13);
        let vals = |inside: [f32; 4], outside: f32| {
            let mut v = [-outside; 8];
            for (c, x) in [0, 3, 5, 6].into_iter().zip(inside) {
                v[c] = x;
            }
            v
        };
        // Inside corner 0 strong: the 3 faces around it are joined
        // (0.9·0.3 − 0.25 > 0), the others not (0.09 − 0.25 < 0): 13.4,
        // interior vertex. Weights 1/|v|: 1/0.9 at corner 0, 1/0.3 at 3, 5,
        // 6, 2 at the outside corners (sum 1/0.9 + 10 + 8): along each axis
        // two inside corners (3, 5 or 6) and two outside ones at 1.
        let v = vals([0.9, 0.3, 0.3, 0.3], 0.5);
        let m = both(&cell(v), [2, 2, 2]);
        assert_eq!(m.vertices.len(), 13);
        let ff = 1.0 / 0.9 + 3.0 / 0.3 + 4.0 / 0.5;
        let x = (2.0 / 0.3 + 2.0 / 0.5) / ff;
        assert!(close(off_grid(&m)[0], [x, x, x]), "{:?}", off_grid(&m));
        // Inside corners 3, 5, 6 strong: the 3 faces around the OUTSIDE
        // corner 7 are joined (0.49 − 0.25 > 0), those around 0 are not
        // (0.21 − 0.25 < 0): 13.5, no interior vertex.
        let m = both(&cell(vals([0.3, 0.7, 0.7, 0.7], 0.5)), [2, 2, 2]);
        assert_eq!(m.vertices.len(), 12);
        // Two adjacent faces joined (x = 1 and y = 1, sharing corner 3):
        // 0.9·0.4 > 0.25 there, 0.4·0.4, 0.2·0.4 and 0.2·0.9 < 0.25 on the
        // other four: 13.3, interior vertex.
        let m = both(&cell(vals([0.2, 0.9, 0.4, 0.4], 0.5)), [2, 2, 2]);
        assert_eq!(m.vertices.len(), 13);
        // All magnitudes equal: every face degenerate, counted joined:
        // 13.1', no interior vertex (the sign-only volume's situation).
        let m = both(&cell(vals([0.5; 4], 0.5)), [2, 2, 2]);
        assert_eq!(m.vertices.len(), 12);
        // Impossible sets emit nothing (only reachable through degenerate
        // face tests): the decision itself.
        assert_eq!(tables::case13_tiling(c13, 0b00_0011), Tiling::Empty);
        assert_eq!(tables::case13_tiling(c13, 0b11_1100), Tiling::Empty);
        assert_eq!(tables::case13_tiling(c13, 0b01_0011), Tiling::Empty);
    }

    #[test]
    fn mesh_lewiner_case7() {
        // Case 7: inside corners 1, 2, 4 (pairwise diagonal on the faces
        // z = 0, y = 0, x = 0, each with outside corner 0 and the fourth).
        // A face joins the inside corners iff v_a·v_c > v_0·v_d there.
        // Corner 0 weak (−0.1) and corner 7 strong: faces around corner 0
        // all joined: 7.4 (no interior vertex). Make face x = 0 (corners 0,
        // 2, 4, 6) separated via a strong corner 6: exactly two joined, 7.3
        // with the interior vertex.
        let c7 = (1 << 1) | (1 << 2) | (1 << 4);
        assert_eq!(lewiner_table()[c7].kind, tables::LewinerKind::Case7);
        let base = [-0.1f32, 0.5, 0.5, -0.5, 0.5, -0.5, -0.5, -0.5];
        let m = both(&cell(base), [2, 2, 2]);
        assert_eq!(m.vertices.len(), 9);
        assert!(off_grid(&m).is_empty());
        let mut v = base;
        v[6] = -0.9; // face x = 0: 0.5·0.5 − 0.1·0.9 > 0 still joined
        v[0] = -0.4; // now 0.25 − 0.36 < 0 on x = 0; 0.25 − 0.2 > 0 on y = 0, z = 0
        let m = both(&cell(v), [2, 2, 2]);
        assert_eq!(m.vertices.len(), 10);
        assert_eq!(off_grid(&m).len(), 1);
    }

    #[test]
    fn mesh_lewiner_kinds() {
        // Kinds per (inside count, ambiguous faces), and the counts of
        // cases per kind (Lewiner: case 6: 48, 7: 16, 10 + 12: 6 + 24, 13: 2).
        let t = lewiner_table();
        let mut n = [0usize; 6];
        for c in t {
            n[c.kind as usize] += 1;
        }
        assert_eq!(n, [256 - 48 - 16 - 30 - 2 - 8, 48, 16, 30, 2, 8]);
        for f in 0..6 {
            let a = tables::face_a_corner(f);
            let (axis, side) = tables::FACES[f];
            assert_eq!((a >> axis) & 1, side);
        }
        // Case 6's interior test never contradicts its face test in exact
        // arithmetic (the slice through the reference edge's zero sees the
        // face's saddle sign), so 6.1.2 does not occur on generic data
        // (only at exact ties: mesh_lewiner_case6_tie).
        let mut r = 12345u64;
        let mut rnd = || {
            r = r
                .wrapping_mul(6364136223846793005)
                .wrapping_add(1442695040888963407);
            ((r >> 33) as f64 / (1u64 << 31) as f64) as f32
        };
        for (ci, lc) in t.iter().enumerate() {
            if lc.kind != tables::LewinerKind::Case6 {
                continue;
            }
            for _ in 0..200 {
                let v: [f64; 8] = std::array::from_fn(|k| {
                    let m = f64::from(rnd()) + 1e-3;
                    if (ci >> k) & 1 == 1 {
                        m
                    } else {
                        -m
                    }
                });
                assert_eq!(lewiner_tiling(ci, &v), Tiling::Plain);
            }
        }
    }

    #[test]
    fn mesh_lewiner_case6_tie() {
        // Case 6 with 5 inside corners (outside: the pair 0, 1 and the lone
        // corner 6) and every |v| = 0.5: the face test is degenerate, which
        // for this polarity means "not joined", and on the reference edge
        // t = 0.5 / (1 + ε) is just below 0.5, so the other values on the
        // slice are −0.5 + t < 0 or 0.5 − t > 0 and only two of them are ≥ 0:
        // tiling 6.1.2 with the interior vertex at the centre (scikit-image
        // gives 13622 of these on case-a's sign-only volume). Both twins agree.
        let ci = 255 - ((1 << 0) | (1 << 1) | (1 << 6));
        assert_eq!(lewiner_table()[ci].kind, tables::LewinerKind::Case6);
        let v: [f32; 8] = std::array::from_fn(|k| if (ci >> k) & 1 == 1 { 0.5 } else { -0.5 });
        let m = both(&cell(v), [2, 2, 2]);
        assert_eq!(off_grid(&m).len(), 1);
        assert!(close(off_grid(&m)[0], [0.5, 0.5, 0.5]));
        // Corner 7 (not on the ambiguous face x = 0) at 0.7: still the tie,
        // interior vertex at (3·2 + 1/0.7) / (7·2 + 1/0.7) = 0.48148 per
        // axis; corner 2 (on that face) at 0.7: no tie, 6.1.1, 7 vertices
        // (both as scikit-image 0.26).
        let mut v2 = v;
        v2[7] = 0.7;
        let m = both(&cell(v2), [2, 2, 2]);
        let x = (6.0 + 1.0 / 0.7) / (14.0 + 1.0 / 0.7);
        assert!(close(off_grid(&m)[0], [x, x, x]), "{:?}", off_grid(&m));
        let mut v3 = v;
        v3[2] = 0.7;
        let m = both(&cell(v3), [2, 2, 2]);
        assert!(off_grid(&m).is_empty());
        assert_eq!(m.vertices.len(), 7);
    }

    #[test]
    fn mesh_lewiner_case4_tube() {
        // Case 4: inside corners 0 and 7 (a body diagonal), 6 edge vertices.
        // Strong inside values (0.9 against −0.1): Lewiner's interior test
        // finds them connected through the cell, tiling 4.2, a tube of 6
        // triangles; weak ones (0.1 against −0.9, or 0.5 against −0.3): 4.1,
        // two triangles (face counts as scikit-image 0.26 gives them).
        let c4 = (1 << 0) | (1 << 7);
        assert_eq!(lewiner_table()[c4].kind, tables::LewinerKind::Case4);
        for (inside, outside, faces) in [(0.9f32, 0.1f32, 6), (0.1, 0.9, 2), (0.5, 0.3, 2)] {
            let mut v = [-outside; 8];
            v[0] = inside;
            v[7] = inside;
            let m = both(&cell(v), [2, 2, 2]);
            assert_eq!(
                (m.vertices.len(), m.faces.len()),
                (6, faces),
                "{inside} / {outside}"
            );
        }
    }

    #[test]
    fn mesh_lewiner_case10_tube() {
        // Case 10 (inside 0, 1, 6, 7; ambiguous faces x = 0 and x = 1).
        // Values from a random search against scikit-image 0.26, which
        // gives tiling 10.1.2 (both faces separated, e.g. x = 0: 0.19·0.37
        // < 0.12·0.97; case 4's test along x finds the tunnel): a tube of 8
        // triangles, no interior vertex. Raising corner 7 to 0.8 joins the
        // face x = 1 (0.97·0.8 > 0.17·0.95): 10.2, 9 vertices, 8 faces.
        let ci = (1 << 0) | (1 << 1) | (1 << 6) | (1 << 7);
        assert!(tables::is_case10(ci));
        for (v, nv, nf) in [
            (
                [0.19f32, 0.97, -0.12, -0.17, -0.97, -0.95, 0.37, 0.15],
                8,
                8,
            ),
            ([0.25, 0.69, -0.76, -0.67, -0.29, -0.21, 0.73, 0.13], 8, 8),
            ([0.19, 0.97, -0.12, -0.17, -0.97, -0.95, 0.37, 0.8], 9, 8),
        ] {
            let m = both(&cell(v), [2, 2, 2]);
            assert_eq!((m.vertices.len(), m.faces.len()), (nv, nf), "{v:?}");
        }
    }

    /// Developer cross-check against scikit-image (not run by default; no
    /// Python here): for each `*.vol` in `$CVRECON_MC_XCHECK` (3 × u32 dims,
    /// then f32 T in `[x, y, z]` order) writes `*.mesh` (u32 vertex and face
    /// counts, f32 vertices, u32 faces) from the f64 twin.
    #[test]
    #[ignore = "needs $CVRECON_MC_XCHECK"]
    fn mesh_xcheck_dump() -> std::result::Result<(), Box<dyn std::error::Error>> {
        let Ok(dir) = std::env::var("CVRECON_MC_XCHECK") else {
            return Ok(());
        };
        let le4 = |c: &[u8]| [c[0], c[1], c[2], c[3]];
        for e in std::fs::read_dir(&dir)? {
            let p = e?.path();
            if p.extension().is_none_or(|x| x != "vol") {
                continue;
            }
            let b = std::fs::read(&p)?;
            let d: Vec<u32> = b[..12]
                .chunks_exact(4)
                .map(|c| u32::from_le_bytes(le4(c)))
                .collect();
            let dims = [d[0], d[1], d[2]];
            let vol: Vec<f32> = b[12..]
                .chunks_exact(4)
                .map(|c| f32::from_le_bytes(le4(c)))
                .collect();
            let m = marching_cubes_volume_cpu_with(&vol, dims, [0.0; 3], 1.0, Precision::F64)?;
            let mut out = Vec::new();
            out.extend((m.vertices.len() as u32).to_le_bytes());
            out.extend((m.faces.len() as u32).to_le_bytes());
            out.extend(bytemuck::cast_slice::<[f32; 3], u8>(&m.vertices));
            out.extend(bytemuck::cast_slice::<[u32; 3], u8>(&m.faces));
            std::fs::write(p.with_extension("mesh"), out)?;
        }
        Ok(())
    }
}
