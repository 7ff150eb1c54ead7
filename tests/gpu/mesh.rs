//! Marching cubes (engine/src/mesh): the generated case table's properties,
//! GPU vs CPU twin on synthetic TSDFs with awkward dims, NaN holes and sparse
//! sets, budgets, PLY / TSDF output, and (ignored) case-a structure + timing.

use crate::common::{self, check_close, rng, Gpu};
use cvrecon_engine::mesh::mc::{bounding_dims, dense_volume};
use cvrecon_engine::mesh::tables::{
    self, case_table, edge_corners, face_corners_ccw, face_segments,
};
use cvrecon_engine::mesh::{
    lewiner_census, marching_cubes_cpu, marching_cubes_volume_cpu, marching_cubes_volume_cpu_with,
    read_ply, vertex_normals, write_ply, write_tsdf, MarchingCubes, Mesh, MeshBudget, Precision,
};
use cvrecon_engine::vk::{Context, DType, Graph, StorageMode, Tensor};
use cvrecon_engine::Error;
use rand::seq::SliceRandom;
use rand::Rng;
use std::collections::{HashMap, HashSet};
use std::sync::Arc;

// ---------------------------------------------------------------------------
// Case table
// ---------------------------------------------------------------------------

fn edge_mid(e: usize) -> [f64; 3] {
    let (a, b) = edge_corners(e);
    let pa = tables::corner_offset(a);
    let pb = tables::corner_offset(b);
    [0, 1, 2].map(|i| 0.5 * f64::from(pa[i] + pb[i]))
}

/// Whether `a`, `b` are neighbours on the loop `poly`.
fn segments_or_loop_neighbours(poly: &[u8], a: u8, b: u8) -> bool {
    let m = poly.len();
    (0..m).any(|i| {
        (poly[i] == a && poly[(i + 1) % m] == b) || (poly[i] == b && poly[(i + 1) % m] == a)
    })
}

/// A tube tiling keeps each edge of every loop once, in its direction.
fn assert_tube_keeps_loop_edges(ci: usize, tris: &[[u8; 3]], polygons: &[Vec<u8>]) {
    for p in polygons {
        for i in 0..p.len() {
            let (a, b) = (p[i], p[(i + 1) % p.len()]);
            let n = tris
                .iter()
                .filter(|tr| (0..3).any(|k| tr[k] == a && tr[(k + 1) % 3] == b))
                .count();
            assert_eq!(n, 1, "case {ci}: tube edge {a}->{b}");
        }
    }
}

/// Case `ci`'s intersected edges are its sign-changing edges, the same as
/// its complement's.
fn check_case_edges(t: &tables::CaseTable, ci: usize, case: &tables::Case) {
    // Intersected edges = sign-changing edges; complement has the same.
    let want: u16 = (0..12)
        .filter(|&e| {
            let (a, b) = edge_corners(e);
            (ci >> a) & 1 != (ci >> b) & 1
        })
        .fold(0, |m, e| m | (1 << e));
    assert_eq!(case.edges, want, "case {ci}: intersected edges");
    assert_eq!(
        case.edges,
        t.cases[255 - ci].edges,
        "case {ci}: complement edges"
    );
}

/// Every triangle vertex of case `ci` is an intersected edge and every such
/// edge is used; no triangle is degenerate; the polygons cover each
/// intersected edge once and have at least 3 vertices.
fn check_case_triangles(ci: usize, case: &tables::Case) {
    // Every triangle vertex is an intersected edge; every such edge is used.
    let mut used = 0u16;
    for tri in &case.triangles {
        for &e in tri {
            assert!(
                case.edges & (1 << e) != 0,
                "case {ci}: triangle {tri:?} uses edge {e}"
            );
            used |= 1 << e;
        }
        assert!(
            tri[0] != tri[1] && tri[1] != tri[2] && tri[0] != tri[2],
            "case {ci}: degenerate {tri:?}"
        );
    }
    assert_eq!(used, case.edges, "case {ci}: unused intersected edges");
    let total_poly: usize = case.polygons.iter().map(|p| p.len()).sum();
    assert_eq!(
        total_poly,
        case.edges.count_ones() as usize,
        "case {ci}: polygons cover each edge once"
    );
    assert!(
        case.polygons.iter().all(|p| p.len() >= 3),
        "case {ci}: polygon shorter than 3"
    );
}

/// Case `ci`'s triangles are closed on the cube boundary with a consistent
/// orientation.
fn check_case_boundary(ci: usize, case: &tables::Case) {
    // Closed on the cube boundary with a consistent orientation: interior
    // pairs appear twice in opposite directions, boundary pairs once, and
    // the directed boundary is exactly the face segments.
    let mut directed: HashMap<(u8, u8), i32> = HashMap::new();
    for tri in &case.triangles {
        for k in 0..3 {
            *directed.entry((tri[k], tri[(k + 1) % 3])).or_default() += 1;
        }
    }
    let mut boundary: HashSet<(u8, u8)> = HashSet::new();
    for (&(a, b), &n) in &directed {
        assert_eq!(n, 1, "case {ci}: directed edge {a}->{b} used {n} times");
        if !directed.contains_key(&(b, a)) {
            boundary.insert((a, b));
        }
    }
    let segments: HashSet<(u8, u8)> = (0..6).flat_map(|f| face_segments(ci, f)).collect();
    assert_eq!(
        boundary, segments,
        "case {ci}: triangle boundary vs face segments"
    );
    let mut deg = [0u32; 12];
    for &(a, b) in &boundary {
        deg[a as usize] += 1;
        deg[b as usize] += 1;
    }
    for (e, &d) in deg.iter().enumerate() {
        let want = if case.edges & (1 << e) != 0 { 2 } else { 0 };
        assert_eq!(d, want, "case {ci}: boundary degree of edge {e}");
    }
}

/// Case `ci`'s polygons face the inside corners and no fan diagonal lies in
/// a cube face; returns how many fan triangles fold against their polygon.
fn check_case_orientation(ci: usize, case: &tables::Case) -> usize {
    // Orientation: every polygon's normal (Newell, on edge midpoints)
    // points to the inside corners (increasing −T), i.e. "descent"; no
    // fan triangle folds against it, and no fan diagonal lies in a face.
    let mut folded = 0;
    for poly in &case.polygons {
        let n = tables::polygon_normal(poly);
        let mut grad = [0f64; 3];
        for &e in poly {
            let (_, hi) = edge_corners(e as usize);
            grad[tables::edge_axis(e as usize)] += if (ci >> hi) & 1 == 1 { 1.0 } else { -1.0 };
        }
        let dot: f64 = (0..3).map(|i| n[i] * grad[i]).sum();
        assert!(
            dot > 0.0,
            "case {ci}: polygon {poly:?} faces away from the inside"
        );
    }
    for tri in &case.triangles {
        let poly = case.polygons.iter().find(|p| p.contains(&tri[0])).unwrap();
        let n = tables::polygon_normal(poly);
        let p = tri.map(|e| edge_mid(e as usize));
        let d1 = [0, 1, 2].map(|i| p[1][i] - p[0][i]);
        let d2 = [0, 1, 2].map(|i| p[2][i] - p[0][i]);
        let tn = [
            d1[1] * d2[2] - d1[2] * d2[1],
            d1[2] * d2[0] - d1[0] * d2[2],
            d1[0] * d2[1] - d1[1] * d2[0],
        ];
        let dot: f64 = (0..3).map(|i| n[i] * tn[i]).sum();
        if dot <= 0.0 {
            folded += 1;
        }
        for k in 0..3 {
            let (a, b) = (tri[k], tri[(k + 1) % 3]);
            let adjacent = segments_or_loop_neighbours(poly, a, b);
            assert!(
                adjacent || !tables::share_face(a as usize, b as usize),
                "case {ci}: fan diagonal {a}-{b} lies in a cube face"
            );
        }
    }
    folded
}

/// Two cells sharing a face cut it with the same segments, reversed.
fn check_shared_faces() {
    for ci in 0..256usize {
        for axis in 0..3 {
            let fa = 2 * axis + 1; // face (axis, 1) of cell A = face (axis, 0) of cell B
            let mut cb = 0usize;
            for c in 0..8 {
                if (c >> axis) & 1 == 1 && (ci >> c) & 1 == 1 {
                    cb |= 1 << (c ^ (1 << axis));
                }
            }
            let map = |e: u8| {
                let (lo, hi) = edge_corners(e as usize);
                tables::edge_between(lo ^ (1 << axis), hi ^ (1 << axis)).unwrap() as u8
            };
            let a: HashSet<(u8, u8)> = face_segments(ci, fa)
                .into_iter()
                .map(|(x, y)| (map(y), map(x)))
                .collect();
            let b: HashSet<(u8, u8)> = face_segments(cb, 2 * axis).into_iter().collect();
            assert_eq!(a, b, "case {ci}: face {fa} vs the neighbour's");
        }
    }
}

/// Lewiner variants: with either decision on an ambiguous face, two cells
/// sharing it still cut it with the same segments, reversed (the decision
/// depends only on the face's values).
fn check_shared_joined_faces() {
    for ci in 0..256usize {
        for axis in 0..3 {
            let fa = 2 * axis + 1;
            if !tables::face_ambiguous(ci, fa) {
                continue;
            }
            let mut cb = 0usize;
            for c in 0..8 {
                if (c >> axis) & 1 == 1 && (ci >> c) & 1 == 1 {
                    cb |= 1 << (c ^ (1 << axis));
                }
            }
            let map = |e: u8| {
                let (lo, hi) = edge_corners(e as usize);
                tables::edge_between(lo ^ (1 << axis), hi ^ (1 << axis)).unwrap() as u8
            };
            let a: HashSet<(u8, u8)> = tables::face_segments_rule(ci, fa, true)
                .into_iter()
                .map(|(x, y)| (map(y), map(x)))
                .collect();
            let b: HashSet<(u8, u8)> = tables::face_segments_rule(cb, 2 * axis, true)
                .into_iter()
                .collect();
            assert_eq!(a, b, "case {ci}: joined face {fa} vs the neighbour's");
        }
    }
}

/// Every Lewiner variant uses each intersected edge once and fans its
/// loops (case 4's two variants and case 10's tube as described); returns
/// how many variants it checked, which must be all of them.
fn check_variants(t: &tables::CaseTable) -> usize {
    let (first, variants) = tables::variant_table();
    let mut nvar = 0;
    for ci in 0..256usize {
        let amb = tables::lewiner_table()[ci].ambiguous;
        if tables::lewiner_table()[ci].kind == tables::LewinerKind::Case4 {
            // 4.1 (the classic two triangles) and the 6-triangle tube 4.2,
            // which keeps each loop edge once, in its direction.
            let (v41, v42) = (
                &variants[first[ci] as usize],
                &variants[first[ci] as usize + 1],
            );
            assert_eq!(v41.plain, t.cases[ci].triangles);
            assert_eq!(v42.plain.len(), 6);
            assert_tube_keeps_loop_edges(ci, &v42.plain, &t.cases[ci].polygons);
            nvar += 2;
            continue;
        }
        if amb == 0 {
            assert_eq!(first[ci], u32::MAX);
            continue;
        }
        if tables::is_case10(ci) {
            // 10.1.2: an 8-triangle tube keeping each loop edge once.
            let tube = &variants[first[ci] as usize + 4];
            assert_eq!(tube.plain.len(), 8);
            assert_tube_keeps_loop_edges(ci, &tube.plain, &t.cases[ci].polygons);
            nvar += 1;
        }
        for j in 0..(1u8 << amb.count_ones()) {
            let v = &variants[first[ci] as usize + j as usize];
            let c = tables::build_case_joined(ci, tables::spread_joined(amb, j));
            let used: HashSet<u8> = c.polygons.iter().flatten().copied().collect();
            assert_eq!(
                used.len(),
                t.cases[ci].edges.count_ones() as usize,
                "case {ci}/{j}"
            );
            let m: usize = c.polygons.iter().map(|p| p.len()).sum();
            assert_eq!(v.plain.len(), m - 2 * c.polygons.len(), "case {ci}/{j}");
            let big = c.polygons.iter().map(|p| p.len()).max().unwrap_or(0);
            assert_eq!(v.interior.len(), v.plain.len() + 2, "case {ci}/{j}");
            assert_eq!(
                v.interior.iter().filter(|t| t[2] == tables::CENTRE).count(),
                big
            );
            assert!(v.plain.len() <= 12 && v.interior.len() <= 13);
            nvar += 1;
        }
    }
    assert_eq!(nvar, variants.len());
    nvar
}

#[test]
fn mesh_table_properties() {
    let t = case_table();
    assert_eq!(t.cases.len(), 256);
    let mut max_tris = 0;
    let mut max_poly = 0;
    let mut folded = 0;
    for (ci, case) in t.cases.iter().enumerate() {
        check_case_edges(t, ci, case);
        max_tris = max_tris.max(case.triangles.len());
        max_poly = max_poly.max(case.polygons.iter().map(|p| p.len()).max().unwrap_or(0));
        check_case_triangles(ci, case);
        check_case_boundary(ci, case);
        folded += check_case_orientation(ci, case);
    }
    assert_eq!(t.cases[0].triangles.len() + t.cases[255].triangles.len(), 0);
    assert!(max_tris <= tables::GPU_MAX_TRIANGLES);
    println!("case table: at most {max_tris} triangles and {max_poly}-gons per case; {folded} fan triangles fold against their polygon (on edge midpoints)");

    check_shared_faces();
    check_face_orders_ccw();
    check_shared_joined_faces();
    let nvar = check_variants(t);
    println!("Lewiner variants: {nvar}");
    let words = t.gpu_words();
    assert_eq!(
        words.len(),
        256 * tables::GPU_WORDS_PER_CASE + nvar * tables::GPU_WORDS_PER_VARIANT
    );
}

/// The CCW face orders are really counter-clockwise seen from outside: four
/// distinct corners on the face, and the quad's Newell normal (the sum over
/// its edges, independent of which corner starts) points out of the cube
/// along the face's axis.
fn check_face_orders_ccw() {
    for f in 0..6 {
        let q = face_corners_ccw(f);
        let (axis, side) = tables::FACES[f];
        assert!(q.iter().all(|&c| (c >> axis) & 1 == side));
        let mut sorted = q;
        sorted.sort_unstable();
        assert!(sorted.windows(2).all(|w| w[0] != w[1]), "face {f}: {q:?}");
        let p = |c: usize| [0, 1, 2].map(|a| ((c >> a) & 1) as i32);
        let mut n = [0i32; 3];
        for k in 0..4 {
            let (a, b) = (p(q[k]), p(q[(k + 1) % 4]));
            n[0] += (a[1] - b[1]) * (a[2] + b[2]);
            n[1] += (a[2] - b[2]) * (a[0] + b[0]);
            n[2] += (a[0] - b[0]) * (a[1] + b[1]);
        }
        let out = if side == 1 { 1 } else { -1 };
        for a in 0..3 {
            let want = if a == axis { 2 * out } else { 0 };
            assert_eq!(n[a], want, "face {f} ({q:?}): Newell normal {n:?}");
        }
    }
}

// ---------------------------------------------------------------------------
// Synthetic scenes
// ---------------------------------------------------------------------------

/// TSDF of a sphere and two boxes (one cut by the volume border), as
/// 1.05·tanh(sdf / 3), with a fraction of random NaN holes and a NaN slab.
fn synthetic_volume(dims: [u32; 3], seed: u64, nan_frac: f32) -> Vec<f32> {
    let mut r = rng(seed);
    let d = dims.map(|v| v as usize);
    let mut v = vec![f32::NAN; d.iter().product()];
    let c = [
        0.41 * d[0] as f32 + 0.3,
        0.48 * d[1] as f32 + 0.1,
        0.49 * d[2] as f32 + 0.2,
    ];
    let rad = 0.3 * d[1] as f32;
    for x in 0..d[0] {
        for y in 0..d[1] {
            for z in 0..d[2] {
                let p = [x as f32, y as f32, z as f32];
                let sphere =
                    ((p[0] - c[0]).powi(2) + (p[1] - c[1]).powi(2) + (p[2] - c[2]).powi(2)).sqrt()
                        - rad;
                let boxd = |ctr: [f32; 3], half: [f32; 3]| {
                    (0..3)
                        .map(|i| (p[i] - ctr[i]).abs() - half[i])
                        .fold(f32::MIN, f32::max)
                };
                let b1 = boxd([d[0] as f32 - 4.2, 5.3, 6.1], [3.7, 2.9, 4.4]);
                let b2 = boxd([6.4, d[1] as f32 - 5.1, d[2] as f32 - 6.7], [3.2, 3.9, 2.6]);
                let sdf = sphere.min(b1).min(b2);
                let mut t = 1.05 * (sdf / 3.0).tanh();
                if r.random::<f32>() < nan_frac || (x == 2 && y > 3) {
                    t = f32::NAN;
                }
                v[(x * d[1] + y) * d[2] + z] = t;
            }
        }
    }
    v
}

/// The defined voxels of a dense volume as a shuffled sparse set.
fn sparse_set(vol: &[f32], dims: [u32; 3], seed: u64) -> (Vec<[i32; 3]>, Vec<f32>) {
    let d = dims.map(|v| v as usize);
    let mut pts: Vec<([i32; 3], f32)> = Vec::new();
    for x in 0..d[0] {
        for y in 0..d[1] {
            for z in 0..d[2] {
                let t = vol[(x * d[1] + y) * d[2] + z];
                if !t.is_nan() {
                    pts.push(([x as i32, y as i32, z as i32], t));
                }
            }
        }
    }
    pts.shuffle(&mut rng(seed));
    pts.into_iter().unzip()
}

/// Uploads a sparse set into tensors of capacity `cap` rows (rows past the
/// count hold garbage coordinates that must be ignored).
struct Inputs {
    coords: Tensor,
    tsdf: Tensor,
    count: Tensor,
    stride: usize,
}

impl Inputs {
    fn new(ctx: &Arc<Context>, cap: usize, stride: usize) -> Inputs {
        Inputs {
            coords: Tensor::new(ctx, "coords", &[cap, stride], DType::I32).unwrap(),
            tsdf: Tensor::activation(ctx, "tsdf", &[cap]).unwrap(),
            count: Tensor::new(ctx, "count", &[1], DType::U32).unwrap(),
            stride,
        }
    }
    fn write(&self, coords: &[[i32; 3]], tsdf: &[f32]) {
        let cap = self.coords.shape()[0];
        let mut c = vec![1_000_000i32; cap * self.stride];
        for (i, p) in coords.iter().enumerate() {
            c[i * self.stride..i * self.stride + 3].copy_from_slice(p);
            if self.stride == 4 {
                c[i * 4 + 3] = 0;
            }
        }
        self.coords.write_pod(&c).unwrap();
        let mut t = vec![0.25f32; cap];
        t[..tsdf.len()].copy_from_slice(tsdf);
        self.tsdf.write_f32(&t).unwrap();
        self.count.write_pod(&[coords.len() as u32]).unwrap();
    }
}

/// The TSDF as the GPU stores it (F16 storage rounds).
fn stored(ctx: &Context, t: &[f32]) -> Vec<f32> {
    match ctx.storage() {
        StorageMode::F16 => t
            .iter()
            .map(|&v| cvrecon_engine::ops::round_f16(v))
            .collect(),
        StorageMode::F32 => t.to_vec(),
    }
}

/// Max over `a` of the distance to the nearest point of `b` (grid hash, cell `h`).
fn nn_max_dist(a: &[[f32; 3]], b: &[[f32; 3]], h: f32) -> f32 {
    let key = |p: &[f32; 3]| p.map(|v| (v / h).floor() as i64);
    let mut cells: HashMap<[i64; 3], Vec<usize>> = HashMap::new();
    for (i, p) in b.iter().enumerate() {
        cells.entry(key(p)).or_default().push(i);
    }
    let mut worst = 0f32;
    for p in a {
        let k = key(p);
        let mut best = f32::INFINITY;
        for dx in -1..=1 {
            for dy in -1..=1 {
                for dz in -1..=1 {
                    if let Some(v) = cells.get(&[k[0] + dx, k[1] + dy, k[2] + dz]) {
                        for &i in v {
                            let q = b[i];
                            let d = ((p[0] - q[0]).powi(2)
                                + (p[1] - q[1]).powi(2)
                                + (p[2] - q[2]).powi(2))
                            .sqrt();
                            best = best.min(d);
                        }
                    }
                }
            }
        }
        worst = worst.max(best);
    }
    worst
}

fn compare(what: &str, got: &Mesh, want: &Mesh) {
    assert_eq!(
        got.vertices.len(),
        want.vertices.len(),
        "{what}: vertex count"
    );
    assert_eq!(got.faces.len(), want.faces.len(), "{what}: face count");
    assert!(got.faces == want.faces, "{what}: faces differ");
    let flat = |m: &Mesh| m.vertices.iter().flatten().copied().collect::<Vec<f32>>();
    check_close(
        &format!(
            "{what}: vertices ({} verts, {} faces)",
            want.vertices.len(),
            want.faces.len()
        ),
        &flat(got),
        &flat(want),
        cvrecon_engine::mesh::mc::TOLERANCE,
        cvrecon_engine::mesh::mc::TOLERANCE,
    );
    let d1 = nn_max_dist(&got.vertices, &want.vertices, 0.01);
    let d2 = nn_max_dist(&want.vertices, &got.vertices, 0.01);
    println!("{what}: vertex sets, max nearest-neighbour distance {d1:.2e} / {d2:.2e} m");
    assert!(d1 < 1e-5 && d2 < 1e-5, "{what}: vertex sets differ");
}

/// Every directed edge has exactly one reverse: closed, consistently oriented.
fn assert_closed(what: &str, m: &Mesh) {
    let mut dir: HashMap<(u32, u32), u32> = HashMap::new();
    for f in &m.faces {
        for k in 0..3 {
            *dir.entry((f[k], f[(k + 1) % 3])).or_default() += 1;
        }
    }
    for (&(a, b), &n) in &dir {
        assert_eq!(n, 1, "{what}: directed edge {a}->{b} appears {n} times");
        assert_eq!(
            dir.get(&(b, a)),
            Some(&1),
            "{what}: edge {a}->{b} has no reverse"
        );
    }
}

fn run_storage(storage: StorageMode) {
    run_on(Gpu::with_storage(storage), storage);
}

fn run_on(gpu: Gpu, storage: StorageMode) {
    let ctx = &gpu.ctx;
    let dims = [37u32, 23, 29];
    let origin = [-1.25f32, 0.5, -0.75];
    let vs = 0.04;
    let cap = 37 * 23 * 29 + 17;
    let budget = MeshBudget::for_dims(dims, 12_000, 24_000);
    let mut mc = MarchingCubes::new(ctx, budget).unwrap();
    let inp = Inputs::new(ctx, cap, 4);
    let mut g = Graph::new("mesh");
    mc.record(&mut g, &inp.coords, &inp.tsdf, &inp.count, dims, origin, vs)
        .unwrap();
    let mut cg = g.compile(ctx).unwrap();
    // One recording, several submits with different data.
    for (seed, nan_frac) in [(1u64, 0.0f32), (2, 0.08), (3, 0.3)] {
        let vol = synthetic_volume(dims, seed, nan_frac);
        let (coords, tsdf) = sparse_set(&vol, dims, seed);
        let tsdf = stored(ctx, &tsdf);
        inp.write(&coords, &tsdf);
        cg.run().unwrap();
        let got = mc.read_mesh().unwrap();
        let want = marching_cubes_cpu(&coords, &tsdf, dims, origin, vs).unwrap();
        assert!(!want.faces.is_empty());
        compare(
            &format!("{storage:?} nan {nan_frac}: GPU vs CPU"),
            &got,
            &want,
        );
        let back = mc.read_volume().unwrap();
        let dense = dense_volume(&coords, &tsdf, dims).unwrap();
        assert!(back
            .iter()
            .zip(&dense)
            .all(|(a, b)| a.to_bits() == b.to_bits() || (a.is_nan() && b.is_nan())));
    }
    // A sparse subset far smaller than the capacity, coordinates [N, 3].
    let inp3 = Inputs::new(ctx, 5000, 3);
    let mut g = Graph::new("mesh3");
    let dims2 = [19u32, 31, 7];
    mc.record(
        &mut g,
        &inp3.coords,
        &inp3.tsdf,
        &inp3.count,
        dims2,
        origin,
        0.05,
    )
    .unwrap();
    let mut cg = g.compile(ctx).unwrap();
    let vol = synthetic_volume(dims2, 9, 0.2);
    let (coords, tsdf) = sparse_set(&vol, dims2, 9);
    let tsdf = stored(ctx, &tsdf);
    inp3.write(
        &coords[..coords.len().min(2500)],
        &tsdf[..coords.len().min(2500)],
    );
    cg.run().unwrap();
    let n = coords.len().min(2500);
    compare(
        &format!("{storage:?} sparse subset of {n}"),
        &mc.read_mesh().unwrap(),
        &marching_cubes_cpu(&coords[..n], &tsdf[..n], dims2, origin, 0.05).unwrap(),
    );
}

#[test]
fn mesh_gpu_matches_cpu_f16() {
    run_storage(StorageMode::F16);
}

#[test]
fn mesh_gpu_matches_cpu_f32() {
    run_storage(StorageMode::F32);
}

/// The classification, scans, compaction and emitters in workgroups of 128.
#[test]
fn mesh_gpu_matches_cpu_workgroup_128() {
    run_on(Gpu::with_workgroup_128(StorageMode::F16), StorageMode::F16);
}

/// Vertices with two or more non-integer coordinates (index units): not on
/// a grid edge, i.e. Lewiner's interior vertices.
fn interior_count(m: &Mesh, origin: [f32; 3], vs: f32) -> usize {
    m.vertices
        .iter()
        .filter(|p| {
            (0..3)
                .filter(|&k| {
                    let a = f64::from(p[k] - origin[k]) / f64::from(vs);
                    (a - a.round()).abs() > 1e-3
                })
                .count()
                >= 2
        })
        .count()
}

#[test]
fn mesh_lewiner_interior_gpu_matches_cpu() {
    // Random corner values (many ambiguous cells, so many of Lewiner's
    // interior vertices and some case-13 cells) with NaN holes, awkward
    // dims; GPU vs the f32 twin exactly (counts, faces), and the f64 twin
    // (scikit-image's precision) must agree on the vertex count.
    let gpu = Gpu::new();
    let ctx = &gpu.ctx;
    let dims = [13u32, 11, 17];
    let d = dims.map(|v| v as usize);
    let origin = [0.5f32, -1.0, 0.25];
    let vs = 0.04;
    let mut r = rng(21);
    let budget = MeshBudget::for_dims(dims, 20_000, 40_000);
    let mut mc = MarchingCubes::new(ctx, budget).unwrap();
    let inp = Inputs::new(ctx, d.iter().product(), 3);
    let mut g = Graph::new("mesh_lewiner");
    mc.record(&mut g, &inp.coords, &inp.tsdf, &inp.count, dims, origin, vs)
        .unwrap();
    let mut cg = g.compile(ctx).unwrap();
    for nan_frac in [0.0f32, 0.12] {
        let vol: Vec<f32> = (0..d.iter().product::<usize>())
            .map(|_| {
                if r.random::<f32>() < nan_frac {
                    f32::NAN
                } else {
                    r.random_range(-1.0f32..1.0)
                }
            })
            .collect();
        let (coords, tsdf) = sparse_set(&vol, dims, 3);
        let tsdf = stored(ctx, &tsdf);
        inp.write(&coords, &tsdf);
        cg.run().unwrap();
        let got = mc.read_mesh().unwrap();
        let want = marching_cubes_cpu(&coords, &tsdf, dims, origin, vs).unwrap();
        compare(&format!("random, nan {nan_frac}: GPU vs CPU"), &got, &want);
        let dense = dense_volume(&coords, &tsdf, dims).unwrap();
        let f64_twin =
            marching_cubes_volume_cpu_with(&dense, dims, origin, vs, Precision::F64).unwrap();
        let (tilings, kinds) = lewiner_census(&dense, dims, Precision::F32);
        let interior = interior_count(&got, origin, vs);
        println!(
            "random, nan {nan_frac}: {} vertices ({interior} interior), {} faces; cells plain / interior / empty {tilings:?}; finite cells per kind (plain, 6, 7, 10+12, 13, 4) {kinds:?}",
            got.vertices.len(),
            got.faces.len()
        );
        assert_eq!(interior, tilings[1]);
        assert!(interior > 50, "too few interior vertices to test them");
        assert_eq!(f64_twin.vertices.len(), want.vertices.len());
    }
}

#[test]
fn mesh_lewiner_empty_case13() {
    // A case-13 cell (inside corners 0, 3, 5, 6) whose face tests Lewiner's
    // table marks impossible: it emits nothing, so only the edges it shares
    // with a processed neighbour get vertices. Cell A (z = 0..1): the z = 0
    // face has values ~1e-8, so |A·C − B·D| = 0.75e-16 < ε and it counts as
    // joined; z = 1 is joined too (0.9·0.9 > 0.5·0.5); the four side faces
    // are separated (e.g. x = 0: 0.5e-8·0.9 < 1e-8·0.5): two opposite joined
    // faces, impossible. Cell B (z = 1..2) has the top layer outside: it
    // shares A's z = 1 face (4 intersected edges) and adds the 2 vertical
    // edges from its inside corners: 6 vertices (classic MC: 14).
    let gpu = Gpu::with_storage(StorageMode::F32);
    let ctx = &gpu.ctx;
    let dims = [2u32, 2, 3];
    let (ai, bo) = (0.5e-8f32, 1e-8f32);
    // v = −T per corner of cell A (our numbering: bit 0 x, bit 1 y, bit 2 z).
    let v = [ai, -bo, -bo, ai, -0.5, 0.9, 0.9, -0.5];
    let mut vol = vec![-0.7f32; 12]; // T; the top layer (z = 2): outside
    for (k, &x) in v.iter().enumerate() {
        let (cx, cy, cz) = (k & 1, (k >> 1) & 1, k >> 2);
        vol[(cx * 2 + cy) * 3 + cz] = -x;
    }
    for x in 0..2 {
        for y in 0..2 {
            vol[(x * 2 + y) * 3 + 2] = 0.7;
        }
    }
    let want = marching_cubes_volume_cpu(&vol, dims, [0.0; 3], 1.0).unwrap();
    assert_eq!(want.vertices.len(), 6);
    let f64_twin =
        marching_cubes_volume_cpu_with(&vol, dims, [0.0; 3], 1.0, Precision::F64).unwrap();
    assert_eq!(f64_twin, want);
    let (tilings, _) = lewiner_census(&vol, dims, Precision::F32);
    assert_eq!(tilings, [1, 0, 1]);
    let (coords, tsdf) = sparse_set(&vol, dims, 5);
    let budget = MeshBudget::for_dims(dims, 64, 64);
    let mut mc = MarchingCubes::new(ctx, budget).unwrap();
    let inp = Inputs::new(ctx, coords.len(), 3);
    inp.write(&coords, &tsdf);
    let mut g = Graph::new("mesh_empty13");
    mc.record(
        &mut g,
        &inp.coords,
        &inp.tsdf,
        &inp.count,
        dims,
        [0.0; 3],
        1.0,
    )
    .unwrap();
    g.compile(ctx).unwrap().run().unwrap();
    compare("empty case 13", &mc.read_mesh().unwrap(), &want);
}

#[test]
fn mesh_closed_and_oriented() {
    // No NaN and an outside border: the surface is closed.
    let dims = [23u32, 17, 19];
    let d = dims.map(|v| v as usize);
    let mut r = rng(5);
    let mut vol = vec![1.0f32; d.iter().product()];
    for x in 1..d[0] - 1 {
        for y in 1..d[1] - 1 {
            for z in 1..d[2] - 1 {
                vol[(x * d[1] + y) * d[2] + z] = r.random_range(-1.0..1.0);
            }
        }
    }
    let m = marching_cubes_volume_cpu(&vol, dims, [0.0; 3], 1.0).unwrap();
    assert!(m.faces.len() > 1000);
    assert_closed("random volume", &m);

    // Sphere: every face normal points to the centre (inside, T < 0).
    let c = [11.3f32, 8.2, 9.1];
    for (i, t) in vol.iter_mut().enumerate() {
        let p = [
            (i / (d[1] * d[2])) as f32,
            ((i / d[2]) % d[1]) as f32,
            (i % d[2]) as f32,
        ];
        let r = ((p[0] - c[0]).powi(2) + (p[1] - c[1]).powi(2) + (p[2] - c[2]).powi(2)).sqrt();
        *t = 1.05 * ((r - 6.0) / 3.0).tanh();
    }
    let m = marching_cubes_volume_cpu(&vol, dims, [0.0; 3], 1.0).unwrap();
    assert_closed("sphere", &m);
    for f in &m.faces {
        let [a, b, cc] = f.map(|i| m.vertices[i as usize]);
        let d1 = [0, 1, 2].map(|k| b[k] - a[k]);
        let d2 = [0, 1, 2].map(|k| cc[k] - a[k]);
        let n = [
            d1[1] * d2[2] - d1[2] * d2[1],
            d1[2] * d2[0] - d1[0] * d2[2],
            d1[0] * d2[1] - d1[1] * d2[0],
        ];
        let out: f32 = (0..3).map(|k| n[k] * (a[k] - c[k])).sum();
        assert!(out < 0.0, "sphere face {f:?} points outwards");
    }
    // Area-weighted vertex normals are unit and point inwards too.
    for (v, n) in m.vertices.iter().zip(vertex_normals(&m)) {
        let l = (n[0] * n[0] + n[1] * n[1] + n[2] * n[2]).sqrt();
        assert!((l - 1.0).abs() < 1e-5);
        let out: f32 = (0..3).map(|k| n[k] * (v[k] - c[k])).sum();
        assert!(out < 0.0);
    }
}

#[test]
fn mesh_mask_rule() {
    // One cell (2x2x2): it is processed iff its FAR corner (1,1,1) is defined.
    let one = |nan: usize, inside: usize| {
        let mut v = vec![0.5f32; 8];
        v[inside] = -0.5;
        v[nan] = f32::NAN;
        let m = marching_cubes_volume_cpu(&v, [2, 2, 2], [0.0; 3], 1.0).unwrap();
        (m.vertices.len(), m.faces.len())
    };
    // Far corner undefined: no vertex, although the 3 edges at (0,0,0) change
    // sign between defined corners.
    assert_eq!(one(7, 0), (0, 0));
    // Near corner undefined: the cell runs; the inside corner's 3 edges are
    // defined, so 3 vertices and their triangle.
    assert_eq!(one(0, 7), (3, 1));
    // Corner 1 undefined, corner 0 inside: the edge 0-1 would give a NaN
    // vertex (dropped with the triangle), the other two stay. (These three
    // results are scikit-image's after its NaN removal; for the first it
    // raises "No surface found".)
    assert_eq!(one(1, 0), (2, 0));

    // 3x3x3 volume, inside at the centre only: an octahedron.
    let dims = [3u32, 3, 3];
    let mut vol = vec![0.5f32; 27];
    vol[13] = -0.5;
    let m = marching_cubes_volume_cpu(&vol, dims, [0.0; 3], 1.0).unwrap();
    assert_eq!(m.vertices.len(), 6);
    assert_eq!(m.faces.len(), 8);
    assert_closed("octahedron", &m);
    // The centre undefined: no sign change left.
    let mut v2 = vol.clone();
    v2[13] = f32::NAN;
    let m = marching_cubes_volume_cpu(&v2, dims, [0.0; 3], 1.0).unwrap();
    assert_eq!((m.vertices.len(), m.faces.len()), (0, 0));
    // T[1,1,2] undefined: cell (0,0,1) (far corner (1,1,2)) is skipped, the
    // vertex on edge centre→(1,1,2) would be NaN; the other 5 vertices stay
    // (each lies in a processed cell) and the 4 upper faces go.
    let mut v3 = vol.clone();
    v3[(3 + 1) * 3 + 2] = f32::NAN;
    let m = marching_cubes_volume_cpu(&v3, dims, [0.0; 3], 1.0).unwrap();
    assert_eq!(m.vertices.len(), 5);
    assert_eq!(m.faces.len(), 4);
    // Only cell (0,0,0) processed (everything else's far corner undefined):
    // its edges at the centre corner (1,1,1) give 3 vertices, one triangle.
    let mut v4 = vec![f32::NAN; 27];
    for x in 0..2 {
        for y in 0..2 {
            for z in 0..2 {
                v4[(x * 3 + y) * 3 + z] = 0.5;
            }
        }
    }
    v4[13] = -0.5;
    let m = marching_cubes_volume_cpu(&v4, dims, [0.0; 3], 1.0).unwrap();
    assert_eq!((m.vertices.len(), m.faces.len()), (3, 1));
    for v in &m.vertices {
        assert!(
            v.iter().filter(|&&c| c == 1.0).count() == 2
                && v.iter().all(|&c| (0.0..=1.0).contains(&c))
        );
    }
}

#[test]
fn mesh_budget_errors() {
    let gpu = Gpu::new();
    let ctx = &gpu.ctx;
    let dims = [37u32, 23, 29];
    let vol = synthetic_volume(dims, 4, 0.05);
    let (coords, tsdf) = sparse_set(&vol, dims, 4);
    let tsdf = stored(ctx, &tsdf);
    let want = marching_cubes_cpu(&coords, &tsdf, dims, [0.0; 3], 0.04).unwrap();
    let nv = want.vertices.len();
    let nf = want.faces.len();
    let inp = Inputs::new(ctx, coords.len(), 3);
    inp.write(&coords, &tsdf);
    for (bv, bf, what) in [
        (nv - 1, nf, "mesh vertices"),
        (nv, nf - 1, "mesh faces"),
        (nv, nf, ""),
    ] {
        let mut mc = MarchingCubes::new(ctx, MeshBudget::for_dims(dims, bv, bf)).unwrap();
        let mut g = Graph::new("budget");
        mc.record(
            &mut g,
            &inp.coords,
            &inp.tsdf,
            &inp.count,
            dims,
            [0.0; 3],
            0.04,
        )
        .unwrap();
        g.compile(ctx).unwrap().run().unwrap();
        match mc.read_mesh() {
            Err(Error::Budget {
                what: w,
                needed,
                budget,
            }) => {
                println!(
                    "budget error: {}",
                    Error::Budget {
                        what: w.clone(),
                        needed,
                        budget
                    }
                );
                assert_eq!(w, what);
                assert_eq!(
                    needed as usize,
                    if what == "mesh vertices" { nv } else { nf }
                );
            }
            Ok(m) => {
                assert!(what.is_empty(), "expected a {what} budget error");
                assert_eq!(m, want);
            }
            Err(e) => panic!("unexpected {e}"),
        }
    }
    // Dims too small for the voxels, and dims beyond the point budget.
    let small = [37u32, 20, 29];
    let mut mc = MarchingCubes::new(ctx, MeshBudget::for_dims(dims, nv, nf)).unwrap();
    let mut g = Graph::new("extent");
    mc.record(
        &mut g,
        &inp.coords,
        &inp.tsdf,
        &inp.count,
        small,
        [0.0; 3],
        0.04,
    )
    .unwrap();
    g.compile(ctx).unwrap().run().unwrap();
    match mc.read_mesh() {
        Err(Error::Budget {
            what,
            needed,
            budget,
        }) => {
            assert!(what.contains("along y"), "{what}");
            assert_eq!((needed, budget), (23, 20));
        }
        other => panic!(
            "expected an extent error, got {:?}",
            other.map(|m| m.vertices.len())
        ),
    }
    assert!(matches!(
        marching_cubes_cpu(&coords, &tsdf, small, [0.0; 3], 0.04),
        Err(Error::Budget {
            needed: 23,
            budget: 20,
            ..
        })
    ));
    let mut g = Graph::new("too big");
    assert!(matches!(
        mc.record(
            &mut g,
            &inp.coords,
            &inp.tsdf,
            &inp.count,
            [38, 23, 29],
            [0.0; 3],
            0.04
        ),
        Err(Error::Budget { .. })
    ));
    assert_eq!(bounding_dims(&coords), dims);
}

// ---------------------------------------------------------------------------
// Output files
// ---------------------------------------------------------------------------

fn scratch_dir(name: &str) -> std::path::PathBuf {
    let d = std::env::temp_dir().join(format!("cvrecon-mesh-{name}-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&d);
    std::fs::create_dir_all(&d).unwrap();
    d
}

#[test]
fn mesh_ply_round_trip() {
    let dims = [21u32, 18, 13];
    let vol = synthetic_volume(dims, 7, 0.02);
    let m = marching_cubes_volume_cpu(&vol, dims, [0.5, -2.0, 1.0], 0.04).unwrap();
    assert!(!m.faces.is_empty());
    let dir = scratch_dir("ply");
    let p = dir.join("mesh.ply");
    for normals in [false, true] {
        write_ply(&p, &m, normals).unwrap();
        let bytes = std::fs::read(&p).unwrap();
        let header_end = bytes
            .windows(11)
            .position(|w| w == b"end_header\n")
            .unwrap()
            + 11;
        let per_vertex = if normals { 24 } else { 12 };
        assert_eq!(
            bytes.len(),
            header_end + per_vertex * m.vertices.len() + 13 * m.faces.len()
        );
        let (back, n) = read_ply(&p).unwrap();
        assert_eq!(back, m);
        match (normals, n) {
            (true, Some(n)) => assert_eq!(n, vertex_normals(&m)),
            (false, None) => {}
            (w, got) => panic!("normals {w} but read {:?}", got.map(|v| v.len())),
        }
    }
    // A failing write leaves the previous file intact and no temporary file.
    let mut bad = m.clone();
    bad.faces.push([0, 1, m.vertices.len() as u32]);
    assert!(matches!(
        write_ply(&p, &bad, false),
        Err(Error::Invalid { .. })
    ));
    assert_eq!(read_ply(&p).unwrap().0, m);
    assert!(matches!(
        write_ply(dir.join("missing/x.ply"), &m, false),
        Err(Error::Io { .. })
    ));
    let names: Vec<String> = std::fs::read_dir(&dir)
        .unwrap()
        .map(|e| e.unwrap().file_name().to_string_lossy().into_owned())
        .collect();
    assert_eq!(
        names,
        vec!["mesh.ply".to_string()],
        "stray files: {names:?}"
    );

    // TSDF dump.
    let tp = dir.join("tsdf.safetensors");
    write_tsdf(&tp, &vol, dims, [0.5, -2.0, 1.0], 0.04).unwrap();
    let g = cvrecon_engine::golden::Golden::open(&tp).unwrap();
    let t = g.f32("tsdf").unwrap();
    assert_eq!(t.shape, vec![21, 18, 13]);
    assert!(t
        .data
        .iter()
        .zip(&vol)
        .all(|(a, b)| a.to_bits() == b.to_bits()));
    assert_eq!(g.f32("origin").unwrap().data, vec![0.5, -2.0, 1.0]);
    assert_eq!(g.f32("voxel_size").unwrap().data, vec![0.04]);
    assert!(write_tsdf(&tp, &vol[1..], dims, [0.0; 3], 0.04).is_err());
    let _ = std::fs::remove_dir_all(&dir);
}

// ---------------------------------------------------------------------------
// Case-a: structure against the golden mesh, and timings (1.57e6 voxels)
// ---------------------------------------------------------------------------

/// The fine voxel coords of case-a, rebuilt from the coarse coords and the
/// coarse / medium pos bits (fixtures README: parent-major 8-child order).
fn case_a_fine(g: &cvrecon_engine::golden::Golden) -> (Vec<[i32; 3]>, Vec<bool>) {
    const O: [[i32; 3]; 8] = [
        [0, 0, 0],
        [1, 0, 0],
        [0, 1, 0],
        [0, 0, 1],
        [1, 1, 0],
        [0, 1, 1],
        [1, 0, 1],
        [1, 1, 1],
    ];
    let c = g.int("coarse.coords").unwrap().data;
    let mut level: Vec<[i32; 3]> = c
        .chunks(3)
        .map(|v| [v[0] as i32, v[1] as i32, v[2] as i32])
        .collect();
    for name in ["coarse", "medium"] {
        let bits = g
            .bits(&format!("{name}.logit_pos_bits"), level.len())
            .unwrap();
        level = level
            .iter()
            .zip(&bits)
            .filter(|(_, &b)| b)
            .flat_map(|(p, _)| {
                O.iter()
                    .map(move |o| [2 * p[0] + o[0], 2 * p[1] + o[1], 2 * p[2] + o[2]])
            })
            .collect();
    }
    let pos = g.bits("fine.logit_pos_bits", level.len()).unwrap();
    (level, pos)
}

/// Case-a's fine level as a sign-only TSDF on its bounding grid.
struct CaseAVolume {
    coords: Vec<[i32; 3]>,
    tsdf: Vec<f32>,
    dims: [u32; 3],
    origin: [f32; 3],
}

/// The GPU mesh of case-a, the marching cubes that made it (its volume is
/// read later) and its times in seconds.
struct CaseAMesh {
    mc: MarchingCubes,
    mesh: Mesh,
    /// Best of 3 graph runs.
    best: f64,
    /// The mesh readback.
    t_read: f64,
}

/// What the counts of the sign-only mesh say against the golden mesh.
struct CaseACounts {
    /// Our interior (cell-centre) vertices.
    n_interior: usize,
    /// The golden's vertex count, and how many more it has than our
    /// grid-edge vertices.
    gv: f64,
    missing: f64,
}

/// Meshes case-a on the GPU (best of 3 runs), reads the mesh back and
/// prints the per-node timings.
fn run_case_a_gpu(ctx: &Arc<Context>, v: &CaseAVolume) -> CaseAMesh {
    let budget = MeshBudget::for_dims(v.dims, 1_500_000, 2_000_000);
    let mut mc = MarchingCubes::new(ctx, budget).unwrap();
    let inp = Inputs::new(ctx, v.coords.len(), 3);
    inp.write(&v.coords, &v.tsdf);
    let mut g = Graph::new("mesh");
    mc.record(
        &mut g,
        &inp.coords,
        &inp.tsdf,
        &inp.count,
        v.dims,
        v.origin,
        0.04,
    )
    .unwrap();
    let mut cg = g.compile(ctx).unwrap();
    let mut best = f64::INFINITY;
    for _ in 0..3 {
        let t0 = std::time::Instant::now();
        cg.run().unwrap();
        best = best.min(t0.elapsed().as_secs_f64());
    }
    let t0 = std::time::Instant::now();
    let mesh = mc.read_mesh().unwrap();
    let t_read = t0.elapsed().as_secs_f64();
    if let Some(t) = cg.timings().unwrap() {
        for n in t {
            println!("  {:<18} {:>9.3} ms", n.label, n.nanos / 1e6);
        }
    }
    CaseAMesh {
        mc,
        mesh,
        best,
        t_read,
    }
}

/// The CPU twin on case-a (timed): the summary line, and the same vertex
/// count and faces as the GPU mesh.
fn check_case_a_cpu_twin(ctx: &Arc<Context>, v: &CaseAVolume, m: &CaseAMesh) {
    let (coords, dims, mesh) = (&v.coords, v.dims, &m.mesh);
    let t0 = std::time::Instant::now();
    let cpu = marching_cubes_cpu(coords, &v.tsdf, dims, v.origin, 0.04).unwrap();
    let t_cpu = t0.elapsed().as_secs_f64();
    println!(
        "case-a: {} voxels, dims {dims:?} ({} points): {} vertices, {} faces; GPU graph {:.1} ms (best of 3), readback {:.1} ms, CPU twin {:.1} ms ({})",
        coords.len(),
        dims.iter().map(|&d| d as u64).product::<u64>(),
        mesh.vertices.len(),
        mesh.faces.len(),
        m.best * 1e3,
        m.t_read * 1e3,
        t_cpu * 1e3,
        ctx.info().name
    );
    assert_eq!(cpu.vertices.len(), mesh.vertices.len());
    assert!(cpu.faces == mesh.faces);
}

/// The sign-only mesh's vertex counts: scikit-image's on the same volume,
/// and all but its interior vertices of the golden (real-TSDF) mesh.
fn check_case_a_counts(
    golden: &cvrecon_engine::golden::Golden,
    mesh: &Mesh,
    origin: [f32; 3],
) -> CaseACounts {
    // The sign-only volume (±0.5) is a tie everywhere: its ambiguous faces
    // are degenerate, and in case 6 with 5 inside corners scikit-image's ε
    // turns the interior test into 6.1.2 (an interior vertex at the cell
    // centre). scikit-image 0.26 on this very volume (marching_cubes(−T, 0,
    // mask = ¬isnan T), NaN vertices dropped; computed offline) gives
    // 1042697 vertices, 13622 of them interior: the whole vertex set must
    // match, interior vertices included.
    let n_interior = interior_count(mesh, origin, 0.04);
    println!(
        "sign-only volume: {} vertices ({n_interior} interior, {} on grid edges); scikit-image on it: 1042697 (13622 interior)",
        mesh.vertices.len(),
        mesh.vertices.len() - n_interior
    );
    assert_eq!(mesh.vertices.len(), 1_042_697);
    assert_eq!(n_interior, 13_622);
    let gv = golden.int("mesh.n_verts").unwrap().data[0] as f64;
    let gf = golden.int("mesh.n_faces").unwrap().data[0];
    let missing = gv - (mesh.vertices.len() - n_interior) as f64;
    println!(
        "golden (real TSDF): {gv} vertices, {gf} faces: {missing} more than our grid-edge vertices ({:.3} %), i.e. its interior vertices",
        100.0 * missing / gv
    );
    assert!(missing >= 0.0 && missing < 0.01 * gv);
    CaseACounts {
        n_interior,
        gv,
        missing,
    }
}

/// Every sampled golden vertex that lies on a grid edge lies on one of
/// ours; prints how the matched samples' vertex order compares.
fn check_case_a_sample_vertices(
    golden: &cvrecon_engine::golden::Golden,
    mesh: &Mesh,
    origin: [f32; 3],
) {
    // Every sampled golden vertex that lies on a grid edge lies on one of ours.
    let ours: HashMap<[i64; 3], usize> = mesh
        .vertices
        .iter()
        .enumerate()
        .map(|(i, v)| {
            (
                [0, 1, 2].map(|k| {
                    ((f64::from(v[k]) - f64::from(origin[k])) / 0.04 * 2.0).round() as i64
                }),
                i,
            )
        })
        .collect();
    let sidx = golden.int("mesh.sample_vert_idx").unwrap().data;
    let mut order: Vec<(i64, usize)> = Vec::new();
    let sv = golden.f32("mesh.sample_verts").unwrap().data;
    let (mut on_edge, mut found, mut interior) = (0, 0, 0);
    for (j, v) in sv.chunks(3).enumerate() {
        let a: Vec<f64> = (0..3)
            .map(|k| (f64::from(v[k]) - f64::from(origin[k])) / 0.04)
            .collect();
        let frac: Vec<usize> = (0..3)
            .filter(|&k| (a[k] - a[k].round()).abs() > 2e-3)
            .collect();
        match frac.as_slice() {
            [axis] => {
                on_edge += 1;
                let mut key = [0, 1, 2].map(|k| 2 * a[k].round() as i64);
                key[*axis] = 2 * a[*axis].floor() as i64 + 1;
                if let Some(&i) = ours.get(&key) {
                    found += 1;
                    order.push((sidx[j], i));
                }
            }
            [] => {}
            _ => interior += 1,
        }
    }
    println!(
        "golden sample: {} vertices, {on_edge} on one grid edge ({found} of them are ours), {interior} off the grid edges",
        sv.len() / 3
    );
    assert!(found as f64 >= 0.999 * on_edge as f64);
    // Vertex order: scikit-image numbers a vertex when the first cell (in
    // the same cell order) uses it, in Lewiner's tiling order; ours by
    // owning grid point. Compare the indices of the matched samples.
    order.sort();
    let inversions = order.windows(2).filter(|w| w[1].1 < w[0].1).count();
    let mut diffs: Vec<i64> = order.iter().map(|&(g, o)| (g - o as i64).abs()).collect();
    diffs.sort();
    let same = diffs.iter().filter(|&&d| d == 0).count();
    println!(
        "vertex order vs the golden's (matched samples, sorted by golden index): {inversions} of {} neighbours out of order; |index difference| median {}, max {}; {same} equal",
        order.len().saturating_sub(1),
        diffs.get(diffs.len() / 2).copied().unwrap_or(0),
        diffs.last().copied().unwrap_or(0)
    );
}

/// The Lewiner census of the signs allows the golden's interior vertices,
/// and every off-grid golden sample lies in a finite cell able to hold one.
fn check_case_a_interior_cells(
    golden: &cvrecon_engine::golden::Golden,
    v: &CaseAVolume,
    mc: &MarchingCubes,
    counts: &CaseACounts,
) {
    let (dims, origin) = (v.dims, v.origin);
    let CaseACounts {
        n_interior,
        gv,
        missing,
    } = *counts;
    let sv = golden.f32("mesh.sample_verts").unwrap().data;
    // The real decisions need the TSDF values, which the golden does not
    // have. What the signs do fix: with real (tie-free) values the interior
    // vertices can only be in finite cells of cases 7, 10, 12, 13 (6.1.2
    // needs a tie), and every off-grid golden sample must lie in such a cell.
    let vol = mc.read_volume().unwrap();
    let (tilings, kinds) = lewiner_census(&vol, dims, Precision::F32);
    let capable = kinds[2] + kinds[3] + kinds[4];
    println!(
        "Lewiner on the signs: processed cells plain / interior / empty {tilings:?}; finite cells per kind (plain, case 6, 7, 10+12, 13, 4) {kinds:?}: at most {capable} interior vertices possible, the golden has {missing} more vertices than our edge set"
    );
    assert_eq!(tilings[1], n_interior);
    assert!(capable as f64 >= missing);
    let d = dims.map(|v| v as usize);
    let lt = tables::lewiner_table();
    let (mut in_capable, mut off) = (0, 0);
    for v in sv.chunks(3) {
        let a: Vec<f64> = (0..3)
            .map(|k| (f64::from(v[k]) - f64::from(origin[k])) / 0.04)
            .collect();
        if (0..3)
            .filter(|&k| (a[k] - a[k].round()).abs() > 2e-3)
            .count()
            < 2
        {
            continue;
        }
        off += 1;
        let c: Vec<usize> = a.iter().map(|x| x.floor() as usize).collect();
        let (mut case, mut fin) = (0usize, 0u32);
        for k in 0..8 {
            let o = tables::corner_offset(k);
            let t = vol[((c[0] + o[0] as usize) * d[1] + c[1] + o[1] as usize) * d[2]
                + c[2]
                + o[2] as usize];
            if t < 0.0 {
                case |= 1 << k;
            }
            if !t.is_nan() {
                fin |= 1 << k;
            }
        }
        let kind = lt[case].kind as usize;
        if fin == 255 && (2..=4).contains(&kind) {
            in_capable += 1;
        }
    }
    println!(
        "golden sample: {in_capable} of its {off} off-grid vertices lie in finite case 7/10/12/13 cells; estimated interior share {:.3} % (sample) vs {:.3} % (counts)",
        100.0 * off as f64 / (sv.len() / 3) as f64,
        100.0 * missing / gv
    );
    assert_eq!(in_capable, off);
}

#[test]
#[ignore = "case-a sized (1.57e6 voxels, 7.7e6 grid points): structure check and timings"]
fn mesh_case_a_structure_and_timing() {
    let Some(golden) = common::case_a_golden() else {
        println!("SKIPPED: no case-a golden");
        return;
    };
    let (coords, pos) = case_a_fine(golden);
    assert_eq!(
        coords.len() as i64,
        golden.int("fine.n_voxels").unwrap().data[0]
    );
    // Only the TSDF signs are in the golden: ±0.5 puts every vertex at an
    // edge midpoint, which keeps the vertex *set* (edges) of the reference.
    let tsdf: Vec<f32> = pos.iter().map(|&p| if p { 0.5 } else { -0.5 }).collect();
    let dims = bounding_dims(&coords);
    let o = golden.f32("grid.origin").unwrap().data;
    let origin = [o[0], o[1], o[2]];
    let v = CaseAVolume {
        coords,
        tsdf,
        dims,
        origin,
    };
    let gpu = Gpu::new();
    let ctx = &gpu.ctx;
    let m = run_case_a_gpu(ctx, &v);
    check_case_a_cpu_twin(ctx, &v, &m);
    let counts = check_case_a_counts(golden, &m.mesh, origin);
    check_case_a_sample_vertices(golden, &m.mesh, origin);
    check_case_a_interior_cells(golden, &v, &m.mc, &counts);
}
