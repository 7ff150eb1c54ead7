//! Analytic test meshes (used by the metric tests and the GPU tests).

use crate::mesh::Mesh;

/// A UV sphere of radius `r` about the origin with `n` segments around
/// (and `n / 2` rings), outward-facing faces.
pub fn sphere(r: f32, n: usize) -> Mesh {
    let n = n.max(4);
    let rings = n / 2;
    let mut m = Mesh::default();
    for i in 0..=rings {
        let th = std::f64::consts::PI * i as f64 / rings as f64;
        for j in 0..n {
            let ph = std::f64::consts::TAU * j as f64 / n as f64;
            let r = f64::from(r);
            m.vertices.push([
                (r * th.sin() * ph.cos()) as f32,
                (r * th.sin() * ph.sin()) as f32,
                (r * th.cos()) as f32,
            ]);
        }
    }
    let at = |i: usize, j: usize| (i * n + j % n) as u32;
    for i in 0..rings {
        for j in 0..n {
            let (a, b, c, d) = (at(i, j), at(i + 1, j), at(i + 1, j + 1), at(i, j + 1));
            if i != 0 {
                m.faces.push([a, b, d]);
            }
            if i + 1 != rings {
                m.faces.push([b, c, d]);
            }
        }
    }
    m
}

/// The unit square [0, 1]² at height `z`, as a `n`×`n` grid of quads.
pub fn plane(z: f32, n: usize) -> Mesh {
    let n = n.max(1);
    let mut m = Mesh::default();
    for i in 0..=n {
        for j in 0..=n {
            m.vertices
                .push([i as f32 / n as f32, j as f32 / n as f32, z]);
        }
    }
    let at = |i: usize, j: usize| (i * (n + 1) + j) as u32;
    for i in 0..n {
        for j in 0..n {
            m.faces.push([at(i, j), at(i + 1, j), at(i + 1, j + 1)]);
            m.faces.push([at(i, j), at(i + 1, j + 1), at(i, j + 1)]);
        }
    }
    m
}
