//! The marching-cubes case table, generated procedurally at first use (no
//! table is copied from anywhere).
//!
//! # Conventions
//!
//! * **Corner** `c` in `0..8` sits at offset `(c & 1, (c >> 1) & 1, (c >> 2) & 1)`
//!   (x, y, z) from the cell's minimum corner. In a case index, bit `c` is set
//!   iff corner `c` is *inside*: `v = −T > 0` (so `T < 0`; NaN and 0 are outside),
//!   the rule of scikit-image's Lewiner code on `−T` at level 0.
//! * **Edge** `e` in `0..12` runs along axis `a = e / 4`; `k = e % 4` gives the
//!   offsets on the two other axes [`OTHER_AXES`]`[a]` (bit 0 → first, bit 1 →
//!   second). Its low corner is [`edge_corners`]`(e).0`, its high corner has bit
//!   `a` added. A vertex on edge `e` is owned by the grid point at the low corner
//!   (see `mc.rs`), so every edge shared by up to four cells is emitted once.
//!
//! # Construction, per case (256 corner-sign configurations)
//!
//! 1. The intersected edges are those whose two corners differ in sign.
//! 2. On each of the 6 cube faces, with its 4 corners in counter-clockwise
//!    order seen from outside the cube, every maximal run of inside corners
//!    `q_i..q_j` gives one directed segment from the face edge leaving the run
//!    (`q_j → q_{j+1}`) to the face edge entering it (`q_{i−1} → q_i`), so the
//!    inside corners lie on the segment's left seen from outside. **Ambiguity
//!    rule:** a face with two diagonal inside corners has two runs, so the
//!    inside corners are always *separated* (the outside corners connected).
//!    The rule depends only on the face's own corner signs, so two cells
//!    sharing a face cut it with the same segments (opposite directions): the
//!    surface is watertight across cells.
//! 3. Every intersected edge starts one segment and ends one, so the segments
//!    chain into closed polygons (one per surface sheet in the cell).
//! 4. Each polygon `p0..p_{m−1}` is fan-triangulated `(p_k, p_{k+i}, p_{k+i+1})`
//!    from the first apex `k` whose fan has no triangle folded against the
//!    polygon's normal (on edge midpoints).
//!    With the inside on the left of the boundary curve, the right-hand normal
//!    `(b − a) × (c − a)` of every triangle points to the inside (increasing
//!    `−T`, decreasing TSDF), which is scikit-image's winding for
//!    `gradient_direction = "descent"` on `−T`.
//!
//! This is classic marching cubes with a fixed face rule; it does not add
//! Lewiner's interior vertex for ambiguous cells (see the `mesh` module docs).

use std::sync::OnceLock;

/// The two axes other than `a`, in increasing order.
pub const OTHER_AXES: [[usize; 2]; 3] = [[1, 2], [0, 2], [0, 1]];

/// Offset (x, y, z) of corner `c` from the cell's minimum corner.
pub const fn corner_offset(c: usize) -> [u32; 3] {
    [(c & 1) as u32, ((c >> 1) & 1) as u32, ((c >> 2) & 1) as u32]
}

/// Axis of edge `e`.
pub const fn edge_axis(e: usize) -> usize {
    e / 4
}

/// The (low, high) corners of edge `e`.
pub const fn edge_corners(e: usize) -> (usize, usize) {
    let a = e / 4;
    let k = e % 4;
    let o = OTHER_AXES[a];
    let lo = ((k & 1) << o[0]) | (((k >> 1) & 1) << o[1]);
    (lo, lo | (1 << a))
}

/// The edge joining corners `c0` and `c1` (adjacent corners), if any.
pub fn edge_between(c0: usize, c1: usize) -> Option<usize> {
    (0..12).find(|&e| {
        let (a, b) = edge_corners(e);
        (a == c0 && b == c1) || (a == c1 && b == c0)
    })
}

/// One case: its intersected edges and its triangles (edge indices).
#[derive(Clone, Debug, Default)]
pub struct Case {
    /// Bit `e` set iff edge `e` is intersected.
    pub edges: u16,
    /// Closed polygons (directed loops of edge indices), before triangulation.
    pub polygons: Vec<Vec<u8>>,
    /// Triangles as edge triples, oriented per the module docs.
    pub triangles: Vec<[u8; 3]>,
}

/// All 256 cases.
#[derive(Debug)]
pub struct CaseTable {
    pub cases: Vec<Case>,
}

/// The 6 faces: (axis, side). Corners of face (a, s) have bit a == s.
pub const FACES: [(usize, usize); 6] = [(0, 0), (0, 1), (1, 0), (1, 1), (2, 0), (2, 1)];

/// The face's four corners in counter-clockwise order seen from outside.
pub fn face_corners_ccw(face: usize) -> [usize; 4] {
    let (a, s) = FACES[face];
    let [u, v] = OTHER_AXES[a];
    let base = s << a;
    let mut q = [
        base,
        base | (1 << u),
        base | (1 << u) | (1 << v),
        base | (1 << v),
    ];
    // Orientation of (u, v) order about +a: sign of the permutation (a, u, v).
    let cross = {
        let p = |c: usize| corner_offset(c).map(|x| x as i32);
        let (p0, p1, p2) = (p(q[0]), p(q[1]), p(q[2]));
        let d1 = [p1[0] - p0[0], p1[1] - p0[1], p1[2] - p0[2]];
        let d2 = [p2[0] - p1[0], p2[1] - p1[1], p2[2] - p1[2]];
        [
            d1[1] * d2[2] - d1[2] * d2[1],
            d1[2] * d2[0] - d1[0] * d2[2],
            d1[0] * d2[1] - d1[1] * d2[0],
        ]
    };
    let outward = if s == 1 { 1 } else { -1 };
    if cross[a] * outward < 0 {
        q.swap(1, 3);
    }
    q
}

/// Directed segments (from edge, to edge) cutting face `face` for case `case`.
pub fn face_segments(case: usize, face: usize) -> Vec<(u8, u8)> {
    let q = face_corners_ccw(face);
    let inside = |i: usize| (case >> q[i % 4]) & 1 == 1;
    let edge = |i: usize| {
        // Face edge i joins q_i and q_{i+1}.
        edge_between(q[i % 4], q[(i + 1) % 4]).map(|e| e as u8)
    };
    let mut segs = Vec::new();
    for i in 0..4 {
        // A run of inside corners starts at q_i if q_{i-1} is outside.
        if inside(i) && !inside(i + 3) {
            let mut j = i;
            while inside(j + 1) {
                j += 1;
            }
            // Leaving edge q_j → q_{j+1}, entering edge q_{i-1} → q_i.
            if let (Some(from), Some(to)) = (edge(j), edge(i + 3)) {
                segs.push((from, to));
            }
        }
    }
    segs
}

/// Midpoint of edge `e` (the representative vertex position used to choose
/// fan apexes).
pub fn edge_midpoint(e: usize) -> [f64; 3] {
    let (a, b) = edge_corners(e);
    let (pa, pb) = (corner_offset(a), corner_offset(b));
    [0, 1, 2].map(|i| 0.5 * f64::from(pa[i] + pb[i]))
}

fn sub(a: [f64; 3], b: [f64; 3]) -> [f64; 3] {
    [a[0] - b[0], a[1] - b[1], a[2] - b[2]]
}

fn cross(a: [f64; 3], b: [f64; 3]) -> [f64; 3] {
    [
        a[1] * b[2] - a[2] * b[1],
        a[2] * b[0] - a[0] * b[2],
        a[0] * b[1] - a[1] * b[0],
    ]
}

fn dot(a: [f64; 3], b: [f64; 3]) -> f64 {
    a[0] * b[0] + a[1] * b[1] + a[2] * b[2]
}

/// Newell normal of a polygon of edges (on the edge midpoints).
pub fn polygon_normal(poly: &[u8]) -> [f64; 3] {
    let mut n = [0f64; 3];
    for i in 0..poly.len() {
        let a = edge_midpoint(poly[i] as usize);
        let b = edge_midpoint(poly[(i + 1) % poly.len()] as usize);
        n[0] += (a[1] - b[1]) * (a[2] + b[2]);
        n[1] += (a[2] - b[2]) * (a[0] + b[0]);
        n[2] += (a[0] - b[0]) * (a[1] + b[1]);
    }
    n
}

/// The two cube faces (indices into [`FACES`]) that edge `e` lies on.
pub fn edge_faces(e: usize) -> [usize; 2] {
    let a = edge_axis(e);
    let [u, v] = OTHER_AXES[a];
    let k = e % 4;
    [2 * u + (k & 1), 2 * v + ((k >> 1) & 1)]
}

/// Whether edges `a` and `b` lie on a common cube face.
pub fn share_face(a: usize, b: usize) -> bool {
    let (fa, fb) = (edge_faces(a), edge_faces(b));
    fa.iter().any(|f| fb.contains(f))
}

/// The fan apex of a (non-planar) polygon. Preferred, in order: no fan
/// diagonal between two edges on a common cube face (such a diagonal lies in
/// the face, where the neighbouring cell may draw the same line, making the
/// mesh edge non-manifold); then the least folded worst triangle against the
/// polygon's normal (on edge midpoints); then the lowest index.
fn fan_apex(poly: &[u8]) -> usize {
    let m = poly.len();
    let n = polygon_normal(poly);
    let mut best = (usize::MAX, f64::NEG_INFINITY, 0);
    for apex in 0..m {
        let mut worst = f64::INFINITY;
        for i in 1..m.saturating_sub(1) {
            let a = edge_midpoint(poly[apex] as usize);
            let b = edge_midpoint(poly[(apex + i) % m] as usize);
            let c = edge_midpoint(poly[(apex + i + 1) % m] as usize);
            let t = cross(sub(b, a), sub(c, a));
            let l = dot(t, t).sqrt().max(1e-12);
            worst = worst.min(dot(t, n) / l);
        }
        let in_face = (2..m.saturating_sub(1))
            .filter(|&i| share_face(poly[apex] as usize, poly[(apex + i) % m] as usize))
            .count();
        if in_face < best.0 || (in_face == best.0 && worst > best.1 + 1e-9) {
            best = (in_face, worst, apex);
        }
    }
    best.2
}

fn build_case(case: usize) -> Case {
    let mut edges = 0u16;
    for e in 0..12 {
        let (a, b) = edge_corners(e);
        if ((case >> a) & 1) != ((case >> b) & 1) {
            edges |= 1 << e;
        }
    }
    let mut next = [u8::MAX; 12];
    for face in 0..6 {
        for (from, to) in face_segments(case, face) {
            next[from as usize] = to;
        }
    }
    let mut used = 0u16;
    let mut polygons = Vec::new();
    for start in 0..12u8 {
        if edges & (1 << start) == 0 || used & (1 << start) != 0 {
            continue;
        }
        let mut poly = Vec::new();
        let mut e = start;
        // At most 12 steps: every edge has one successor.
        for _ in 0..12 {
            if used & (1 << e) != 0 {
                break;
            }
            used |= 1 << e;
            poly.push(e);
            let n = next[e as usize];
            if n == u8::MAX {
                break;
            }
            e = n;
        }
        polygons.push(poly);
    }
    let mut triangles = Vec::new();
    for p in &polygons {
        let apex = fan_apex(p);
        let m = p.len();
        for i in 1..m.saturating_sub(1) {
            triangles.push([p[apex], p[(apex + i) % m], p[(apex + i + 1) % m]]);
        }
    }
    Case {
        edges,
        polygons,
        triangles,
    }
}

/// The table, built once.
pub fn case_table() -> &'static CaseTable {
    static T: OnceLock<CaseTable> = OnceLock::new();
    T.get_or_init(|| CaseTable {
        cases: (0..256).map(build_case).collect(),
    })
}

/// u32 words per case in [`CaseTable::gpu_words`].
pub const GPU_WORDS_PER_CASE: usize = 8;

/// Most triangles a case can hold in the GPU layout (7 words of 8 nibbles).
pub const GPU_MAX_TRIANGLES: usize = (GPU_WORDS_PER_CASE - 1) * 8 / 3;

impl CaseTable {
    /// Largest triangle count of any case.
    pub fn max_triangles(&self) -> usize {
        self.cases
            .iter()
            .map(|c| c.triangles.len())
            .max()
            .unwrap_or(0)
    }

    /// The GPU layout: per case [`GPU_WORDS_PER_CASE`] words; word 0 = triangle
    /// count (bits 0..8) | intersected-edge mask << 8; then the triangles' edge
    /// indices, one nibble each (nibble `n` in word `1 + n / 8`, bits
    /// `4 (n % 8)`), triangle `t` vertex `j` at nibble `3t + j`.
    pub fn gpu_words(&self) -> Vec<u32> {
        let mut w = vec![0u32; 256 * GPU_WORDS_PER_CASE];
        for (ci, c) in self.cases.iter().enumerate() {
            let base = ci * GPU_WORDS_PER_CASE;
            let nt = c.triangles.len().min(GPU_MAX_TRIANGLES);
            w[base] = nt as u32 | (u32::from(c.edges) << 8);
            for (t, tri) in c.triangles.iter().take(nt).enumerate() {
                for (j, &e) in tri.iter().enumerate() {
                    let n = 3 * t + j;
                    w[base + 1 + n / 8] |= u32::from(e) << (4 * (n % 8));
                }
            }
        }
        w
    }
}
