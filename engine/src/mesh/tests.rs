//! Unit tests of the marching-cubes CPU twin (tables, Lewiner cases,
//! f32 against f64); the GPU against the twin is in tests/gpu/mesh.rs.

use super::reference::*;
use super::tables::{self, lewiner_table, lewiner_tiling, Tiling};
use super::Mesh;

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
