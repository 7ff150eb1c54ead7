//! CPU twin of marching cubes (f32 as the GPU, f64 as the reference) and
//! the dense-volume helpers; semantics in the [`crate::mesh`] docs.

use super::tables::{
    self, case_table, edge_axis, edge_corners, interior_vertex, lewiner_table, lewiner_tiling,
    Real, Tiling,
};
use super::volume::dense_volume;
use super::Mesh;
use crate::error::{Error, Result};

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
    /// f32, as the GPU (the twin of [`super::MarchingCubes`]).
    #[default]
    F32,
    /// f64, as scikit-image (which reads the f32 volume into doubles).
    F64,
}

/// CPU twin on a dense volume T (`[nx, ny, nz]`, x slowest, NaN = undefined).
/// Same output (order included) as [`super::MarchingCubes`].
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

/// CPU twin of [`super::MarchingCubes`] on sparse voxels.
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
