//! The dense TSDF volume of a set of sparse voxels (NaN where no voxel is),
//! as the reference builds it for marching cubes and as `--tsdf` writes it.

use crate::error::{Error, Result};

/// Scatters sparse voxels into the dense volume T (NaN elsewhere), with the
/// GPU's coordinate checks.
pub fn dense_volume(coords: &[[i32; 3]], tsdf: &[f32], dims: [u32; 3]) -> Result<Vec<f32>> {
    if coords.len() != tsdf.len() {
        return Err(Error::invalid(
            "marching cubes voxels",
            format!(
                "{} coordinates for {} TSDF values",
                coords.len(),
                tsdf.len()
            ),
        ));
    }
    let d = dims.map(|v| v as usize);
    let mut vol = vec![f32::NAN; d.iter().product()];
    for (c, &t) in coords.iter().zip(tsdf) {
        if c.iter().any(|&v| v < 0) {
            return Err(Error::invalid(
                "marching-cubes voxels",
                "a voxel coordinate is negative",
            ));
        }
        for (axis, name) in ["x", "y", "z"].iter().enumerate() {
            if c[axis] as u32 >= dims[axis] {
                let needed = coords.iter().map(|c| c[axis] as i64 + 1).max().unwrap_or(0);
                return Err(Error::Budget {
                    what: format!("marching-cubes volume extent along {name}"),
                    needed: needed as u64,
                    budget: u64::from(dims[axis]),
                });
            }
        }
        vol[(c[0] as usize * d[1] + c[1] as usize) * d[2] + c[2] as usize] = t;
    }
    Ok(vol)
}

/// Dims of the reference's dense volume: max coordinate + 1 per axis.
pub fn bounding_dims(coords: &[[i32; 3]]) -> [u32; 3] {
    let mut d = [0u32; 3];
    for c in coords {
        for a in 0..3 {
            d[a] = d[a].max(c[a].max(-1).wrapping_add(1) as u32);
        }
    }
    d
}
