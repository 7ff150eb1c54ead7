//! Pure metric code (no GPU): surface sampling, Open3D-style voxel
//! down-sampling, nearest-neighbour distances (k-d tree from `kiddo`), the 3D
//! mesh metrics and the 2D depth metrics of the papers, and the error colour
//! ramp. Formulas and sources are in `docs/eval.md`.

use super::{Comparison, DepthMetrics, MeshMetrics};
use crate::error::{Error, Result};
use crate::mesh::Mesh;
use kiddo::{ImmutableKdTree, SquaredEuclidean};
use rand::{Rng, SeedableRng};

/// Checks that a mesh can be measured: vertices finite, faces in range.
/// `what` names the mesh in the error.
pub fn check_mesh(what: &str, mesh: &Mesh) -> Result<()> {
    if let Some((i, v)) = mesh
        .vertices
        .iter()
        .enumerate()
        .find(|(_, v)| v.iter().any(|c| !c.is_finite()))
    {
        return Err(Error::invalid(
            what,
            format!("vertex {i} is not finite ({v:?})"),
        ));
    }
    let n = mesh.vertices.len();
    if let Some(f) = mesh
        .faces
        .iter()
        .find(|f| f.iter().any(|&i| i as usize >= n))
    {
        return Err(Error::invalid(
            what,
            format!("face {f:?} indexes past the {n} vertices"),
        ));
    }
    Ok(())
}

/// Twice the area of triangle `f` (|(b − a) × (c − a)|), in f64; 0 for a
/// face past the vertices (rejected by [`check_mesh`] first).
fn double_area(mesh: &Mesh, f: &[u32; 3]) -> f64 {
    crate::mesh::ply::face_cross(mesh, f)
        .map_or(0.0, |n| (n[0] * n[0] + n[1] * n[1] + n[2] * n[2]).sqrt())
}

/// Surface area of a mesh (m²).
pub fn surface_area(mesh: &Mesh) -> f64 {
    mesh.faces.iter().map(|f| double_area(mesh, f)).sum::<f64>() * 0.5
}

/// `count` points uniformly distributed over the mesh surface (as Open3D's
/// `sample_points_uniformly`): a triangle is picked with probability
/// proportional to its area, then a point uniformly inside it (square-root
/// barycentric mapping). Seeded, so the same inputs give the same points.
/// Errors on a mesh without faces of non-zero area (named by `what`).
pub fn sample_surface(what: &str, mesh: &Mesh, count: usize, seed: u64) -> Result<Vec<[f32; 3]>> {
    check_mesh(what, mesh)?;
    let mut cdf = Vec::with_capacity(mesh.faces.len());
    let mut total = 0f64;
    for f in &mesh.faces {
        total += double_area(mesh, f);
        cdf.push(total);
    }
    if !(total > 0.0 && total.is_finite()) {
        return Err(Error::invalid(
            what,
            format!(
                "has no surface to sample ({} faces, total area {})",
                mesh.faces.len(),
                total * 0.5
            ),
        ));
    }
    let mut rng = rand::rngs::StdRng::seed_from_u64(seed);
    let mut out = Vec::with_capacity(count);
    for _ in 0..count {
        let r = rng.random::<f64>() * total;
        let fi = cdf.partition_point(|&c| c <= r).min(cdf.len() - 1);
        let f = mesh.faces[fi];
        let (r1, r2) = (rng.random::<f64>().sqrt(), rng.random::<f64>());
        let (wa, wb, wc) = (1.0 - r1, r1 * (1.0 - r2), r1 * r2);
        let p = |i: u32| mesh.vertices[i as usize].map(f64::from);
        let (a, b, c) = (p(f[0]), p(f[1]), p(f[2]));
        out.push(std::array::from_fn(|k| {
            (wa * a[k] + wb * b[k] + wc * c[k]) as f32
        }));
    }
    Ok(out)
}

/// Open3D's `voxel_down_sample`: points binned into cubes of side `size`
/// anchored half a voxel below the points' minimum, each occupied cube
/// replaced by the mean of its points. Output order: by cube index (x, y, z
/// lexicographic), so it does not depend on the input order.
pub fn voxel_down_sample(points: &[[f32; 3]], size: f32) -> Vec<[f32; 3]> {
    if points.is_empty() || size.is_nan() || size <= 0.0 {
        return points.to_vec();
    }
    let size = f64::from(size);
    let mut lo = [f64::INFINITY; 3];
    for p in points {
        for (l, v) in lo.iter_mut().zip(p) {
            *l = l.min(f64::from(*v));
        }
    }
    let anchor = lo.map(|v| v - size * 0.5);
    let mut cells: std::collections::BTreeMap<[i64; 3], ([f64; 3], u32)> = Default::default();
    for p in points {
        let key = std::array::from_fn(|k| ((f64::from(p[k]) - anchor[k]) / size).floor() as i64);
        let e = cells.entry(key).or_insert(([0.0; 3], 0));
        for (acc, v) in e.0.iter_mut().zip(p) {
            *acc += f64::from(*v);
        }
        e.1 += 1;
    }
    cells
        .values()
        .map(|(s, n)| s.map(|v| (v / f64::from(*n)) as f32))
        .collect()
}

/// Nearest-neighbour distances to a fixed point set (a balanced, immutable
/// k-d tree of `kiddo`).
pub struct NearestIndex {
    tree: ImmutableKdTree<f64, 3>,
    len: usize,
}

impl NearestIndex {
    /// Errors when `points` is empty (named by `what`).
    pub fn new(what: &str, points: &[[f32; 3]]) -> Result<NearestIndex> {
        if points.is_empty() {
            return Err(Error::invalid(what, "has no points"));
        }
        let pts: Vec<[f64; 3]> = points.iter().map(|p| p.map(f64::from)).collect();
        Ok(NearestIndex {
            tree: ImmutableKdTree::new_from_slice(&pts),
            len: pts.len(),
        })
    }

    pub fn len(&self) -> usize {
        self.len
    }

    pub fn is_empty(&self) -> bool {
        self.len == 0
    }

    /// Euclidean distance from each query to its nearest point.
    pub fn distances(&self, queries: &[[f32; 3]]) -> Vec<f32> {
        queries
            .iter()
            .map(|q| {
                let nn = self.tree.nearest_one::<SquaredEuclidean>(&q.map(f64::from));
                nn.distance.max(0.0).sqrt() as f32
            })
            .collect()
    }
}

/// The 3D metrics from the two distance lists: `pred_to_gt` (one per
/// predicted point: accuracy, precision) and `gt_to_pred` (one per GT point:
/// completeness, recall). `max_dist` clamps each distance first (the
/// TransformerFusion protocol's 1 m; `f32::INFINITY` for none).
pub fn mesh_metrics(
    pred_to_gt: &[f32],
    gt_to_pred: &[f32],
    threshold: f32,
    cmp: Comparison,
    max_dist: f32,
) -> MeshMetrics {
    let clamp = |d: &f32| f64::from(d.min(max_dist));
    let mean = |v: &[f32]| v.iter().map(clamp).sum::<f64>() / v.len().max(1) as f64;
    let within = |v: &[f32]| {
        v.iter()
            .filter(|d| match cmp {
                Comparison::Less => d.min(max_dist) < threshold,
                Comparison::LessEqual => d.min(max_dist) <= threshold,
            })
            .count() as f64
            / v.len().max(1) as f64
    };
    let accuracy = mean(pred_to_gt);
    let completeness = mean(gt_to_pred);
    let precision = within(pred_to_gt);
    let recall = within(gt_to_pred);
    let fscore = if precision + recall > 0.0 {
        2.0 * precision * recall / (precision + recall)
    } else {
        0.0
    };
    MeshMetrics {
        accuracy,
        completeness,
        chamfer: 0.5 * (accuracy + completeness),
        precision,
        recall,
        fscore,
        threshold: f64::from(threshold),
        pred_points: pred_to_gt.len(),
        gt_points: gt_to_pred.len(),
    }
}

/// Per-frame sums of the 2D depth metrics (Atlas's `eval_depth`): a pixel
/// counts where GT depth is in (0, `max_depth`) and the prediction is > 0.
/// Returns `None` when no pixel is valid.
pub fn depth_metrics(pred: &[f32], gt: &[f32], max_depth: f32) -> Option<DepthMetrics> {
    let mut n = 0usize;
    let mut s = [0f64; 8];
    for (&p, &g) in pred.iter().zip(gt) {
        if !(g > 0.0 && g < max_depth && p > 0.0 && p.is_finite()) {
            continue;
        }
        let (p, g) = (f64::from(p), f64::from(g));
        let d = (p - g).abs();
        let ratio = (g / p).max(p / g);
        n += 1;
        s[0] += d;
        s[1] += d / g;
        s[2] += d * d / g;
        s[3] += d * d;
        s[4] += (p.ln() - g.ln()).powi(2);
        s[5] += f64::from(u8::from(ratio < 1.25));
        s[6] += f64::from(u8::from(ratio < 1.25f64.powi(2)));
        s[7] += f64::from(u8::from(ratio < 1.25f64.powi(3)));
    }
    if n == 0 {
        return None;
    }
    let predicted = pred.iter().filter(|&&p| p > 0.0 && p.is_finite()).count();
    let m = |i: usize| s[i] / n as f64;
    Some(DepthMetrics {
        abs_diff: m(0),
        abs_rel: m(1),
        sq_rel: m(2),
        rmse: m(3).sqrt(),
        log_rmse: m(4).sqrt(),
        delta: [m(5), m(6), m(7)],
        complete: predicted as f64 / pred.len().max(1) as f64,
        frames: 1,
        pixels: n,
    })
}

/// The mean of per-frame metrics over the frames that had valid pixels (as
/// the references average, skipping frames without any: `nanmean`).
pub fn mean_depth_metrics(frames: &[DepthMetrics]) -> Option<DepthMetrics> {
    let n = frames.len();
    if n == 0 {
        return None;
    }
    let avg = |f: &dyn Fn(&DepthMetrics) -> f64| frames.iter().map(f).sum::<f64>() / n as f64;
    Some(DepthMetrics {
        abs_diff: avg(&|m| m.abs_diff),
        abs_rel: avg(&|m| m.abs_rel),
        sq_rel: avg(&|m| m.sq_rel),
        rmse: avg(&|m| m.rmse),
        log_rmse: avg(&|m| m.log_rmse),
        delta: [
            avg(&|m| m.delta[0]),
            avg(&|m| m.delta[1]),
            avg(&|m| m.delta[2]),
        ],
        complete: avg(&|m| m.complete),
        frames: frames.iter().map(|m| m.frames).sum(),
        pixels: frames.iter().map(|m| m.pixels).sum(),
    })
}

/// Colour ramp for distances: 0 → blue, `max`/2 → green, ≥ `max` → red
/// (piecewise linear through blue, cyan, green, yellow, red).
pub fn error_color(d: f32, max: f32) -> [u8; 3] {
    const STOPS: [[f32; 3]; 5] = [
        [0.0, 0.0, 1.0],
        [0.0, 1.0, 1.0],
        [0.0, 1.0, 0.0],
        [1.0, 1.0, 0.0],
        [1.0, 0.0, 0.0],
    ];
    let t = if max > 0.0 && d.is_finite() {
        (d / max).clamp(0.0, 1.0)
    } else {
        1.0
    };
    let x = t * (STOPS.len() - 1) as f32;
    let i = (x.floor() as usize).min(STOPS.len() - 2);
    let f = x - i as f32;
    std::array::from_fn(|k| {
        let v = STOPS[i][k] * (1.0 - f) + STOPS[i + 1][k] * f;
        (v * 255.0).round().clamp(0.0, 255.0) as u8
    })
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::eval::shapes::{plane, sphere};

    type R = std::result::Result<(), Box<dyn std::error::Error>>;

    fn metrics(pred: &Mesh, gt: &Mesh, thr: f32, n: usize) -> Result<MeshMetrics> {
        let p = sample_surface("pred", pred, n, 1)?;
        let g = sample_surface("gt", gt, n, 2)?;
        let (ip, ig) = (NearestIndex::new("pred", &p)?, NearestIndex::new("gt", &g)?);
        Ok(mesh_metrics(
            &ig.distances(&p),
            &ip.distances(&g),
            thr,
            Comparison::LessEqual,
            f32::INFINITY,
        ))
    }

    #[test]
    fn sphere_against_larger_sphere() -> R {
        let (a, b) = (sphere(1.0, 96), sphere(1.03, 96));
        let m5 = metrics(&a, &b, 0.05, 40_000)?;
        println!("sphere r=1 vs r=1.03 at 5 cm: {m5:?}");
        // Facets of a 96-segment sphere sit up to r(1 − cos(π/96)) ≈ 0.5 mm
        // inside; nearest-sample spacing adds a few tenths of a mm.
        assert!((m5.accuracy - 0.03).abs() < 2e-3, "{m5:?}");
        assert!((m5.completeness - 0.03).abs() < 2e-3, "{m5:?}");
        assert!((m5.fscore - 1.0).abs() < 1e-9, "{m5:?}");
        let m2 = metrics(&a, &b, 0.02, 40_000)?;
        assert!(m2.fscore < 1e-9, "{m2:?}");
        Ok(())
    }

    #[test]
    fn plane_against_shifted_plane() -> R {
        let (a, b) = (plane(0.0, 8), plane(0.04, 8));
        let m = metrics(&a, &b, 0.05, 20_000)?;
        println!("plane vs plane + 4 cm: {m:?}");
        // Interior points are 4 cm away; near the border a little more.
        assert!(m.accuracy > 0.0399 && m.accuracy < 0.042, "{m:?}");
        assert!(m.completeness > 0.0399 && m.completeness < 0.042, "{m:?}");
        assert!(m.fscore > 0.97, "{m:?}");
        let m3 = metrics(&a, &b, 0.03, 20_000)?;
        assert!(m3.fscore < 1e-9, "{m3:?}");
        Ok(())
    }

    #[test]
    fn mesh_against_itself() -> R {
        let a = sphere(1.0, 48);
        let v = NearestIndex::new("a", &a.vertices)?;
        let d = v.distances(&a.vertices);
        let m = mesh_metrics(&d, &d, 0.05, Comparison::Less, 1.0);
        assert!(
            m.accuracy.abs() < 1e-9 && m.completeness.abs() < 1e-9,
            "{m:?}"
        );
        assert!((m.fscore - 1.0).abs() < 1e-12);
        Ok(())
    }

    #[test]
    fn missing_half_lowers_completeness_and_recall_only() -> R {
        let full = sphere(1.0, 64);
        let mut half = full.clone();
        half.faces
            .retain(|f| f.iter().all(|&i| full.vertices[i as usize][2] >= -1e-6));
        let m = metrics(&half, &full, 0.05, 30_000)?;
        println!("upper half vs full sphere: {m:?}");
        assert!(m.precision > 0.999, "{m:?}");
        // Both sample sets are ~2 cm apart: the self-distance floor is ~1 cm.
        assert!(m.accuracy < 0.015, "{m:?}");
        // A lower-hemisphere point at angle a below the rim is 2 sin(a/2)
        // from it: mean 0.552 m over that half, 5 cm reached by a share
        // sin(0.05) of it; the kept half adds its sampling floor.
        let comp = 0.5 * 0.5523 + 0.5 * m.accuracy;
        assert!((m.completeness - comp).abs() < 0.01, "{m:?} vs {comp}");
        assert!(
            (m.recall - (0.5 + 0.5 * 0.05f64.sin())).abs() < 0.01,
            "{m:?}"
        );
        Ok(())
    }

    #[test]
    fn voxel_down_sample_averages_cells() {
        let pts = [[0.0, 0.0, 0.0], [0.004, 0.0, 0.0], [0.05, 0.0, 0.0]];
        let d = voxel_down_sample(&pts, 0.02);
        assert_eq!(d.len(), 2);
        assert!((d[0][0] - 0.002).abs() < 1e-6 && (d[1][0] - 0.05).abs() < 1e-6);
    }

    #[test]
    fn depth_metrics_known_values() {
        let gt = [1.0, 2.0, 0.0, 4.0];
        let pred = [1.1, 2.0, 5.0, 0.0];
        let m = depth_metrics(&pred, &gt, 10.0).unwrap_or_default();
        assert_eq!(m.pixels, 2);
        assert!((m.abs_diff - 0.05).abs() < 1e-6);
        assert!((m.abs_rel - 0.05).abs() < 1e-6);
        assert!((m.delta[0] - 1.0).abs() < 1e-12);
        assert!((m.complete - 0.75).abs() < 1e-12);
        assert!(depth_metrics(&[0.0], &[1.0], 10.0).is_none());
    }

    #[test]
    fn bad_meshes_are_named_errors() {
        let mut m = sphere(1.0, 8);
        m.vertices[3][1] = f32::NAN;
        let e = sample_surface("prediction", &m, 10, 0)
            .err()
            .map(|e| e.to_string());
        assert!(e.is_some_and(|e| e.contains("prediction") && e.contains("vertex 3")));
        let flat = Mesh {
            vertices: vec![[0.0; 3]; 3],
            faces: vec![],
        };
        let e = sample_surface("gt", &flat, 10, 0)
            .err()
            .map(|e| e.to_string());
        assert!(e.is_some_and(|e| e.contains("no surface")));
        assert!(NearestIndex::new("gt", &[]).is_err());
    }

    #[test]
    fn error_ramp_ends() {
        assert_eq!(error_color(0.0, 0.1), [0, 0, 255]);
        assert_eq!(error_color(1.0, 0.1), [255, 0, 0]);
        assert_eq!(error_color(0.05, 0.1), [0, 255, 0]);
    }
}
