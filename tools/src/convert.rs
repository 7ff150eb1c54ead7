//! Checkpoint → [`HostModel`]: config inference, validation, layout changes and BN folding.

use std::collections::BTreeMap;
use std::io::Write;
use std::path::Path;

use cvrecon_model::model::{
    layer_tensors, layers, Derived, DerivedValues, HostModel, HostTensor, Layer, LayerOp, Level,
    ModelConfig, Provenance, StorageDtype, BN_EPS, VIEW_ENCODING_CHANNELS,
};

use crate::checkpoint::{Checkpoint, TensorData};
use crate::plan::{plan, Disposition, ElementClass, PlannedEntry, BN_PARAMS};
use crate::ConvertError;

/// Name and version written into [`Provenance::converter`].
pub const CONVERTER: &str = concat!("cvrecon-convert ", env!("CARGO_PKG_VERSION"));

/// Absolute tolerance for derived float buffers (they are exact formulas evaluated in f32).
pub const DERIVED_TOLERANCE: f32 = 1e-6;

/// The result of a conversion: the model and what happened to every state-dict entry.
#[derive(Clone, Debug)]
pub struct Conversion {
    /// The converted, validated model (f32 values, not yet rounded to the storage dtype).
    pub model: HostModel,
    /// Every expected entry that was present, with its fate.
    pub entries: Vec<PlannedEntry>,
}

impl Conversion {
    /// Entry names per disposition.
    pub fn by_disposition(&self) -> BTreeMap<Disposition, Vec<&str>> {
        let mut map: BTreeMap<Disposition, Vec<&str>> = BTreeMap::new();
        for e in &self.entries {
            map.entry(e.disposition).or_default().push(&e.name);
        }
        map
    }
}

/// How a hyper-parameter follows from one dimension d of an entry: `(d − minus) / over`,
/// which must be exact and at least 1.
#[derive(Clone, Copy)]
struct Rel {
    minus: usize,
    over: usize,
}

impl Rel {
    const IS: Rel = Rel { minus: 0, over: 1 };

    fn minus(minus: usize) -> Rel {
        Rel { minus, over: 1 }
    }

    fn over(over: usize) -> Rel {
        Rel { minus: 0, over }
    }
}

/// One reading of a hyper-parameter off a state-dict shape: `rel(shape[axis])`, with the
/// entry required to have rank `rank`.
struct Obs<'a> {
    name: String,
    rank: usize,
    axis: usize,
    rel: Rel,
    ckpt: &'a Checkpoint,
}

impl Obs<'_> {
    fn value(&self, quantity: &'static str) -> Result<usize, ConvertError> {
        let shape = self.ckpt.shape(&self.name)?;
        let fail = |reason: String| ConvertError::Unrecognised {
            quantity,
            name: self.name.clone(),
            shape: shape.to_vec(),
            reason,
        };
        let d = match shape.get(self.axis) {
            Some(&d) if shape.len() == self.rank => d,
            _ => return Err(fail(format!("expected a rank-{} tensor", self.rank))),
        };
        let Rel { minus, over } = self.rel;
        match d.checked_sub(minus) {
            Some(r) if r >= over && over > 0 && r % over == 0 => Ok(r / over),
            _ => Err(fail(format!(
                "dimension {} is {d}, not {minus} + {over}·n with n ≥ 1",
                self.axis
            ))),
        }
    }

    /// How the entry is named in an [`ConvertError::Inconsistent`] message.
    fn label(&self) -> String {
        if self.rank > 1 {
            format!("{} (dim {})", self.name, self.axis)
        } else {
            self.name.clone()
        }
    }
}

/// Reads `quantity` off the first observation and checks that all the others agree.
fn agree(quantity: &'static str, obs: &[Obs<'_>]) -> Result<usize, ConvertError> {
    let Some((first, rest)) = obs.split_first() else {
        return Err(ConvertError::BadEntry {
            name: quantity.into(),
            reason: "internal: no observation".into(),
        });
    };
    let value = first.value(quantity)?;
    for o in rest {
        check_agrees(
            quantity,
            &first.label(),
            value,
            &o.label(),
            o.value(quantity)?,
        )?;
    }
    Ok(value)
}

fn check_agrees(
    quantity: &'static str,
    first: &str,
    first_value: usize,
    second: &str,
    second_value: usize,
) -> Result<(), ConvertError> {
    if first_value == second_value {
        return Ok(());
    }
    Err(ConvertError::Inconsistent {
        quantity,
        first: first.into(),
        first_value,
        second: second.into(),
        second_value,
    })
}

/// Infers the [`ModelConfig`] from the state-dict shapes (and recorded hyper-parameters), and
/// cross-checks D and C across every entry that depends on them
/// (`cost_volume.mlp.net.4`, `cv_global_encoder.*`, `unshared_conv.*`, `depth_mlp`).
pub fn infer_config(ckpt: &Checkpoint, dtype: StorageDtype) -> Result<ModelConfig, ConvertError> {
    let obs = |name: String, rank: usize, axis: usize, rel: Rel| Obs {
        name,
        rank,
        axis,
        rel,
        ckpt,
    };
    let mut cha = [0; 3];
    let mut base = [0; 3];
    for level in Level::ALL {
        let view = format!("view_embedders.{level}.conv.0.weight");
        cha[level.index()] = obs(view.clone(), 4, 0, Rel::IS).value("feature channels")?;
        agree(
            "feature channels",
            &[
                obs(view.clone(), 4, 0, Rel::IS),
                obs(view, 4, 1, Rel::minus(VIEW_ENCODING_CHANNELS)),
            ],
        )?;
        let stem = format!("cnns3d.{level}.stem.0.kernel");
        base[level.index()] = obs(stem, 3, 2, Rel::IS).value("UNet base width")?;
    }
    let f = obs("matching_encoder.net.8.weight".into(), 4, 0, Rel::IS).value("F")?;

    let mut c_obs = vec![
        obs("cost_volume.mlp.net.4.weight".into(), 2, 0, Rel::IS),
        obs("cost_volume.mlp.net.4.bias".into(), 1, 0, Rel::IS),
    ];
    for level in Level::ALL {
        let cha = cha[level.index()];
        c_obs.push(obs(
            format!("unshared_conv.{level}.weight"),
            4,
            1,
            Rel::minus(cha),
        ));
    }
    let c = agree("C", &c_obs)?;

    let mut d_obs = Vec::new();
    for level in Level::ALL {
        let cha = cha[level.index()];
        let encoder = format!("cv_global_encoder.{level}");
        for axis in [0, 1] {
            d_obs.push(obs(format!("{encoder}.0.weight"), 4, axis, Rel::minus(cha)));
        }
        for p in BN_PARAMS {
            d_obs.push(obs(format!("{encoder}.1.{p}"), 1, 0, Rel::minus(cha)));
        }
        d_obs.push(obs(
            format!("unshared_conv.{level}.weight"),
            4,
            0,
            Rel::over(c),
        ));
        d_obs.push(obs(
            format!("unshared_conv.{level}.bias"),
            1,
            0,
            Rel::over(c),
        ));
        let depth_mlp = format!("mv_fusion.{level}.depth_mlp.weight");
        d_obs.push(obs(depth_mlp, 2, 1, Rel::minus(c + 1)));
    }
    let d = agree("D", &d_obs)?;

    // The MLP input width is F + 4 + (F + 10)·K.
    let width = Rel {
        minus: f + 4,
        over: f + 10,
    };
    let k = obs("cost_volume.mlp.net.0.weight".into(), 2, 1, width).value("K")?;

    let layers = count_encoder_layers(ckpt);
    let hyper = &ckpt.hyper;
    let recorded = [
        (
            "D",
            d_obs[0].label(),
            d,
            hyper.depth_planes,
            "hyper_parameters num_depth_bins",
        ),
        (
            "C",
            c_obs[0].label(),
            c,
            hyper.cv_channels,
            "hyper_parameters cv_channels",
        ),
        (
            "attention layers",
            "mv_fusion.coarse.transformer.encoder_layers.*".to_string(),
            layers,
            hyper.attn_layers,
            "hyper_parameters attn_layers",
        ),
    ];
    for (quantity, source, value, recorded, what) in recorded {
        if let Some(v) = recorded {
            check_agrees(quantity, &source, value, what, v)?;
        }
    }

    let config = ModelConfig {
        depth_planes: d,
        cv_channels: c,
        source_views: k,
        matching_channels: f,
        attn_heads: hyper.attn_heads.unwrap_or(ModelConfig::DEFAULT_ATTN_HEADS),
        attn_layers: layers,
        feature_channels: cha,
        unet_base: base,
        depth_range: ModelConfig::DEPTH_RANGE,
        pixel_mean: ModelConfig::PIXEL_MEAN,
        pixel_std: ModelConfig::PIXEL_STD,
        voxel_sizes: ModelConfig::VOXEL_SIZES,
        dtype,
        provenance: Provenance {
            source_file: ckpt.file_name(),
            source_sha256: ckpt.sha256.clone(),
            converter: CONVERTER.to_string(),
        },
    };
    config.validate()?;
    Ok(config)
}

/// Number of `mv_fusion.coarse.transformer.encoder_layers.<i>` indices (max + 1).
fn count_encoder_layers(ckpt: &Checkpoint) -> usize {
    let prefix = "mv_fusion.coarse.transformer.encoder_layers.";
    ckpt.entries
        .keys()
        .filter_map(|k| {
            k.strip_prefix(prefix)?
                .split('.')
                .next()?
                .parse::<usize>()
                .ok()
        })
        .max()
        .map_or(0, |m| m + 1)
}

/// Converts a checkpoint: infers the config, checks every entry, transforms the layers.
pub fn convert(ckpt: &Checkpoint, dtype: StorageDtype) -> Result<Conversion, ConvertError> {
    let config = infer_config(ckpt, dtype)?;
    let entries = check_entries(ckpt, &config)?;
    let mut tensors = BTreeMap::new();
    for layer in layers(&config) {
        let values = convert_layer(ckpt, &config, &layer)?;
        let specs = layer_tensors(&layer);
        if specs.len() != values.len() {
            return Err(ConvertError::BadEntry {
                name: layer.name.clone(),
                reason: format!(
                    "internal: {} tensors produced for {} specs",
                    values.len(),
                    specs.len()
                ),
            });
        }
        for (spec, data) in specs.into_iter().zip(values) {
            if let Some(index) = data.iter().position(|v| !v.is_finite()) {
                return Err(ConvertError::NonFinite {
                    name: spec.name,
                    index,
                });
            }
            let tensor = HostTensor {
                shape: spec.shape,
                data,
                kind: spec.kind,
            };
            tensors.insert(spec.name, tensor);
        }
    }
    let model = HostModel::new(config, tensors)?;
    Ok(Conversion { model, entries })
}

/// Checks presence, element type and shape of every planned entry, and that nothing else is in
/// the state dict. Returns the entries present.
fn check_entries(
    ckpt: &Checkpoint,
    config: &ModelConfig,
) -> Result<Vec<PlannedEntry>, ConvertError> {
    let planned = plan(config);
    let mut present = Vec::with_capacity(planned.len());
    for p in planned {
        let Some(t) = ckpt.entries.get(&p.name) else {
            if p.optional {
                continue;
            }
            return Err(ConvertError::MissingTensor { name: p.name });
        };
        let float = t.dtype.is_float();
        match (p.element, float) {
            (ElementClass::Float, false) => {
                return Err(ConvertError::DType {
                    name: p.name,
                    expected: "a float tensor",
                    found: t.dtype.name().into(),
                })
            }
            (ElementClass::Int, true) => {
                return Err(ConvertError::DType {
                    name: p.name,
                    expected: "an integer tensor",
                    found: t.dtype.name().into(),
                })
            }
            _ => {}
        }
        if p.disposition != Disposition::Derived && t.shape != p.shape {
            return Err(ConvertError::ShapeMismatch {
                name: p.name,
                expected: p.shape,
                found: t.shape.clone(),
            });
        }
        if let TensorData::Float(v) = &t.data {
            if p.disposition != Disposition::Ignored {
                if let Some(index) = v.iter().position(|x| !x.is_finite()) {
                    return Err(ConvertError::NonFinite {
                        name: p.name,
                        index,
                    });
                }
            }
        }
        present.push(p);
    }
    if present.len() != ckpt.entries.len() {
        let known: std::collections::HashSet<&str> =
            present.iter().map(|p| p.name.as_str()).collect();
        if let Some(name) = ckpt.entries.keys().find(|k| !known.contains(k.as_str())) {
            return Err(ConvertError::UnknownEntry { name: name.clone() });
        }
    }
    Ok(present)
}

/// Checks a derived buffer against its formula.
fn verify_derived(ckpt: &Checkpoint, config: &ModelConfig, d: Derived) -> Result<(), ConvertError> {
    let name = d.name();
    let t = ckpt.entry(name)?;
    let mismatch = |reason: String| ConvertError::DerivedMismatch {
        name: name.into(),
        reason,
    };
    let shape = d.shape(config);
    if t.shape != shape {
        return Err(mismatch(format!(
            "shape {:?}, the formula for this config gives {shape:?}",
            t.shape
        )));
    }
    let first_difference = match (d.values(config), &t.data) {
        (DerivedValues::Int(want), TensorData::Int(found)) => want
            .iter()
            .zip(found)
            .position(|(w, f)| w != f)
            .map(|i| (i, found[i].to_string(), want[i].to_string())),
        (DerivedValues::Float(want), TensorData::Float(found)) => want
            .iter()
            .zip(found)
            .position(|(w, f)| (w - f).abs() > DERIVED_TOLERANCE)
            .map(|i| (i, found[i].to_string(), want[i].to_string())),
        _ => return Err(mismatch(format!("wrong element type {}", t.dtype.name()))),
    };
    if let Some((i, found, want)) = first_difference {
        return Err(mismatch(format!("element {i} is {found}, expected {want}")));
    }
    Ok(())
}

/// `[rows, cols]` → `[cols, rows]`.
fn transpose(data: &[f32], rows: usize, cols: usize) -> Vec<f32> {
    let mut out = vec![0.0; data.len()];
    for (r, row) in data.chunks_exact(cols).take(rows).enumerate() {
        for (c, v) in row.iter().enumerate() {
            out[c * rows + r] = *v;
        }
    }
    out
}

/// BN scale γ/√(σ²+ε) and shift β − μ·scale, in f64.
fn bn_affine(ckpt: &Checkpoint, bn: &str) -> Result<(Vec<f64>, Vec<f64>), ConvertError> {
    let get = |p: &str| ckpt.floats(&format!("{bn}.{p}"));
    let (gamma, beta, mean, var) = (
        get("weight")?,
        get("bias")?,
        get("running_mean")?,
        get("running_var")?,
    );
    let scale: Vec<f64> = gamma
        .iter()
        .zip(var)
        .map(|(&g, &v)| f64::from(g) / (f64::from(v) + BN_EPS).sqrt())
        .collect();
    let shift = beta
        .iter()
        .zip(mean)
        .zip(&scale)
        .map(|((&b, &m), &s)| f64::from(b) - f64::from(m) * s)
        .collect();
    Ok((scale, shift))
}

/// Folds BN `bn` into a weight stored `[rows, cout]` (cout fastest) and its optional bias.
fn fold(
    ckpt: &Checkpoint,
    bn: &str,
    weight: &mut [f32],
    bias: Option<&[f32]>,
) -> Result<Vec<f32>, ConvertError> {
    let (scale, shift) = bn_affine(ckpt, bn)?;
    for row in weight.chunks_exact_mut(scale.len()) {
        for (w, s) in row.iter_mut().zip(&scale) {
            *w = (f64::from(*w) * s) as f32;
        }
    }
    Ok(scale
        .iter()
        .zip(&shift)
        .enumerate()
        .map(|(i, (s, t))| {
            let b = bias.and_then(|b| b.get(i)).map_or(0.0, |&b| f64::from(b));
            (t + b * s) as f32
        })
        .collect())
}

/// The stored tensors of `layer`, in [`layer_tensors`] order.
fn convert_layer(
    ckpt: &Checkpoint,
    config: &ModelConfig,
    layer: &Layer,
) -> Result<Vec<Vec<f32>>, ConvertError> {
    let n = &layer.name;
    // (weight laid out [rows, cout], its own bias)
    let (mut weight, bias) = match layer.op {
        LayerOp::Conv2d { cout, bias, .. } => {
            let w = ckpt.floats(&format!("{n}.weight"))?;
            let b = bias
                .then(|| ckpt.floats(&format!("{n}.bias")))
                .transpose()?;
            (transpose(w, cout, w.len() / cout.max(1)), b)
        }
        LayerOp::Linear {
            out,
            inp,
            weight,
            bias,
        } => {
            let w = ckpt.floats(&format!("{n}.{weight}"))?;
            let b = bias.map(|b| ckpt.floats(&format!("{n}.{b}"))).transpose()?;
            (transpose(w, out, inp), b)
        }
        LayerOp::Sparse { .. } => (ckpt.floats(&format!("{n}.kernel"))?.to_vec(), None),
        LayerOp::BatchNorm { .. } => {
            let (scale, shift) = bn_affine(ckpt, n)?;
            let f32s = |v: Vec<f64>| v.into_iter().map(|x| x as f32).collect();
            return Ok(vec![f32s(scale), f32s(shift)]);
        }
        LayerOp::LayerNorm { .. } => {
            return ["weight", "bias"]
                .iter()
                .map(|p| ckpt.floats(&format!("{n}.{p}")).map(<[f32]>::to_vec))
                .collect();
        }
        LayerOp::Derived(d) => {
            verify_derived(ckpt, config, d)?;
            return Ok(Vec::new());
        }
    };
    let bias = match &layer.folded_bn {
        Some(bn) => Some(fold(ckpt, bn, &mut weight, bias)?),
        None => bias.map(<[f32]>::to_vec),
    };
    Ok(std::iter::once(weight).chain(bias).collect())
}

/// Writes `bytes` to `path` atomically: a temporary file in the same directory, then a rename.
/// On any error the temporary file is removed and `path` is untouched.
pub fn write_atomic(path: &Path, bytes: &[u8]) -> Result<(), ConvertError> {
    let io = |source: std::io::Error| ConvertError::Io {
        path: path.to_path_buf(),
        source,
    };
    let dir = match path.parent() {
        Some(p) if !p.as_os_str().is_empty() => p,
        _ => Path::new("."),
    };
    let mut builder = tempfile::Builder::new();
    builder.prefix(".cvrecon-convert-").suffix(".tmp");
    // tempfile creates 0600 files; a model file is an ordinary artefact (umask still applies).
    #[cfg(unix)]
    {
        use std::os::unix::fs::PermissionsExt;
        builder.permissions(std::fs::Permissions::from_mode(0o644));
    }
    let mut tmp = builder.tempfile_in(dir).map_err(io)?;
    tmp.write_all(bytes).map_err(io)?;
    tmp.as_file().sync_all().map_err(io)?;
    tmp.persist(path).map_err(|e| io(e.error))?;
    Ok(())
}

/// Reads `input`, converts it and writes the model file `output` (atomically).
pub fn convert_file(
    input: &Path,
    output: &Path,
    dtype: StorageDtype,
) -> Result<Conversion, ConvertError> {
    let ckpt = Checkpoint::open(input)?;
    let conversion = convert(&ckpt, dtype)?;
    let bytes = conversion.model.to_bytes()?;
    write_atomic(output, &bytes)?;
    Ok(conversion)
}

/// Loads a model for inference: an engine model file as it is, anything
/// else ([`Checkpoint::from_bytes`] formats) converted in memory with its
/// values kept in f32 (the engine rounds to its storage dtype at upload).
pub fn load_model(path: &Path) -> Result<cvrecon_model::model::HostModel, ConvertError> {
    let bytes = std::fs::read(path).map_err(|source| ConvertError::Io {
        path: path.to_path_buf(),
        source,
    })?;
    if cvrecon_model::model::is_model_file(&bytes) {
        return Ok(cvrecon_model::model::HostModel::from_bytes(&bytes)?);
    }
    let ckpt = Checkpoint::from_bytes(path, &bytes)?;
    Ok(convert(&ckpt, StorageDtype::F32)?.model)
}
