//! Reading a state dict out of a Lightning checkpoint, a `torch.save` state dict or a
//! safetensors file.
//!
//! * **torch zip** (`.ckpt`, `.pth`; docs/design.md §8.1): a zip with one top-level folder holding
//!   `data.pkl`, `data/<key>` storages and optionally `byteorder`. `data.pkl` is read with the
//!   non-executing [`crate::pickle`] reader. If the root dict has a `state_dict` key (Lightning)
//!   that is the state dict, otherwise the root itself is. Everything else (optimizer state,
//!   callbacks, loops, ...) is never looked at, except `hyper_parameters` (`attn_heads`,
//!   `attn_layers`, `num_depth_bins`, `cv_channels`, directly or under `config`).
//! * **safetensors**: every tensor is a state-dict entry.
//!
//! Legacy (pre-1.6, non-zip) torch files are refused. The `cvrecon.` key prefix is optional and
//! removed. Float storages (f64/f32/f16/bf16) are read as f32, integer and bool storages as i64.

use std::collections::{BTreeMap, HashMap};
use std::io::{Cursor, Read};
use std::path::{Path, PathBuf};

use safetensors::{Dtype, SafeTensors};
use serde::Serialize;
use zip::ZipArchive;

use crate::pickle::{Id, Pickle, Value};
use crate::ConvertError;

/// The optional key prefix of the authors' Lightning wrapper.
pub const KEY_PREFIX: &str = "cvrecon.";

/// Element type of a state-dict entry as stored in the source file.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize)]
#[serde(rename_all = "lowercase")]
pub enum SourceDtype {
    F64,
    F32,
    F16,
    BF16,
    I64,
    I32,
    I16,
    I8,
    U8,
    Bool,
}

impl SourceDtype {
    /// Bytes per element.
    pub fn size(self) -> usize {
        match self {
            SourceDtype::F64 | SourceDtype::I64 => 8,
            SourceDtype::F32 | SourceDtype::I32 => 4,
            SourceDtype::F16 | SourceDtype::BF16 | SourceDtype::I16 => 2,
            SourceDtype::I8 | SourceDtype::U8 | SourceDtype::Bool => 1,
        }
    }

    /// Whether the values are floating point.
    pub fn is_float(self) -> bool {
        matches!(
            self,
            SourceDtype::F64 | SourceDtype::F32 | SourceDtype::F16 | SourceDtype::BF16
        )
    }

    /// Lower-case name (`f32`, `i64`, ...).
    pub fn name(self) -> &'static str {
        match self {
            SourceDtype::F64 => "f64",
            SourceDtype::F32 => "f32",
            SourceDtype::F16 => "f16",
            SourceDtype::BF16 => "bf16",
            SourceDtype::I64 => "i64",
            SourceDtype::I32 => "i32",
            SourceDtype::I16 => "i16",
            SourceDtype::I8 => "i8",
            SourceDtype::U8 => "u8",
            SourceDtype::Bool => "bool",
        }
    }

    /// The dtype of a torch legacy storage class (`FloatStorage`, ...).
    fn from_storage_class(class: &str) -> Option<Self> {
        Some(match class {
            "DoubleStorage" => SourceDtype::F64,
            "FloatStorage" => SourceDtype::F32,
            "HalfStorage" => SourceDtype::F16,
            "BFloat16Storage" => SourceDtype::BF16,
            "LongStorage" => SourceDtype::I64,
            "IntStorage" => SourceDtype::I32,
            "ShortStorage" => SourceDtype::I16,
            "CharStorage" => SourceDtype::I8,
            "ByteStorage" => SourceDtype::U8,
            "BoolStorage" => SourceDtype::Bool,
            _ => return None,
        })
    }

    fn from_safetensors(dtype: Dtype) -> Option<Self> {
        Some(match dtype {
            Dtype::F64 => SourceDtype::F64,
            Dtype::F32 => SourceDtype::F32,
            Dtype::F16 => SourceDtype::F16,
            Dtype::BF16 => SourceDtype::BF16,
            Dtype::I64 => SourceDtype::I64,
            Dtype::I32 => SourceDtype::I32,
            Dtype::I16 => SourceDtype::I16,
            Dtype::I8 => SourceDtype::I8,
            Dtype::U8 => SourceDtype::U8,
            Dtype::BOOL => SourceDtype::Bool,
            _ => return None,
        })
    }

    /// Decodes one little-endian element.
    /// Decodes one little-endian element (missing trailing bytes read as zero).
    fn decode(self, b: &[u8]) -> Element {
        let mut a = [0u8; 8];
        for (dst, src) in a.iter_mut().zip(b.iter().take(self.size())) {
            *dst = *src;
        }
        let [a0, a1, a2, a3, ..] = a;
        let (two, four) = ([a0, a1], [a0, a1, a2, a3]);
        match self {
            SourceDtype::F64 => Element::Float(f64::from_le_bytes(a) as f32),
            SourceDtype::F32 => Element::Float(f32::from_le_bytes(four)),
            SourceDtype::F16 => Element::Float(half::f16::from_le_bytes(two).to_f32()),
            SourceDtype::BF16 => Element::Float(half::bf16::from_le_bytes(two).to_f32()),
            SourceDtype::I64 => Element::Int(i64::from_le_bytes(a)),
            SourceDtype::I32 => Element::Int(i64::from(i32::from_le_bytes(four))),
            SourceDtype::I16 => Element::Int(i64::from(i16::from_le_bytes(two))),
            SourceDtype::I8 => Element::Int(i64::from(i8::from_le_bytes([a0]))),
            SourceDtype::U8 | SourceDtype::Bool => Element::Int(i64::from(a0)),
        }
    }
}

enum Element {
    Float(f32),
    Int(i64),
}

/// Values of a state-dict entry, row-major.
#[derive(Clone, Debug, PartialEq)]
pub enum TensorData {
    /// Any float dtype, as f32.
    Float(Vec<f32>),
    /// Any integer or bool dtype, as i64.
    Int(Vec<i64>),
}

/// One state-dict entry.
#[derive(Clone, Debug, PartialEq)]
pub struct SourceTensor {
    /// Element type in the source file.
    pub dtype: SourceDtype,
    /// Shape.
    pub shape: Vec<usize>,
    /// Values.
    pub data: TensorData,
}

impl SourceTensor {
    /// Number of elements.
    pub fn numel(&self) -> usize {
        self.shape.iter().product()
    }

    fn from_elements(
        dtype: SourceDtype,
        shape: Vec<usize>,
        elements: impl Iterator<Item = Element>,
    ) -> Self {
        let data = if dtype.is_float() {
            TensorData::Float(
                elements
                    .map(|e| match e {
                        Element::Float(v) => v,
                        Element::Int(v) => v as f32,
                    })
                    .collect(),
            )
        } else {
            TensorData::Int(
                elements
                    .map(|e| match e {
                        Element::Int(v) => v,
                        Element::Float(v) => v as i64,
                    })
                    .collect(),
            )
        };
        SourceTensor { dtype, shape, data }
    }
}

/// The container a state dict came from.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize)]
#[serde(rename_all = "snake_case")]
pub enum SourceFormat {
    /// A PyTorch Lightning `.ckpt` (torch zip with a `state_dict` key).
    LightningCheckpoint,
    /// A `torch.save`d state dict (torch zip).
    TorchStateDict,
    /// A safetensors state dict.
    Safetensors,
}

impl SourceFormat {
    /// Human-readable name.
    pub fn describe(self) -> &'static str {
        match self {
            SourceFormat::LightningCheckpoint => "PyTorch Lightning checkpoint",
            SourceFormat::TorchStateDict => "torch state dict",
            SourceFormat::Safetensors => "safetensors state dict",
        }
    }
}

/// Hyper-parameters recorded in a Lightning checkpoint, where present.
#[derive(Clone, Debug, Default, PartialEq, Eq, Serialize)]
pub struct HyperParams {
    pub attn_heads: Option<usize>,
    pub attn_layers: Option<usize>,
    /// `num_depth_bins` (D).
    pub depth_planes: Option<usize>,
    /// `cv_channels` (C).
    pub cv_channels: Option<usize>,
}

/// A state dict read from a file.
#[derive(Clone, Debug)]
pub struct Checkpoint {
    /// The file it was read from.
    pub path: PathBuf,
    /// Its container format.
    pub format: SourceFormat,
    /// Entries by name, without the `cvrecon.` prefix.
    pub entries: BTreeMap<String, SourceTensor>,
    /// How many entry names carried the `cvrecon.` prefix.
    pub prefixed: usize,
    /// Recorded hyper-parameters.
    pub hyper: HyperParams,
    /// File size in bytes.
    pub file_size: u64,
    /// Lower-case hex SHA-256 of the file.
    pub sha256: String,
}

pub use cvrecon_model::model::sha256_hex;

/// Reads a whole file.
pub fn read_file(path: &Path) -> Result<Vec<u8>, ConvertError> {
    std::fs::read(path).map_err(|source| ConvertError::Io {
        path: path.to_path_buf(),
        source,
    })
}

/// What the first bytes of a file say it is.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Sniffed {
    Zip,
    Safetensors,
    LegacyTorch,
    Unknown,
}

/// Classifies a file by its first bytes.
pub fn sniff(bytes: &[u8]) -> Sniffed {
    if bytes.starts_with(b"PK\x03\x04") || bytes.starts_with(b"PK\x05\x06") {
        return Sniffed::Zip;
    }
    if let Some(head) = bytes.get(..8) {
        let mut n = [0u8; 8];
        n.copy_from_slice(head);
        let n = u64::from_le_bytes(n);
        if n >= 2 && bytes.get(8) == Some(&b'{') {
            return Sniffed::Safetensors;
        }
    }
    if bytes.first() == Some(&0x80) {
        return Sniffed::LegacyTorch;
    }
    Sniffed::Unknown
}

impl Checkpoint {
    /// Reads the state dict of the file at `path`.
    pub fn open(path: impl AsRef<Path>) -> Result<Self, ConvertError> {
        let path = path.as_ref();
        let bytes = read_file(path)?;
        Self::from_bytes(path, &bytes)
    }

    /// Reads a state dict from the bytes of a file (`path` names it in errors).
    pub fn from_bytes(path: &Path, bytes: &[u8]) -> Result<Self, ConvertError> {
        let not_ckpt = |reason: &str| ConvertError::NotACheckpoint {
            path: path.to_path_buf(),
            reason: reason.into(),
        };
        let (format, raw, hyper) = match sniff(bytes) {
            Sniffed::Zip => read_torch_zip(path, bytes)?,
            Sniffed::Safetensors => read_safetensors(path, bytes)?,
            Sniffed::LegacyTorch => {
                return Err(not_ckpt(
                    "legacy (pre-1.6, non-zip) torch serialization is not supported; re-save it with a current torch.save",
                ))
            }
            Sniffed::Unknown if bytes.is_empty() => return Err(not_ckpt("the file is empty")),
            Sniffed::Unknown => {
                return Err(not_ckpt(
                    "neither a torch zip archive nor a safetensors file",
                ))
            }
        };
        let mut entries = BTreeMap::new();
        let mut prefixed = 0;
        for (name, tensor) in raw {
            let short = match name.strip_prefix(KEY_PREFIX) {
                Some(short) => {
                    prefixed += 1;
                    short.to_string()
                }
                None => name,
            };
            if entries.contains_key(&short) {
                return Err(ConvertError::DuplicateEntry { name: short });
            }
            entries.insert(short, tensor);
        }
        if entries.is_empty() {
            return Err(not_ckpt("the state dict is empty"));
        }
        Ok(Checkpoint {
            path: path.to_path_buf(),
            format,
            entries,
            prefixed,
            hyper,
            file_size: bytes.len() as u64,
            sha256: sha256_hex(bytes),
        })
    }

    /// The entry `name` (without prefix).
    pub fn entry(&self, name: &str) -> Result<&SourceTensor, ConvertError> {
        self.entries
            .get(name)
            .ok_or_else(|| ConvertError::MissingTensor { name: name.into() })
    }

    /// The shape of entry `name`.
    pub fn shape(&self, name: &str) -> Result<&[usize], ConvertError> {
        Ok(&self.entry(name)?.shape)
    }

    /// The values of float entry `name`.
    pub fn floats(&self, name: &str) -> Result<&[f32], ConvertError> {
        let t = self.entry(name)?;
        match &t.data {
            TensorData::Float(v) => Ok(v),
            TensorData::Int(_) => Err(ConvertError::DType {
                name: name.into(),
                expected: "a float tensor",
                found: t.dtype.name().into(),
            }),
        }
    }

    /// The file name (no directory), for provenance.
    pub fn file_name(&self) -> String {
        self.path
            .file_name()
            .map(|n| n.to_string_lossy().into_owned())
            .unwrap_or_default()
    }
}

type RawEntries = Vec<(String, SourceTensor)>;

fn read_safetensors(
    path: &Path,
    bytes: &[u8],
) -> Result<(SourceFormat, RawEntries, HyperParams), ConvertError> {
    let st = SafeTensors::deserialize(bytes).map_err(|e| ConvertError::CorruptArchive {
        path: path.to_path_buf(),
        member: None,
        reason: format!("safetensors: {e}"),
    })?;
    let mut out = Vec::new();
    for (name, view) in st.iter() {
        let dtype =
            SourceDtype::from_safetensors(view.dtype()).ok_or_else(|| ConvertError::DType {
                name: name.into(),
                expected: "a float, integer or bool tensor",
                found: format!("{:?}", view.dtype()),
            })?;
        let size = dtype.size();
        let elements = view.data().chunks_exact(size).map(|b| dtype.decode(b));
        let tensor = SourceTensor::from_elements(dtype, view.shape().to_vec(), elements);
        out.push((name.to_string(), tensor));
    }
    Ok((SourceFormat::Safetensors, out, HyperParams::default()))
}

/// A `_rebuild_tensor_v2(storage, offset, size, stride, ...)` record.
struct TensorRef {
    dtype: SourceDtype,
    key: String,
    storage_numel: usize,
    offset: usize,
    shape: Vec<usize>,
    stride: Vec<usize>,
}

fn read_torch_zip(
    path: &Path,
    bytes: &[u8],
) -> Result<(SourceFormat, RawEntries, HyperParams), ConvertError> {
    let corrupt = |member: Option<&str>, reason: String| ConvertError::CorruptArchive {
        path: path.to_path_buf(),
        member: member.map(str::to_string),
        reason,
    };
    let mut zip = ZipArchive::new(Cursor::new(bytes)).map_err(|e| corrupt(None, e.to_string()))?;
    let names = zip
        .file_names()
        .map(|n| n.map(|n| n.into_owned()))
        .collect::<Result<Vec<String>, _>>()
        .map_err(|e| corrupt(None, e.to_string()))?;
    let pickles: Vec<&String> = names
        .iter()
        .filter(|n| {
            n.strip_suffix("/data.pkl")
                .is_some_and(|dir| !dir.is_empty() && !dir.contains('/'))
        })
        .collect();
    let pkl_name = match pickles.as_slice() {
        [one] => one.as_str(),
        [] => {
            return Err(ConvertError::NotACheckpoint {
                path: path.to_path_buf(),
                reason: "the zip archive has no <folder>/data.pkl (not a torch.save file)".into(),
            })
        }
        _ => {
            return Err(ConvertError::NotACheckpoint {
                path: path.to_path_buf(),
                reason: format!("the zip archive has {} data.pkl files", pickles.len()),
            })
        }
    };
    let folder = pkl_name.trim_end_matches("data.pkl").to_string();
    let mut read_member = |name: &str| -> Result<Vec<u8>, ConvertError> {
        let mut entry = zip
            .by_name(name)
            .map_err(|e| corrupt(Some(name), e.to_string()))?;
        let mut buf = Vec::new();
        entry
            .read_to_end(&mut buf)
            .map_err(|e| corrupt(Some(name), e.to_string()))?;
        Ok(buf)
    };
    let byteorder = format!("{folder}byteorder");
    if names.contains(&byteorder) {
        let order = read_member(&byteorder)?;
        if order.trim_ascii() != b"little" {
            return Err(corrupt(
                Some(&byteorder),
                format!(
                    "byte order {:?} is not supported (little-endian only)",
                    String::from_utf8_lossy(&order)
                ),
            ));
        }
    }
    let pkl = read_member(pkl_name)?;
    let pickle = Pickle::parse(&pkl).map_err(|source| ConvertError::CorruptPickle {
        path: path.to_path_buf(),
        member: pkl_name.to_string(),
        source,
    })?;
    let root = pickle.root();
    let (format, state_dict) = match pickle.get(root, "state_dict") {
        Some(sd) => (SourceFormat::LightningCheckpoint, sd),
        None => (SourceFormat::TorchStateDict, root),
    };
    let items = pickle
        .items(state_dict)
        .ok_or_else(|| ConvertError::NotACheckpoint {
            path: path.to_path_buf(),
            reason:
                "data.pkl holds no state dict (neither a dict nor a dict with a state_dict key)"
                    .into(),
        })?;

    let mut storages: HashMap<String, Vec<u8>> = HashMap::new();
    let mut out = Vec::with_capacity(items.len());
    for &(k, v) in items {
        let name = pickle
            .str(k)
            .ok_or_else(|| ConvertError::NotACheckpoint {
                path: path.to_path_buf(),
                reason: "the state dict has a key that is not a string".into(),
            })?
            .to_string();
        let bad = |reason: String| ConvertError::BadEntry {
            name: name.clone(),
            reason,
        };
        let r = tensor_ref(&pickle, v, 0).map_err(bad)?;
        let member = format!("{folder}data/{}", r.key);
        if !storages.contains_key(&r.key) {
            let data = read_member(&member)?;
            storages.insert(r.key.clone(), data);
        }
        let storage = storages.get(&r.key).map(Vec::as_slice).unwrap_or_default();
        let needed = r.storage_numel.checked_mul(r.dtype.size());
        if needed.is_none_or(|n| n > storage.len()) {
            return Err(corrupt(
                Some(&member),
                format!(
                    "storage of {name} has {} bytes, its record needs {} {} elements",
                    storage.len(),
                    r.storage_numel,
                    r.dtype.name()
                ),
            ));
        }
        let tensor = gather(storage, &r).map_err(bad)?;
        out.push((name, tensor));
    }
    Ok((format, out, hyper_params(&pickle, root)))
}

/// Follows `_rebuild_parameter` / `_rebuild_tensor_v2` to the storage record.
fn tensor_ref(p: &Pickle, id: Id, depth: usize) -> Result<TensorRef, String> {
    let Value::Object { callable, args, .. } = p.value(id) else {
        return Err(format!("not a tensor ({})", describe(p.value(id))));
    };
    let args = p.seq(*args).ok_or("tensor arguments are not a tuple")?;
    match p.global(*callable) {
        Some(("torch._utils", "_rebuild_tensor_v2" | "_rebuild_tensor")) => {}
        Some(("torch._utils", "_rebuild_parameter")) if depth == 0 => {
            let data = args.first().ok_or("empty _rebuild_parameter arguments")?;
            return tensor_ref(p, *data, 1);
        }
        Some((module, name)) => return Err(format!("not a tensor ({module}.{name})")),
        None => return Err("not a tensor".into()),
    }
    let [storage, offset, size, stride, ..] = args else {
        return Err(format!(
            "_rebuild_tensor_v2 has {} arguments, needs 4",
            args.len()
        ));
    };
    let Value::PersistentId(pid) = p.value(*storage) else {
        return Err("tensor storage is not a persistent id".into());
    };
    let pid = p.seq(*pid).ok_or("storage record is not a tuple")?;
    let [tag, class, key, _location, numel, ..] = pid else {
        return Err("storage record has fewer than 5 fields".into());
    };
    if p.str(*tag) != Some("storage") {
        return Err("persistent id is not a ('storage', ...) record".into());
    }
    let (_, class) = p.global(*class).ok_or("storage class is not a global")?;
    let dtype = SourceDtype::from_storage_class(class)
        .ok_or_else(|| format!("unsupported storage class {class}"))?;
    let key = p.str(*key).ok_or("storage key is not a string")?;
    if key.is_empty() || key.contains(['/', '\\']) || key.contains("..") {
        return Err(format!("storage key {key:?} is not a plain name"));
    }
    let index = |id: Id, what: &str| -> Result<usize, String> {
        p.int(id)
            .and_then(|v| usize::try_from(v).ok())
            .ok_or_else(|| format!("{what} is not a non-negative integer"))
    };
    let ints = |id: Id, what: &str| -> Result<Vec<usize>, String> {
        p.seq(id)
            .ok_or_else(|| format!("{what} is not a tuple"))?
            .iter()
            .map(|&i| index(i, what))
            .collect()
    };
    let shape = ints(*size, "size")?;
    let stride = ints(*stride, "stride")?;
    if shape.len() != stride.len() {
        return Err(format!(
            "size has {} dims but stride has {}",
            shape.len(),
            stride.len()
        ));
    }
    Ok(TensorRef {
        dtype,
        key: key.to_string(),
        storage_numel: index(*numel, "storage size")?,
        offset: index(*offset, "storage offset")?,
        shape,
        stride,
    })
}

/// Reads a (possibly strided) view out of its storage bytes.
fn gather(storage: &[u8], r: &TensorRef) -> Result<SourceTensor, String> {
    let numel = r
        .shape
        .iter()
        .try_fold(1usize, |acc, &d| acc.checked_mul(d))
        .ok_or("shape overflows")?;
    if numel > 0 {
        let last = r
            .shape
            .iter()
            .zip(&r.stride)
            .try_fold(r.offset, |acc, (&d, &s)| {
                (d - 1).checked_mul(s).and_then(|x| acc.checked_add(x))
            });
        if last.is_none_or(|l| l >= r.storage_numel) {
            return Err(format!(
                "view (offset {}, size {:?}, stride {:?}) runs past its storage of {} elements",
                r.offset, r.shape, r.stride, r.storage_numel
            ));
        }
        if numel > r.storage_numel {
            return Err("view has more elements than its storage".into());
        }
    }
    let size = r.dtype.size();
    // In bounds: every index is < storage_numel, and storage_numel·size ≤ storage.len().
    let element = |i: usize| r.dtype.decode(storage.get(i * size..).unwrap_or_default());
    let contiguous = {
        let mut expect = 1;
        r.shape.iter().zip(&r.stride).rev().all(|(&d, &s)| {
            let ok = d == 1 || s == expect;
            expect *= d;
            ok
        })
    };
    let tensor = if contiguous {
        SourceTensor::from_elements(
            r.dtype,
            r.shape.clone(),
            (r.offset..r.offset + numel).map(element),
        )
    } else {
        let mut index = vec![0usize; r.shape.len()];
        let offsets = (0..numel).map(|_| {
            let at = r.offset
                + index
                    .iter()
                    .zip(&r.stride)
                    .map(|(i, s)| i * s)
                    .sum::<usize>();
            for axis in (0..index.len()).rev() {
                index[axis] += 1;
                if index[axis] < r.shape[axis] {
                    break;
                }
                index[axis] = 0;
            }
            at
        });
        SourceTensor::from_elements(r.dtype, r.shape.clone(), offsets.map(element))
    };
    Ok(tensor)
}

fn describe(v: &Value) -> &'static str {
    match v {
        Value::None => "None",
        Value::Bool(_) => "a bool",
        Value::Int(_) | Value::BigInt(_) => "an int",
        Value::Float(_) => "a float",
        Value::Str(_) => "a string",
        Value::Bytes(_) => "bytes",
        Value::Tuple(_) => "a tuple",
        Value::List(_) => "a list",
        Value::Dict(_) => "a dict",
        Value::Set(_) => "a set",
        Value::Global { .. } => "a global",
        Value::Object { .. } => "an object",
        Value::PersistentId(_) => "a persistent id",
    }
}

/// `hyper_parameters` of a Lightning checkpoint (keys directly in it or under `config`).
fn hyper_params(p: &Pickle, root: Id) -> HyperParams {
    let Some(h) = p.get(root, "hyper_parameters") else {
        return HyperParams::default();
    };
    let config = p.get(h, "config");
    let lookup = |key: &str| {
        p.get(h, key)
            .or_else(|| config.and_then(|c| p.get(c, key)))
            .and_then(|id| p.int(id))
            .and_then(|v| usize::try_from(v).ok())
    };
    HyperParams {
        attn_heads: lookup("attn_heads"),
        attn_layers: lookup("attn_layers"),
        depth_planes: lookup("num_depth_bins"),
        cv_channels: lookup("cv_channels"),
    }
}
