//! Converting the genuine case-a Lightning checkpoint (D = 32, C = 1).

mod common;

use std::collections::BTreeSet;

use cvrecon_model::model::{HostModel, StorageDtype, TensorKind};
use cvrecon_tools::plan::Disposition;
use cvrecon_tools::{convert, convert_file, Checkpoint, SourceFormat};
use rand::rngs::StdRng;
use rand::{Rng, SeedableRng};

#[test]
fn every_state_dict_entry_is_accounted_for() {
    let path = require_case_a!();
    let ckpt = Checkpoint::open(&path).expect("read checkpoint");
    assert_eq!(ckpt.format, SourceFormat::LightningCheckpoint);
    assert_eq!(ckpt.entries.len(), 826);
    assert_eq!(ckpt.prefixed, 826, "every key carries the cvrecon. prefix");

    let conversion = convert(&ckpt, StorageDtype::F16).expect("convert");
    let by = conversion.by_disposition();
    let count = |d| by.get(&d).map_or(0, Vec::len);
    // 118 BNs: 113 folded (4 entries each), 5 FPN pre-activation BNs kept as scale/shift.
    assert_eq!(count(Disposition::Used), 250);
    assert_eq!(count(Disposition::Folded), 452);
    assert_eq!(count(Disposition::Derived), 6);
    assert_eq!(count(Disposition::Ignored), 118);

    let mut union = BTreeSet::new();
    for names in by.values() {
        for name in names {
            assert!(union.insert(name.to_string()), "{name} in two categories");
        }
    }
    let keys: BTreeSet<String> = ckpt.entries.keys().cloned().collect();
    assert_eq!(union, keys, "the categories cover exactly the state dict");

    let derived: BTreeSet<&str> = by[&Disposition::Derived].iter().copied().collect();
    assert_eq!(
        derived,
        BTreeSet::from([
            "upsampler.upsample_offsets",
            "upsampler.upsample_mul",
            "matching_encoder.net.3.1.filt",
            "cost_volume.linear_ramp_1d11",
            "cost_volume.backprojector.pix_coords_13N",
            "cost_volume.projector.eps",
        ])
    );
    assert!(by[&Disposition::Ignored]
        .iter()
        .all(|n| n.ends_with(".num_batches_tracked")));
    for fpn_bn in ["inner1", "inner2", "out1", "out2", "out3"] {
        let bn = format!("cnn2d.{fpn_bn}.0");
        assert!(by[&Disposition::Used].contains(&format!("{bn}.running_var").as_str()));
        assert!(conversion.model.tensor(&format!("{bn}.scale")).is_some());
        assert!(conversion.model.tensor(&format!("{bn}.shift")).is_some());
    }
    for folded in [
        "cnn2d.conv0.1.running_mean",
        "cnn2d.conv2.2.layers.7.weight",
        "matching_encoder.net.4.1.bn2.bias",
        "cv_global_encoder.fine.1.running_var",
        "cnns3d.medium.up1.1.0.downsample.1.weight",
    ] {
        assert!(by[&Disposition::Folded].contains(&folded), "{folded}");
    }

    // docs/design.md §0.4 parameter counts.
    let float_params: usize = conversion
        .entries
        .iter()
        .filter(|e| e.role == cvrecon_tools::plan::EntryRole::Parameter)
        .filter(|e| e.element == cvrecon_tools::plan::ElementClass::Float)
        .map(|e| e.numel())
        .sum();
    assert_eq!(float_params, 6_899_036);
}

#[test]
fn config_is_inferred_and_files_round_trip() {
    let path = require_case_a!();
    let dir = tempfile::tempdir().expect("tempdir");
    let ckpt = Checkpoint::open(&path).expect("read");
    for dtype in [StorageDtype::F16, StorageDtype::F32] {
        let out = dir.path().join(format!("case-a-{dtype}.cvrm"));
        let conversion = convert_file(&path, &out, dtype).expect("convert");
        let loaded = HostModel::load(&out).expect("load");
        let cfg = loaded.config();
        assert_eq!(
            (cfg.depth_planes, cfg.cv_channels, cfg.source_views),
            (32, 1, 7)
        );
        assert_eq!(
            (cfg.matching_channels, cfg.attn_heads, cfg.attn_layers),
            (16, 2, 2)
        );
        assert_eq!(cfg.feature_channels, [80, 40, 24]);
        assert_eq!(cfg.unet_base, [32, 16, 8]);
        assert_eq!(cfg.dtype, dtype);
        assert_eq!(cfg.provenance.source_file, "model.ckpt");
        assert_eq!(cfg.provenance.source_sha256, ckpt.sha256);
        assert_eq!(loaded.tensors().len(), 353);
        for (name, t) in conversion.model.tensors() {
            let l = loaded.tensor(name).expect("tensor");
            assert_eq!(l.shape, t.shape);
            for (a, b) in t.data.iter().zip(&l.data) {
                let rounded = match dtype {
                    StorageDtype::F16 => half::f16::from_f32(*a).to_f32(),
                    StorageDtype::F32 => *a,
                };
                assert_eq!(rounded.to_bits(), b.to_bits(), "{name}");
            }
        }
    }
    // Only the two model files: no temporary files left behind.
    assert_eq!(std::fs::read_dir(dir.path()).expect("dir").count(), 2);
}

#[test]
fn layouts_follow_the_spec() {
    let path = require_case_a!();
    let ckpt = Checkpoint::open(&path).expect("read");
    let model = convert(&ckpt, StorageDtype::F32).expect("convert").model;
    // Linear [out, in] → [in, out], no folding.
    let w = ckpt.floats("cost_volume.mlp.net.0.weight").expect("w");
    let t = model
        .get("cost_volume.mlp.net.0.weight", &[202, 128])
        .expect("stored");
    for o in 0..128 {
        for i in 0..202 {
            assert_eq!(t.data[i * 128 + o], w[o * 202 + i]);
        }
    }
    let attn = "mv_fusion.coarse.transformer.encoder_layers.0.attn.in_proj_weight";
    assert_eq!(
        model.get(attn, &[80, 240]).expect("in_proj").data.len(),
        240 * 80
    );
    // Grouped conv [C·D, cha+C, 3, 3] → [(cha+C)·9, C·D] with its own bias.
    let u = model
        .get("unshared_conv.medium.weight", &[41 * 9, 32])
        .expect("u");
    assert_eq!(
        u.kind,
        TensorKind::Conv2dWeight {
            cout: 32,
            cin_per_group: 41,
            kh: 3,
            kw: 3,
            groups: 32
        }
    );
    let src = ckpt.floats("unshared_conv.medium.weight").expect("src");
    assert_eq!(u.data[5 * 32 + 7], src[7 * 41 * 9 + 5]);
    assert_eq!(
        model
            .get("unshared_conv.medium.bias", &[32])
            .expect("b")
            .data,
        ckpt.floats("unshared_conv.medium.bias").expect("b")
    );
    // Sparse kernels keep their layout; the candle-style path builder names the full path.
    let p = model.pp("cnns3d").pp("coarse");
    p.get("stem.0.kernel", &[27, 80, 32]).expect("stem");
    let err = p
        .get("stem.0.kernel", &[27, 80, 16])
        .expect_err("wrong shape");
    let msg = err.to_string();
    assert!(
        msg.contains("cnns3d.coarse.stem.0.kernel")
            && msg.contains("[27, 80, 16]")
            && msg.contains("[27, 80, 32]"),
        "{msg}"
    );
    assert!(
        model.get("cnns3d.coarse.stem.1.weight", &[32]).is_err(),
        "BN folded away"
    );
}

/// Direct stride-1 2D convolution with zero padding; `weight(co, ci_in_group, ky, kx)`.
/// Returns the output and, per output, Σ|w·x| (for the FP16 error bound).
fn conv2d(
    x: &[f32],
    (cin, h, w): (usize, usize, usize),
    cout: usize,
    groups: usize,
    k: usize,
    weight: impl Fn(usize, usize, usize, usize) -> f32,
) -> (Vec<f32>, Vec<f32>) {
    let pad = k / 2;
    let (cin_g, cout_g) = (cin / groups, cout / groups);
    let mut out = vec![0f32; cout * h * w];
    let mut mag = vec![0f32; cout * h * w];
    for co in 0..cout {
        let g = co / cout_g;
        for y in 0..h {
            for xx in 0..w {
                let (mut acc, mut m) = (0f64, 0f64);
                for ci in 0..cin_g {
                    for ky in 0..k {
                        for kx in 0..k {
                            let (iy, ix) = (
                                (y + ky) as isize - pad as isize,
                                (xx + kx) as isize - pad as isize,
                            );
                            if iy < 0 || ix < 0 || iy >= h as isize || ix >= w as isize {
                                continue;
                            }
                            let v = x[((g * cin_g + ci) * h + iy as usize) * w + ix as usize];
                            let p = f64::from(weight(co, ci, ky, kx)) * f64::from(v);
                            acc += p;
                            m += p.abs();
                        }
                    }
                }
                out[(co * h + y) * w + xx] = acc as f32;
                mag[(co * h + y) * w + xx] = m as f32;
            }
        }
    }
    (out, mag)
}

/// FP16 storage tolerance: each stored weight and bias carries at most half an ulp of relative
/// error (u = 2⁻¹¹), subnormal weights at most 2⁻²⁵ absolute, so
/// |y₁₆ − y| ≤ u·(Σ|w·x| + |b|) + 2⁻²⁵·Σ|x| (+ f32 arithmetic slack 1e-5·(1+|y|)).
const FP16_U: f32 = 1.0 / 2048.0;

#[test]
fn folded_conv_equals_conv_then_batchnorm() {
    let path = require_case_a!();
    let ckpt = Checkpoint::open(&path).expect("read");
    let f16_model = convert(&ckpt, StorageDtype::F16).expect("convert");
    let dir = tempfile::tempdir().expect("tempdir");
    let file = dir.path().join("m.cvrm");
    std::fs::write(&file, f16_model.model.to_bytes().expect("bytes")).expect("write");
    let f16_model = HostModel::load(&file).expect("load");
    let f32_model = convert(&ckpt, StorageDtype::F32).expect("convert").model;
    let mut rng = StdRng::seed_from_u64(7);

    // (conv, bn, cin, cout, groups, k)
    let cases = [
        ("cnn2d.conv0.0", "cnn2d.conv0.1", 3, 32, 1, 3),
        ("cnn2d.conv0.3", "cnn2d.conv0.4", 32, 32, 32, 3),
        (
            "cnn2d.conv1.0.layers.3",
            "cnn2d.conv1.0.layers.4",
            72,
            72,
            72,
            5,
        ),
        (
            "matching_encoder.net.0",
            "matching_encoder.net.1",
            3,
            64,
            1,
            7,
        ),
        (
            "matching_encoder.net.4.0.conv2",
            "matching_encoder.net.4.0.bn2",
            64,
            64,
            1,
            3,
        ),
        (
            "cv_global_encoder.coarse.0",
            "cv_global_encoder.coarse.1",
            112,
            112,
            1,
            3,
        ),
    ];
    let (h, w) = (6, 7);
    for (conv, bn, cin, cout, groups, k) in cases {
        let x: Vec<f32> = (0..cin * h * w)
            .map(|_| rng.random_range(-2.0..2.0))
            .collect();
        let src = ckpt.floats(&format!("{conv}.weight")).expect("weight");
        let cin_g = cin / groups;
        let (y, _) = conv2d(&x, (cin, h, w), cout, groups, k, |co, ci, ky, kx| {
            src[((co * cin_g + ci) * k + ky) * k + kx]
        });
        let bnp = |p: &str| ckpt.floats(&format!("{bn}.{p}")).expect("bn");
        let (g, b, m, v) = (
            bnp("weight"),
            bnp("bias"),
            bnp("running_mean"),
            bnp("running_var"),
        );
        let reference: Vec<f32> = y
            .iter()
            .enumerate()
            .map(|(i, &y)| {
                let c = i / (h * w);
                (y - m[c]) / (v[c] + 1e-5).sqrt() * g[c] + b[c]
            })
            .collect();
        for (model, fp16) in [(&f32_model, false), (&f16_model, true)] {
            let wt = model.tensor(&format!("{conv}.weight")).expect("w");
            let bias = model.tensor(&format!("{conv}.bias")).expect("b");
            assert_eq!(wt.shape, vec![cin_g * k * k, cout]);
            let (y, mag) = conv2d(&x, (cin, h, w), cout, groups, k, |co, ci, ky, kx| {
                wt.data[((ci * k + ky) * k + kx) * cout + co]
            });
            let abs_x: f32 = x.iter().map(|v| v.abs()).sum();
            for (i, (&got, &want)) in y.iter().zip(&reference).enumerate() {
                let c = i / (h * w);
                let got = got + bias.data[c];
                let slack = 1e-5 * (1.0 + want.abs());
                let tol = if fp16 {
                    FP16_U * (mag[i] + bias.data[c].abs()) + abs_x / (1u32 << 25) as f32 + slack
                } else {
                    slack
                };
                assert!(
                    (got - want).abs() <= tol,
                    "{conv} (fp16 {fp16}) output {i}: {got} vs {want} (tol {tol})"
                );
            }
        }
    }

    // Sparse conv + BN (torchsparse y = Σ_k x_k·W[k]) and the 1×1 shortcut.
    for (conv, bn, volume, cin, cout) in [
        ("cnns3d.fine.stem.0", "cnns3d.fine.stem.1", 27, 73, 8),
        (
            "cnns3d.coarse.up1.1.0.downsample.0",
            "cnns3d.coarse.up1.1.0.downsample.1",
            1,
            160,
            96,
        ),
    ] {
        let x: Vec<f32> = (0..volume * cin)
            .map(|_| rng.random_range(-2.0..2.0))
            .collect();
        let src = ckpt.floats(&format!("{conv}.kernel")).expect("kernel");
        let bnp = |p: &str| ckpt.floats(&format!("{bn}.{p}")).expect("bn");
        let (g, b, m, v) = (
            bnp("weight"),
            bnp("bias"),
            bnp("running_mean"),
            bnp("running_var"),
        );
        let wt = f16_model.tensor(&format!("{conv}.kernel")).expect("w");
        let bias = f16_model.tensor(&format!("{conv}.bias")).expect("b");
        for co in 0..cout {
            let (mut y, mut yf, mut mag) = (0f64, 0f64, 0f64);
            for i in 0..volume * cin {
                y += f64::from(x[i]) * f64::from(src[i * cout + co]);
                let p = f64::from(x[i]) * f64::from(wt.data[i * cout + co]);
                yf += p;
                mag += p.abs();
            }
            let want = (y as f32 - m[co]) / (v[co] + 1e-5).sqrt() * g[co] + b[co];
            let got = yf as f32 + bias.data[co];
            let tol = FP16_U * (mag as f32 + bias.data[co].abs()) + 1e-5 * (1.0 + want.abs());
            assert!((got - want).abs() <= tol, "{conv} {co}: {got} vs {want}");
        }
    }
}
