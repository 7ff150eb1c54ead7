//! Reading reference tensors (the fixtures' `golden.safetensors`,
//! `sparse-a.safetensors`) for parity checks, in tests and `cvrecon parity`.

use crate::error::{HostError, HostResult};
use safetensors::{Dtype, SafeTensors};
use std::path::{Path, PathBuf};

/// A safetensors file held in memory.
pub struct Golden {
    path: PathBuf,
    bytes: Vec<u8>,
}

/// A tensor widened to f32 (or kept as integers), with its shape.
#[derive(Clone, Debug)]
pub struct GoldenTensor<T> {
    pub shape: Vec<usize>,
    pub data: Vec<T>,
}

impl Golden {
    pub fn open(path: impl AsRef<Path>) -> HostResult<Golden> {
        let path = path.as_ref().to_path_buf();
        let bytes = std::fs::read(&path).map_err(|source| HostError::Io {
            path: path.display().to_string(),
            source,
        })?;
        SafeTensors::deserialize(&bytes)
            .map_err(|e| HostError::invalid(path.display().to_string(), e.to_string()))?;
        Ok(Golden { path, bytes })
    }

    fn st(&self) -> HostResult<SafeTensors<'_>> {
        SafeTensors::deserialize(&self.bytes)
            .map_err(|e| HostError::invalid(self.path.display().to_string(), e.to_string()))
    }

    /// The named tensor, or an error naming the file and the tensor.
    fn view(&self, name: &str) -> HostResult<safetensors::tensor::TensorView<'_>> {
        self.st()?
            .tensor(name)
            .map_err(|_| self.missing(name, "no such tensor"))
    }

    fn missing(&self, name: &str, reason: &str) -> HostError {
        HostError::invalid(
            format!("{}: `{name}`", self.path.display()),
            reason.to_string(),
        )
    }

    /// Tensor names, sorted.
    pub fn names(&self) -> HostResult<Vec<String>> {
        let mut v: Vec<String> = self
            .st()?
            .names()
            .into_iter()
            .map(|s| s.to_string())
            .collect();
        v.sort();
        Ok(v)
    }

    pub fn has(&self, name: &str) -> bool {
        self.view(name).is_ok()
    }

    /// Metadata value of the file header.
    pub fn metadata(&self, key: &str) -> Option<String> {
        let (_, meta) = SafeTensors::read_metadata(&self.bytes).ok()?;
        meta.metadata().as_ref()?.get(key).cloned()
    }

    /// A float tensor (F32, F16 or F64) as f32.
    pub fn f32(&self, name: &str) -> HostResult<GoldenTensor<f32>> {
        let t = self.view(name)?;
        let b = t.data();
        let data = match t.dtype() {
            Dtype::F32 => bytemuck::pod_collect_to_vec::<u8, f32>(b),
            Dtype::F64 => bytemuck::pod_collect_to_vec::<u8, f64>(b)
                .into_iter()
                .map(|v| v as f32)
                .collect(),
            Dtype::F16 => bytemuck::pod_collect_to_vec::<u8, half::f16>(b)
                .into_iter()
                .map(f32::from)
                .collect(),
            d => return Err(self.missing(name, &format!("dtype {d:?} is not a float type"))),
        };
        Ok(GoldenTensor {
            shape: t.shape().to_vec(),
            data,
        })
    }

    /// A float tensor as f64 (for checksums stored in F64).
    pub fn f64(&self, name: &str) -> HostResult<GoldenTensor<f64>> {
        let t = self.view(name)?;
        let data = match t.dtype() {
            Dtype::F64 => bytemuck::pod_collect_to_vec::<u8, f64>(t.data()),
            Dtype::F32 => bytemuck::pod_collect_to_vec::<u8, f32>(t.data())
                .into_iter()
                .map(f64::from)
                .collect(),
            d => return Err(self.missing(name, &format!("dtype {d:?} is not f32/f64"))),
        };
        Ok(GoldenTensor {
            shape: t.shape().to_vec(),
            data,
        })
    }

    /// An integer tensor (I32, I64, U8) as i64.
    pub fn int(&self, name: &str) -> HostResult<GoldenTensor<i64>> {
        let t = self.view(name)?;
        let b = t.data();
        let data = match t.dtype() {
            Dtype::I32 => bytemuck::pod_collect_to_vec::<u8, i32>(b)
                .into_iter()
                .map(i64::from)
                .collect(),
            Dtype::I64 => bytemuck::pod_collect_to_vec::<u8, i64>(b),
            Dtype::U8 => b.iter().map(|v| i64::from(*v)).collect(),
            d => return Err(self.missing(name, &format!("dtype {d:?} is not an integer type"))),
        };
        Ok(GoldenTensor {
            shape: t.shape().to_vec(),
            data,
        })
    }

    /// Unpacks a `np.packbits(..., bitorder='little')` tensor into `n` booleans.
    pub fn bits(&self, name: &str, n: usize) -> HostResult<Vec<bool>> {
        let packed = self.int(name)?.data;
        if packed.len() * 8 < n {
            return Err(self.missing(name, &format!("holds {} bits, need {n}", packed.len() * 8)));
        }
        Ok((0..n)
            .map(|i| (packed[i / 8] >> (i % 8)) & 1 == 1)
            .collect())
    }
}

/// The shared fixtures folder: `$CVRECON_SHARED`, else `../shared` beside the
/// repository (found from `manifest_dir`, the root package's directory).
pub fn shared_dir(manifest_dir: &Path) -> Option<PathBuf> {
    if let Some(p) = std::env::var_os("CVRECON_SHARED") {
        let p = PathBuf::from(p);
        return p.is_dir().then_some(p);
    }
    let p = manifest_dir.join("..").join("shared");
    p.is_dir().then_some(p)
}
