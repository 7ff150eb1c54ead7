//! The fine-level sparse TSDF as a safetensors file (`cvrecon reconstruct
//! --tsdf`).
//!
//! [`crate::mesh::write_tsdf`] writes the *dense* volume (NaN where no
//! voxel), which does not fit a sparse set over a whole scene, so this is a
//! writer of its own (same conventions, atomic write):
//!
//! * `coords` i32 `[N, 3]`: fine voxel indices (x, y, z) in the scene grid;
//! * `tsdf` f32 `[N]`: `1.05 · tanh(logit)` (a running average in fragment mode);
//! * `weight` f32 `[N]` (only when present: fragment mode's integration weights);
//! * `origin` f32 `[3]`: world position of index 0; `voxel_size` f32 `[1]`;
//!   world = origin + voxel_size · index (also in the metadata as text).

use crate::error::{Error, Result};
use std::collections::HashMap;
use std::io::Write;
use std::path::Path;

/// A sparse TSDF: voxel coordinates, values and the grid placement.
#[derive(Clone, Debug, Default, PartialEq)]
pub struct SparseTsdf {
    pub coords: Vec<[i32; 3]>,
    pub tsdf: Vec<f32>,
    /// Integration weights (fragment mode), one per voxel.
    pub weight: Option<Vec<f32>>,
    pub origin: [f32; 3],
    pub voxel_size: f32,
}

const FORMAT: &str = "cvrecon-sparse-tsdf/1";

impl SparseTsdf {
    fn check(&self, what: &str) -> Result<()> {
        let n = self.coords.len();
        if self.tsdf.len() != n || self.weight.as_ref().is_some_and(|w| w.len() != n) {
            return Err(Error::invalid(
                what.to_string(),
                format!(
                    "{n} coordinates, {} TSDF values, {} weights",
                    self.tsdf.len(),
                    self.weight.as_ref().map_or(n, |w| w.len())
                ),
            ));
        }
        Ok(())
    }

    /// Writes the safetensors file atomically (temporary file + rename).
    pub fn write(&self, path: impl AsRef<Path>) -> Result<()> {
        let path = path.as_ref();
        let name = path.display().to_string();
        self.check(&name)?;
        let st = |e: safetensors::SafeTensorError| Error::invalid(name.clone(), e.to_string());
        let n = self.coords.len();
        let vs = [self.voxel_size];
        let mut parts: Vec<(&str, safetensors::Dtype, Vec<usize>, &[u8])> = vec![
            (
                "coords",
                safetensors::Dtype::I32,
                vec![n, 3],
                bytemuck::cast_slice(&self.coords),
            ),
            (
                "tsdf",
                safetensors::Dtype::F32,
                vec![n],
                bytemuck::cast_slice(&self.tsdf),
            ),
            (
                "origin",
                safetensors::Dtype::F32,
                vec![3],
                bytemuck::cast_slice(&self.origin),
            ),
            (
                "voxel_size",
                safetensors::Dtype::F32,
                vec![1],
                bytemuck::cast_slice(&vs),
            ),
        ];
        if let Some(w) = &self.weight {
            parts.push((
                "weight",
                safetensors::Dtype::F32,
                vec![n],
                bytemuck::cast_slice(w),
            ));
        }
        let views = parts
            .iter()
            .map(|(name, dt, shape, data)| {
                safetensors::tensor::TensorView::new(*dt, shape.clone(), data).map(|v| (*name, v))
            })
            .collect::<std::result::Result<Vec<_>, _>>()
            .map_err(st)?;
        let meta = HashMap::from([
            ("format".to_string(), FORMAT.to_string()),
            (
                "layout".to_string(),
                "coords[N, 3] = fine voxel (x, y, z); tsdf[N]; world = origin + voxel_size * coords"
                    .to_string(),
            ),
            ("voxel_size".to_string(), self.voxel_size.to_string()),
            (
                "origin".to_string(),
                format!(
                    "{} {} {}",
                    self.origin[0], self.origin[1], self.origin[2]
                ),
            ),
        ]);
        let bytes = safetensors::serialize(views, Some(meta)).map_err(st)?;
        crate::mesh::ply::write_atomic(path, |w| w.write_all(&bytes))
    }

    /// Reads a file written by [`SparseTsdf::write`].
    pub fn read(path: impl AsRef<Path>) -> Result<SparseTsdf> {
        let path = path.as_ref();
        let name = path.display().to_string();
        let bad = |r: String| Error::invalid(name.clone(), r);
        let bytes = std::fs::read(path).map_err(|source| Error::Io {
            path: name.clone(),
            source,
        })?;
        let st = safetensors::SafeTensors::deserialize(&bytes).map_err(|e| bad(e.to_string()))?;
        let get = |k: &str, dt: safetensors::Dtype| -> Result<(Vec<usize>, Vec<u8>)> {
            let t = st.tensor(k).map_err(|e| bad(format!("`{k}`: {e}")))?;
            if t.dtype() != dt {
                return Err(bad(format!("`{k}` is {:?}, expected {dt:?}", t.dtype())));
            }
            Ok((t.shape().to_vec(), t.data().to_vec()))
        };
        let (cs, c) = get("coords", safetensors::Dtype::I32)?;
        let (ts, t) = get("tsdf", safetensors::Dtype::F32)?;
        let (_, o) = get("origin", safetensors::Dtype::F32)?;
        let (_, v) = get("voxel_size", safetensors::Dtype::F32)?;
        let n = ts.first().copied().unwrap_or(0);
        if cs != [n, 3] || ts.len() != 1 || o.len() != 12 || v.len() != 4 {
            return Err(bad(format!(
                "shapes: coords {cs:?}, tsdf {ts:?}, origin {} B, voxel_size {} B",
                o.len(),
                v.len()
            )));
        }
        let coords: Vec<i32> = bytemuck::pod_collect_to_vec(&c);
        let weight = match st.tensor("weight") {
            Ok(_) => {
                let (ws, w) = get("weight", safetensors::Dtype::F32)?;
                if ws != [n] {
                    return Err(bad(format!("weight shape {ws:?} for {n} voxels")));
                }
                Some(bytemuck::pod_collect_to_vec(&w))
            }
            Err(_) => None,
        };
        let origin: Vec<f32> = bytemuck::pod_collect_to_vec(&o);
        let vs: Vec<f32> = bytemuck::pod_collect_to_vec(&v);
        Ok(SparseTsdf {
            coords: coords.chunks_exact(3).map(|c| [c[0], c[1], c[2]]).collect(),
            tsdf: bytemuck::pod_collect_to_vec(&t),
            weight,
            origin: [origin[0], origin[1], origin[2]],
            voxel_size: vs[0],
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn round_trip() -> std::result::Result<(), Box<dyn std::error::Error>> {
        let tmp = tempfile::tempdir()?;
        let dir = tmp.path();
        let mut t = SparseTsdf {
            coords: vec![[0, 1, 2], [3, 4, 5], [-1, 7, 9]],
            tsdf: vec![0.5, -1.05, 0.0],
            weight: None,
            origin: [-1.5, 0.25, 3.0],
            voxel_size: 0.04,
        };
        let p = dir.join("a.safetensors");
        t.write(&p)?;
        assert_eq!(SparseTsdf::read(&p)?, t);
        // plain safetensors readers see the documented layout
        let bytes = std::fs::read(&p)?;
        let (_, meta) = safetensors::SafeTensors::read_metadata(&bytes)?;
        let meta = meta.metadata().clone().ok_or("no metadata")?;
        assert_eq!(meta["format"], FORMAT);
        assert_eq!(meta["voxel_size"], "0.04");
        let st = safetensors::SafeTensors::deserialize(&bytes)?;
        let c = st.tensor("coords")?;
        assert_eq!(
            (c.dtype(), c.shape()),
            (safetensors::Dtype::I32, &[3, 3][..])
        );
        let c: Vec<i32> = bytemuck::pod_collect_to_vec(c.data());
        assert_eq!(c, [0, 1, 2, 3, 4, 5, -1, 7, 9]);
        let v = st.tensor("tsdf")?;
        assert_eq!((v.dtype(), v.shape()), (safetensors::Dtype::F32, &[3][..]));
        assert!(st.tensor("weight").is_err());
        t.weight = Some(vec![1.0, 2.0, 3.0]);
        t.write(&p)?;
        assert_eq!(SparseTsdf::read(&p)?, t);
        let empty = SparseTsdf {
            voxel_size: 0.04,
            ..Default::default()
        };
        empty.write(&p)?;
        assert_eq!(SparseTsdf::read(&p)?, empty);
        t.tsdf.pop();
        assert!(t.write(dir.join("b.safetensors")).is_err());
        assert!(!dir.join("b.safetensors").exists());
        // no temporary files left behind
        assert_eq!(std::fs::read_dir(dir)?.count(), 1);
        Ok(())
    }
}
