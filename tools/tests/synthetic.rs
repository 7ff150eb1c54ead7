//! Synthetic state dicts (no fixtures needed): the released 64×7 configuration, the input
//! container formats, and every named error of a bad state dict.

mod common;

use std::collections::BTreeMap;
use std::path::Path;

use common::{config, safetensors_bytes, synthetic_state_dict, torch_zip_bytes, TorchZip};
use cvrecon_model::model::{HostModel, ModelError, StorageDtype};
use cvrecon_tools::plan::Disposition;
use cvrecon_tools::{
    convert, convert_file, Checkpoint, ConvertError, SourceFormat, SourceTensor, TensorData,
};

fn ckpt_from(bytes: &[u8]) -> Result<Checkpoint, ConvertError> {
    Checkpoint::from_bytes(Path::new("synthetic"), bytes)
}

fn convert_bytes(bytes: &[u8]) -> Result<cvrecon_tools::Conversion, ConvertError> {
    convert(&ckpt_from(bytes)?, StorageDtype::F16)
}

fn sd_64x7() -> BTreeMap<String, SourceTensor> {
    synthetic_state_dict(&config(64, 7), 64)
}

/// Converts through a file into an empty directory and checks nothing is left on failure.
fn convert_in_dir(bytes: &[u8]) -> Result<HostModel, ConvertError> {
    let dir = tempfile::tempdir().expect("tempdir");
    let input = dir.path().join("in.safetensors");
    std::fs::write(&input, bytes).expect("write");
    let out = dir.path().join("out.cvrm");
    let result = convert_file(&input, &out, StorageDtype::F16);
    let left: Vec<_> = std::fs::read_dir(dir.path())
        .expect("dir")
        .map(|e| e.expect("entry").file_name())
        .collect();
    match &result {
        Ok(_) => assert_eq!(left.len(), 2, "{left:?}"),
        Err(_) => assert_eq!(
            left,
            vec!["in.safetensors"],
            "a failed conversion left files"
        ),
    }
    result.map(|_| HostModel::load(&out).expect("load"))
}

#[test]
fn released_64x7_config_is_inferred() {
    let sd = sd_64x7();
    assert_eq!(sd.len(), 826);
    let model = convert_in_dir(&safetensors_bytes(&sd, "cvrecon.")).expect("convert");
    let cfg = model.config();
    assert_eq!(
        (
            cfg.depth_planes,
            cfg.cv_channels,
            cfg.source_views,
            cfg.matching_channels
        ),
        (64, 7, 7, 16)
    );
    assert_eq!(
        (cfg.attn_heads, cfg.attn_layers),
        (2, 2),
        "heads default to 2"
    );
    assert_eq!(cfg.feature_channels, [80, 40, 24]);
    assert_eq!(cfg.unet_base, [32, 16, 8]);
    model
        .get("unshared_conv.coarse.weight", &[87 * 9, 448])
        .expect("grouped conv");
    model
        .get("cv_global_encoder.fine.0.weight", &[88 * 9, 88])
        .expect("global encoder");
    model
        .get("mv_fusion.medium.depth_mlp.weight", &[72, 40])
        .expect("depth mlp");
    model.get("cost_volume.mlp.net.4.bias", &[7]).expect("mlp");

    // docs/design.md §0.4: 7,695,554 float parameters for D64C7.
    let conversion = convert_bytes(&safetensors_bytes(&sd, "")).expect("unprefixed");
    let params: usize = conversion
        .entries
        .iter()
        .filter(|e| e.role == cvrecon_tools::plan::EntryRole::Parameter)
        .filter(|e| e.element == cvrecon_tools::plan::ElementClass::Float)
        .map(|e| e.numel())
        .sum();
    assert_eq!(params, 7_695_554);
    let by = conversion.by_disposition();
    assert_eq!(by[&Disposition::Folded].len(), 452);
    assert_eq!(by[&Disposition::Ignored].len(), 118);
}

#[test]
fn torch_zip_state_dicts_with_and_without_lightning() {
    let sd = synthetic_state_dict(&config(32, 1), 3);
    let transposed = "cost_volume.mlp.net.2.weight";
    // A plain torch.save(state_dict) without prefix, with a strided view and shared storages.
    let plain = torch_zip_bytes(
        &sd,
        TorchZip {
            prefix: "",
            lightning: None,
            transposed: Some(transposed),
        },
    );
    let ckpt = ckpt_from(&plain).expect("plain pth");
    assert_eq!(ckpt.format, SourceFormat::TorchStateDict);
    assert_eq!((ckpt.prefixed, ckpt.entries.len()), (0, 826));
    assert_eq!(
        ckpt.entries, sd,
        "values survive strides, offsets and int storages"
    );
    let a = convert(&ckpt, StorageDtype::F32).expect("convert plain");

    // A Lightning-style checkpoint with unknown classes and recorded hyper-parameters.
    let ckpt_bytes = torch_zip_bytes(
        &sd,
        TorchZip {
            prefix: "cvrecon.",
            lightning: Some(4),
            transposed: None,
        },
    );
    let ckpt = ckpt_from(&ckpt_bytes).expect("lightning");
    assert_eq!(ckpt.format, SourceFormat::LightningCheckpoint);
    assert_eq!(ckpt.hyper.attn_heads, Some(4));
    let b = convert(&ckpt, StorageDtype::F32).expect("convert lightning");
    assert_eq!(b.model.config().attn_heads, 4);
    assert_eq!(a.model.tensors(), b.model.tensors());
}

fn expect_err(sd: &BTreeMap<String, SourceTensor>) -> ConvertError {
    match convert_in_dir(&safetensors_bytes(sd, "cvrecon.")) {
        Ok(_) => panic!("conversion should fail"),
        Err(e) => {
            assert!(!e.to_string().is_empty());
            e
        }
    }
}

#[test]
fn missing_key_is_named() {
    for name in [
        "cnns3d.fine.up2.1.1.net.3.kernel",
        "cv_global_encoder.medium.1.running_var",
        "cost_volume.projector.eps",
        "view_embedders.coarse.conv.0.weight",
    ] {
        let mut sd = sd_64x7();
        sd.remove(name);
        match expect_err(&sd) {
            ConvertError::MissingTensor { name: n } => assert_eq!(n, name),
            e => panic!("{name}: {e}"),
        }
    }
}

#[test]
fn wrong_shape_is_named() {
    let mut sd = sd_64x7();
    let name = "cnn2d.out2.2.weight";
    sd.insert(
        name.into(),
        common::float(vec![40, 80, 1, 3], vec![0.0; 40 * 80 * 3]),
    );
    match expect_err(&sd) {
        ConvertError::ShapeMismatch {
            name: n,
            expected,
            found,
        } => {
            assert_eq!(n, name);
            assert_eq!(expected, vec![40, 80, 3, 3]);
            assert_eq!(found, vec![40, 80, 1, 3]);
        }
        e => panic!("{e}"),
    }
}

#[test]
fn inconsistent_depth_planes_name_both_tensors() {
    let mut sd = sd_64x7();
    // depth_mlp says D + C + 1 = 40 + 7 + 1 while the global encoders say D = 64.
    let name = "mv_fusion.fine.depth_mlp.weight";
    sd.insert(name.into(), common::float(vec![24, 48], vec![0.0; 24 * 48]));
    match expect_err(&sd) {
        ConvertError::Inconsistent {
            quantity,
            first,
            first_value,
            second,
            second_value,
        } => {
            assert_eq!(quantity, "D");
            assert_eq!(first, "cv_global_encoder.coarse.0.weight (dim 0)");
            assert_eq!(first_value, 64);
            assert!(second.starts_with(name), "{second}");
            assert_eq!(second_value, 40);
        }
        e => panic!("{e}"),
    }
    let mut sd = sd_64x7();
    sd.insert(
        "cost_volume.mlp.net.4.bias".into(),
        common::float(vec![5], vec![0.0; 5]),
    );
    match expect_err(&sd) {
        ConvertError::Inconsistent {
            quantity, second, ..
        } => {
            assert_eq!(
                (quantity, second.as_str()),
                ("C", "cost_volume.mlp.net.4.bias")
            );
        }
        e => panic!("{e}"),
    }
}

#[test]
fn derived_entries_are_verified() {
    let name = "cost_volume.linear_ramp_1d11";
    // A ramp for the wrong D.
    let mut sd = sd_64x7();
    let ramp32 = synthetic_state_dict(&config(32, 1), 0)
        .remove(name)
        .expect("ramp");
    sd.insert(name.into(), ramp32);
    match expect_err(&sd) {
        ConvertError::DerivedMismatch { name: n, reason } => {
            assert_eq!(n, name);
            assert!(reason.contains("[1, 32, 1, 1]"), "{reason}");
        }
        e => panic!("{e}"),
    }
    // Right shape, wrong values; and a wrong integer constant.
    for (name, index) in [(name, 10), ("upsampler.upsample_offsets", 5)] {
        let mut sd = sd_64x7();
        if let Some(t) = sd.get_mut(name) {
            match &mut t.data {
                TensorData::Float(v) => v[index] += 0.01,
                TensorData::Int(v) => v[index] += 1,
            }
        }
        match expect_err(&sd) {
            ConvertError::DerivedMismatch { name: n, reason } => {
                assert_eq!(n, name);
                assert!(reason.contains(&format!("element {index}")), "{reason}");
            }
            e => panic!("{e}"),
        }
    }
}

#[test]
fn other_bad_entries_are_named() {
    let mut sd = sd_64x7();
    sd.insert(
        "cnns3d.coarse.extra.kernel".into(),
        common::float(vec![1], vec![0.0]),
    );
    assert!(
        matches!(expect_err(&sd), ConvertError::UnknownEntry { name } if name == "cnns3d.coarse.extra.kernel")
    );

    let mut sd = sd_64x7();
    let name = "layer_norms.fine.weight";
    sd.insert(
        name.into(),
        SourceTensor {
            dtype: cvrecon_tools::SourceDtype::I64,
            shape: vec![24],
            data: TensorData::Int(vec![1; 24]),
        },
    );
    assert!(matches!(expect_err(&sd), ConvertError::DType { name: n, .. } if n == name));

    let mut sd = sd_64x7();
    let name = "cnns3d.medium.stage2.1.net.1.running_var";
    if let Some(TensorData::Float(v)) = sd.get_mut(name).map(|t| &mut t.data) {
        v[3] = f32::NAN;
    }
    assert!(matches!(expect_err(&sd), ConvertError::NonFinite { name: n, index: 3 } if n == name));

    // num_batches_tracked may be absent (it is ignored anyway).
    let mut sd = sd_64x7();
    sd.retain(|k, _| !k.ends_with("num_batches_tracked"));
    let conversion = convert_bytes(&safetensors_bytes(&sd, "")).expect("without nbt");
    assert!(!conversion
        .by_disposition()
        .contains_key(&Disposition::Ignored));
}

#[test]
fn host_model_rejects_bad_files() {
    let conversion = convert_bytes(&safetensors_bytes(&sd_64x7(), "")).expect("convert");
    let good = conversion.model.to_bytes().expect("bytes");
    HostModel::from_bytes(&good).expect("round trip");

    let (_, header) = safetensors::SafeTensors::read_metadata(&good).expect("header");
    let meta = header.metadata().clone().expect("metadata");
    let file = safetensors::SafeTensors::deserialize(&good).expect("file");
    let rewrite = |meta: std::collections::HashMap<String, String>, skip: Option<&str>| {
        let views: Vec<(String, safetensors::tensor::TensorView<'_>)> = file
            .tensors()
            .into_iter()
            .filter(|(n, _)| Some(n.as_str()) != skip)
            .collect();
        safetensors::serialize(views, Some(meta)).expect("serialize")
    };

    let mut m = meta.clone();
    m.insert("format".into(), "cvrecon-model/2".into());
    match HostModel::from_bytes(&rewrite(m, None)) {
        Err(ModelError::UnsupportedVersion { found, supported }) => {
            assert_eq!(
                (found.as_str(), supported),
                ("cvrecon-model/2", "cvrecon-model/1")
            );
        }
        other => panic!("{other:?}"),
    }
    // The same through a file.
    let dir = tempfile::tempdir().expect("dir");
    let path = dir.path().join("v2.cvrm");
    let mut m = meta.clone();
    m.insert("format".into(), "cvrecon-model/0".into());
    std::fs::write(&path, rewrite(m, None)).expect("write");
    assert!(matches!(
        HostModel::load(&path),
        Err(ModelError::UnsupportedVersion { .. })
    ));

    let mut m = meta.clone();
    m.remove("format");
    assert!(matches!(
        HostModel::from_bytes(&rewrite(m, None)),
        Err(ModelError::NotAModelFile { .. })
    ));

    let name = "cnns3d.coarse.stem.0.bias";
    match HostModel::from_bytes(&rewrite(meta.clone(), Some(name))) {
        Err(ModelError::MissingTensor { name: n }) => assert_eq!(n, name),
        other => panic!("{other:?}"),
    }

    let mut m = meta.clone();
    let cfg = m["config"].replace("\"attn_heads\":2", "\"attn_heads\":3");
    m.insert("config".into(), cfg);
    assert!(matches!(
        HostModel::from_bytes(&rewrite(m, None)),
        Err(ModelError::InvalidConfig {
            field: "attn_heads",
            ..
        })
    ));

    let mut m = meta.clone();
    let cfg = m["config"].replace("\"depth_planes\":64", "\"depth_planes\":32");
    m.insert("config".into(), cfg);
    assert!(matches!(
        HostModel::from_bytes(&rewrite(m, None)),
        Err(ModelError::ShapeMismatch { .. })
    ));

    let mut m = meta;
    m.insert("config".into(), "{".into());
    assert!(matches!(
        HostModel::from_bytes(&rewrite(m, None)),
        Err(ModelError::ConfigSyntax { .. })
    ));
    assert!(matches!(
        HostModel::from_bytes(&good[..good.len() / 2]),
        Err(ModelError::NotAModelFile { .. })
    ));
}
