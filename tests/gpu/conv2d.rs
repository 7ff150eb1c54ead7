//! conv2d / depthwise conv against the CPU twin, on awkward sizes.

use crate::common::*;
use cvrecon_engine::ops::conv2d::{
    self, Act, Conv2dShape, Conv2dWeights, HostConv, Io, Padding, Prologue, Slice, UniformWeights,
};
use cvrecon_engine::ops::conv2d_winograd::{self, WinogradConv, WinogradScratch};
use cvrecon_engine::ops::round_f16;
use cvrecon_engine::vk::{DType, Graph, StorageMode, Tensor};

struct Case {
    name: &'static str,
    s: Conv2dShape,
    h: usize,
    w: usize,
    bias: bool,
    residual: bool,
    prologue: Option<Act>,
    /// (input total channels, input offset, output total channels, output offset)
    slices: Option<(usize, usize, usize, usize)>,
}

fn run(storage: StorageMode, c: &Case, seed: u64) {
    run_with(storage, c, seed, Path::Direct(conv2d::Kernel::Auto))
}

/// Which implementation a case runs.
#[derive(Clone, Copy, Debug)]
enum Path {
    Direct(conv2d::Kernel),
    /// The fast kernel with the weights as uniform-buffer blocks.
    FastUniform,
    Winograd,
}

fn run_with(storage: StorageMode, c: &Case, seed: u64, path: Path) {
    run_on(&Gpu::with_storage(storage), c, seed, path);
}

/// [`run_with`] on a given context (its storage mode and plan).
fn run_on(gpu: &Gpu, c: &Case, seed: u64, path: Path) {
    let ctx = &gpu.ctx;
    let storage = ctx.storage();
    let mut r = rng(seed);
    let s = &c.s;
    let (oh, ow) = s.out_size(c.h, c.w);
    let q = |v: Vec<f32>| -> Vec<f32> {
        match storage {
            StorageMode::F16 => v.into_iter().map(round_f16).collect(),
            StorageMode::F32 => v,
        }
    };
    let (in_tot, in_off, out_tot, out_off) = c.slices.unwrap_or((s.cin, 0, s.cout, 0));
    let x_all = q(random_vec(&mut r, in_tot * c.h * c.w, -1.0, 1.0));
    let x = x_all[in_off * c.h * c.w..(in_off + s.cin) * c.h * c.w].to_vec();
    let scale = (1.0 / (s.k_rows() as f32)).sqrt() * 1.7;
    let wts = q(random_vec(&mut r, s.k_rows() * s.cout, -scale, scale));
    let bias = random_vec(&mut r, s.cout, -0.5, 0.5);
    let res = q(random_vec(&mut r, s.cout * oh * ow, -1.0, 1.0));
    let mut aff = random_vec(&mut r, s.cin, 0.5, 1.5);
    aff.extend(random_vec(&mut r, s.cin, -0.3, 0.3));
    let want = conv2d::reference(
        s,
        &HostConv {
            weight: &wts,
            bias: c.bias.then_some(&bias[..]),
            prologue: c.prologue.map(|a| (&aff[..], a)),
        },
        &x,
        c.h,
        c.w,
        c.residual.then_some(&res[..]),
    );
    let dt = storage.dtype();
    let tin = Tensor::from_f32(ctx, "in", &[in_tot, c.h, c.w], dt, &x_all).unwrap();
    let blocks = match path {
        Path::FastUniform => {
            let b = UniformWeights::build(ctx, "w", s, &wts, dt).unwrap();
            Some(b.unwrap_or_else(|| panic!("{}: no uniform blocks", c.name)))
        }
        _ => None,
    };
    let tw = Conv2dWeights {
        weight: Tensor::from_f32(ctx, "w", &[s.k_rows(), s.cout], dt, &wts).unwrap(),
        bias: c
            .bias
            .then(|| Tensor::from_f32(ctx, "b", &[s.cout], DType::F32, &bias).unwrap()),
        blocks,
    };
    let pro = c.prologue.map(|a| Prologue {
        affine: Tensor::from_f32(ctx, "aff", &[2 * s.cin], DType::F32, &aff).unwrap(),
        act: a,
    });
    let tres = Tensor::from_f32(ctx, "res", &[s.cout, oh, ow], dt, &res).unwrap();
    let tout = Tensor::activation(ctx, "out", &[out_tot, oh, ow]).unwrap();
    let mut g = Graph::new(c.name);
    let input = Slice::channels(&tin, in_off, s.cin).unwrap();
    let residual = c.residual.then(|| Slice::all(&tres).unwrap());
    let output = Slice::channels(&tout, out_off, s.cout).unwrap();
    let (mx, mn) = match path {
        Path::Direct(_) | Path::FastUniform => {
            let kernel = match path {
                Path::Direct(k) => k,
                _ => conv2d::Kernel::Fast,
            };
            conv2d::record(
                &mut g,
                ctx,
                c.name,
                s,
                &tw,
                Io::new(input, output)
                    .prologue(pro.as_ref())
                    .residual(residual),
                kernel,
            )
            .unwrap();
            match storage {
                StorageMode::F16 => conv2d::TOLERANCE_F16,
                StorageMode::F32 => conv2d::TOLERANCE_F32,
            }
        }
        Path::Winograd => {
            let b = c.bias.then_some(&bias[..]);
            let wc = WinogradConv::new(ctx, c.name, s, &wts, b, c.h, c.w).unwrap();
            let io = Io::new(input, output)
                .prologue(pro.as_ref())
                .residual(residual);
            wc.record(&mut g, ctx, c.name, io).unwrap();
            match storage {
                StorageMode::F16 => conv2d_winograd::TOLERANCE_F16,
                StorageMode::F32 => conv2d_winograd::TOLERANCE_F32,
            }
        }
    };
    g.compile(ctx).unwrap().run().unwrap();
    let all = tout.read_f32().unwrap();
    let got = &all[out_off * oh * ow..(out_off + s.cout) * oh * ow];
    check_close(
        &format!("conv2d[{storage:?}, {path:?}] {}", c.name),
        got,
        &want,
        mx,
        mn,
    );
    if c.slices.is_some() {
        // channels outside the output slice stay untouched (zero)
        let outside = all
            .iter()
            .enumerate()
            .filter(|(i, _)| *i < out_off * oh * ow || *i >= (out_off + s.cout) * oh * ow);
        assert!(
            outside.into_iter().all(|(_, v)| *v == 0.0),
            "{}: wrote outside its slice",
            c.name
        );
    }
}

fn cases() -> Vec<Case> {
    vec![
        Case {
            name: "3x3 s1 bias relu residual",
            s: Conv2dShape::same(5, 19, 3, 1).act(Act::Relu),
            h: 13,
            w: 17,
            bias: true,
            residual: true,
            prologue: None,
            slices: None,
        },
        Case {
            name: "7x7 s2 pad3 (stem)",
            s: Conv2dShape::same(3, 20, 7, 2).act(Act::Relu),
            h: 23,
            w: 31,
            bias: true,
            residual: false,
            prologue: None,
            slices: None,
        },
        Case {
            name: "3x3 s2 replicate, prologue leaky",
            s: Conv2dShape::same(9, 6, 3, 2).padding(Padding::Replicate),
            h: 15,
            w: 22,
            bias: true,
            residual: false,
            prologue: Some(Act::Leaky(0.2)),
            slices: None,
        },
        Case {
            name: "4x4 s2 reflect asym depthwise (blur pool)",
            s: Conv2dShape::same(10, 10, 4, 2)
                .groups(10)
                .padding(Padding::Reflect)
                .pad([1, 1, 2, 2]),
            h: 19,
            w: 25,
            bias: false,
            residual: false,
            prologue: None,
            slices: None,
        },
        Case {
            name: "5x5 s2 depthwise relu",
            s: Conv2dShape::same(24, 24, 5, 2).groups(24).act(Act::Relu),
            h: 17,
            w: 21,
            bias: true,
            residual: false,
            prologue: None,
            slices: None,
        },
        Case {
            name: "3x3 groups=4",
            s: Conv2dShape::same(12, 8, 3, 1)
                .groups(4)
                .act(Act::Leaky(0.01)),
            h: 11,
            w: 9,
            bias: true,
            residual: false,
            prologue: None,
            slices: None,
        },
        Case {
            name: "1x1 slices, prologue relu",
            s: Conv2dShape::same(40, 23, 1, 1),
            h: 9,
            w: 14,
            bias: false,
            residual: true,
            prologue: Some(Act::Relu),
            slices: Some((47, 3, 30, 5)),
        },
        Case {
            name: "3x3 K>64 (multi-tile) cout 37",
            s: Conv2dShape::same(29, 37, 3, 1),
            h: 10,
            w: 7,
            bias: true,
            residual: false,
            prologue: None,
            slices: None,
        },
    ]
}

#[test]
fn conv2d_fp16_matches_cpu_twin() {
    for (i, c) in cases().iter().enumerate() {
        run(StorageMode::F16, c, 100 + i as u64);
    }
}

#[test]
fn conv2d_fp32_matches_cpu_twin() {
    for (i, c) in cases().iter().enumerate() {
        run(StorageMode::F32, c, 200 + i as u64);
    }
}

/// Shapes for the fast kernel: sizes that are not multiples of its 64-pixel
/// × 64-channel tile or its 32-row K stage, every padding mode, strides 1
/// and 2, groups, prologue, residual and channel slices.
fn fast_cases() -> Vec<Case> {
    vec![
        Case {
            name: "fast 3x3 s1 70->83 leaky (global encoder like)",
            s: Conv2dShape::same(70, 83, 3, 1).act(Act::Leaky(0.2)),
            h: 13,
            w: 19,
            bias: true,
            residual: false,
            prologue: None,
            slices: None,
        },
        Case {
            name: "fast 3x3 s2 reflect 33->17 prologue relu residual",
            s: Conv2dShape::same(33, 17, 3, 2).padding(Padding::Reflect),
            h: 21,
            w: 26,
            bias: true,
            residual: true,
            prologue: Some(Act::Relu),
            slices: None,
        },
        Case {
            name: "fast 5x5 s1 replicate asym 6->65 prologue leaky",
            s: Conv2dShape::same(6, 65, 5, 1)
                .padding(Padding::Replicate)
                .pad([1, 2, 3, 0]),
            h: 11,
            w: 14,
            bias: false,
            residual: false,
            prologue: Some(Act::Leaky(0.1)),
            slices: None,
        },
        Case {
            name: "fast 3x3 s1 20->72 (64 + 32 channel tiles, aligned weights)",
            s: Conv2dShape::same(20, 72, 3, 1).act(Act::Leaky(0.2)),
            h: 9,
            w: 37,
            bias: true,
            residual: true,
            prologue: None,
            slices: None,
        },
        Case {
            name: "fast 1x1 slices 45->30",
            s: Conv2dShape::same(45, 30, 1, 1).act(Act::Relu),
            h: 9,
            w: 15,
            bias: true,
            residual: true,
            prologue: None,
            slices: Some((50, 4, 37, 6)),
        },
        Case {
            name: "fast 3x3 groups=3 cout_g 18",
            s: Conv2dShape::same(21, 54, 3, 1).groups(3),
            h: 10,
            w: 11,
            bias: true,
            residual: false,
            prologue: None,
            slices: None,
        },
    ]
}

#[test]
fn conv2d_fast_fp16_matches_cpu_twin() {
    for (i, c) in fast_cases().iter().chain(cases().iter()).enumerate() {
        if c.s.groups == c.s.cin && c.s.groups > 1 {
            continue; // depthwise: dwconv2d.comp
        }
        run_with(
            StorageMode::F16,
            c,
            300 + i as u64,
            Path::Direct(conv2d::Kernel::Fast),
        );
    }
}

#[test]
fn conv2d_fast_fp32_matches_cpu_twin() {
    for (i, c) in fast_cases().iter().chain(cases().iter()).enumerate() {
        if c.s.groups == c.s.cin && c.s.groups > 1 {
            continue;
        }
        run_with(
            StorageMode::F32,
            c,
            400 + i as u64,
            Path::Direct(conv2d::Kernel::Fast),
        );
    }
}

/// The fast kernel's and Winograd's 32-bit-pair builds (`NO_INT64`: devices
/// without shaderInt64 or 64-bit subgroup broadcasts, and MoltenVK), planned
/// under `KernelOverrides::no_int64`: weights from storage buffers and from
/// uniform blocks, both Winograd tiles, FP16 and FP32.
#[test]
fn conv2d_fast_32bit_pairs_match_cpu_twin() {
    for storage in [StorageMode::F16, StorageMode::F32] {
        let mut o = options(storage);
        o.kernels.no_int64 = true;
        let gpu = Gpu::with_options(&o);
        let k = gpu.ctx.policy();
        assert!(k.fast_conv.on, "{}", k.fast_conv.why);
        assert!(!k.conv_words64.on && k.conv_words64.why.contains("CVRECON_NO_INT64"));
        assert!(k.winograd.on && k.winograd.why.contains("32-bit-pair"));
        assert!(k.sparse_fast.on && !k.int64);
        for (i, c) in fast_cases().iter().enumerate() {
            if c.s.groups == c.s.cin && c.s.groups > 1 {
                continue;
            }
            run_on(&gpu, c, 900 + i as u64, Path::Direct(conv2d::Kernel::Fast));
        }
        for (i, c) in uniform_cases().iter().enumerate() {
            run_on(&gpu, c, 950 + i as u64, Path::FastUniform);
        }
        for (i, c) in winograd_cases().iter().enumerate() {
            run_on(&gpu, c, 980 + i as u64, Path::Winograd);
        }
    }
}

/// Uniform-buffer weight blocks: quad-aligned channels (the blocks need
/// them), 13 groups (a second dispatch of 12-group chunks with one group),
/// K large enough that a 96-channel tile's block fills most of a 64 KiB
/// descriptor (runs of one tile), a generic 8-channel remainder, pixel
/// counts off the 32-pixel workgroup; and the fast-path cases whose
/// channels are whole quads.
fn uniform_cases() -> Vec<Case> {
    let aligned = fast_cases()
        .into_iter()
        .filter(|c| c.s.cout % 4 == 0 && (c.s.cout / c.s.groups) % 4 == 0);
    let mut v = vec![
        Case {
            name: "uniform 1x1 groups=13 cin_g 90 cout_g 200",
            s: Conv2dShape::same(13 * 90, 13 * 200, 1, 1).groups(13),
            h: 5,
            w: 9,
            bias: true,
            residual: true,
            prologue: None,
            slices: None,
        },
        Case {
            name: "uniform 3x3 groups=2 cin_g 12 cout_g 100 prologue leaky",
            s: Conv2dShape::same(24, 200, 3, 1)
                .groups(2)
                .act(Act::Leaky(0.2)),
            h: 7,
            w: 13,
            bias: true,
            residual: false,
            prologue: Some(Act::Leaky(0.1)),
            slices: None,
        },
        Case {
            name: "uniform 1x1 slices 44->28",
            s: Conv2dShape::same(44, 28, 1, 1).act(Act::Relu),
            h: 9,
            w: 15,
            bias: false,
            residual: true,
            prologue: None,
            slices: Some((50, 4, 37, 6)),
        },
    ];
    v.extend(aligned);
    v
}

#[test]
fn conv2d_fast_uniform_weights_match_cpu_twin() {
    for storage in [StorageMode::F16, StorageMode::F32] {
        for (i, c) in uniform_cases().iter().enumerate() {
            run_with(storage, c, 800 + i as u64, Path::FastUniform);
        }
    }
    // The first case's blocks: 13 groups need two 12-group dispatches per
    // run of tiles, and with K = 90 a run holds one 96-channel tile.
    let gpu = Gpu::with_storage(StorageMode::F32);
    let c = &uniform_cases()[0];
    let w = vec![0.5f32; c.s.k_rows() * c.s.cout];
    let b = UniformWeights::build(&gpu.ctx, "w", &c.s, &w, DType::F32)
        .unwrap()
        .expect("blocks");
    assert!(b.dispatch_count() >= 4, "{}", b.dispatch_count());
    // Columns that are not whole quads get no blocks.
    let odd = Conv2dShape::same(10, 30, 1, 1).groups(2);
    let w = vec![0.5f32; odd.k_rows() * odd.cout];
    assert!(UniformWeights::build(&gpu.ctx, "w", &odd, &w, DType::F32)
        .unwrap()
        .is_none());
    // Blocks built for another shape are an error naming both.
    let ctx = &gpu.ctx;
    let built = Conv2dShape::same(12, 64, 1, 1).groups(2);
    let conv = Conv2dShape::same(12, 64, 1, 1).groups(4);
    let w = vec![0.5f32; built.k_rows() * built.cout];
    let tw = Conv2dWeights {
        weight: Tensor::activation(ctx, "w", &[conv.k_rows(), conv.cout]).unwrap(),
        bias: None,
        blocks: UniformWeights::build(ctx, "w", &built, &w, DType::F32).unwrap(),
    };
    assert!(tw.blocks.is_some());
    let x = Tensor::activation(ctx, "x", &[12, 6, 6]).unwrap();
    let y = Tensor::activation(ctx, "y", &[64, 6, 6]).unwrap();
    let e = record_err(ctx, &conv, &tw, &x, &y, conv2d::Kernel::Fast);
    assert!(e.contains("(K, cout, groups)"), "{e}");
}

/// The error of recording `s` over `x` into `y` (the recording must fail).
fn record_err(
    ctx: &std::sync::Arc<cvrecon_engine::vk::Context>,
    s: &Conv2dShape,
    w: &Conv2dWeights,
    x: &Tensor,
    y: &Tensor,
    kernel: conv2d::Kernel,
) -> String {
    let mut g = Graph::new("bad");
    let input = Slice::all(x).unwrap();
    let output = Slice::all(y).unwrap();
    conv2d::record(&mut g, ctx, "bad", s, w, Io::new(input, output), kernel)
        .map(|_| ())
        .expect_err("the recording must fail")
        .to_string()
}

/// Winograd F(4x4, 3x3) shapes: widths with and without whole 64-bit quads
/// of pixels (w % 4) and tile rows that need padding to whole tile quads,
/// odd heights and widths, channel counts off the GEMM's 64 / 32-channel
/// tiles, every epilogue, the prologue and channel slices.
fn winograd_cases() -> Vec<Case> {
    let case = |name, cin, cout, h, w, act, bias, residual, prologue, slices| Case {
        name,
        s: Conv2dShape::same(cin, cout, 3, 1).act(act),
        h,
        w,
        bias,
        residual,
        prologue,
        slices,
    };
    vec![
        case(
            "wino 56->56 leaky, w 24 (quads)",
            56,
            56,
            10,
            24,
            Act::Leaky(0.2),
            true,
            false,
            None,
            None,
        ),
        case(
            "wino 13->37 odd 11x19 (scalar)",
            13,
            37,
            11,
            19,
            Act::None,
            true,
            true,
            None,
            None,
        ),
        case(
            "wino 24->32 w 20 (pixel quads, padded tile row)",
            24,
            32,
            7,
            20,
            Act::Relu,
            false,
            true,
            Some(Act::Relu),
            None,
        ),
        case(
            "wino 5->70 w 4 h 1",
            5,
            70,
            1,
            4,
            Act::Leaky(0.1),
            true,
            false,
            Some(Act::Leaky(0.2)),
            None,
        ),
        case(
            "wino slices 9->20 w 30",
            9,
            20,
            9,
            30,
            Act::Relu,
            true,
            true,
            None,
            Some((14, 3, 27, 4)),
        ),
        case(
            "wino 72->72 w 40 (64 + generic tail)",
            72,
            72,
            6,
            40,
            Act::Leaky(0.2),
            true,
            false,
            None,
            None,
        ),
        // Images large enough for F(6x6) (WinoTile::for_image).
        case(
            "wino F6 20->44 45x44 (quads, padded tile rows)",
            20,
            44,
            45,
            44,
            Act::Leaky(0.2),
            true,
            true,
            Some(Act::Relu),
            None,
        ),
        case(
            "wino F6 slices 11->26 47x45 (scalar)",
            11,
            26,
            47,
            45,
            Act::None,
            true,
            false,
            None,
            Some((16, 2, 30, 3)),
        ),
    ]
}

#[test]
fn conv2d_winograd_matches_cpu_twin() {
    use conv2d_winograd::WinoTile;
    let cases = winograd_cases();
    // Both tiles are covered.
    let f6 = cases
        .iter()
        .filter(|c| WinoTile::by_size(c.h, c.w) == WinoTile::F6)
        .count();
    assert!(f6 >= 2 && f6 < cases.len(), "{f6} F(6x6) cases");
    for storage in [StorageMode::F16, StorageMode::F32] {
        for (i, c) in cases.iter().enumerate() {
            run_with(storage, c, 500 + i as u64, Path::Winograd);
        }
    }
}

/// Two Winograd convs of different shapes sharing one scratch, the second
/// reading the first's output in the same graph (the graph must order the
/// scratch reuse: synchronization validation is on), both in bands of tile
/// rows: 3 + 1 rows and 4 x 1 row (every band reuses the same V and M).
#[test]
fn conv2d_winograd_shared_scratch_and_bands() {
    let gpu = Gpu::with_storage(StorageMode::F32);
    let ctx = &gpu.ctx;
    let mut r = rng(900);
    let (h, w) = (13, 24);
    let sa = Conv2dShape::same(20, 33, 3, 1).act(Act::Relu);
    let sb = Conv2dShape::same(33, 17, 3, 1);
    let x = random_vec(&mut r, sa.cin * h * w, -1.0, 1.0);
    let wa = random_vec(&mut r, sa.k_rows() * sa.cout, -0.2, 0.2);
    let wb = random_vec(&mut r, sb.k_rows() * sb.cout, -0.2, 0.2);
    let ba = random_vec(&mut r, sa.cout, -0.5, 0.5);
    let host = |s: &Conv2dShape, wt: &[f32], b: Option<&[f32]>, input: &[f32]| {
        let hc = HostConv {
            weight: wt,
            bias: b,
            prologue: None,
        };
        conv2d::reference(s, &hc, input, h, w, None)
    };
    let ya = host(&sa, &wa, Some(&ba), &x);
    let yb = host(&sb, &wb, None, &ya);
    let scratch = WinogradScratch::for_convs(ctx, "shared", &[(sa, h, w), (sb, h, w)]).unwrap();
    let sc = Some(&scratch);
    let ca = WinogradConv::new_banded(ctx, "a", &sa, &wa, Some(&ba), (h, w), sc, Some(3)).unwrap();
    let cb = WinogradConv::new_banded(ctx, "b", &sb, &wb, None, (h, w), sc, Some(1)).unwrap();
    assert_eq!((ca.bands().len(), cb.bands().len()), (2, 4));
    let tx = Tensor::from_f32(ctx, "x", &[sa.cin, h, w], DType::F32, &x).unwrap();
    let ta = Tensor::activation(ctx, "ya", &[sa.cout, h, w]).unwrap();
    let tb = Tensor::activation(ctx, "yb", &[sb.cout, h, w]).unwrap();
    let mut g = Graph::new("shared-scratch");
    let all = |t| Slice::all(t).unwrap();
    ca.record(&mut g, ctx, "a", Io::new(all(&tx), all(&ta)))
        .unwrap();
    cb.record(&mut g, ctx, "b", Io::new(all(&ta), all(&tb)))
        .unwrap();
    g.compile(ctx).unwrap().run().unwrap();
    let (mx, mn) = conv2d_winograd::TOLERANCE_F32;
    check_close(
        "winograd shared scratch a",
        &ta.read_f32().unwrap(),
        &ya,
        mx,
        mn,
    );
    check_close(
        "winograd shared scratch b",
        &tb.read_f32().unwrap(),
        &yb,
        mx,
        mn,
    );
}

#[test]
fn conv2d_rejects_bad_shapes() {
    let gpu = Gpu::new();
    let ctx = &gpu.ctx;
    let s = Conv2dShape::same(4, 8, 3, 1);
    let x = Tensor::activation(ctx, "x", &[4, 8, 8]).unwrap();
    let wrong = Tensor::activation(ctx, "y", &[8, 7, 8]).unwrap();
    let w = Conv2dWeights {
        weight: Tensor::activation(ctx, "w", &[36, 8]).unwrap(),
        bias: None,
        blocks: None,
    };
    let e = record_err(ctx, &s, &w, &x, &wrong, conv2d::Kernel::Auto);
    assert!(e.contains("conv produces [8, 8, 8]"), "{e}");
}

/// One dense conv of the bench: its label, its shape and its input size.
struct BenchConv {
    name: &'static str,
    s: Conv2dShape,
    h: usize,
    w: usize,
}

/// The convs that dominate the 2D stages, in the order the bench reports them.
fn bench_convs() -> Vec<BenchConv> {
    [
        (
            "3x3 64->64 120x160",
            Conv2dShape::same(64, 64, 3, 1).act(Act::Relu),
            120,
            160,
        ),
        (
            "rccv coarse 3x3 112->112 30x40",
            Conv2dShape::same(112, 112, 3, 1).act(Act::Leaky(0.2)),
            30,
            40,
        ),
        (
            "rccv medium 3x3 72->72 60x80",
            Conv2dShape::same(72, 72, 3, 1).act(Act::Leaky(0.2)),
            60,
            80,
        ),
        (
            "rccv fine 3x3 56->56 120x160",
            Conv2dShape::same(56, 56, 3, 1).act(Act::Leaky(0.2)),
            120,
            160,
        ),
        (
            "pyr 1x1 32->16 240x320",
            Conv2dShape::same(32, 16, 1, 1),
            240,
            320,
        ),
        (
            "pyr 1x1 16->48 240x320",
            Conv2dShape::same(16, 48, 1, 1).act(Act::Relu),
            240,
            320,
        ),
        (
            "pyr 1x1 72->24 120x160",
            Conv2dShape::same(72, 24, 1, 1),
            120,
            160,
        ),
        (
            "pyr 1x1 24->72 120x160",
            Conv2dShape::same(24, 72, 1, 1).act(Act::Relu),
            120,
            160,
        ),
        (
            "pyr 1x1 120->40 60x80",
            Conv2dShape::same(120, 40, 1, 1),
            60,
            80,
        ),
        (
            "pyr 3x3 s2 3->32 480x640",
            Conv2dShape::same(3, 32, 3, 2).act(Act::Relu),
            480,
            640,
        ),
        (
            "1x1 64->128 120x160",
            Conv2dShape::same(64, 128, 1, 1),
            120,
            160,
        ),
        (
            "stem 7x7 s2 3->64 480x640",
            Conv2dShape::same(3, 64, 7, 2).act(Act::Relu),
            480,
            640,
        ),
        (
            "3x3 s2 128->80 60x80",
            Conv2dShape::same(128, 80, 3, 2).padding(Padding::Replicate),
            60,
            80,
        ),
        (
            "gemm 1x1 g16 56->56 60x80",
            Conv2dShape::same(16 * 56, 16 * 56, 1, 1).groups(16),
            60,
            80,
        ),
        (
            "gemm 1x1 g16 224->56 60x80",
            Conv2dShape::same(16 * 224, 16 * 56, 1, 1).groups(16),
            60,
            80,
        ),
        (
            "gemm 1x1 g4 56->56 120x160",
            Conv2dShape::same(4 * 56, 4 * 56, 1, 1).groups(4),
            120,
            160,
        ),
        (
            "dw 5x5 120 120x160",
            Conv2dShape::same(120, 120, 5, 1).groups(120),
            120,
            160,
        ),
    ]
    .into_iter()
    .map(|(name, s, h, w)| BenchConv { name, s, h, w })
    .collect()
}

/// The implementations a bench conv is timed on: the direct kernel alone for
/// a depthwise conv, else generic and fast; Winograd too where it applies.
fn bench_paths(s: &Conv2dShape) -> Vec<Path> {
    let mut paths = if s.groups == s.cin && s.groups > 1 {
        vec![Path::Direct(conv2d::Kernel::Auto)]
    } else {
        vec![
            Path::Direct(conv2d::Kernel::Generic),
            Path::Direct(conv2d::Kernel::Fast),
        ]
    };
    if conv2d_winograd::supports(s) {
        paths.push(Path::Winograd);
    }
    paths
}

/// The tensors every path of one bench conv reads and writes.
struct BenchIo {
    x: Tensor,
    y: Tensor,
    wts: Conv2dWeights,
}

/// Times one bench conv on each of its paths.
fn bench_conv(ctx: &std::sync::Arc<cvrecon_engine::vk::Context>, c: &BenchConv) {
    let s = &c.s;
    let x = Tensor::activation(ctx, "x", &[s.cin, c.h, c.w]).unwrap();
    let (oh, ow) = s.out_size(c.h, c.w);
    let y = Tensor::activation(ctx, "y", &[s.cout, oh, ow]).unwrap();
    let wts = Conv2dWeights {
        weight: Tensor::activation(ctx, "w", &[s.k_rows(), s.cout]).unwrap(),
        bias: None,
        blocks: None,
    };
    let io = BenchIo { x, y, wts };
    for path in bench_paths(s) {
        bench_path(ctx, c, &io, path);
    }
}

/// Records the conv three times on one path, runs the graph twice and prints
/// the best of the three (all of a conv's dispatches summed), with the
/// Winograd stages of the last one.
fn bench_path(
    ctx: &std::sync::Arc<cvrecon_engine::vk::Context>,
    c: &BenchConv,
    io: &BenchIo,
    path: Path,
) {
    let (name, s, h, w) = (c.name, &c.s, c.h, c.w);
    let zeros = vec![0f32; s.k_rows() * s.cout];
    let mut g = Graph::new("bench");
    let wino = (0..3)
        .map(|i| {
            matches!(path, Path::Winograd)
                .then(|| WinogradConv::new(ctx, &format!("w{i}"), s, &zeros, None, h, w).unwrap())
        })
        .collect::<Vec<_>>();
    for (i, wc) in wino.iter().enumerate() {
        let label = format!("conv{i}");
        let (input, output) = (Slice::all(&io.x).unwrap(), Slice::all(&io.y).unwrap());
        match path {
            Path::Direct(kernel) => conv2d::record(
                &mut g,
                ctx,
                &label,
                s,
                &io.wts,
                Io::new(input, output),
                kernel,
            )
            .unwrap(),
            Path::Winograd | Path::FastUniform => wc
                .as_ref()
                .unwrap()
                .record(&mut g, ctx, &label, Io::new(input, output))
                .unwrap(),
        }
    }
    let mut cg = g.compile(ctx).unwrap();
    cg.run().unwrap();
    cg.run().unwrap();
    let t = cg.timings().unwrap().unwrap();
    // A conv may be several dispatches ("conv{i}", "conv{i}.tail").
    let best = (0..3)
        .map(|i| {
            let me = format!("conv{i}");
            t.iter()
                .filter(|n| n.label == me || n.label.starts_with(&format!("{me}.")))
                .map(|n| n.nanos)
                .sum::<f64>()
        })
        .fold(f64::INFINITY, f64::min);
    let gf = s.flops(h, w) as f64 / best;
    println!(
        "{name} [{path:?}]: {:.2} ms, {gf:.2} GFLOP/s (direct-conv FLOPs)",
        best / 1e6
    );
    if matches!(path, Path::Winograd) {
        for n in t.iter().filter(|n| n.label.starts_with("conv2.")) {
            println!("    {:.2} ms  {}", n.nanos / 1e6, n.label);
        }
    }
}

/// The dense convs that dominate the 2D stages, generic vs fast kernel in
/// the same run, against the FMA peak measured before and after
/// (`cargo test --profile dev --test gpu conv2d_bench -- --ignored --nocapture`;
/// CVRECON_CONV_TC picks the generic kernel's depthwise channel tile).
#[test]
#[ignore]
fn conv2d_bench() {
    use cvrecon_engine::vk::{Context, ContextOptions};
    let ctx = Context::new(&ContextOptions::from_env()).unwrap();
    let peak = || cvrecon_engine::ops::peak::measure_standard(&ctx).unwrap();
    println!(
        "device storage {:?}, FMA peak before: {:.1?} GFLOP/s",
        ctx.storage(),
        peak()
    );
    let only = std::env::var("CVRECON_CONV_BENCH").ok();
    for c in bench_convs() {
        if only.as_deref().is_some_and(|o| !c.name.contains(o)) {
            continue;
        }
        bench_conv(&ctx, &c);
    }
    println!("FMA peak after: {:.1?} GFLOP/s", peak());
}

#[test]
#[ignore]
fn fma_peak_bench() {
    use cvrecon_engine::vk::{Context, ContextOptions};
    let ctx = Context::new(&ContextOptions::from_env()).unwrap();
    let gf = cvrecon_engine::ops::peak::measure_standard(&ctx).unwrap();
    println!("FMA peak: {gf:?} GFLOP/s");
}
