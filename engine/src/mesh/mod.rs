//! TSDF → triangle mesh (docs/design.md §7.8, fixtures/README.md §3 "Mesh"): GPU
//! marching cubes with GPU compaction and indirect dispatch, its CPU twin,
//! and the output files (binary PLY, TSDF volume dump).
//!
//! # Semantics (scikit-image 0.18 `measure.marching_cubes`, Lewiner, on −T)
//!
//! Input: a sparse set of fine voxels, integer coords (x, y, z) ≥ 0 and a
//! TSDF value each (`1.05·tanh(logit)`). The dense volume T has the caller's
//! `dims` (the reference uses max index + 1 per axis), NaN where no voxel is.
//! The reference runs on −T at level 0 with mask = ¬isnan(T):
//!
//! * a corner is *inside* iff −T > 0 (T < 0; NaN counts as outside);
//! * the cell with minimum corner (i, j, k) is processed iff T[i+1, j+1, k+1]
//!   is finite (scikit-image tests the mask at the cell's *far* corner only,
//!   so a processed cell may still have NaN corners);
//! * a vertex lies on each sign-changing edge of a processed cell, at
//!   t = |v₀| / (|v₀| + |v₁|) from the low corner (v = −T); an edge with a
//!   NaN corner gives a NaN vertex in the reference, which is dropped there
//!   together with every face using it, so here such edges give no vertex
//!   and such triangles are not emitted: vertex set = sign-changing edges
//!   with two finite corners that belong to at least one processed cell;
//! * vertex (a₀, a₁, a₂) is in index units of (x, y, z); world vertex =
//!   `voxel_size · a + origin` (0.04 m in the reference);
//! * face winding as `gradient_direction = "descent"`: the right-hand normal
//!   `(b − a) × (c − a)` points to increasing −T (into T < 0).
//!
//! **Lewiner's vertex set.** A processed cell whose case has an ambiguous
//! face gets Lewiner's tests ([`tables::lewiner_tiling`], the decisions of
//! scikit-image's implementation): the face test (the sign of A·C − B·D on
//! the face, with the case's polarity; degenerate counts as joined inside)
//! and, in case 6, the interior test. Tilings 6.1.2, 7.3, 10.2, 12.2, 13.3
//! and 13.4 (and complements) add Lewiner's interior vertex, at the centre
//! of mass of the 8 corners with weights 1 / (ε + |v|) (ε = 2.2e-16), and
//! only when all 8 corners are finite (otherwise the reference's is NaN and
//! dropped); case-13 face-test sets that Lewiner's table marks impossible
//! emit nothing, so their edges get a vertex only from a neighbouring cell.
//! 6.1.2 needs an exact tie (a TSDF of ±c), where the reference's doubles
//! feel ε; the f32 paths emulate that. With that the vertex set equals
//! scikit-image's: on random volumes with NaN holes, and on case-a's
//! sign-only volume (1 042 697 vertices, 13 622 interior). f64 twin = the
//! reference's precision, f32 twin = the GPU's (they can differ only in
//! near-ties of the tests and in the last bits of positions).
//!
//! **Triangles.** Each ambiguous face is cut as Lewiner's test decides
//! (inside corners joined or separated; the same on both cells sharing the
//! face), giving one of the case variants ([`tables::variant_table`]); its
//! loops are fan-triangulated, and with the interior vertex the loop that
//! the joined faces merge is fanned around it; cases 4 and 10 take
//! Lewiner's interior test and their tubes 4.2 and 10.1.2. Per cell this
//! has Lewiner's topology and triangle count except the remaining tunnel
//! tilings (7.4.2, 12.1.2, 13.5.2, and 6.1.2 which needs exact ties): left
//! as separate loops. The triangles themselves differ (Lewiner's diagonals
//! are table data), and so do the survivors next to NaN corners. Face
//! counts against scikit-image: equal on random volumes without NaN (29 581
//! faces over 60 volumes), +2 to +3 % with 15–20 % NaN holes, −5.6 % on
//! case-a's sign-only volume (its ties make 13 622 6.1.2 tubes).
//! **Order**: ours is by owning grid point (below); scikit-image's is by
//! the first cell that uses a vertex, in Lewiner's tiling order.
//!
//! # GPU pipeline ([`MarchingCubes`]; all in one recorded graph, no readback)
//!
//! 1. fill the dense f32 volume with NaN; `mc_scatter` writes the voxels
//!    (indirect, sized from the GPU voxel count; out-of-box coordinates are
//!    flagged);
//! 2. `mc_classify`: per grid point, the vertex edges it *owns* (an edge
//!    belongs to its low corner, so an edge shared by 4 cells is emitted
//!    once) and, at a processed cell's minimum corner, its case, finite mask
//!    and triangle count; the cells whose case needs Lewiner's tests go to a
//!    list, and two more specializations of the shader run the tests on it
//!    (the variant and its triangle count; interior vertex: one more vertex
//!    for the point; empty: no triangles, and its edges re-checked) — apart,
//!    since lavapipe executes every branch of a shader under a mask;
//! 3. exclusive prefix sums of (active point, vertices, triangles) in three
//!    passes (`mc_scan_reduce`, `mc_scan_blocks`, `mc_compact`) compacting the
//!    active points in order; `mc_scan_blocks` also writes the totals and the
//!    budget-overflow flags;
//! 4. `mc_emit_verts` and `mc_emit_faces` over the active points, dispatched
//!    indirectly with arguments written by the GPU (`ops::indirect`); the interior
//!    vertices by `mc_emit_verts` over the Lewiner list.
//!
//! The output order is deterministic (points in order lin = (x·ny + y)·nz + z,
//! vertices in axis order then the cell's interior vertex, triangles in
//! table order) and the CPU twin
//! [`marching_cubes_cpu`] produces the same order, so counts and faces match
//! exactly. After the submit, [`MarchingCubes::read_mesh`] reads the counts,
//! turns overflows into [`crate::Error::Budget`] and reads the buffers back.
//!
//! ```ignore
//! let mc = MarchingCubes::new(&ctx, MeshBudget { max_points, max_vertices, max_faces })?;
//! let mut g = Graph::new("mesh");
//! mc.record(&mut g, &coords, &tsdf, &count, dims, origin, 0.04)?;
//! let mut cg = g.compile(&ctx)?;
//! cg.run()?;
//! let mesh = mc.read_mesh()?;
//! write_ply("scene.ply", &mesh, true)?;
//! ```
//!
//! # Output
//!
//! [`write_ply`]: binary little-endian PLY (float x, y, z; optional float
//! nx, ny, nz from area-weighted face normals; faces as uchar count + int
//! indices), written to a temporary file in the target folder and renamed,
//! so a failed write never leaves a partial file. [`write_tsdf`]: the dense
//! TSDF volume (with NaN) as safetensors (`tsdf` f32 `[nx, ny, nz]`, `origin`
//! f32 `[3]`, `voxel_size` f32 `[1]`), for a `--tsdf` option.

pub mod glb;
pub mod mc;
mod params;
pub mod ply;
pub mod reference;
pub mod tables;
#[cfg(test)]
mod tests;
pub mod volume;

pub use glb::{read_glb, write_glb, GlbMesh};
pub use mc::{MarchingCubes, MeshBudget};
pub use ply::{
    read_ply, read_ply_data, vertex_normals, write_ply, write_ply_with, write_tsdf, PlyData,
};
pub use reference::{
    lewiner_census, marching_cubes_cpu, marching_cubes_volume_cpu, marching_cubes_volume_cpu_with,
    Precision,
};

/// A triangle mesh: world-space vertices and vertex-index triangles.
#[derive(Clone, Debug, Default, PartialEq)]
pub struct Mesh {
    pub vertices: Vec<[f32; 3]>,
    pub faces: Vec<[u32; 3]>,
}
