//! Shared helpers of the converter tests: fixture lookup, synthetic state dicts and writers for
//! the two input container formats (safetensors, torch zip with a hand-written pickle).

#![allow(dead_code)]

use std::collections::BTreeMap;
use std::io::{Cursor, Read, Write};
use std::path::{Path, PathBuf};

use cvrecon_model::model::{Derived, DerivedValues, ModelConfig, Provenance, StorageDtype};
use cvrecon_tools::plan::{plan, Disposition, ElementClass};
use cvrecon_tools::{SourceDtype, SourceTensor, TensorData};
use rand::rngs::StdRng;
use rand::{Rng, SeedableRng};

/// The shared folder: `$CVRECON_SHARED`, else `../shared` relative to the repo root.
pub fn shared_dir() -> PathBuf {
    match std::env::var_os("CVRECON_SHARED") {
        Some(dir) => PathBuf::from(dir),
        None => Path::new(env!("CARGO_MANIFEST_DIR")).join("../../shared"),
    }
}

/// `fixtures/case-a/model.ckpt`, or `None` (with a message) when the shared folder is absent.
pub fn case_a_ckpt() -> Option<PathBuf> {
    let path = shared_dir().join("fixtures/case-a/model.ckpt");
    if path.is_file() {
        Some(path)
    } else {
        // Straight to the stderr handle, so the harness's output capture does not hide it.
        let _ = writeln!(
            std::io::stderr(),
            "SKIPPED: {} not found (set CVRECON_SHARED to the shared folder)",
            path.display()
        );
        None
    }
}

/// Unwraps the case-a checkpoint path or returns from the test.
#[macro_export]
macro_rules! require_case_a {
    () => {
        match common::case_a_ckpt() {
            Some(path) => path,
            None => return,
        }
    };
}

/// A config with the released architecture and the given D and C.
pub fn config(d: usize, c: usize) -> ModelConfig {
    let provenance = Provenance {
        source_file: "synthetic".into(),
        source_sha256: "0".repeat(64),
        converter: "test".into(),
    };
    ModelConfig::released(d, c, StorageDtype::F16, provenance)
}

pub fn float(shape: Vec<usize>, data: Vec<f32>) -> SourceTensor {
    SourceTensor {
        dtype: SourceDtype::F32,
        shape,
        data: TensorData::Float(data),
    }
}

/// A complete state dict for `config` (names without prefix): seeded random weights, positive
/// running variances, derived buffers from their formulas.
pub fn synthetic_state_dict(config: &ModelConfig, seed: u64) -> BTreeMap<String, SourceTensor> {
    let mut rng = StdRng::seed_from_u64(seed);
    let mut out = BTreeMap::new();
    for e in plan(config) {
        let n = e.numel();
        let tensor = if e.disposition == Disposition::Derived {
            let d = Derived::ALL
                .into_iter()
                .find(|d| d.name() == e.name)
                .expect("derived entry");
            match d.values(config) {
                DerivedValues::Int(v) => SourceTensor {
                    dtype: SourceDtype::I32,
                    shape: e.shape,
                    data: TensorData::Int(v),
                },
                DerivedValues::Float(v) => float(e.shape, v),
            }
        } else if e.element == ElementClass::Int {
            SourceTensor {
                dtype: SourceDtype::I64,
                shape: e.shape,
                data: TensorData::Int(vec![1; n]),
            }
        } else {
            let range = if e.name.ends_with("running_var") {
                0.5..2.0
            } else {
                -0.5..0.5
            };
            float(
                e.shape,
                (0..n).map(|_| rng.random_range(range.clone())).collect(),
            )
        };
        out.insert(e.name, tensor);
    }
    out
}

fn le_bytes(t: &SourceTensor) -> Vec<u8> {
    match (&t.data, t.dtype) {
        (TensorData::Float(v), SourceDtype::F32) => {
            v.iter().flat_map(|x| x.to_le_bytes()).collect()
        }
        (TensorData::Int(v), SourceDtype::I64) => v.iter().flat_map(|x| x.to_le_bytes()).collect(),
        (TensorData::Int(v), SourceDtype::I32) => {
            v.iter().flat_map(|x| (*x as i32).to_le_bytes()).collect()
        }
        (_, d) => panic!("test writer does not encode {d:?}"),
    }
}

/// A safetensors state dict with `prefix` before every key.
pub fn safetensors_bytes(entries: &BTreeMap<String, SourceTensor>, prefix: &str) -> Vec<u8> {
    use safetensors::tensor::TensorView;
    use safetensors::Dtype;
    let data: Vec<(String, &SourceTensor, Vec<u8>)> = entries
        .iter()
        .map(|(k, t)| (format!("{prefix}{k}"), t, le_bytes(t)))
        .collect();
    let views: Vec<(String, TensorView<'_>)> = data
        .iter()
        .map(|(k, t, b)| {
            let dtype = match t.dtype {
                SourceDtype::F32 => Dtype::F32,
                SourceDtype::I64 => Dtype::I64,
                SourceDtype::I32 => Dtype::I32,
                d => panic!("unexpected {d:?}"),
            };
            (
                k.clone(),
                TensorView::new(dtype, t.shape.clone(), b).expect("view"),
            )
        })
        .collect();
    safetensors::serialize(views, None).expect("serialize")
}

/// Minimal protocol-2 pickle writer for `torch.save`-style archives.
pub struct PickleWriter(pub Vec<u8>);

impl PickleWriter {
    pub fn new() -> Self {
        PickleWriter(vec![0x80, 2])
    }
    pub fn op(&mut self, op: u8) -> &mut Self {
        self.0.push(op);
        self
    }
    pub fn str(&mut self, s: &str) -> &mut Self {
        self.0.push(b'X');
        self.0.extend((s.len() as u32).to_le_bytes());
        self.0.extend(s.as_bytes());
        self
    }
    pub fn int(&mut self, v: i32) -> &mut Self {
        self.0.push(b'J');
        self.0.extend(v.to_le_bytes());
        self
    }
    pub fn global(&mut self, module: &str, name: &str) -> &mut Self {
        self.0.push(b'c');
        self.0.extend(format!("{module}\n{name}\n").as_bytes());
        self
    }
    pub fn int_tuple(&mut self, v: &[usize]) -> &mut Self {
        self.op(b'(');
        for &x in v {
            self.int(x as i32);
        }
        self.op(b't')
    }
    /// `collections.OrderedDict()` on the stack.
    pub fn ordered_dict(&mut self) -> &mut Self {
        self.global("collections", "OrderedDict").op(b')').op(b'R')
    }
    /// A `_rebuild_tensor_v2` record on the stack.
    pub fn tensor(&mut self, r: &TensorRecord) -> &mut Self {
        self.global("torch._utils", "_rebuild_tensor_v2").op(b'(');
        self.op(b'(')
            .str("storage")
            .global("torch", r.class)
            .str(&r.key)
            .str("cpu")
            .int(r.storage_numel as i32)
            .op(b't')
            .op(b'Q');
        self.int(r.offset as i32)
            .int_tuple(&r.shape)
            .int_tuple(&r.stride)
            .op(0x89)
            .ordered_dict()
            .op(b't')
            .op(b'R')
    }
    pub fn stop(&mut self) -> Vec<u8> {
        self.op(b'.');
        std::mem::take(&mut self.0)
    }
}

/// One tensor of a torch zip: its record and the storage it lives in.
pub struct TensorRecord {
    pub name: String,
    pub class: &'static str,
    pub key: String,
    pub storage_numel: usize,
    pub offset: usize,
    pub shape: Vec<usize>,
    pub stride: Vec<usize>,
}

fn contiguous_stride(shape: &[usize]) -> Vec<usize> {
    let mut stride = vec![1; shape.len()];
    for i in (0..shape.len().saturating_sub(1)).rev() {
        stride[i] = stride[i + 1] * shape[i + 1];
    }
    stride
}

fn storage_class(d: SourceDtype) -> &'static str {
    match d {
        SourceDtype::F32 => "FloatStorage",
        SourceDtype::I64 => "LongStorage",
        SourceDtype::I32 => "IntStorage",
        d => panic!("unexpected {d:?}"),
    }
}

/// Writes a zip with stored members.
pub fn zip_bytes(members: &[(String, Vec<u8>)]) -> Vec<u8> {
    let mut zip = zip::ZipWriter::new(Cursor::new(Vec::new()));
    let options =
        zip::write::SimpleFileOptions::default().compression_method(zip::CompressionMethod::Stored);
    for (name, data) in members {
        zip.start_file(name.as_str(), options).expect("start_file");
        zip.write_all(data).expect("write");
    }
    zip.finish().expect("finish").into_inner()
}

/// Reads every member of a zip, in order.
pub fn zip_members(bytes: &[u8]) -> Vec<(String, Vec<u8>)> {
    let mut zip = zip::ZipArchive::new(Cursor::new(bytes)).expect("zip");
    (0..zip.len())
        .map(|i| {
            let mut f = zip.by_index(i).expect("member");
            let mut data = Vec::new();
            f.read_to_end(&mut data).expect("read");
            (f.name().expect("name").into_owned(), data)
        })
        .collect()
}

/// Options of [`torch_zip_bytes`].
#[derive(Clone, Copy)]
pub struct TorchZip<'a> {
    /// Key prefix (`"cvrecon."` or `""`).
    pub prefix: &'a str,
    /// Wrap in a Lightning-style checkpoint dict (with unknown classes and hyper-parameters).
    pub lightning: Option<usize>,
    /// Store this entry transposed in its storage (a non-contiguous view).
    pub transposed: Option<&'a str>,
}

/// A `torch.save`-style zip of `entries`: one storage per tensor, except that every BN's
/// `weight` and `bias` share one storage (with an offset), and `transposed` is a strided view.
pub fn torch_zip_bytes(entries: &BTreeMap<String, SourceTensor>, opts: TorchZip<'_>) -> Vec<u8> {
    let mut members = Vec::new();
    let mut records = Vec::new();
    let mut shared_bias = BTreeMap::new();
    for (i, (name, t)) in entries.iter().enumerate() {
        let key = i.to_string();
        let mut bytes = le_bytes(t);
        let mut rec = TensorRecord {
            name: format!("{}{name}", opts.prefix),
            class: storage_class(t.dtype),
            key: key.clone(),
            storage_numel: t.numel(),
            offset: 0,
            shape: t.shape.clone(),
            stride: contiguous_stride(&t.shape),
        };
        if Some(name.as_str()) == opts.transposed {
            if let (TensorData::Float(v), [rows, cols]) = (&t.data, t.shape.as_slice()) {
                let (rows, cols) = (*rows, *cols);
                let mut tr = vec![0f32; v.len()];
                for r in 0..rows {
                    for c in 0..cols {
                        tr[c * rows + r] = v[r * cols + c];
                    }
                }
                bytes = tr.iter().flat_map(|x| x.to_le_bytes()).collect();
                rec.stride = vec![1, rows];
            }
        }
        if let Some(bn) = name.strip_suffix(".bias") {
            if entries.contains_key(&format!("{bn}.running_var")) {
                shared_bias.insert(bn.to_string(), (rec, bytes));
                continue;
            }
        }
        records.push(rec);
        members.push((key, bytes));
    }
    // Append each BN bias behind its weight in the weight's storage.
    for (bn, (mut rec, bytes)) in shared_bias {
        let weight = format!("{}{bn}.weight", opts.prefix);
        let Some(pos) = records.iter().position(|r| r.name == weight) else {
            continue;
        };
        let (wkey, wnumel) = (records[pos].key.clone(), records[pos].storage_numel);
        if let Some(m) = members.iter_mut().find(|(k, _)| *k == wkey) {
            m.1.extend(bytes);
        }
        rec.key = wkey.clone();
        rec.offset = wnumel;
        rec.storage_numel += wnumel;
        for r in records.iter_mut().filter(|r| r.key == wkey) {
            r.storage_numel = rec.storage_numel;
        }
        records.push(rec);
    }

    let mut p = PickleWriter::new();
    if let Some(heads) = opts.lightning {
        p.op(b'}').op(b'(');
        p.str("epoch").int(1);
        p.str("pytorch-lightning_version").str("2.4.0");
        // An optimizer-like object of an unknown class, with BUILD state.
        p.str("optimizer_states").op(b']').op(b'(');
        p.global("torch.optim.sgd", "SGD").op(b')').op(b'R');
        p.op(b'}').str("lr").op(b'G').0.extend(0.0f64.to_be_bytes());
        p.op(b's').op(b'b');
        p.op(b'e');
        // hyper_parameters as an AttributeDict built with NEWOBJ + SETITEMS.
        p.str("hyper_parameters");
        p.global("lightning_fabric.utilities.data", "AttributeDict")
            .op(b')')
            .op(0x81);
        p.op(b'(').str("config").op(b'}').op(b'(');
        p.str("attn_heads").int(heads as i32);
        p.op(b'u').op(b'u');
        p.str("state_dict");
    }
    p.ordered_dict().op(b'(');
    for r in &records {
        p.str(&r.name).tensor(r);
    }
    p.op(b'u');
    if opts.lightning.is_some() {
        p.op(b'u');
    }
    let pkl = p.stop();

    let mut zip = vec![
        ("archive/data.pkl".to_string(), pkl),
        ("archive/byteorder".to_string(), b"little".to_vec()),
    ];
    zip.extend(
        members
            .into_iter()
            .map(|(k, b)| (format!("archive/data/{k}"), b)),
    );
    zip.push(("archive/version".to_string(), b"3\n".to_vec()));
    zip_bytes(&zip)
}
