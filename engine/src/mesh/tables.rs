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
//! This is classic marching cubes with a fixed face rule. On top of it,
//! [`lewiner_table`] classifies every case for Lewiner's ambiguity
//! resolution (see "Lewiner" below and the `mesh` module docs), and
//! [`variant_table`] rebuilds the cases with ambiguous faces for every
//! joined / separated decision of those faces (steps 2–4 with the face rule
//! of the decision), with and without the interior vertex.
//!
//! # Lewiner
//!
//! Lewiner, Lopes, Vieira, Tavares (2003), as implemented by scikit-image
//! (`_marching_cubes_lewiner_cy.pyx`), picks one of several tilings per case
//! with face tests (the sign of the bilinear saddle of an ambiguous face)
//! and, for some cases, an interior test. Only tilings 6.1.2, 7.3, 10.2,
//! 12.2, 13.3 and 13.4 (and their complements) use the interior vertex; the
//! case-13 face-test combinations that Lewiner's sub-configuration table
//! marks impossible emit nothing. Which tests a case needs follows from its
//! sign pattern (count of inside corners and of ambiguous faces), derived
//! here; the one coordinate-dependent choice (case 6's reference edge) is
//! described at [`case6_reference_edge`].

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
    build_case_joined(case, 0)
}

/// The segments of face `face`: the classic rule, or with `join` (an
/// ambiguous face whose inside corners Lewiner's face test joins) the
/// reversed segments of the complement, which cut off the two outside
/// corners with the inside still on the left.
pub fn face_segments_rule(case: usize, face: usize, join: bool) -> Vec<(u8, u8)> {
    if join && face_ambiguous(case, face) {
        face_segments(255 - case, face)
            .into_iter()
            .map(|(a, b)| (b, a))
            .collect()
    } else {
        face_segments(case, face)
    }
}

/// A case's polygons and classic-style triangles with the ambiguous faces
/// in `joined` (bits over [`FACES`]) resolved as joined.
pub fn build_case_joined(case: usize, joined: u8) -> Case {
    let mut edges = 0u16;
    for e in 0..12 {
        let (a, b) = edge_corners(e);
        if ((case >> a) & 1) != ((case >> b) & 1) {
            edges |= 1 << e;
        }
    }
    let mut next = [u8::MAX; 12];
    for face in 0..6 {
        for (from, to) in face_segments_rule(case, face, (joined >> face) & 1 == 1) {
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
pub const GPU_WORDS_PER_CASE: usize = 16;

/// Most triangles a case can hold in the GPU layout (words 1..8, 8 nibbles
/// each).
pub const GPU_MAX_TRIANGLES: usize = 7 * 8 / 3;

/// First word of the classic triangles and of the Lewiner data in a case's
/// GPU entry.
pub const GPU_TRIS_WORD: usize = 1;
pub const GPU_LEWINER_WORD: usize = 8;

/// Edge index standing for the cell's interior vertex in fan triangles.
pub const CENTRE: u8 = 12;

/// u32 words per variant in [`CaseTable::gpu_words`] (after the 256 cases).
pub const GPU_WORDS_PER_VARIANT: usize = 12;

/// Word of a case's entry holding the index of its first variant
/// (`u32::MAX` for cases without an ambiguous face).
pub const GPU_VARIANT_WORD: usize = 9;

/// A case resolved by Lewiner's face tests: the triangles with the
/// ambiguous faces in a given joined subset, without and with the interior
/// vertex.
#[derive(Clone, Debug, Default)]
pub struct Variant {
    /// Fan triangles of the polygons (as the classic table).
    pub plain: Vec<[u8; 3]>,
    /// The largest polygon fanned around [`CENTRE`], the others as `plain`
    /// (Lewiner's 7.3, 10.2, 12.2, 13.3, 13.4 have the interior vertex on
    /// the one polygon that joined faces merge).
    pub interior: Vec<[u8; 3]>,
}

/// Spreads the compressed joined bits `j` (bit i = the i-th ambiguous face)
/// over the faces of the mask `amb`.
pub fn spread_joined(amb: u8, j: u8) -> u8 {
    let mut out = 0u8;
    let mut i = 0;
    for f in 0..6 {
        if (amb >> f) & 1 == 1 {
            if (j >> i) & 1 == 1 {
                out |= 1 << f;
            }
            i += 1;
        }
    }
    out
}

fn build_variant(case: usize, joined: u8) -> Variant {
    let c = build_case_joined(case, joined);
    let big = (0..c.polygons.len())
        .max_by_key(|&i| (c.polygons[i].len(), usize::MAX - i))
        .unwrap_or(0);
    let mut interior = Vec::new();
    for (pi, p) in c.polygons.iter().enumerate() {
        let m = p.len();
        if pi == big {
            for i in 0..m {
                interior.push([p[i], p[(i + 1) % m], CENTRE]);
            }
        } else {
            let apex = fan_apex(p);
            for i in 1..m.saturating_sub(1) {
                interior.push([p[apex], p[(apex + i) % m], p[(apex + i + 1) % m]]);
            }
        }
    }
    Variant {
        plain: c.triangles,
        interior,
    }
}

/// All variants: for each case with k ambiguous faces, 2^k entries indexed
/// by the compressed joined bits; `(first variant per case, variants)`.
pub fn variant_table() -> &'static (Vec<u32>, Vec<Variant>) {
    static T: OnceLock<(Vec<u32>, Vec<Variant>)> = OnceLock::new();
    T.get_or_init(|| {
        let mut first = vec![u32::MAX; 256];
        let mut vs = Vec::new();
        for (case, f) in first.iter_mut().enumerate() {
            let amb = lewiner_table()[case].ambiguous;
            if lewiner_table()[case].kind == LewinerKind::Case4 {
                // Variant 0: 4.1, variant 1: the tube 4.2.
                *f = vs.len() as u32;
                vs.push(build_variant(case, 0));
                let tube = case4_tube(&case_table().cases[case]);
                vs.push(Variant {
                    plain: tube.clone(),
                    interior: tube,
                });
                continue;
            }
            if amb == 0 {
                continue;
            }
            *f = vs.len() as u32;
            for j in 0..(1u8 << amb.count_ones()) {
                vs.push(build_variant(case, spread_joined(amb, j)));
            }
            if is_case10(case) {
                // Variant 4: the tube 10.1.2 (both faces separated).
                let tube = case10_tube(&case_table().cases[case], amb);
                vs.push(Variant {
                    plain: tube.clone(),
                    interior: tube,
                });
            }
        }
        (first, vs)
    })
}

/// Lewiner's tiling 4.2 built from case 4's two 3-edge loops (around the
/// two corners on a body diagonal): a band of 6 triangles. Around the
/// diagonal the loops' vertices alternate, and between two consecutive
/// vertices of one loop (edges along axes α, β) lies the other loop's edge
/// along the third axis; each loop step (in its own direction, so the
/// boundary and the neighbours' faces are unchanged) makes one triangle
/// with it.
pub fn case4_tube(c: &Case) -> Vec<[u8; 3]> {
    let mut tris = Vec::new();
    if c.polygons.len() != 2 {
        return c.triangles.clone();
    }
    for (k, l) in c.polygons.iter().enumerate() {
        let other = &c.polygons[1 - k];
        for i in 0..l.len() {
            let (e1, e2) = (l[i], l[(i + 1) % l.len()]);
            let third = 3 - edge_axis(e1 as usize) - edge_axis(e2 as usize);
            if let Some(&m) = other.iter().find(|&&m| edge_axis(m as usize) == third) {
                tris.push([e1, e2, m]);
            }
        }
    }
    tris
}

/// Case 10: 4 inside corners on two diagonally opposite parallel edges,
/// whose two ambiguous faces are opposite.
pub fn is_case10(case: usize) -> bool {
    let l = &lewiner_table()[case];
    l.kind == LewinerKind::TwoFaces && (0..3).any(|a| l.ambiguous == 3 << (2 * a))
}

/// Lewiner's tiling 10.1.2 built from case 10's two 4-edge loops (around the
/// two inside edges, along the ambiguous faces' axis α): a band of 4 quads,
/// 8 triangles. A loop vertex on an edge along β at α-side X faces the
/// other loop's vertex along the third axis at the same side; each loop
/// step a → a' makes (a, a', â) and (a', â', â) with â the facing vertex
/// (the other loop runs the opposite way, so both loops keep their
/// direction and the neighbours' faces are unchanged).
pub fn case10_tube(c: &Case, amb: u8) -> Vec<[u8; 3]> {
    if c.polygons.len() != 2 {
        return c.triangles.clone();
    }
    let alpha = (amb.trailing_zeros() / 2) as usize;
    let side = |e: u8| (edge_corners(e as usize).0 >> alpha) & 1;
    let mut tris = Vec::new();
    let (a, b) = (&c.polygons[0], &c.polygons[1]);
    let facing = |e: u8| {
        let third = 3 - alpha - edge_axis(e as usize);
        b.iter()
            .copied()
            .find(|&m| edge_axis(m as usize) == third && side(m) == side(e))
    };
    for i in 0..a.len() {
        let (e1, e2) = (a[i], a[(i + 1) % a.len()]);
        if let (Some(f1), Some(f2)) = (facing(e1), facing(e2)) {
            tris.push([e1, e2, f1]);
            tris.push([e2, f2, f1]);
        }
    }
    tris
}

/// Case 10: whether Lewiner's tiling is the tube 10.1.2 (both faces
/// separated, then case 4's interior test with a positive sign).
pub fn case10_tunnel<F: Real>(case: usize, v: &[F; 8]) -> bool {
    let amb = lewiner_table()[case].ambiguous;
    is_case10(case)
        && (0..6)
            .filter(|&f| (amb >> f) & 1 == 1)
            .all(|f| !face_test(v, f, true))
        && !case4_interior_test(v, true)
}

/// Lewiner's interior test of case 4 as scikit-image computes it (along
/// its z, our x): true for 4.1, false for the tube 4.2. `positive`: the two
/// diagonal corners are the inside ones.
pub fn case4_interior_test<F: Real>(v: &[F; 8], positive: bool) -> bool {
    let l = |i: usize| v[LEWINER_CORNER[i]];
    let (v0, v1, v2, v3, v4, v5, v6, v7) = (l(0), l(1), l(2), l(3), l(4), l(5), l(6), l(7));
    let two = F::ONE + F::ONE;
    let a = (v4 - v0) * (v6 - v2) - (v7 - v3) * (v5 - v1);
    let b = v2 * (v4 - v0) + v0 * (v6 - v2) - v1 * (v7 - v3) - v3 * (v5 - v1);
    let t = -b / (two * a + F::EPS);
    if t < F::ZERO || t > F::ONE {
        return positive;
    }
    let at = v0 + (v4 - v0) * t;
    let bt = v3 + (v7 - v3) * t;
    let ct = v2 + (v6 - v2) * t;
    let dt = v1 + (v5 - v1) * t;
    let test = usize::from(at >= F::ZERO)
        | usize::from(bt >= F::ZERO) << 1
        | usize::from(ct >= F::ZERO) << 2
        | usize::from(dt >= F::ZERO) << 3;
    // scikit-image's Cython returns 0 (false) where the C original would
    // fall through to `s < 0` (tests 5 and 10 with the other saddle sign).
    match test {
        5 => at * ct - bt * dt < F::EPS && positive,
        10 => at * ct - bt * dt >= F::EPS && positive,
        7 | 11 | 13 | 14 | 15 => !positive,
        _ => positive,
    }
}

/// Case 4: whether Lewiner's tiling is the tube 4.2.
pub fn case4_tunnel<F: Real>(case: usize, v: &[F; 8]) -> bool {
    !case4_interior_test(v, (case as u32).count_ones() < 4)
}

/// Loop successor of each intersected edge (the polygon order), `u8::MAX`
/// for the others.
pub fn polygon_next(c: &Case) -> [u8; 12] {
    let mut next = [u8::MAX; 12];
    for p in &c.polygons {
        for i in 0..p.len() {
            next[p[i] as usize] = p[(i + 1) % p.len()];
        }
    }
    next
}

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
    /// count (bits 0..8) | intersected-edge mask << 8; words 1..8: the
    /// triangles' edge indices, one nibble each (nibble `n` in word
    /// `1 + n / 8`, bits `4 (n % 8)`), triangle `t` vertex `j` at nibble
    /// `3t + j`; word 8: the Lewiner data ([`LewinerCase`]): bits 0..3 kind,
    /// 3 minority inside, 4..7 reference start corner, 7..9 reference axis,
    /// 9..15 ambiguous faces; word 9: the case's first [`Variant`] or
    /// `u32::MAX`. Then the variants, [`GPU_WORDS_PER_VARIANT`] words each:
    /// word 0 = plain count | interior count << 8, words 1..6 the plain
    /// triangles, words 6..11 the interior ones (same nibble layout, edge
    /// [`CENTRE`] = the interior vertex).
    pub fn gpu_words(&self) -> Vec<u32> {
        let mut w = vec![0u32; 256 * GPU_WORDS_PER_CASE];
        for (ci, c) in self.cases.iter().enumerate() {
            let base = ci * GPU_WORDS_PER_CASE;
            let nt = c.triangles.len().min(GPU_MAX_TRIANGLES);
            w[base] = nt as u32 | (u32::from(c.edges) << 8);
            let mut put = |first: usize, n: usize, e: u8| {
                w[base + first + n / 8] |= u32::from(e) << (4 * (n % 8));
            };
            for (t, tri) in c.triangles.iter().take(nt).enumerate() {
                for (j, &e) in tri.iter().enumerate() {
                    put(GPU_TRIS_WORD, 3 * t + j, e);
                }
            }
            let l = &lewiner_table()[ci];
            w[base + GPU_LEWINER_WORD] = (l.kind as u32)
                | u32::from(l.minority_inside) << 3
                | u32::from(l.ref_start) << 4
                | u32::from(l.ref_axis) << 7
                | u32::from(l.ambiguous) << 9;
            w[base + GPU_VARIANT_WORD] = variant_table().0[ci];
        }
        for v in &variant_table().1 {
            let mut e = vec![0u32; GPU_WORDS_PER_VARIANT];
            e[0] = v.plain.len() as u32 | (v.interior.len() as u32) << 8;
            for (first, tris) in [(1, &v.plain), (6, &v.interior)] {
                for (t, tri) in tris.iter().enumerate() {
                    for (j, &x) in tri.iter().enumerate() {
                        let n = 3 * t + j;
                        e[first + n / 8] |= u32::from(x) << (4 * (n % 8));
                    }
                }
            }
            w.extend(e);
        }
        w
    }
}

// ---------------------------------------------------------------------------
// Lewiner's ambiguity resolution
// ---------------------------------------------------------------------------

/// Lewiner's corner numbering (x, y, z offsets in *its* axes, where its x is
/// our z and its z is our x: scikit-image walks the array `[x, y, z]` with
/// its z on the first index), mapped to our corner numbers.
pub const LEWINER_CORNER: [usize; 8] = {
    const L: [[usize; 3]; 8] = [
        [0, 0, 0],
        [1, 0, 0],
        [1, 1, 0],
        [0, 1, 0],
        [0, 0, 1],
        [1, 0, 1],
        [1, 1, 1],
        [0, 1, 1],
    ];
    let mut m = [0usize; 8];
    let mut i = 0;
    while i < 8 {
        // Lewiner (x, y, z) = our (z, y, x).
        m[i] = L[i][2] | (L[i][1] << 1) | (L[i][0] << 2);
        i += 1;
    }
    m
};

/// Lewiner's faces (1-based in its code) as its corners (A, B, C, D): the
/// face test reads A·(A·C − B·D), so A and its diagonal C matter.
const LEWINER_FACES: [[usize; 4]; 6] = [
    [0, 4, 5, 1],
    [1, 5, 6, 2],
    [2, 6, 7, 3],
    [3, 7, 4, 0],
    [0, 3, 2, 1],
    [4, 7, 6, 5],
];

/// Lewiner's edges (corner pairs, in its numbering); the first corner is
/// where its interior test starts interpolating.
const LEWINER_EDGES: [[usize; 2]; 12] = [
    [0, 1],
    [1, 2],
    [2, 3],
    [3, 0],
    [4, 5],
    [5, 6],
    [6, 7],
    [7, 4],
    [0, 4],
    [1, 5],
    [2, 6],
    [3, 7],
];

/// For each of our faces (index into [`FACES`]), the corner Lewiner's face
/// test calls A (our numbering).
pub fn face_a_corner(face: usize) -> usize {
    let (axis, side) = FACES[face];
    LEWINER_FACES
        .iter()
        .map(|f| f.map(|c| LEWINER_CORNER[c]))
        .find(|q| q.iter().all(|&c| (c >> axis) & 1 == side))
        .map(|q| q[0])
        .unwrap_or(0)
}

/// The diagonal corner of `c` on face `face` (flip the two in-face axes).
pub fn face_diagonal(face: usize, c: usize) -> usize {
    let (axis, _) = FACES[face];
    let [u, v] = OTHER_AXES[axis];
    c ^ (1 << u) ^ (1 << v)
}

/// The start corner of our edge between corners `a` and `b` in Lewiner's
/// edge orientation.
pub fn lewiner_edge_start(a: usize, b: usize) -> usize {
    LEWINER_EDGES
        .iter()
        .map(|e| e.map(|c| LEWINER_CORNER[c]))
        .find(|e| (e[0] == a && e[1] == b) || (e[0] == b && e[1] == a))
        .map(|e| e[0])
        .unwrap_or(a.min(b))
}

/// Which Lewiner decision a case needs for the vertex set and the cell's
/// emptiness (the other tests only change triangles inside the cell).
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum LewinerKind {
    /// No decision changes the vertex set (cases 0–5, 8, 9, 11, 14).
    Plain = 0,
    /// Case 6 (3 corners of one sign: an edge pair and a lone corner, one
    /// ambiguous face): face test, then the interior test; 6.1.2 has the
    /// interior vertex.
    Case6 = 1,
    /// Case 7 (3 corners, pairwise diagonal on 3 ambiguous faces): exactly
    /// two faces "joined" gives 7.3, with the interior vertex.
    Case7 = 2,
    /// Cases 10 and 12 (4 inside, 2 ambiguous faces): the two face tests
    /// disagree gives 10.2 / 12.2, with the interior vertex.
    TwoFaces = 3,
    /// Case 13 (4 inside on a tetrahedron, 6 ambiguous faces): see
    /// [`case13_tiling`].
    Case13 = 4,
    /// Case 4 (2 corners of one sign on a body diagonal): Lewiner's
    /// interior test picks 4.1 (two loops) or 4.2 (a tube joining them;
    /// [`case4_tunnel`]); no vertex changes.
    Case4 = 5,
}

/// One case's Lewiner data.
#[derive(Clone, Copy, Debug)]
pub struct LewinerCase {
    pub kind: LewinerKind,
    /// Bit f set iff face f (index into [`FACES`]) is ambiguous: two
    /// diagonal corners inside, the other two outside.
    pub ambiguous: u8,
    /// Cases 6 and 7: the 3-corner sign class is the inside one (Lewiner's
    /// tests then have a positive sign; for the complements, negative).
    pub minority_inside: bool,
    /// Case 6: start corner and axis of the reference edge.
    pub ref_start: u8,
    pub ref_axis: u8,
}

/// Face `f` of `case` is ambiguous.
pub fn face_ambiguous(case: usize, face: usize) -> bool {
    let q = face_corners_ccw(face);
    let s = q.map(|c| (case >> c) & 1);
    s[0] == s[2] && s[1] == s[3] && s[0] != s[1]
}

fn adjacent(a: usize, b: usize) -> bool {
    (a ^ b).count_ones() == 1
}

/// Case 6's reference edge for the interior test: from the lone corner L
/// along `axis`, oriented as Lewiner's edge. Lewiner's table (test6) takes
/// one of the two edges from L inside the ambiguous face; the choice is not
/// invariant under rotations (the two are mirror images), so it is stated
/// here as the rule read off that table (checked against scikit-image on
/// all 48 configurations): along our x unless the pair's edge is along x;
/// then along y if the pair's (y, z) offsets are equal, else along z.
pub fn case6_reference_edge(lone: usize, pair: [usize; 2]) -> (usize, usize) {
    let pair_axis = (pair[0] ^ pair[1]).trailing_zeros() as usize;
    let axis = if pair_axis != 0 {
        0
    } else if (pair[0] >> 1) & 1 == (pair[0] >> 2) & 1 {
        1
    } else {
        2
    };
    let other = lone ^ (1 << axis);
    (lewiner_edge_start(lone, other), axis)
}

fn build_lewiner(case: usize) -> LewinerCase {
    let n = (case as u32).count_ones();
    let ambiguous = (0..6)
        .filter(|&f| face_ambiguous(case, f))
        .fold(0u8, |m, f| m | (1 << f));
    let na = ambiguous.count_ones();
    let mut lc = LewinerCase {
        kind: LewinerKind::Plain,
        ambiguous,
        minority_inside: n < 4,
        ref_start: 0,
        ref_axis: 0,
    };
    match (n, na) {
        (3 | 5, 1) => {
            lc.kind = LewinerKind::Case6;
            let bit = usize::from(n == 3);
            let m: Vec<usize> = (0..8).filter(|&c| (case >> c) & 1 == bit).collect();
            let lone = m
                .iter()
                .copied()
                .find(|&c| m.iter().all(|&o| !adjacent(c, o)))
                .unwrap_or(0);
            let pair: Vec<usize> = m.iter().copied().filter(|&c| c != lone).collect();
            let (start, axis) = case6_reference_edge(lone, [pair[0], pair[1]]);
            lc.ref_start = start as u8;
            lc.ref_axis = axis as u8;
        }
        (3 | 5, 3) => lc.kind = LewinerKind::Case7,
        (4, 2) => lc.kind = LewinerKind::TwoFaces,
        (4, 6) => lc.kind = LewinerKind::Case13,
        (2 | 6, 0) => {
            let bit = usize::from(n == 2);
            let m: Vec<usize> = (0..8).filter(|&c| (case >> c) & 1 == bit).collect();
            if m[0] ^ m[1] == 7 {
                lc.kind = LewinerKind::Case4;
            }
        }
        _ => {}
    }
    lc
}

/// The Lewiner data of all 256 cases, built once.
pub fn lewiner_table() -> &'static [LewinerCase] {
    static T: OnceLock<Vec<LewinerCase>> = OnceLock::new();
    T.get_or_init(|| (0..256).map(build_lewiner).collect())
}

/// What Lewiner's tiling of a cell amounts to for the vertex set.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Tiling {
    /// Edge vertices only.
    Plain,
    /// Edge vertices plus the interior vertex.
    Interior,
    /// Nothing (case 13 face tests that Lewiner's table marks impossible).
    Empty,
}

/// Case 13 from the set `joined` of faces (bits over [`FACES`]) whose inside
/// corners the face test joins: 2 adjacent joined faces (13.3), 4 whose two
/// unjoined are adjacent (13.3 complement) or 3 around an *inside* corner
/// (13.4) have the interior vertex; 3 around an outside corner (13.5) or
/// 0, 1, 5, 6 faces do not; sets with an opposite pair of joined faces (2,
/// 3) or of unjoined faces (4) are impossible for Lewiner and emit nothing.
pub fn case13_tiling(case: usize, joined: u8) -> Tiling {
    let opposite = |m: u8| (0..3).any(|a| (m >> (2 * a)) & 3 == 3);
    match joined.count_ones() {
        2 if opposite(joined) => Tiling::Empty,
        4 if opposite(!joined & 63) => Tiling::Empty,
        2 | 4 => Tiling::Interior,
        3 if opposite(joined) => Tiling::Empty,
        3 => {
            // One face per axis: the corner they share.
            let corner = (0..3).fold(0usize, |c, a| {
                c | ((((joined >> (2 * a + 1)) & 1) as usize) << a)
            });
            if (case >> corner) & 1 == 1 {
                Tiling::Interior
            } else {
                Tiling::Plain
            }
        }
        _ => Tiling::Plain,
    }
}

/// The arithmetic of Lewiner's tests, in the precision of the caller (f64:
/// scikit-image; f32: the GPU).
pub trait Real:
    Copy
    + PartialOrd
    + std::ops::Add<Output = Self>
    + std::ops::Sub<Output = Self>
    + std::ops::Mul<Output = Self>
    + std::ops::Div<Output = Self>
    + std::ops::Neg<Output = Self>
{
    const ZERO: Self;
    const ONE: Self;
    /// scikit-image's `FLT_EPSILON` (which is `np.spacing(1.0)`, 2.2e-16).
    const EPS: Self;
    /// The type absorbs `EPS` in `x + EPS` for |x| ~ 1, so where scikit-image's
    /// doubles depend on it (case 6's interior test at exact ties) the
    /// effect is emulated.
    const EMULATE_EPS: bool;
    fn of(v: f32) -> Self;
    fn abs(self) -> Self;
    fn is_nan(self) -> bool;
    fn to_f32(self) -> f32;
}

impl Real for f32 {
    const ZERO: f32 = 0.0;
    const ONE: f32 = 1.0;
    const EPS: f32 = f64::EPSILON as f32;
    const EMULATE_EPS: bool = true;
    fn of(v: f32) -> f32 {
        v
    }
    fn abs(self) -> f32 {
        f32::abs(self)
    }
    fn is_nan(self) -> bool {
        f32::is_nan(self)
    }
    fn to_f32(self) -> f32 {
        self
    }
}

impl Real for f64 {
    const ZERO: f64 = 0.0;
    const ONE: f64 = 1.0;
    const EPS: f64 = f64::EPSILON;
    const EMULATE_EPS: bool = false;
    fn of(v: f32) -> f64 {
        f64::from(v)
    }
    fn abs(self) -> f64 {
        f64::abs(self)
    }
    fn is_nan(self) -> bool {
        f64::is_nan(self)
    }
    fn to_f32(self) -> f32 {
        self as f32
    }
}

/// Lewiner's face test on face `face` for corner values `v` (= −T, our
/// corner order): with `positive`, true iff the inside corners are joined
/// across the face (saddle ≥ 0; a degenerate |A·C − B·D| < ε counts as
/// joined); without, true iff the outside ones are (degenerate: false).
/// NaN gives false either way, as in scikit-image.
pub fn face_test<F: Real>(v: &[F; 8], face: usize, positive: bool) -> bool {
    let a = face_a_corner(face);
    let c = face_diagonal(face, a);
    let (u, w) = {
        let (axis, _) = FACES[face];
        let [u, _] = OTHER_AXES[axis];
        (a ^ (1 << u), c ^ (1 << u))
    };
    let x = v[a] * v[c] - v[u] * v[w];
    if x > -F::EPS && x < F::EPS {
        return positive;
    }
    let s = if positive { v[a] } else { -v[a] };
    s * x >= F::ZERO
}

/// Lewiner's interior test for case 6 on the reference edge (start corner,
/// axis): on the slice through the zero of the reference edge, count the
/// other three parallel edges' interpolated values that are ≥ 0; at most
/// one gives the sign of the minority class ("true": tiling 6.1.1), more
/// the opposite (6.1.2, interior vertex). In exact arithmetic this repeats
/// the face test, so it only matters at exact ties (e.g. a TSDF of ±c),
/// where scikit-image's `t = v_s / (v_s − v_e + ε)` is perturbed by ε: a
/// value that is exactly 0 then has the sign of −(v_e2 − v_s2)·v_s, which
/// is what [`Real::EMULATE_EPS`] types use (for |v_s − v_e| < 2, where the
/// doubles do not absorb ε).
pub fn case6_interior_test<F: Real>(v: &[F; 8], lc: &LewinerCase) -> bool {
    let s = lc.ref_start as usize;
    let axis = lc.ref_axis as usize;
    let e = s ^ (1 << axis);
    let d = v[s] - v[e];
    let t = v[s] / (d + F::EPS);
    let two = F::ONE + F::ONE;
    let perturbed = F::EMULATE_EPS && d.abs() < two;
    let [p, q] = OTHER_AXES[axis];
    let mut count = 0;
    for m in 1..4usize {
        let s2 = s ^ ((m & 1) << p) ^ ((m >> 1) << q);
        let e2 = s2 ^ (1 << axis);
        let val = v[s2] + (v[e2] - v[s2]) * t;
        let nonneg = if perturbed && val == F::ZERO {
            (v[e2] - v[s2]) * v[s] <= F::ZERO
        } else {
            val >= F::ZERO
        };
        if nonneg {
            count += 1;
        }
    }
    if count <= 1 {
        lc.minority_inside
    } else {
        !lc.minority_inside
    }
}

/// The faces (bits over [`FACES`], only ambiguous ones) whose inside
/// corners Lewiner's tiling joins: the face test with the case's polarity
/// (inside for cases 3, 6, 7 with fewer than 4 inside corners and for 4
/// inside; otherwise the test is on the outside corners, and joined inside
/// = not joined outside, so degenerate and NaN faces count as joined there).
pub fn lewiner_joined<F: Real>(case: usize, v: &[F; 8]) -> u8 {
    let lc = &lewiner_table()[case];
    let positive = (case as u32).count_ones() <= 4;
    (0..6)
        .filter(|&f| (lc.ambiguous >> f) & 1 == 1)
        .filter(|&f| face_test(v, f, positive) == positive)
        .fold(0u8, |m, f| m | (1 << f))
}

/// The compressed form of a joined-faces mask (bit i = i-th ambiguous face).
pub fn compress_joined(amb: u8, joined: u8) -> u8 {
    let mut out = 0u8;
    let mut i = 0;
    for f in 0..6 {
        if (amb >> f) & 1 == 1 {
            if (joined >> f) & 1 == 1 {
                out |= 1 << i;
            }
            i += 1;
        }
    }
    out
}

/// Lewiner's tiling class of a processed cell of case `case` with corner
/// values `v` (= −T; NaN allowed). The interior vertex needs all 8 corners
/// finite (otherwise the reference's is NaN and dropped, with its faces).
pub fn lewiner_tiling<F: Real>(case: usize, v: &[F; 8]) -> Tiling {
    let lc = &lewiner_table()[case];
    let faces = || (0..6).filter(move |&f| (lc.ambiguous >> f) & 1 == 1);
    let t = match lc.kind {
        LewinerKind::Plain => Tiling::Plain,
        LewinerKind::Case6 => {
            let f = faces().next().unwrap_or(0);
            if face_test(v, f, lc.minority_inside) || case6_interior_test(v, lc) {
                Tiling::Plain
            } else {
                Tiling::Interior
            }
        }
        LewinerKind::Case7 => {
            let n = faces()
                .filter(|&f| face_test(v, f, lc.minority_inside))
                .count();
            if n == 2 {
                Tiling::Interior
            } else {
                Tiling::Plain
            }
        }
        LewinerKind::TwoFaces => {
            let mut it = faces();
            let (f0, f1) = (it.next().unwrap_or(0), it.next().unwrap_or(0));
            if face_test(v, f0, true) != face_test(v, f1, true) {
                Tiling::Interior
            } else {
                Tiling::Plain
            }
        }
        LewinerKind::Case4 => Tiling::Plain,
        LewinerKind::Case13 => {
            let joined = faces()
                .filter(|&f| face_test(v, f, true))
                .fold(0u8, |m, f| m | (1 << f));
            case13_tiling(case, joined)
        }
    };
    if t == Tiling::Interior && v.iter().any(|x| x.is_nan()) {
        Tiling::Plain
    } else {
        t
    }
}

/// The interior vertex of a cell (offsets from its minimum corner):
/// scikit-image's centre of mass of the corners with weights 1 / (ε + |v|),
/// summed in Lewiner's corner order.
pub fn interior_vertex<F: Real>(v: &[F; 8]) -> [F; 3] {
    let mut f = [F::ZERO; 3];
    let mut ff = F::ZERO;
    for &c in &LEWINER_CORNER {
        let w = F::ONE / (F::EPS + v[c].abs());
        ff = ff + w;
        for (a, fa) in f.iter_mut().enumerate() {
            if (c >> a) & 1 == 1 {
                *fa = *fa + w;
            }
        }
    }
    f.map(|x| x / ff)
}
