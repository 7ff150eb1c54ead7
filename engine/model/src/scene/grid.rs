//! Scene bounds, the coarse grid and its tiles (docs/design.md §7.2, §7.3, §7.5).
//!
//! * Bounds: for every frame, the image corners (0,0), (W,0), (W,H), (0,H)
//!   back-projected to depth [`FRUSTUM_DEPTH`] and moved to world; origin o =
//!   per-axis minimum, M = maximum, in float64, not snapped to any grid.
//!   As in the reference, K⁻¹ is computed in float32 (LAPACK order: a
//!   division per entry) and the f32 poses are widened to f64; this gives
//!   the golden float64 origin bit for bit.
//! * Tiles: [`CROP_FINE`] = 96×96×48 fine voxels = [`TILE_COARSE`] =
//!   24×24×12 coarse voxels; n_a = ⌈(M_a − o_a) / crop_a⌉ with crop =
//!   (96, 96, 48)·r_fine (r_fine: the model's fine voxel size, 0.04 m in the
//!   released model); tiles enumerated x slowest, z fastest; tile (tx, ty, tz)
//!   starts at coarse index (24tx, 24ty, 12tz).
//! * [`coarse_voxels`]: the dense coarse grid tile-major, inside a tile x
//!   slowest and z fastest, at `float32(l·r_c + (t·r_c + o))` (float64,
//!   r_c = 4·r_fine, t = the tile's origin index, l = local index;
//!   fixtures/README.md §3).

use super::poses::{mat4_from_rows, w2c_f32};
use super::{Scene, SceneResult};

/// Fine voxels per coarse voxel along an axis (two 2× upsamplings).
pub const FINE_PER_COARSE: u32 = 4;
/// Crop (tile) size in fine voxels.
pub const CROP_FINE: [u32; 3] = [96, 96, 48];
/// Tile size in coarse voxels.
pub const TILE_COARSE: [i32; 3] = [
    (CROP_FINE[0] / FINE_PER_COARSE) as i32,
    (CROP_FINE[1] / FINE_PER_COARSE) as i32,
    (CROP_FINE[2] / FINE_PER_COARSE) as i32,
];
/// Coarse voxels per tile.
pub const TILE_VOXELS: usize = (TILE_COARSE[0] * TILE_COARSE[1] * TILE_COARSE[2]) as usize;
/// Depth of the frustum corners that bound the scene (m).
pub const FRUSTUM_DEPTH: f64 = 4.0;

/// Scene bounds and tiles.
#[derive(Clone, Debug, PartialEq)]
pub struct SceneGrid {
    /// Scene minimum o (float64). Voxel index i at size r lies at o + i·r.
    pub origin: [f64; 3],
    /// Scene maximum M (float64).
    pub maxbound: [f64; 3],
    /// Tiles per axis.
    pub n_tiles: [usize; 3],
    /// Coarse index of each tile's origin, x slowest, z fastest.
    pub tiles: Vec<[i32; 3]>,
    /// Coarse grid size n·(24, 24, 12).
    pub coarse_dims: [i32; 3],
    /// Fine voxel size r_fine (m, float64; the model's, see
    /// `ModelConfig::voxel_size_f64`).
    pub fine_voxel_size: f64,
}

/// K⁻¹ in float32 as LAPACK's `sgesv` computes it for an upper-triangular K
/// (back substitution, one division per entry).
#[allow(clippy::needless_range_loop)]
pub fn intrinsics_inverse_f32(k: &[[f32; 3]; 3]) -> [[f32; 3]; 3] {
    let (fx, s, cx, fy, cy) = (k[0][0], k[0][1], k[0][2], k[1][1], k[1][2]);
    // Column j of X solves K x = e_j, bottom row first.
    let mut inv = [[0.0f32; 3]; 3];
    for j in 0..3 {
        let e = [f32::from(j == 0), f32::from(j == 1), f32::from(j == 2)];
        let x2 = e[2] / k[2][2];
        let x1 = (e[1] - cy * x2) / fy;
        let x0 = (e[0] - cx * x2 - s * x1) / fx;
        inv[0][j] = x0;
        inv[1][j] = x1;
        inv[2][j] = x2;
    }
    inv
}

/// §7.2: scene bounds (o, M) in float64.
pub fn scene_bounds(scene: &Scene) -> ([f64; 3], [f64; 3]) {
    frusta_bounds(scene, scene.frames.iter().map(|f| f.index))
}

/// The bounds (o, M) of the frusta of `frames` of `scene`, as
/// [`scene_bounds`] computes them for all frames.
pub fn frusta_bounds(scene: &Scene, frames: impl Iterator<Item = usize>) -> ([f64; 3], [f64; 3]) {
    let ki = intrinsics_inverse_f32(&scene.intrinsics);
    let (w, h) = (f64::from(scene.width), f64::from(scene.height));
    let corners = [(0.0, 0.0), (w, 0.0), (w, h), (0.0, h)];
    let cams: Vec<[f64; 3]> = corners
        .iter()
        .map(|&(u, v)| {
            let mut c = [0.0; 3];
            for (r, cr) in c.iter_mut().enumerate() {
                let k = ki[r].map(f64::from);
                *cr = (k[0] * u + k[1] * v + k[2] * 1.0) * FRUSTUM_DEPTH;
            }
            c
        })
        .collect();
    let mut lo = [f64::INFINITY; 3];
    let mut hi = [f64::NEG_INFINITY; 3];
    for f in frames.filter_map(|i| scene.frames.get(i)) {
        let p = f.pose_f32();
        for c in &cams {
            for r in 0..3 {
                let x = p[r][0] * c[0] + p[r][1] * c[1] + p[r][2] * c[2] + p[r][3] * 1.0;
                lo[r] = lo[r].min(x);
                hi[r] = hi[r].max(x);
            }
        }
    }
    (lo, hi)
}

impl SceneGrid {
    /// Bounds and tiles of `scene` (§7.2, §7.3) for fine voxels of
    /// `fine_voxel_size` metres.
    pub fn new(scene: &Scene, fine_voxel_size: f64) -> SceneGrid {
        let (o, m) = scene_bounds(scene);
        SceneGrid::from_bounds(o, m, fine_voxel_size)
    }

    /// The region seen by `frames` of `scene` (their frusta to
    /// [`FRUSTUM_DEPTH`]) on the world-anchored lattice: the origin is the
    /// bounds' minimum rounded down to a multiple of the coarse voxel size,
    /// so the voxels of any two such regions are whole voxels apart and need
    /// no scene bounds. None when `frames` names no frame of the scene.
    pub fn anchored(scene: &Scene, frames: &[usize], fine_voxel_size: f64) -> Option<SceneGrid> {
        let (o, m) = frusta_bounds(scene, frames.iter().copied());
        if !(0..3).all(|a| o[a].is_finite() && m[a].is_finite()) {
            return None;
        }
        let r = fine_voxel_size * f64::from(FINE_PER_COARSE);
        let snapped = o.map(|v| (v / r).floor() * r);
        Some(SceneGrid::from_bounds(snapped, m, fine_voxel_size))
    }

    /// Tiles for given bounds.
    pub fn from_bounds(origin: [f64; 3], maxbound: [f64; 3], fine_voxel_size: f64) -> SceneGrid {
        let mut n_tiles = [0usize; 3];
        for a in 0..3 {
            let crop = f64::from(CROP_FINE[a]) * fine_voxel_size;
            n_tiles[a] = ((maxbound[a] - origin[a]) / crop).ceil().max(0.0) as usize;
        }
        let mut tiles = Vec::with_capacity(n_tiles.iter().product());
        for x in 0..n_tiles[0] as i32 {
            for y in 0..n_tiles[1] as i32 {
                for z in 0..n_tiles[2] as i32 {
                    tiles.push([x * TILE_COARSE[0], y * TILE_COARSE[1], z * TILE_COARSE[2]]);
                }
            }
        }
        let coarse_dims = [0, 1, 2].map(|a| n_tiles[a] as i32 * TILE_COARSE[a]);
        SceneGrid {
            origin,
            maxbound,
            n_tiles,
            tiles,
            coarse_dims,
            fine_voxel_size,
        }
    }

    /// The coarse voxel size as the reference computes it (4 · r_fine, a double).
    pub fn coarse_voxel_size(&self) -> f64 {
        self.fine_voxel_size * f64::from(FINE_PER_COARSE)
    }

    /// The origin as float32 (golden `grid.origin`; the medium/fine position base).
    pub fn origin_f32(&self) -> [f32; 3] {
        self.origin.map(|v| v as f32)
    }

    /// Number of coarse voxels (all tiles).
    pub fn n_coarse(&self) -> usize {
        self.tiles.len() * TILE_VOXELS
    }

    /// Position of voxel `idx` at voxel size `r` for the medium and fine
    /// levels: `float32(i)·float32(r) + float32(o)`, all float32.
    pub fn position_f32(&self, idx: [i32; 3], r: f64) -> [f32; 3] {
        let o = self.origin_f32();
        [0, 1, 2].map(|a| idx[a] as f32 * r as f32 + o[a])
    }
}

/// The coarse voxels of all tiles in the reference's order with their exact
/// positions (see the module docs). Tile `t` owns entries
/// `t·TILE_VOXELS .. (t+1)·TILE_VOXELS`.
pub fn coarse_voxels(grid: &SceneGrid) -> (Vec<[i32; 3]>, Vec<[f32; 3]>) {
    let n = grid.n_coarse();
    let mut idx = Vec::with_capacity(n);
    let mut pos = Vec::with_capacity(n);
    let r = grid.coarse_voxel_size();
    for t in &grid.tiles {
        let base = [0, 1, 2].map(|a| f64::from(t[a]) * r + grid.origin[a]);
        for i in 0..TILE_COARSE[0] {
            for j in 0..TILE_COARSE[1] {
                for k in 0..TILE_COARSE[2] {
                    let l = [i, j, k];
                    idx.push([t[0] + i, t[1] + j, t[2] + k]);
                    pos.push([0, 1, 2].map(|a| (f64::from(l[a]) * r + base[a]) as f32));
                }
            }
        }
    }
    (idx, pos)
}

/// §7.5 views per tile, as indices into `keyframes`. With at most `n_views`
/// keyframes every tile takes all of them (the reference's case, and the
/// case-a goldens'). Otherwise the candidates are the keyframes in which at
/// least one of the tile's coarse voxels projects strictly inside the image
/// with z > 1e-10 (full-resolution K, float32 as the reference); the
/// reference then draws `n_views` at random, which cannot be reproduced, so
/// this takes them evenly spaced over the candidates (or all candidates plus
/// the first non-candidates when there are too few). Callers that need a
/// reference run's exact views should pass its `tiles.frame_inds`.
pub fn tile_views(
    scene: &Scene,
    grid: &SceneGrid,
    keyframes: &[usize],
    n_views: usize,
) -> SceneResult<Vec<Vec<usize>>> {
    let all: Vec<usize> = (0..keyframes.len()).collect();
    for &f in keyframes {
        scene.frame(f)?;
    }
    if keyframes.len() <= n_views {
        return Ok(vec![all; grid.tiles.len()]);
    }
    let k4 = {
        let k = &scene.intrinsics;
        mat4_from_rows(&[
            [k[0][0], k[0][1], k[0][2], 0.0],
            [k[1][0], k[1][1], k[1][2], 0.0],
            [k[2][0], k[2][1], k[2][2], 0.0],
            [0.0, 0.0, 0.0, 1.0],
        ])
    };
    let projs: Vec<glam::Mat4> = keyframes
        .iter()
        .map(|&f| k4 * w2c_f32(&scene.frames[f].pose_f32()))
        .collect();
    let (_, pos) = coarse_voxels(grid);
    let (w, h) = (scene.width as f32, scene.height as f32);
    let views = (0..grid.tiles.len())
        .map(|t| {
            let pts = &pos[t * TILE_VOXELS..(t + 1) * TILE_VOXELS];
            let sees = |m: &glam::Mat4| {
                pts.iter().any(|p| {
                    let q = *m * glam::Vec4::new(p[0], p[1], p[2], 1.0);
                    let z_ok = q.z > 1e-10;
                    let z = if z_ok { q.z } else { 1.0 };
                    let (u, v) = (q.x / z, q.y / z);
                    z_ok && u > 0.0 && u < w && v > 0.0 && v < h
                })
            };
            let (cand, rest): (Vec<usize>, Vec<usize>) =
                all.iter().partition(|&&i| sees(&projs[i]));
            if cand.len() >= n_views {
                (0..n_views)
                    .map(|i| cand[i * cand.len() / n_views])
                    .collect()
            } else {
                let mut v = cand.clone();
                v.extend(rest.iter().take(n_views - cand.len()));
                v
            }
        })
        .collect();
    Ok(views)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn tiles_and_positions_follow_the_voxel_size() {
        let (o, m) = ([-1.0, 0.5, -0.25], [4.0, 6.0, 2.0]);
        // 0.04 m: crops of 3.84 × 3.84 × 1.92 m → 2 × 2 × 2 tiles.
        let g = SceneGrid::from_bounds(o, m, 0.04);
        assert_eq!(g.n_tiles, [2, 2, 2]);
        // 0.06 m: crops of 5.76 × 5.76 × 2.88 m → 1 × 1 × 1 tile.
        let g = SceneGrid::from_bounds(o, m, 0.06);
        assert_eq!(g.n_tiles, [1, 1, 1]);
        assert_eq!(g.coarse_dims, TILE_COARSE);
        assert!((g.coarse_voxel_size() - 0.24).abs() < 1e-15);
        let (idx, pos) = coarse_voxels(&g);
        assert_eq!((idx.len(), pos.len()), (TILE_VOXELS, TILE_VOXELS));
        // Last voxel of the tile: local index (23, 23, 11).
        let last = TILE_VOXELS - 1;
        assert_eq!(idx[last], [23, 23, 11]);
        let want = [23.0, 23.0, 11.0].map(|l: f64| l * 0.24);
        for a in 0..3 {
            assert!((f64::from(pos[last][a]) - (want[a] + o[a])).abs() < 1e-6);
        }
    }
}
