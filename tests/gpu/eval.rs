//! Evaluation: the depth renderer and TSDF fusion ops against their CPU
//! twins, and the acceptance tests of `cvrecon eval` (issue 19).

use crate::common::*;
use cvrecon_engine::eval::render::{self, DepthRenderer};
use cvrecon_engine::eval::Camera;
use cvrecon_engine::mesh::Mesh;
use rand::Rng;

fn look_at(centre: [f64; 3], target: [f64; 3]) -> [[f64; 4]; 4] {
    let f = {
        let d = [0, 1, 2].map(|i| target[i] - centre[i]);
        let n = (d[0] * d[0] + d[1] * d[1] + d[2] * d[2]).sqrt();
        d.map(|v| v / n)
    };
    let up = [0.0, 0.0, 1.0];
    let cross = |a: [f64; 3], b: [f64; 3]| {
        [
            a[1] * b[2] - a[2] * b[1],
            a[2] * b[0] - a[0] * b[2],
            a[0] * b[1] - a[1] * b[0],
        ]
    };
    let r = cross(f, up);
    let rn = (r[0] * r[0] + r[1] * r[1] + r[2] * r[2]).sqrt();
    let r = r.map(|v| v / rn);
    let d = cross(f, r);
    [
        [r[0], d[0], f[0], centre[0]],
        [r[1], d[1], f[1], centre[1]],
        [r[2], d[2], f[2], centre[2]],
        [0.0, 0.0, 0.0, 1.0],
    ]
}

fn k_for(w: u32, h: u32, f: f64) -> [[f64; 3]; 3] {
    [
        [f, 0.0, (f64::from(w) - 1.0) / 2.0],
        [0.0, f, (f64::from(h) - 1.0) / 2.0],
        [0.0, 0.0, 1.0],
    ]
}

/// Random triangles around the origin, some crossing the near plane.
fn random_soup(r: &mut impl Rng, n: usize) -> Mesh {
    let mut m = Mesh::default();
    for i in 0..n {
        let c = [0, 1, 2].map(|_| r.random_range(-1.5f32..1.5));
        for _ in 0..3 {
            m.vertices
                .push(std::array::from_fn(|k| c[k] + r.random_range(-0.4f32..0.4)));
        }
        m.faces
            .push([3 * i as u32, 3 * i as u32 + 1, 3 * i as u32 + 2]);
    }
    m
}

#[test]
fn depth_render_matches_cpu_twin() {
    let gpu = Gpu::new();
    let mut r = rng(19);
    // Awkward sizes; the last camera sits among the triangles (near clipping).
    for (w, h, n, centre) in [
        (37u32, 29u32, 200usize, [3.0, 0.4, 0.8]),
        (64, 48, 1000, [-2.5, -2.0, 1.0]),
        (33, 65, 300, [0.2, 0.1, 0.0]),
    ] {
        let mesh = random_soup(&mut r, n);
        let cam = Camera::new(
            &k_for(w, h, 0.9 * f64::from(w)),
            &look_at(centre, [0.0; 3]),
            w,
            h,
        )
        .unwrap();
        let mut rd = DepthRenderer::new(&gpu.ctx, &mesh).unwrap();
        let got = rd.render(&cam).unwrap();
        let want = render::render_cpu(&mesh, &cam).unwrap();
        let cover_diff = got
            .iter()
            .zip(&want)
            .filter(|(g, w)| (**g > 0.0) != (**w > 0.0))
            .count();
        let covered = want.iter().filter(|v| **v > 0.0).count();
        assert!(covered > (w * h / 4) as usize, "{covered} pixels covered");
        let share = cover_diff as f64 / want.len() as f64;
        assert!(
            share <= render::COVERAGE_TOLERANCE,
            "{cover_diff} pixels differ in coverage"
        );
        let (g2, w2): (Vec<f32>, Vec<f32>) = got
            .iter()
            .zip(&want)
            .filter(|(g, w)| **g > 0.0 && **w > 0.0)
            .map(|(g, w)| (*g, *w))
            .unzip();
        check_close(
            &format!("depth_render {w}x{h}, {n} faces"),
            &g2,
            &w2,
            render::TOLERANCE,
            render::TOLERANCE,
        );
    }
}

#[test]
fn depth_render_of_a_plane_is_exact() {
    let gpu = Gpu::new();
    // A 4 m × 4 m square at z = 0 seen from 1.5 m straight above.
    let mut plane = cvrecon_engine::eval::shapes::plane(0.0, 3);
    for v in &mut plane.vertices {
        v[0] = 4.0 * v[0] - 2.0;
        v[1] = 4.0 * v[1] - 2.0;
    }
    let pose = [
        [1.0, 0.0, 0.0, 0.1],
        [0.0, -1.0, 0.0, 0.0],
        [0.0, 0.0, -1.0, 1.5],
        [0.0, 0.0, 0.0, 1.0],
    ];
    let (w, h) = (40, 30);
    let cam = Camera::new(&k_for(w, h, 30.0), &pose, w, h).unwrap();
    let d = DepthRenderer::new(&gpu.ctx, &plane)
        .unwrap()
        .render(&cam)
        .unwrap();
    let max_err = d.iter().map(|z| (z - 1.5).abs()).fold(0f32, f32::max);
    println!("plane depth: max |z - 1.5| = {max_err:.2e}");
    assert!(max_err < 1e-5, "{max_err}");
}
