//! Marching cubes on the GPU (shaders/mc_*.comp); the semantics and the
//! pipeline are described in the [`crate::mesh`] docs, the push constants
//! are in `mesh::params` and the CPU twin in [`crate::mesh::reference`].

pub use super::params::{
    BlocksPush, ClassifyPush, CompactPush, FacesPush, ReducePush, ScatterPush, VertsPush,
};
use super::tables::case_table;
pub use super::volume::{bounding_dims, dense_volume};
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
    /// Index base of the next recordings ([`MarchingCubes::set_index_base`]).
    base: [i32; 3],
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
        let table = Tensor::from_ints(ctx, "mc.table", &[table_words.len()], &table_words)?;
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
            base: [0; 3],
        })
    }

    pub fn budget(&self) -> MeshBudget {
        self.budget
    }

    /// Places the volumes of the next recordings at `base` on a larger
    /// integer lattice: world vertex = `origin + voxel_size · (base +
    /// index)`, computed in that order, so that a vertex shared by volumes
    /// meshed apart (the global TSDF's regions) comes out bit for bit alike.
    /// Default `[0; 3]`.
    pub fn set_index_base(&mut self, base: [i32; 3]) {
        self.base = base;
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
    /// * world vertex = `origin + voxel_size · (base + index)`
    ///   ([`MarchingCubes::set_index_base`], default 0).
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
        crate::ops::check_count(count, 0)?;
        let points = self.check_volume(dims, origin, voxel_size)?;
        let cap32 = to_u32("marching-cubes voxel capacity", cap)?;
        let [nx, ny, nz] = dims;
        let vol = Binding::range(self.volume.buffer(), 0, points * 4);

        self.record_zero_counts(g)?;
        g.fill("mc.fill_nan", vol.clone(), NAN_BITS)?;

        let wg_scatter = self.p.scatter.workgroup_size()[0];
        self.record_args(g, 0, "mc.scatter_args", count, wg_scatter, cap32)?;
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
        let at = Recorded { dims, cap: cap32 };
        self.record_stages(g, at, origin, voxel_size)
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
        self.record_stages(g, Recorded { dims, cap: 0 }, origin, voxel_size)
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

    /// Records the node writing args buffer `i`: a grid-stride loop over
    /// `min(count[0], cap)` items, `per_group` per workgroup (the mc kernels
    /// loop, so the workgroups are clamped, not split).
    fn record_args(
        &self,
        g: &mut Graph,
        i: usize,
        label: &str,
        count: &Tensor,
        per_group: u32,
        cap: u32,
    ) -> Result<()> {
        let req = indirect::Request::new(0, per_group).cap(cap).grid_stride();
        indirect::record(g, &self.ctx, label, count, req, &self.args[i])?;
        Ok(())
    }

    /// An indirect dispatch with the workgroup counts of args buffer `i`.
    fn indirect_at(&self, i: usize) -> Dispatch {
        Dispatch::Indirect {
            buffer: self.args[i].clone(),
            offset: 0,
        }
    }

    /// Classification, scans, compaction and emission on the dense volume
    /// of `at`, which the recording then is.
    fn record_stages(
        &mut self,
        g: &mut Graph,
        at: Recorded,
        origin: [f32; 3],
        voxel_size: f32,
    ) -> Result<()> {
        let st = self.stage_shared(at.dims);
        self.record_classify(g, &st)?;
        self.record_scan(g, &st)?;
        self.record_emit(g, &st, origin, voxel_size)?;
        self.recorded = Some(at);
        Ok(())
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
        let lc = &self.lewiner_count;
        self.record_args(g, 3, "mc.lewiner_args", lc, wg_classify, st.max_active)?;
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
            self.record_args(g, i, label, &self.counters, wg, max_active)?;
        }
        let verts_push = VertsPush {
            nx,
            ny,
            nz,
            max_active,
            max_verts,
            origin,
            voxel_size,
            base: self.base,
        };
        // Edge vertices of the active points, then Lewiner's interior ones
        // of the listed cells.
        let emits = [
            ("mc.emit_verts", totals.clone(), (&self.active).into(), 1),
            (
                "mc.emit_interior_verts",
                (&self.lewiner_count).into(),
                (&self.lewiner_cells).into(),
                3,
            ),
        ];
        for (m, (label, t, a, args)) in emits.into_iter().enumerate() {
            g.dispatch(
                label,
                &self.p.verts[m],
                &[
                    ("T", t.into()),
                    ("A", Binding::into(a)),
                    ("Code", st.code.clone().into()),
                    ("VB", st.vbase.clone().into()),
                    ("V", st.vol.clone().into()),
                    ("Out", (&self.vertices).into()),
                ],
                &verts_push,
                self.indirect_at(args),
            )?;
        }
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
