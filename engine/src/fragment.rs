//! Incremental reconstruction for AR (`cvrecon reconstruct --fragment N`,
//! run by a streaming [`crate::session::Reconstructor`]).
//!
//! Keyframes arrive in order; every `every` new keyframes the session
//! reconstructs a *fragment* from the window of the `window` most recent
//! keyframes ([`fragment_windows`] is the schedule), and the fragment's fine
//! TSDF is integrated into a global sparse TSDF by weighted running average:
//!
//! `T(x) ← (W(x)·T(x) + w·t(x)) / (W(x) + w)`, `W(x) ← W(x) + w`
//!
//! for every fine voxel x of the fragment (value t, weight w = 1 here).
//! Every fragment's grid is on one world-anchored lattice
//! ([`crate::scene::SceneGrid::anchored`]), so its fine indices are the
//! global ones shifted by a whole number of voxels.
//!
//! The session's global TSDF lives on the GPU
//! ([`crate::global_tsdf::GpuTsdf`]); [`GlobalTsdf`] here is its CPU twin, a
//! host `HashMap` that keeps a sum and a weight in f64 (order-independent
//! up to rounding), meshed on the CPU over its dense bounding box.

use crate::error::{Error, Result};
use crate::mesh::{marching_cubes_volume_cpu, Mesh};
use crate::sparse_tsdf::SparseTsdf;
use std::collections::HashMap;
use std::ops::Range;

/// The global sparse TSDF: fine voxel → (weighted sum, weight).
#[derive(Clone, Debug)]
pub struct GlobalTsdf {
    origin: [f32; 3],
    voxel_size: f32,
    map: HashMap<[i32; 3], (f64, f64)>,
}

impl GlobalTsdf {
    /// An empty TSDF on the grid with `origin` (world position of index 0)
    /// and `voxel_size`.
    pub fn new(origin: [f32; 3], voxel_size: f32) -> GlobalTsdf {
        GlobalTsdf {
            origin,
            voxel_size,
            map: HashMap::new(),
        }
    }

    /// A host map holding `s`'s voxels and weights (weight 1 where `s` has
    /// none), e.g. a copy of a [`crate::global_tsdf::GpuTsdf`].
    pub fn from_sparse(s: &SparseTsdf) -> GlobalTsdf {
        let ones = vec![1.0; s.coords.len()];
        let w = s.weight.as_deref().unwrap_or(&ones);
        let map = s
            .coords
            .iter()
            .zip(s.tsdf.iter().zip(w))
            .map(|(c, (&t, &w))| (*c, (f64::from(t) * f64::from(w), f64::from(w))))
            .collect();
        GlobalTsdf {
            origin: s.origin,
            voxel_size: s.voxel_size,
            map,
        }
    }

    pub fn origin(&self) -> [f32; 3] {
        self.origin
    }
    pub fn voxel_size(&self) -> f32 {
        self.voxel_size
    }
    /// Voxels observed so far.
    pub fn len(&self) -> usize {
        self.map.len()
    }
    pub fn is_empty(&self) -> bool {
        self.map.is_empty()
    }

    /// Integrates one fragment (its voxels on the grid with `origin`, whole
    /// voxels from the global origin) with weight `weight` per voxel. Fails,
    /// changing nothing, on mismatched lengths, an origin off the lattice, a
    /// non-finite value or a non-positive weight.
    pub fn integrate(
        &mut self,
        coords: &[[i32; 3]],
        tsdf: &[f32],
        origin: [f32; 3],
        weight: f32,
    ) -> Result<()> {
        let offset = check_fragment((self.origin, self.voxel_size), coords, tsdf, origin, weight)?;
        let w = f64::from(weight);
        for (c, &t) in coords.iter().zip(tsdf) {
            let g = [0, 1, 2].map(|a| c[a] + offset[a]);
            let e = self.map.entry(g).or_insert((0.0, 0.0));
            e.0 += w * f64::from(t);
            e.1 += w;
        }
        Ok(())
    }

    /// The running average and weight at a voxel.
    pub fn get(&self, c: [i32; 3]) -> Option<(f32, f32)> {
        self.map.get(&c).map(|&(s, w)| ((s / w) as f32, w as f32))
    }

    /// All voxels in coordinate order (x, then y, then z), with weights.
    pub fn to_sparse(&self) -> SparseTsdf {
        let mut keys: Vec<[i32; 3]> = self.map.keys().copied().collect();
        keys.sort_unstable();
        let mut tsdf = Vec::with_capacity(keys.len());
        let mut weight = Vec::with_capacity(keys.len());
        for k in &keys {
            let (s, w) = self.map[k];
            tsdf.push((s / w) as f32);
            weight.push(w as f32);
        }
        SparseTsdf {
            coords: keys,
            tsdf,
            weight: Some(weight),
            origin: self.origin,
            voxel_size: self.voxel_size,
        }
    }

    /// Bounding box: (minimum coordinate, dims), None when empty.
    pub fn bounds(&self) -> Option<([i32; 3], [u32; 3])> {
        let mut it = self.map.keys();
        let first = *it.next()?;
        let (mut lo, mut hi) = (first, first);
        for c in it {
            for a in 0..3 {
                lo[a] = lo[a].min(c[a]);
                hi[a] = hi[a].max(c[a]);
            }
        }
        Some((lo, [0, 1, 2].map(|a| (hi[a] - lo[a]) as u32 + 1)))
    }

    /// Voxels shifted to the bounding box (coords ≥ 0), the box's dims and
    /// world origin; None when empty.
    fn shifted(&self) -> Option<(SparseTsdf, [u32; 3])> {
        let (lo, dims) = self.bounds()?;
        let mut s = self.to_sparse();
        for c in &mut s.coords {
            *c = [c[0] - lo[0], c[1] - lo[1], c[2] - lo[2]];
        }
        s.origin = [0, 1, 2].map(|a| self.origin[a] + self.voxel_size * lo[a] as f32);
        Some((s, dims))
    }

    /// The dense volume over the bounding box (x slowest, NaN = unknown),
    /// its dims and the world position of its index 0.
    pub fn dense(&self) -> Result<(Vec<f32>, [u32; 3], [f32; 3])> {
        let Some((s, dims)) = self.shifted() else {
            return Ok((Vec::new(), [0; 3], self.origin));
        };
        let vol = crate::mesh::mc::dense_volume(&s.coords, &s.tsdf, dims)?;
        Ok((vol, dims, s.origin))
    }

    /// CPU twin of [`crate::global_tsdf::GpuTsdf::mesh`]: marching cubes
    /// over the dense bounding box (values as the GPU stores them are the
    /// caller's concern: FP16 storage rounds the TSDF for meshing).
    pub fn mesh_cpu(&self) -> Result<Mesh> {
        let (vol, dims, origin) = self.dense()?;
        if vol.is_empty() {
            return Ok(Mesh::default());
        }
        marching_cubes_volume_cpu(&vol, dims, origin, self.voxel_size)
    }
}

/// A map's lattice: the world position of voxel 0 and the voxel size.
pub type Lattice = ([f32; 3], f32);

/// Whole voxels from the lattice's voxel 0 to `origin` (within 1e-3 of a
/// voxel), None when `origin` is off the lattice.
pub fn lattice_offset((map, size): Lattice, origin: [f32; 3]) -> Option<[i32; 3]> {
    let r = f64::from(size);
    let d = [0, 1, 2].map(|a| (f64::from(origin[a]) - f64::from(map[a])) / r);
    d.iter()
        .all(|v| v.is_finite() && (v - v.round()).abs() <= 1e-3 && v.abs() < 1e9)
        .then(|| d.map(|v| v.round() as i32))
}

/// The checks every map makes of a fragment (its voxels on the grid with
/// `origin`, values `tsdf`, weight `weight`): as many values as voxels, an
/// origin on the map's lattice, finite values, a weight > 0. Returns the
/// fragment's whole-voxel offset on the map.
pub fn check_fragment(
    map: Lattice,
    coords: &[[i32; 3]],
    tsdf: &[f32],
    origin: [f32; 3],
    weight: f32,
) -> Result<[i32; 3]> {
    let what = "fragment TSDF";
    if coords.len() != tsdf.len() {
        return Err(Error::invalid(
            what,
            format!("{} coordinates for {} values", coords.len(), tsdf.len()),
        ));
    }
    let Some(offset) = lattice_offset(map, origin) else {
        return Err(Error::invalid(
            what,
            format!(
                "grid origin {origin:?} is not a whole number of {} m voxels from the \
                 global TSDF's {:?}",
                map.1, map.0
            ),
        ));
    };
    if !(weight.is_finite() && weight > 0.0) {
        return Err(Error::invalid(what, format!("weight {weight} is not > 0")));
    }
    if let Some(i) = tsdf.iter().position(|v| !v.is_finite()) {
        return Err(Error::invalid(
            what,
            format!("voxel {:?} has TSDF {}", coords[i], tsdf[i]),
        ));
    }
    Ok(offset)
}

/// Fragment schedule.
#[derive(Clone, Copy, Debug)]
pub struct FragmentOptions {
    /// A fragment every this many new keyframes (≥ 1).
    pub every: usize,
    /// Keyframes per fragment: the most recent ones (≥ 2, the pipeline's
    /// minimum).
    pub window: usize,
}

impl FragmentOptions {
    /// `every` new keyframes, window `window` (default: `every`, at least 2).
    pub fn new(every: usize, window: Option<usize>) -> FragmentOptions {
        FragmentOptions {
            every,
            window: window.unwrap_or(every.max(2)),
        }
    }

    /// `every` ≥ 1 and `window` ≥ 2.
    pub fn validate(&self) -> Result<()> {
        if self.every == 0 {
            return Err(Error::invalid(
                "fragment every (--fragment)",
                "must be at least 1 keyframe",
            ));
        }
        if self.window < 2 {
            return Err(Error::invalid(
                "fragment window (--window)",
                format!("{} keyframe(s); a fragment needs at least 2", self.window),
            ));
        }
        Ok(())
    }
}

/// The keyframe ranges (into the scene's keyframe list) of the fragments:
/// fragment k ends after keyframe `min(every·(k+1), n)` and spans the
/// `window` keyframes before that. A window with fewer than 2 keyframes
/// (the first ones, when `every` = 1) is left to the next fragment.
pub fn fragment_windows(n: usize, o: &FragmentOptions) -> Result<Vec<Range<usize>>> {
    o.validate()?;
    let mut out = Vec::new();
    let mut end = 0;
    while end < n {
        end = (end + o.every).min(n);
        let start = end.saturating_sub(o.window);
        if end - start >= 2 {
            out.push(start..end);
        }
    }
    if out.is_empty() {
        return Err(Error::invalid(
            "fragments",
            format!("the scene has {n} keyframe(s); a fragment needs at least 2"),
        ));
    }
    Ok(out)
}

/// One fragment's figures.
#[derive(Clone, Debug, Default)]
pub struct FragmentReport {
    /// 0-based fragment number.
    pub index: usize,
    /// The window's keyframes (frame indices).
    pub keyframes: Vec<usize>,
    /// Fine voxels of this fragment, voxels of the global TSDF after it.
    pub fine_voxels: usize,
    pub global_voxels: usize,
    /// Wall times (ms): the pipeline run, the integration, both.
    pub pipeline_ms: f64,
    pub integrate_ms: f64,
    pub total_ms: f64,
    /// The pipeline's own stage times.
    pub stage_ms: Vec<(String, f64)>,
    /// Peak device memory during this fragment ([`Context::reset_peak`]
    /// before each one).
    pub peak_device_bytes: u64,
    /// The buffers live at that peak, by name, largest first.
    pub peak_breakdown: Vec<(String, u64)>,
}

/// The fragment's line: its keyframes, voxels, times and peak memory.
impl std::fmt::Display for FragmentReport {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(
            f,
            "fragment {}: keyframes {:?}: {} fine voxels, global {}; {:.0} ms (pipeline {:.0} ms \
             + integrate {:.1} ms), peak device memory {:.1} MiB",
            self.index + 1,
            self.keyframes,
            self.fine_voxels,
            self.global_voxels,
            self.total_ms,
            self.pipeline_ms,
            self.integrate_ms,
            self.peak_device_bytes as f64 / 1048576.0
        )
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    type TestResult = std::result::Result<(), Box<dyn std::error::Error>>;

    #[test]
    fn running_average_of_two_overlapping_fragments() -> TestResult {
        let o = [1.0, -2.0, 0.5];
        let mut g = GlobalTsdf::new(o, 0.04);
        // fragment A: three voxels; fragment B overlaps two of them
        g.integrate(
            &[[0, 0, 0], [1, 0, 0], [2, 0, 0]],
            &[0.5, -0.25, 1.0],
            o,
            1.0,
        )?;
        g.integrate(
            &[[1, 0, 0], [2, 0, 0], [3, 1, 0]],
            &[0.75, -1.0, 0.125],
            o,
            1.0,
        )?;
        assert_eq!(g.len(), 4);
        assert_eq!(g.get([0, 0, 0]), Some((0.5, 1.0)));
        assert_eq!(g.get([1, 0, 0]), Some((0.25, 2.0)));
        assert_eq!(g.get([2, 0, 0]), Some((0.0, 2.0)));
        assert_eq!(g.get([3, 1, 0]), Some((0.125, 1.0)));
        // a third, heavier observation: (2·0.25 + 2·1.0) / 4 = 0.625
        g.integrate(&[[1, 0, 0]], &[1.0], o, 2.0)?;
        assert_eq!(g.get([1, 0, 0]), Some((0.625, 4.0)));
        let s = g.to_sparse();
        assert_eq!(s.coords, vec![[0, 0, 0], [1, 0, 0], [2, 0, 0], [3, 1, 0]]);
        assert_eq!(s.tsdf, vec![0.5, 0.625, 0.0, 0.125]);
        assert_eq!(s.weight, Some(vec![1.0, 4.0, 2.0, 1.0]));
        assert_eq!(g.bounds(), Some(([0, 0, 0], [4, 2, 1])));
        // errors change nothing
        assert!(g.integrate(&[[9, 9, 9]], &[0.0, 1.0], o, 1.0).is_err());
        assert!(g.integrate(&[[9, 9, 9]], &[f32::NAN], o, 1.0).is_err());
        assert!(g.integrate(&[[9, 9, 9]], &[0.0], [0.0; 3], 1.0).is_err());
        assert!(g.integrate(&[[9, 9, 9]], &[0.0], o, 0.0).is_err());
        assert_eq!(g.len(), 4);
        Ok(())
    }

    #[test]
    fn dense_volume_over_the_bounds() -> TestResult {
        let o = [0.0; 3];
        let mut g = GlobalTsdf::new(o, 0.5);
        g.integrate(&[[2, 3, 4], [3, 3, 5]], &[-0.5, 0.5], o, 1.0)?;
        let (vol, dims, origin) = g.dense()?;
        assert_eq!(dims, [2, 1, 2]);
        assert_eq!(origin, [1.0, 1.5, 2.0]);
        assert_eq!(vol[0], -0.5);
        assert_eq!(vol[3], 0.5);
        assert!(vol[1].is_nan() && vol[2].is_nan());
        assert!(GlobalTsdf::new(o, 0.5).mesh_cpu()?.faces.is_empty());
        Ok(())
    }

    #[test]
    fn windows() -> TestResult {
        let w = |n, every, window| fragment_windows(n, &FragmentOptions::new(every, window));
        assert_eq!(w(5, 2, None)?, vec![0..2, 2..4, 3..5]);
        assert_eq!(w(5, 2, Some(3))?, vec![0..2, 1..4, 2..5]);
        assert_eq!(w(3, 1, None)?, vec![0..2, 1..3]);
        assert_eq!(w(4, 10, None)?, vec![0..4]);
        assert!(w(4, 0, None).is_err());
        assert!(w(4, 2, Some(1)).is_err());
        assert!(w(1, 1, None).is_err());
        Ok(())
    }
}
