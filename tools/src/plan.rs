//! The state-dict side of the layer table: which entries a config expects, with which shapes,
//! and what becomes of each (used, folded, derived or ignored).

use cvrecon_model::model::{layer_tensors, layers, Layer, LayerOp, ModelConfig};
use serde::Serialize;

/// The four BN parameters that a fold or a scale/shift consumes.
pub const BN_PARAMS: [&str; 4] = ["weight", "bias", "running_mean", "running_var"];

/// What the converter does with a state-dict entry.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash, PartialOrd, Ord, Serialize)]
#[serde(rename_all = "snake_case")]
pub enum Disposition {
    /// Stored in the model file (possibly transposed, or turned into a BN scale/shift).
    Used,
    /// A BatchNorm parameter folded into the preceding conv's weight and bias.
    Folded,
    /// A buffer the engine recomputes; checked against its formula.
    Derived,
    /// Not needed at inference (`num_batches_tracked`).
    Ignored,
}

impl Disposition {
    /// All dispositions, in report order.
    pub const ALL: [Disposition; 4] = [
        Disposition::Used,
        Disposition::Folded,
        Disposition::Derived,
        Disposition::Ignored,
    ];

    /// Lower-case name.
    pub fn name(self) -> &'static str {
        match self {
            Disposition::Used => "used",
            Disposition::Folded => "folded",
            Disposition::Derived => "derived",
            Disposition::Ignored => "ignored",
        }
    }
}

/// Element class of a state-dict entry.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize)]
#[serde(rename_all = "snake_case")]
pub enum ElementClass {
    Float,
    Int,
}

/// Whether an entry is a learned parameter or a buffer (docs/design.md §0.4 counts them apart).
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize)]
#[serde(rename_all = "snake_case")]
pub enum EntryRole {
    Parameter,
    Buffer,
}

/// One expected state-dict entry.
#[derive(Clone, Debug, PartialEq, Eq, Serialize)]
pub struct PlannedEntry {
    /// Key without the `cvrecon.` prefix.
    pub name: String,
    /// Shape in the state dict.
    pub shape: Vec<usize>,
    /// Float or integer.
    pub element: ElementClass,
    /// Parameter or buffer.
    pub role: EntryRole,
    /// What happens to it.
    pub disposition: Disposition,
    /// The model-file tensors it contributes to (empty for derived / ignored entries).
    pub into: Vec<String>,
    /// May be absent (`num_batches_tracked`).
    pub optional: bool,
}

impl PlannedEntry {
    /// Number of elements.
    pub fn numel(&self) -> usize {
        self.shape.iter().product()
    }
}

fn entry(
    name: String,
    shape: Vec<usize>,
    role: EntryRole,
    disposition: Disposition,
    into: Vec<String>,
) -> PlannedEntry {
    PlannedEntry {
        name,
        shape,
        element: ElementClass::Float,
        role,
        disposition,
        into,
        optional: false,
    }
}

/// The entries of a BatchNorm module `bn` with `channels` channels.
fn bn_entries(
    bn: &str,
    channels: usize,
    disposition: Disposition,
    into: &[String],
) -> Vec<PlannedEntry> {
    let mut v: Vec<PlannedEntry> = BN_PARAMS
        .iter()
        .map(|p| {
            let role = if p.starts_with("running") {
                EntryRole::Buffer
            } else {
                EntryRole::Parameter
            };
            entry(
                format!("{bn}.{p}"),
                vec![channels],
                role,
                disposition,
                into.to_vec(),
            )
        })
        .collect();
    v.push(PlannedEntry {
        name: format!("{bn}.num_batches_tracked"),
        shape: Vec::new(),
        element: ElementClass::Int,
        role: EntryRole::Buffer,
        disposition: Disposition::Ignored,
        into: Vec::new(),
        optional: true,
    });
    v
}

/// The state-dict entries that make up `layer`, in order.
pub fn layer_entries(config: &ModelConfig, layer: &Layer) -> Vec<PlannedEntry> {
    let stored: Vec<String> = layer_tensors(layer).into_iter().map(|t| t.name).collect();
    let used = |name: String, shape: Vec<usize>, into: &str| {
        entry(
            name,
            shape,
            EntryRole::Parameter,
            Disposition::Used,
            vec![into.to_string()],
        )
    };
    let n = &layer.name;
    let mut v = match layer.op {
        LayerOp::Conv2d {
            cout,
            cin_per_group,
            kh,
            kw,
            bias,
            ..
        } => {
            let mut v = vec![used(
                format!("{n}.weight"),
                vec![cout, cin_per_group, kh, kw],
                &format!("{n}.weight"),
            )];
            if bias {
                v.push(used(format!("{n}.bias"), vec![cout], &format!("{n}.bias")));
            }
            v
        }
        LayerOp::Linear {
            out,
            inp,
            weight,
            bias,
        } => {
            let w = format!("{n}.{weight}");
            let mut v = vec![used(w.clone(), vec![out, inp], &w)];
            if let Some(b) = bias {
                let b = format!("{n}.{b}");
                v.push(used(b.clone(), vec![out], &b));
            }
            v
        }
        LayerOp::Sparse { volume, cin, cout } => {
            let k = format!("{n}.kernel");
            vec![used(
                k.clone(),
                cvrecon_model::model::sparse_shape(volume, cin, cout),
                &k,
            )]
        }
        LayerOp::BatchNorm { channels } => bn_entries(n, channels, Disposition::Used, &stored),
        LayerOp::LayerNorm { channels } => ["weight", "bias"]
            .iter()
            .map(|p| {
                let name = format!("{n}.{p}");
                used(name.clone(), vec![channels], &name)
            })
            .collect(),
        LayerOp::Derived(d) => {
            let (element, role) = if d.is_int() {
                (ElementClass::Int, EntryRole::Parameter)
            } else {
                (ElementClass::Float, EntryRole::Buffer)
            };
            vec![PlannedEntry {
                name: d.name().to_string(),
                shape: d.shape(config),
                element,
                role,
                disposition: Disposition::Derived,
                into: Vec::new(),
                optional: false,
            }]
        }
    };
    if let (Some(bn), Some(cout)) = (&layer.folded_bn, layer.out_channels()) {
        v.extend(bn_entries(bn, cout, Disposition::Folded, &stored));
    }
    v
}

/// Every state-dict entry `config` expects, in state-dict order.
pub fn plan(config: &ModelConfig) -> Vec<PlannedEntry> {
    layers(config)
        .iter()
        .flat_map(|l| layer_entries(config, l))
        .collect()
}
