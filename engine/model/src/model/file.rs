//! The model file (`.cvrm`): a safetensors file with cvrecon metadata, and its host-side reader.

use std::collections::{BTreeMap, HashMap};
use std::path::Path;

use half::f16;
use safetensors::{Dtype, SafeTensors};

use super::config::{ModelConfig, StorageDtype};
use super::layers::{expected_tensors, TensorKind, TensorSpec};
use super::ModelError;

/// Metadata key holding the format version.
pub const FORMAT_KEY: &str = "format";
/// The format version this build reads and writes.
pub const FORMAT_VERSION: &str = "cvrecon-model/1";
/// Metadata key holding the JSON [`ModelConfig`].
pub const CONFIG_KEY: &str = "config";
/// Conventional file extension of a model file.
pub const FILE_EXTENSION: &str = "cvrm";

/// One tensor on the host, as f32 whatever the stored dtype.
#[derive(Clone, Debug, PartialEq)]
pub struct HostTensor {
    /// Stored shape (see [`TensorKind`] for the layout).
    pub shape: Vec<usize>,
    /// Row-major values.
    pub data: Vec<f32>,
    /// Role and original dimensions.
    pub kind: TensorKind,
}

impl HostTensor {
    /// Number of elements.
    pub fn numel(&self) -> usize {
        self.data.len()
    }
}

/// A validated model: config plus every tensor of [`expected_tensors`], in host memory.
#[derive(Clone, Debug, PartialEq)]
pub struct HostModel {
    config: ModelConfig,
    tensors: BTreeMap<String, HostTensor>,
}

impl HostModel {
    /// Builds a model from parts, checking the config and every tensor against the layer table.
    pub fn new(
        config: ModelConfig,
        tensors: BTreeMap<String, HostTensor>,
    ) -> Result<Self, ModelError> {
        config.validate()?;
        let expected = expected_tensors(&config);
        for spec in &expected {
            let tensor = tensors
                .get(&spec.name)
                .ok_or_else(|| ModelError::MissingTensor {
                    name: spec.name.clone(),
                })?;
            check_shape(spec, &tensor.shape)?;
            if tensor.kind != spec.kind {
                return Err(ModelError::KindMismatch {
                    name: spec.name.clone(),
                    expected: format!("{:?}", spec.kind),
                    found: format!("{:?}", tensor.kind),
                });
            }
            if tensor.data.len() != spec.numel() {
                return Err(ModelError::DataLength {
                    name: spec.name.clone(),
                    len: tensor.data.len(),
                    shape: spec.shape.clone(),
                });
            }
        }
        if tensors.len() != expected.len() {
            let known: std::collections::HashSet<&str> =
                expected.iter().map(|s| s.name.as_str()).collect();
            if let Some(extra) = tensors.keys().find(|n| !known.contains(n.as_str())) {
                return Err(ModelError::UnexpectedTensor {
                    name: extra.clone(),
                });
            }
        }
        Ok(HostModel { config, tensors })
    }

    /// Reads and validates a model file.
    pub fn load(path: impl AsRef<Path>) -> Result<Self, ModelError> {
        let path = path.as_ref();
        let bytes = std::fs::read(path).map_err(|source| ModelError::Io {
            path: path.to_path_buf(),
            source,
        })?;
        Self::from_bytes(&bytes)
    }

    /// Parses and validates the bytes of a model file.
    pub fn from_bytes(bytes: &[u8]) -> Result<Self, ModelError> {
        let not_model = |e: safetensors::SafeTensorError| ModelError::NotAModelFile {
            reason: e.to_string(),
        };
        let (_, header) = SafeTensors::read_metadata(bytes).map_err(not_model)?;
        let meta = header
            .metadata()
            .as_ref()
            .ok_or_else(|| ModelError::NotAModelFile {
                reason: "the safetensors header has no __metadata__".into(),
            })?;
        let config = parse_metadata(meta)?;
        let file = SafeTensors::deserialize(bytes).map_err(not_model)?;
        let expected = expected_tensors(&config);
        let specs: HashMap<&str, &TensorSpec> =
            expected.iter().map(|s| (s.name.as_str(), s)).collect();
        let mut tensors = BTreeMap::new();
        for (name, view) in file.iter() {
            let spec = specs
                .get(name)
                .ok_or_else(|| ModelError::UnexpectedTensor { name: name.into() })?;
            check_shape(spec, view.shape())?;
            let data = decode(name, config.dtype, view.dtype(), view.data())?;
            let tensor = HostTensor {
                shape: view.shape().to_vec(),
                data,
                kind: spec.kind,
            };
            tensors.insert(name.to_string(), tensor);
        }
        Self::new(config, tensors)
    }

    /// Serializes the model to the bytes of a model file, rounding to the config's dtype.
    pub fn to_bytes(&self) -> Result<Vec<u8>, ModelError> {
        let dtype = self.config.dtype;
        let encoded: Vec<(&str, Vec<usize>, Vec<u8>)> = self
            .tensors
            .iter()
            .map(|(name, t)| (name.as_str(), t.shape.clone(), encode(dtype, &t.data)))
            .collect();
        let st_dtype = match dtype {
            StorageDtype::F16 => Dtype::F16,
            StorageDtype::F32 => Dtype::F32,
        };
        let serialize_err = |e: safetensors::SafeTensorError| ModelError::Serialize {
            reason: e.to_string(),
        };
        let views = encoded
            .iter()
            .map(|(name, shape, data)| {
                safetensors::tensor::TensorView::new(st_dtype, shape.clone(), data)
                    .map(|view| (*name, view))
            })
            .collect::<Result<Vec<_>, _>>()
            .map_err(serialize_err)?;
        let config = serde_json::to_string(&self.config).map_err(|e| ModelError::Serialize {
            reason: e.to_string(),
        })?;
        let metadata = HashMap::from([
            (FORMAT_KEY.to_string(), FORMAT_VERSION.to_string()),
            (CONFIG_KEY.to_string(), config),
        ]);
        safetensors::serialize(views, Some(metadata)).map_err(serialize_err)
    }

    /// The network's hyper-parameters.
    pub fn config(&self) -> &ModelConfig {
        &self.config
    }

    /// The dtype the float tensors are stored in.
    pub fn dtype(&self) -> StorageDtype {
        self.config.dtype
    }

    /// All tensors, by name.
    pub fn tensors(&self) -> &BTreeMap<String, HostTensor> {
        &self.tensors
    }

    /// The tensor `name`, if present.
    pub fn tensor(&self, name: &str) -> Option<&HostTensor> {
        self.tensors.get(name)
    }

    /// The tensor `name`, which must have shape `shape`.
    pub fn get(&self, name: &str, shape: &[usize]) -> Result<&HostTensor, ModelError> {
        let tensor = self
            .tensors
            .get(name)
            .ok_or_else(|| ModelError::MissingTensor { name: name.into() })?;
        if tensor.shape != shape {
            return Err(ModelError::ShapeMismatch {
                name: name.into(),
                expected: shape.to_vec(),
                found: tensor.shape.clone(),
            });
        }
        Ok(tensor)
    }

    /// A path builder rooted at `prefix`, in the style of candle's `VarBuilder::pp`.
    pub fn pp(&self, prefix: impl AsRef<str>) -> ModelPath<'_> {
        ModelPath {
            model: self,
            prefix: prefix.as_ref().to_string(),
        }
    }

    /// Total stored elements (folded biases and BN scale/shift included).
    pub fn parameter_count(&self) -> usize {
        self.tensors.values().map(HostTensor::numel).sum()
    }
}

/// A prefix into a [`HostModel`]'s tensor names: `model.pp("cnns3d").pp("coarse").get("stem.0.kernel", ..)`.
#[derive(Clone, Debug)]
pub struct ModelPath<'a> {
    model: &'a HostModel,
    prefix: String,
}

impl<'a> ModelPath<'a> {
    /// A sub-path `<prefix>.<name>`.
    pub fn pp(&self, name: impl std::fmt::Display) -> ModelPath<'a> {
        ModelPath {
            model: self.model,
            prefix: self.path(name),
        }
    }

    /// The full name of `name` under this prefix.
    pub fn path(&self, name: impl std::fmt::Display) -> String {
        if self.prefix.is_empty() {
            name.to_string()
        } else {
            format!("{}.{name}", self.prefix)
        }
    }

    /// The tensor `<prefix>.<name>`, which must have shape `shape`.
    pub fn get(
        &self,
        name: impl std::fmt::Display,
        shape: &[usize],
    ) -> Result<&'a HostTensor, ModelError> {
        self.model.get(&self.path(name), shape)
    }

    /// The prefix of this path.
    pub fn prefix(&self) -> &str {
        &self.prefix
    }
}

/// Whether `bytes` look like a model file of any version: a safetensors header whose
/// `__metadata__` has a [`FORMAT_KEY`]. [`HostModel::from_bytes`] says whether it can be read.
pub fn is_model_file(bytes: &[u8]) -> bool {
    SafeTensors::read_metadata(bytes).is_ok_and(|(_, header)| {
        header
            .metadata()
            .as_ref()
            .is_some_and(|m| m.contains_key(FORMAT_KEY))
    })
}

/// Reads the format version and config out of the safetensors `__metadata__`.
fn parse_metadata(meta: &HashMap<String, String>) -> Result<ModelConfig, ModelError> {
    let format = meta
        .get(FORMAT_KEY)
        .ok_or_else(|| ModelError::NotAModelFile {
            reason: format!("no {FORMAT_KEY:?} metadata key"),
        })?;
    if format != FORMAT_VERSION {
        return Err(ModelError::UnsupportedVersion {
            found: format.clone(),
            supported: FORMAT_VERSION,
        });
    }
    let config = meta
        .get(CONFIG_KEY)
        .ok_or_else(|| ModelError::NotAModelFile {
            reason: format!("no {CONFIG_KEY:?} metadata key"),
        })?;
    let config: ModelConfig =
        serde_json::from_str(config).map_err(|e| ModelError::ConfigSyntax {
            reason: e.to_string(),
        })?;
    config.validate()?;
    Ok(config)
}

fn check_shape(spec: &TensorSpec, found: &[usize]) -> Result<(), ModelError> {
    if spec.shape != found {
        return Err(ModelError::ShapeMismatch {
            name: spec.name.clone(),
            expected: spec.shape.clone(),
            found: found.to_vec(),
        });
    }
    Ok(())
}

/// Stored little-endian bytes → f32, checking the dtype against the config.
fn decode(
    name: &str,
    want: StorageDtype,
    found: Dtype,
    bytes: &[u8],
) -> Result<Vec<f32>, ModelError> {
    match (want, found) {
        (StorageDtype::F16, Dtype::F16) => Ok(bytes
            .chunks_exact(2)
            .map(|b| f16::from_le_bytes([b[0], b[1]]).to_f32())
            .collect()),
        (StorageDtype::F32, Dtype::F32) => Ok(bytes
            .chunks_exact(4)
            .map(|b| f32::from_le_bytes([b[0], b[1], b[2], b[3]]))
            .collect()),
        _ => Err(ModelError::DType {
            name: name.into(),
            expected: want.name().into(),
            found: format!("{found:?}").to_lowercase(),
        }),
    }
}

/// f32 → little-endian bytes of `dtype` (round to nearest even for f16).
fn encode(dtype: StorageDtype, data: &[f32]) -> Vec<u8> {
    match dtype {
        StorageDtype::F16 => data
            .iter()
            .flat_map(|v| f16::from_f32(*v).to_le_bytes())
            .collect(),
        StorageDtype::F32 => data.iter().flat_map(|v| v.to_le_bytes()).collect(),
    }
}
