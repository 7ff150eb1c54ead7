//! `inspect`: a summary of a checkpoint (as it would convert) or of a converted model file.

use std::collections::BTreeMap;
use std::path::Path;

use cvrecon_model::model::{expected_tensors, is_model_file, HostModel, ModelConfig};
use serde::Serialize;

use crate::checkpoint::{read_file, sha256_hex, Checkpoint};
use crate::convert::convert;
use crate::plan::{plan, Disposition, EntryRole, PlannedEntry};
use crate::ConvertError;

/// One state-dict entry in a report.
#[derive(Clone, Debug, Serialize)]
pub struct EntryReport {
    pub name: String,
    pub shape: Vec<usize>,
    /// Source dtype (absent when reporting a model file, which no longer has it).
    #[serde(skip_serializing_if = "Option::is_none")]
    pub dtype: Option<String>,
    pub disposition: Disposition,
    /// Model-file tensors it went into.
    pub into: Vec<String>,
}

/// One stored tensor in a report.
#[derive(Clone, Debug, Serialize)]
pub struct TensorReport {
    pub name: String,
    pub shape: Vec<usize>,
    /// Shape of the state-dict entry it was made from (before transposing).
    pub source_shape: Vec<usize>,
    pub kind: cvrecon_model::model::TensorKind,
}

/// Element and entry counts.
#[derive(Clone, Debug, Default, Serialize)]
pub struct Counts {
    /// State-dict entries per disposition.
    pub entries: BTreeMap<Disposition, usize>,
    /// Float elements of learned parameters (docs/design.md §0.4 "total float parameters").
    pub float_parameters: usize,
    /// Integer elements of parameters (the upsampler constants).
    pub int_parameters: usize,
    /// Buffer elements (BN running statistics, derived constants, `num_batches_tracked`).
    pub buffer_elements: usize,
    /// Tensors in the model file.
    pub stored_tensors: usize,
    /// Elements in the model file.
    pub stored_elements: usize,
    /// Bytes of tensor data in the model file (at the config's dtype).
    pub stored_bytes: usize,
}

/// What `inspect` prints.
#[derive(Clone, Debug, Serialize)]
pub struct Report {
    /// The inspected file.
    pub file: String,
    /// What it is.
    pub format: String,
    pub file_bytes: u64,
    /// SHA-256 of the inspected file.
    pub sha256: String,
    pub config: ModelConfig,
    pub counts: Counts,
    pub entries: Vec<EntryReport>,
    pub tensors: Vec<TensorReport>,
}

fn counts(config: &ModelConfig, entries: &[PlannedEntry]) -> Counts {
    let mut c = Counts::default();
    for e in entries {
        *c.entries.entry(e.disposition).or_default() += 1;
        let n = e.numel();
        match (e.role, e.element) {
            (EntryRole::Parameter, crate::plan::ElementClass::Float) => c.float_parameters += n,
            (EntryRole::Parameter, crate::plan::ElementClass::Int) => c.int_parameters += n,
            (EntryRole::Buffer, _) => c.buffer_elements += n,
        }
    }
    let stored = expected_tensors(config);
    c.stored_tensors = stored.len();
    c.stored_elements = stored.iter().map(|t| t.numel()).sum();
    c.stored_bytes = c.stored_elements * config.dtype.size();
    c
}

fn tensor_reports(config: &ModelConfig) -> Vec<TensorReport> {
    expected_tensors(config)
        .into_iter()
        .map(|t| TensorReport {
            source_shape: t.kind.source_shape(&t.shape),
            name: t.name,
            shape: t.shape,
            kind: t.kind,
        })
        .collect()
}

/// Inspects a checkpoint (converting it in memory, F16) or a model file.
pub fn inspect(path: &Path) -> Result<Report, ConvertError> {
    let bytes = read_file(path)?;
    let file = path.display().to_string();
    let sha256 = sha256_hex(&bytes);
    let file_bytes = bytes.len() as u64;
    if is_model_file(&bytes) {
        let model = HostModel::from_bytes(&bytes)?;
        let config = model.config().clone();
        // A model file no longer holds the state dict; its entries follow from the config.
        let planned = plan(&config);
        let entries = planned
            .iter()
            .map(|e| EntryReport {
                name: e.name.clone(),
                shape: e.shape.clone(),
                dtype: None,
                disposition: e.disposition,
                into: e.into.clone(),
            })
            .collect();
        return Ok(Report {
            file,
            format: format!(
                "cvrecon model file ({})",
                cvrecon_model::model::FORMAT_VERSION
            ),
            file_bytes,
            sha256,
            counts: counts(&config, &planned),
            tensors: tensor_reports(&config),
            entries,
            config,
        });
    }
    let ckpt = Checkpoint::from_bytes(path, &bytes)?;
    let conversion = convert(&ckpt, Default::default())?;
    let config = conversion.model.config().clone();
    let entries = conversion
        .entries
        .iter()
        .map(|e| EntryReport {
            name: e.name.clone(),
            shape: e.shape.clone(),
            dtype: ckpt
                .entries
                .get(&e.name)
                .map(|t| t.dtype.name().to_string()),
            disposition: e.disposition,
            into: e.into.clone(),
        })
        .collect();
    Ok(Report {
        file,
        format: ckpt.format.describe().to_string(),
        file_bytes,
        sha256,
        counts: counts(&config, &conversion.entries),
        tensors: tensor_reports(&config),
        entries,
        config,
    })
}

impl Report {
    /// A human-readable multi-line summary.
    pub fn to_text(&self, verbose: bool) -> String {
        use std::fmt::Write;
        let mut s = String::new();
        let c = &self.config;
        let _ = writeln!(
            s,
            "file      {} ({}, {} bytes)",
            self.file, self.format, self.file_bytes
        );
        let _ = writeln!(s, "sha256    {}", self.sha256);
        let _ = writeln!(
            s,
            "config    D={} C={} K={} F={} heads={} layers={} cha={:?} unet_base={:?} dtype={}",
            c.depth_planes,
            c.cv_channels,
            c.source_views,
            c.matching_channels,
            c.attn_heads,
            c.attn_layers,
            c.feature_channels,
            c.unet_base,
            c.dtype
        );
        let _ = writeln!(
            s,
            "source    {} sha256 {} ({})",
            c.provenance.source_file, c.provenance.source_sha256, c.provenance.converter
        );
        let n = &self.counts;
        let total: usize = n.entries.values().sum();
        let per: Vec<String> = Disposition::ALL
            .iter()
            .map(|d| format!("{} {}", n.entries.get(d).copied().unwrap_or(0), d.name()))
            .collect();
        let _ = writeln!(s, "entries   {total}: {}", per.join(", "));
        let _ = writeln!(
            s,
            "params    {} float, {} int, {} buffer elements",
            n.float_parameters, n.int_parameters, n.buffer_elements
        );
        let _ = writeln!(
            s,
            "stored    {} tensors, {} elements, {} bytes of {} data",
            n.stored_tensors, n.stored_elements, n.stored_bytes, c.dtype
        );
        for d in [
            Disposition::Folded,
            Disposition::Derived,
            Disposition::Ignored,
        ] {
            let names: Vec<&str> = self
                .entries
                .iter()
                .filter(|e| e.disposition == d)
                .map(|e| e.name.as_str())
                .collect();
            if verbose {
                let _ = writeln!(s, "{} ({}):", d.name(), names.len());
                for e in self.entries.iter().filter(|e| e.disposition == d) {
                    let into = if e.into.is_empty() {
                        String::new()
                    } else {
                        format!(" -> {}", e.into.join(", "))
                    };
                    let _ = writeln!(s, "  {} {:?}{into}", e.name, e.shape);
                }
            } else if d == Disposition::Derived {
                let _ = writeln!(s, "derived   {}", names.join(", "));
            }
        }
        if verbose {
            let _ = writeln!(s, "tensors ({}):", self.tensors.len());
            for t in &self.tensors {
                let _ = writeln!(
                    s,
                    "  {} {:?} (source {:?})",
                    t.name, t.shape, t.source_shape
                );
            }
        }
        s
    }
}
