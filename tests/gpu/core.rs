//! Vulkan core: graphs, round trips, indirect dispatch, teardown, errors.

use crate::common::*;
use cvrecon_engine::ops::{self, axpy, compact, indirect, reduce, scale};
use cvrecon_engine::vk::{
    Buffer, BufferUsage, Context, ContextOptions, DType, Feature, Graph, ParamBuffer, StorageMode,
    Tensor,
};
use cvrecon_engine::Error;

fn chain(storage: StorageMode) {
    chain_on(Gpu::with_storage(storage), storage);
}

fn chain_on(gpu: Gpu, storage: StorageMode) {
    let ctx = &gpu.ctx;
    let n = 10_007; // not a multiple of the workgroup size
    let mut r = rng(1);
    let x = Tensor::activation(ctx, "x", &[n]).unwrap();
    let y = Tensor::activation(ctx, "y", &[n]).unwrap();
    let z = Tensor::activation(ctx, "z", &[n]).unwrap();
    let out = Tensor::activation(ctx, "out", &[n]).unwrap();
    let partials = Tensor::new(ctx, "partials", &[reduce::MAX_PARTIALS], DType::F32).unwrap();
    let total = Tensor::new(ctx, "total", &[1], DType::F32).unwrap();
    let (a, s) = (1.5f32, 100.0f32);
    let mut g = Graph::new("chain");
    axpy::record(&mut g, ctx, "axpy", a, &x, &y, &z).unwrap();
    reduce::record(&mut g, ctx, "sum", &z, &partials, &total).unwrap();
    scale::record(&mut g, ctx, "normalise", &z, &total, s, &out).unwrap();
    let mut cg = g.compile(ctx).unwrap();
    // axpy -> partial -> final -> scale: each depends on the previous one.
    assert_eq!(cg.barrier_count(), 3, "one barrier per dependent node");

    let round = |v: Vec<f32>| -> Vec<f32> {
        match storage {
            StorageMode::F16 => v.into_iter().map(ops::round_f16).collect(),
            StorageMode::F32 => v,
        }
    };
    for submit in 0..3 {
        let xs = round(random_vec(&mut r, n, 0.0, 1.0));
        let ys = round(random_vec(&mut r, n, 0.0, 1.0));
        x.write_f32(&xs).unwrap();
        y.write_f32(&ys).unwrap();
        cg.run().unwrap();
        let z_ref = round(axpy::reference(a, &xs, &ys));
        let t_ref = reduce::reference(&z_ref);
        let o_ref = scale::reference(&z_ref, t_ref, s);
        check_close(
            &format!("chain[{storage:?}] axpy #{submit}"),
            &z.read_f32().unwrap(),
            &z_ref,
            axpy::TOLERANCE,
            axpy::TOLERANCE,
        );
        let t = total.read_f32().unwrap()[0];
        let rel = ((t - t_ref) / t_ref).abs() as f64;
        println!("chain[{storage:?}] sum #{submit}: gpu {t} cpu {t_ref} rel {rel:.2e}");
        assert!(rel <= reduce::TOLERANCE);
        check_close(
            &format!("chain[{storage:?}] scale #{submit}"),
            &out.read_f32().unwrap(),
            &o_ref,
            scale::TOLERANCE,
            scale::TOLERANCE,
        );
    }
    let timings = cg.timings().unwrap();
    if ctx.timestamps() {
        let t = timings.expect("timestamps");
        assert_eq!(t.len(), 4);
        assert!(t.iter().all(|n| n.nanos >= 0.0));
        println!("node timings: {t:?}");
    }
}

#[test]
fn graph_of_dependent_dispatches_fp16() {
    chain(StorageMode::F16);
}

#[test]
fn graph_of_dependent_dispatches_fp32() {
    chain(StorageMode::F32);
}

/// axpy, the two-pass reduction and scale_by_sum in 128-invocation
/// workgroups (10 007 elements: not a multiple of either size).
#[test]
fn graph_of_dependent_dispatches_workgroup_128() {
    chain_on(Gpu::with_workgroup_128(StorageMode::F16), StorageMode::F16);
}

/// The workgroup size of the 1-D kernels follows the plan: specialized at
/// pipeline creation, reported by the pipeline (every dispatch is sized
/// from it), and within the device's limit under android-baseline.
#[test]
fn workgroup_size_follows_the_plan() {
    use cvrecon_engine::ops::registry;
    use cvrecon_engine::vk::{PipelineDesc, WORKGROUP_SIZE_SPEC};
    for (gpu, want) in [
        (Gpu::new(), None),
        (Gpu::with_workgroup_128(StorageMode::F16), Some(128)),
        (
            Gpu::with_profile(StorageMode::F32, "android-baseline"),
            Some(128),
        ),
    ] {
        let ctx = &gpu.ctx;
        let wg = ctx.policy().workgroup;
        if let Some(w) = want {
            assert_eq!(wg, w, "{}", ctx.policy().workgroup_why);
        }
        assert!(wg <= ctx.info().limits.max_workgroup_invocations);
        let s = registry::AXPY.source(ctx.storage());
        let r = cvrecon_engine::vk::Reflection::of(&s).unwrap();
        assert!(r
            .spec_constants
            .iter()
            .any(|(id, _)| *id == WORKGROUP_SIZE_SPEC));
        let p = ctx
            .pipeline(&PipelineDesc {
                shader: s,
                spec: &[],
                push_bytes: 8,
            })
            .unwrap();
        assert_eq!(p.workgroup_size(), [wg, 1, 1]);
        println!("axpy workgroup {wg} ({})", ctx.policy().workgroup_why);
    }
}

#[test]
fn independent_nodes_share_no_barrier() {
    let gpu = Gpu::new();
    let ctx = &gpu.ctx;
    let t: Vec<Tensor> = (0..4)
        .map(|i| Tensor::activation(ctx, &format!("t{i}"), &[1000]).unwrap())
        .collect();
    let mut g = Graph::new("independent");
    axpy::record(&mut g, ctx, "a", 1.0, &t[0], &t[0], &t[1]).unwrap();
    axpy::record(&mut g, ctx, "b", 1.0, &t[0], &t[0], &t[2]).unwrap();
    axpy::record(&mut g, ctx, "c", 1.0, &t[1], &t[2], &t[3]).unwrap();
    let mut cg = g.compile(ctx).unwrap();
    assert_eq!(
        cg.barrier_count(),
        1,
        "a and b are independent; c depends on both"
    );
    t[0].write_f32(&vec![1.0; 1000]).unwrap();
    cg.run().unwrap();
    assert!(t[3]
        .read_f32()
        .unwrap()
        .iter()
        .all(|v| (*v - 4.0).abs() < 1e-3));
}

#[test]
fn round_trips() {
    let gpu = Gpu::new();
    let ctx = &gpu.ctx;
    let mut r = rng(2);
    for n in [1usize, 7, 1023, 65537] {
        let v = random_vec(&mut r, n, -100.0, 100.0);
        let t32 = Tensor::from_f32(ctx, "rt32", &[n], DType::F32, &v).unwrap();
        assert_eq!(t32.read_f32().unwrap(), v, "f32 round trip n={n}");
        let t16 = Tensor::from_f32(ctx, "rt16", &[n], DType::F16, &v).unwrap();
        let back = t16.read_f32().unwrap();
        let want: Vec<f32> = v.iter().map(|x| ops::round_f16(*x)).collect();
        assert_eq!(
            back, want,
            "f16 round trip n={n} must equal half's rounding"
        );
        let worst = v
            .iter()
            .zip(&back)
            .map(|(a, b)| ((a - b) / a.abs().max(1e-3)).abs())
            .fold(0f32, f32::max);
        assert!(worst <= 1.0 / 1024.0, "f16 relative error {worst}");
        let iv: Vec<i32> = (0..n as i32).map(|i| i * 7 - 3).collect();
        let ti = Tensor::from_ints(ctx, "rti", &[n], &iv).unwrap();
        assert_eq!(ti.read_pod::<i32>().unwrap(), iv);
    }
    // parameter buffers are host-visible and written directly
    let p = ParamBuffer::new(ctx, "params", 64).unwrap();
    p.write(8, &[1.0f32, 2.0, 3.0]).unwrap();
    assert_eq!(p.read::<f32>(8, 3).unwrap(), vec![1.0, 2.0, 3.0]);
    // wrong sizes are errors, not panics
    let t = Tensor::new(ctx, "small", &[4], DType::F32).unwrap();
    assert!(matches!(t.write_f32(&[1.0; 5]), Err(Error::Tensor { .. })));
    assert!(matches!(t.read_pod::<u16>(), Err(Error::Tensor { .. })));
}

/// The one indirect-argument builder against its twin: counts around the
/// 65,535-workgroup split, capped, `div`/`mul` item counts, z, grid-stride
/// clamping and row chunks (with empty chunks past the count); a repeated
/// request reuses its slot; more requests than slots is a named error.
#[test]
fn dispatch_args_match_twin() {
    use indirect::{ArgsPool, IndirectArgs, Request};
    let gpu = Gpu::new();
    let ctx = &gpu.ctx;
    let counts = [0u32, 1, 65_535, 65_536, 200_003, 9_999_999];
    let count = Tensor::new(ctx, "counts", &[counts.len()], DType::U32).unwrap();
    count.write_pod(&counts).unwrap();
    let reqs = |i: u32| {
        [
            Request::new(i, 1),
            Request::new(i, 64).cap(150_000),
            Request::new(i, 3).items(7, 27).z(5),
            Request::new(i, 1).grid_stride(),
            Request::new(i, 256).cap(4_000_000).grid_stride(),
        ]
    };
    let slot = |d: &cvrecon_engine::vk::Dispatch| match d {
        cvrecon_engine::vk::Dispatch::Indirect { offset, .. } => *offset,
        cvrecon_engine::vk::Dispatch::Fixed(_) => u64::MAX,
    };
    let n_req = counts.len() * reqs(0).len();
    let pool = ArgsPool::new(ctx, "pool", n_req as u32).unwrap();
    let mut args = IndirectArgs::new(&pool);
    let mut g = Graph::new("dispatch_args");
    let mut plain = Vec::new();
    for i in 0..counts.len() as u32 {
        for req in reqs(i) {
            let d = args.dispatch(&mut g, ctx, "args", &count, req).unwrap();
            let again = args.dispatch(&mut g, ctx, "args", &count, req).unwrap();
            assert_eq!(slot(&d), slot(&again), "one slot per request");
            plain.push((i, req, d));
        }
    }
    let (cap, len) = (300_000u32, 70_000u32);
    let chunk_req = Request::new(4, 1).cap(cap).items(2, 1);
    let chunks = args
        .chunked(&mut g, ctx, "chunks", &count, chunk_req, len)
        .unwrap();
    assert_eq!(chunks.len() as u32, cap.div_ceil(len));
    let mut cg = g.compile(ctx).unwrap();
    cg.run().unwrap();
    let read = |d: &cvrecon_engine::vk::Dispatch| -> [u32; 3] {
        let cvrecon_engine::vk::Dispatch::Indirect { buffer, offset } = d else {
            panic!("not an indirect dispatch")
        };
        let b = buffer.read_bytes(*offset, 12).unwrap();
        let w: &[u32] = bytemuck::cast_slice(&b);
        [w[0], w[1], w[2]]
    };
    for (i, req, d) in &plain {
        let want = indirect::reference(counts[*i as usize], req, None);
        assert_eq!(read(d), want, "count {} {req:?}", counts[*i as usize]);
        assert!(want[0] <= indirect::MAX_GROUPS && want[1] <= indirect::MAX_GROUPS);
    }
    for (c, (d, rows)) in chunks.iter().enumerate() {
        let want = indirect::reference(counts[4], &chunk_req, Some((c as u32, len)));
        assert_eq!(read(d), want, "chunk {c} rows {rows:?}");
        assert_eq!(rows.start, c as u32 * len);
    }
    // 200,003 rows capped at 300,000 in chunks of 70,000: chunk 2 is
    // partial, chunks 3 and 4 are empty
    assert!(read(&chunks[2].0)[0] > 0);
    assert_eq!(read(&chunks[3].0)[..2], [0, 0]);
    let small = ArgsPool::new(ctx, "small", 1).unwrap();
    let mut one = IndirectArgs::new(&small);
    let mut g = Graph::new("too_many");
    one.dispatch(&mut g, ctx, "a", &count, Request::new(0, 1))
        .unwrap();
    let err = one
        .dispatch(&mut g, ctx, "b", &count, Request::new(1, 1))
        .err()
        .expect("out of slots");
    assert!(err.to_string().contains("too_many"), "{err}");
}

#[test]
fn indirect_dispatch_sized_by_gpu() {
    let gpu = Gpu::new();
    let ctx = &gpu.ctx;
    let n = 5_003;
    let mut r = rng(3);
    let x = Tensor::activation(ctx, "x", &[n]).unwrap();
    let count = Tensor::new(ctx, "count", &[1], DType::U32).unwrap();
    let idx = Tensor::new(ctx, "idx", &[n], DType::U32).unwrap();
    let y = Tensor::activation(ctx, "y", &[n]).unwrap();
    let groups = Tensor::new(ctx, "groups", &[1], DType::U32).unwrap();
    let args = indirect::args_buffer(ctx, "args").unwrap();
    let wg = compact::gather_group_size(ctx).unwrap();
    let mut g = Graph::new("indirect");
    compact::record_compact(&mut g, ctx, "compact", &x, &count, &idx).unwrap();
    let req = indirect::Request::new(0, wg);
    let d = indirect::record(&mut g, ctx, "args", &count, req, &args).unwrap();
    compact::record_gather(&mut g, ctx, "gather", &count, &idx, &x, 3.0, &y, &groups, d).unwrap();
    let mut cg = g.compile(ctx).unwrap();
    for (submit, frac) in [0.5f32, 0.05, 0.95].into_iter().enumerate() {
        let xs: Vec<f32> = (0..n)
            .map(|_| {
                if r.random::<f32>() < frac {
                    r.random_range(0.1..2.0)
                } else {
                    -1.0
                }
            })
            .collect();
        let xs: Vec<f32> = xs.into_iter().map(ops::round_f16).collect();
        x.write_f32(&xs).unwrap();
        cg.run().unwrap();
        let want = compact::reference(&xs, 3.0);
        let c = count.read_pod::<u32>().unwrap()[0] as usize;
        assert_eq!(c, want.len(), "count #{submit}");
        let gr = groups.read_pod::<u32>().unwrap()[0];
        assert_eq!(
            gr,
            indirect::reference(c as u32, &req, None)[0],
            "indirect workgroup count #{submit}"
        );
        let mut got = y.read_f32().unwrap()[..c].to_vec();
        got.sort_by(f32::total_cmp);
        let want16: Vec<f32> = want.into_iter().map(ops::round_f16).collect();
        check_close(
            &format!("indirect gather #{submit} (count {c}, {gr} groups)"),
            &got,
            &want16,
            compact::TOLERANCE,
            compact::TOLERANCE,
        );
    }
}

use rand::Rng;

#[test]
fn teardown_leaks_nothing() {
    let gpu = Gpu::new();
    let ctx = gpu.ctx.clone();
    let log = ctx.validation_log();
    let baseline = ctx.live_objects();
    {
        let x = Tensor::activation(&ctx, "x", &[777]).unwrap();
        let y = Tensor::activation(&ctx, "y", &[777]).unwrap();
        let z = Tensor::activation(&ctx, "z", &[777]).unwrap();
        let mut g = Graph::new("leak");
        axpy::record(&mut g, &ctx, "axpy", 2.0, &x, &y, &z).unwrap();
        let mut cg = g.compile(&ctx).unwrap();
        cg.run().unwrap();
        assert!(ctx.live_objects() > baseline);
        assert!(!ctx.allocator_report().allocations.is_empty());
    }
    ctx.release_staging().unwrap();
    assert_eq!(ctx.live_objects(), baseline, "wrapper objects left alive");
    let report = ctx.allocator_report();
    assert!(
        report.allocations.is_empty(),
        "gpu-allocator reports live allocations: {:?}",
        report.allocations
    );
    assert_eq!(ctx.memory_bytes().0, 0);
    // Destroy the device and instance; the validation layer reports any
    // object still alive at vkDestroyDevice into the (still open) log.
    drop(gpu);
    assert_eq!(Arc::strong_count(&ctx), 1);
    drop(ctx);
    let msgs = log.take();
    assert!(msgs.is_empty(), "teardown messages: {msgs:?}");
}

use std::sync::Arc;

/// Column blocks of a row tensor larger than a descriptor: the fewest
/// blocks that fit, the columns spread evenly over them (each block pads
/// less than one vec4), and values round-trip through every block.
#[test]
fn row_blocks_spread_columns_evenly() {
    let mut rng = rng(29);
    for (rows, cols, limit) in [
        (37, 27, 37 * 4 * 8),
        (64, 21, 64 * 2 * 20),
        (101, 53, 101 * 2 * 20),
        (300, 10, 300 * 4 * 4),
    ] {
        let gpu = Gpu::with_binding_limit(StorageMode::F16, limit as u64);
        let ctx = &gpu.ctx;
        for dtype in [DType::F16, DType::U32] {
            let t = Tensor::rows(ctx, "blocked", rows, cols, dtype).unwrap();
            let b = t.blocks().expect("larger than the limit: blocked");
            let widest = (ctx.binding_limit() as usize / (rows * dtype.size())) / 4 * 4;
            assert_eq!(
                b.count,
                cols.div_ceil(widest),
                "{rows}x{cols} {dtype:?}: fewest blocks"
            );
            assert!(b.width % 4 == 0 && b.width <= widest, "{b:?}");
            assert!(
                b.count * b.width < cols + 4 * b.count,
                "{b:?}: pads a vec4 or more"
            );
            let n = rows * cols;
            if dtype == DType::U32 {
                let want: Vec<u32> = (0..n as u32).map(|i| i * 7 + 1).collect();
                t.write_pod(&want).unwrap();
                assert_eq!(t.read_pod::<u32>().unwrap(), want);
            } else {
                let want = random_vec(&mut rng, n, -2.0, 2.0);
                t.write_f32(&want).unwrap();
                check_close("blocked rows", &t.read_f32().unwrap(), &want, 1e-3, 1e-3);
            }
        }
    }
}

#[test]
fn peak_breakdown_names_the_buffers_live_at_the_peak() {
    let gpu = Gpu::new();
    let ctx = gpu.ctx.clone();
    let mib = 1u64 << 20;
    ctx.reset_peak();
    let base = ctx.memory_bytes().0;
    let a = Buffer::new(&ctx, "pb.a", 6 * mib, BufferUsage::STORAGE).unwrap();
    let b1 = Buffer::new(&ctx, "pb.b", 3 * mib, BufferUsage::STORAGE).unwrap();
    let b2 = Buffer::new(&ctx, "pb.b", 2 * mib, BufferUsage::STORAGE).unwrap();
    drop(a);
    // Live again below the peak: not part of it.
    let c = Buffer::new(&ctx, "pb.c", 4 * mib, BufferUsage::STORAGE).unwrap();
    let (_, peak) = ctx.memory_bytes();
    let rows = ctx.peak_breakdown();
    let bytes = |n: &str| rows.iter().find(|(k, _)| k == n).map(|(_, b)| *b);
    assert!(bytes("pb.a").is_some_and(|b| b >= 6 * mib), "{rows:?}");
    assert!(
        bytes("pb.b").is_some_and(|b| b >= 5 * mib),
        "same names sum: {rows:?}"
    );
    assert_eq!(bytes("pb.c"), None, "{rows:?}");
    assert_eq!(rows[0].0, "pb.a", "largest first: {rows:?}");
    let sum: u64 = rows.iter().map(|(_, b)| b).sum();
    assert!(
        sum <= peak && sum + mib >= peak,
        "sum {sum}, peak {peak} (base {base})"
    );
    // A reset starts a new peak from what is live now.
    drop((b1, b2));
    ctx.reset_peak();
    let rows = ctx.peak_breakdown();
    assert!(rows.iter().any(|(k, _)| k == "pb.c") && !rows.iter().any(|(k, _)| k == "pb.a"));
    drop(c);
}

#[test]
fn missing_feature_is_a_readable_error() {
    let mut o = options(StorageMode::F16);
    o.require = vec![Feature::ShaderFloat16];
    o.mask = vec![Feature::ShaderFloat16];
    let err = Context::new(&o).err().expect("must fail");
    let text = err.to_string();
    println!("{text}");
    assert!(matches!(
        err,
        Error::MissingFeature {
            feature: "shaderFloat16",
            ..
        }
    ));
    assert!(
        text.contains("lacks required feature `shaderFloat16`"),
        "{text}"
    );
    // FP16 storage is optional: without it the context stores FP32 and
    // says so in a note ...
    let mut o = options(StorageMode::F16);
    o.mask = vec![Feature::StorageBuffer16BitAccess];
    let ctx = Context::new(&o).expect("FP32 storage fallback");
    assert_eq!(ctx.storage(), StorageMode::F32);
    assert!(
        ctx.notes()
            .iter()
            .any(|n| n.contains("storageBuffer16BitAccess") && n.contains("FP32")),
        "{:?}",
        ctx.notes()
    );
    drop(ctx);
    // ... unless the caller requires it
    let mut o = options(StorageMode::F16);
    o.require = vec![Feature::StorageBuffer16BitAccess];
    o.mask = vec![Feature::StorageBuffer16BitAccess];
    let err = Context::new(&o).err().expect("must fail");
    assert!(
        err.to_string().contains("storageBuffer16BitAccess"),
        "{err}"
    );
    // a device selector that matches nothing
    let mut o = ContextOptions::default();
    o.device = Some("no-such-gpu".parse().unwrap());
    let err = Context::new(&o).err().expect("must fail");
    assert!(matches!(err, Error::DeviceNotFound { .. }), "{err}");
}

#[test]
fn host_shader_mismatch_is_an_error() {
    use cvrecon_engine::ops::registry;
    use cvrecon_engine::vk::{PipelineDesc, SpecValue};
    let gpu = Gpu::new();
    let src = registry::AXPY.source(gpu.ctx.storage());
    let bad_push = PipelineDesc {
        shader: src,
        spec: &[],
        push_bytes: 12,
    };
    let e = gpu
        .ctx
        .pipeline(&bad_push)
        .err()
        .expect("push size mismatch");
    assert!(matches!(e, Error::InterfaceMismatch { .. }), "{e}");
    assert!(e.to_string().contains("push constants"), "{e}");
    let bad_spec = PipelineDesc {
        shader: src,
        spec: &[(42, SpecValue::U32(1))],
        push_bytes: 8,
    };
    let e = gpu.ctx.pipeline(&bad_spec).err().expect("spec mismatch");
    assert!(e.to_string().contains("specialization constant 42"), "{e}");
}

/// A dispatch binds every binding of the shader by its block name, once:
/// an unknown, a missing and a repeated name are interface errors naming
/// the pipeline and the binding.
#[test]
fn dispatch_binds_by_name() {
    use cvrecon_engine::ops::registry;
    use cvrecon_engine::vk::{Bound, Dispatch, PipelineDesc};
    let gpu = Gpu::new();
    let ctx = &gpu.ctx;
    let p = ctx
        .pipeline(&PipelineDesc {
            shader: registry::AXPY.source(ctx.storage()),
            spec: &[],
            push_bytes: 8,
        })
        .unwrap();
    let t: Vec<Tensor> = (0..3)
        .map(|i| Tensor::activation(ctx, &format!("t{i}"), &[64]).unwrap())
        .collect();
    let push = [64u32, 0];
    let d = || Dispatch::Fixed([1, 1, 1]);
    let mut g = Graph::new("named");
    let cases = [
        (
            vec![("X", &t[0]), ("Y", &t[1]), ("Q", &t[2])],
            "no binding `Q`",
        ),
        (vec![("X", &t[0]), ("Z", &t[2])], "binding `Y` is not bound"),
        (
            vec![("X", &t[0]), ("Y", &t[1]), ("X", &t[1]), ("Z", &t[2])],
            "binding `X` is bound twice",
        ),
    ];
    for (binds, want) in cases {
        let named: Vec<(&str, Bound)> = binds.iter().map(|(n, t)| (*n, (*t).into())).collect();
        let e = g
            .dispatch("bad", &p, &named, &push, d())
            .map(|_| ())
            .expect_err(want);
        assert!(
            matches!(&e, Error::InterfaceMismatch { pipeline, .. } if pipeline == p.label()),
            "{e}"
        );
        assert!(e.to_string().contains(want), "{e}");
    }
    // In any order.
    let named = [
        ("Z", (&t[2]).into()),
        ("X", (&t[0]).into()),
        ("Y", (&t[1]).into()),
    ];
    g.dispatch("good", &p, &named, &push, d()).unwrap();
    assert_eq!(g.len(), 1);
    t[0].write_f32(&[1.0; 64]).unwrap();
    t[1].write_f32(&[2.0; 64]).unwrap();
    g.compile(ctx).unwrap().run().unwrap();
    // push a = 0 (bits of 0u32): z = y
    assert!(t[2]
        .read_f32()
        .unwrap()
        .iter()
        .all(|v| (v - 2.0).abs() < 1e-3));
}

#[test]
fn uniform_bindings_are_reflected_and_checked() {
    use cvrecon_engine::ops::conv2d::ConvPush;
    use cvrecon_engine::ops::registry;
    use cvrecon_engine::vk::{
        Access, Binding, BindingKind, Bound, Dispatch, Graph, PipelineDesc, Reflection, Tensor,
    };
    let gpu = Gpu::new();
    let src = registry::CONV2D_FAST_U.source(gpu.ctx.storage());
    let r = Reflection::of(&src).unwrap();
    let wq = r.bindings.iter().find(|b| b.name == "Wq").expect("Wq");
    assert_eq!(
        (wq.binding, wq.kind, wq.count, wq.access),
        (6, BindingKind::Uniform, 12, Access::Read)
    );
    assert!(r
        .bindings
        .iter()
        .filter(|b| b.name != "Wq")
        .all(|b| b.kind == BindingKind::Storage && b.count == 1));
    let p = gpu
        .ctx
        .pipeline(&PipelineDesc {
            shader: src,
            spec: &[],
            push_bytes: std::mem::size_of::<ConvPush>(),
        })
        .unwrap();
    assert_eq!(p.descriptor_count(), 21);
    let t = Tensor::new(&gpu.ctx, "t", &[40000], cvrecon_engine::vk::DType::F32).unwrap();
    let push = ConvPush::default();
    let mut g = Graph::new("uniform");
    let named = |wq: Vec<Binding>| -> Vec<(&str, Bound)> {
        let mut v: Vec<(&str, Bound)> =
            ["In", "Wt", "Bias", "Pro", "Res", "Out", "Xq", "ResQ", "Yq"]
                .into_iter()
                .map(|n| (n, (&t).into()))
                .collect();
        v.push(("Wq", wq.into()));
        v
    };
    // One descriptor too few for the array binding.
    let few = named((0..11).map(|_| (&t).into()).collect());
    let e = g
        .dispatch("few", &p, &few, &push, Dispatch::Fixed([1, 1, 1]))
        .map(|_| ())
        .expect_err("descriptor count");
    assert!(matches!(e, Error::InterfaceMismatch { .. }), "{e}");
    assert!(
        e.to_string().contains("`Wq` takes 12 descriptors, got 11"),
        "{e}"
    );
    // A uniform range over maxUniformBufferRange, then one off the offset alignment.
    let max = u64::from(gpu.ctx.info().limits.max_uniform_buffer_range);
    for (off, size) in [(0, max + 16), (4, 64)] {
        let mut wq: Vec<Binding> = (0..12).map(|_| (&t).into()).collect();
        wq[0] = Binding::range(t.buffer(), off, size);
        let e = g
            .dispatch("big", &p, &named(wq), &push, Dispatch::Fixed([1, 1, 1]))
            .map(|_| ())
            .expect_err("uniform range");
        assert!(e.to_string().contains("maxUniformBufferRange"), "{e}");
    }
}

/// The `TEXEL_X` sparse builds reflect their kernel map, input and weights
/// as one storage texel buffer each, in the declared formats, in every
/// build (a column-blocked map or input is one view over its blocks); the
/// residual and output keep their column blocks. A dispatch checks each
/// view's texel count and offset, with a named error.
#[test]
fn texel_bindings_are_reflected_and_checked() {
    use cvrecon_engine::ops::registry;
    use cvrecon_engine::sparse::conv::SparseConvPush;
    use cvrecon_engine::vk::{
        Access, Binding, BindingKind, Bound, DType, Dispatch, Graph, PipelineDesc, Reflection,
        Tensor, TexelFormat, SEG_BUILDS,
    };
    for (mode, quad) in [
        (StorageMode::F16, TexelFormat::Rgba16Uint),
        (StorageMode::F32, TexelFormat::Rgba32Uint),
    ] {
        for (shader, blocks) in [
            (registry::SPARSE_CONV_ROWS_TEXEL, 1),
            (registry::SPARSE_CONV_FAST_TEXEL_SEG, SEG_BUILDS[0]),
            (registry::SPARSE_CONV_ROWS_TEXEL_SEG8, SEG_BUILDS[1]),
        ] {
            let r = Reflection::of(&shader.source(mode)).unwrap();
            let kinds: Vec<(&str, BindingKind, usize)> = r
                .bindings
                .iter()
                .map(|b| (b.name.as_str(), b.kind, b.count as usize))
                .collect();
            let st = BindingKind::Storage;
            assert_eq!(
                kinds,
                [
                    ("C", st, 1),
                    ("map", BindingKind::Texel(TexelFormat::R32Uint), 1),
                    ("x", BindingKind::Texel(quad), 1),
                    ("W", BindingKind::Texel(quad), 1),
                    ("B", st, 1),
                    ("res", st, blocks),
                    ("outv", st, blocks),
                ],
                "{}",
                shader.name
            );
            assert!(r
                .bindings
                .iter()
                .all(|b| b.access == Access::Read || b.name == "outv"));
        }
    }
    // A view past maxTexelBufferElements (its range is checked before the
    // buffer's size), then one off minTexelBufferOffsetAlignment.
    let gpu = Gpu::new();
    let ctx = &gpu.ctx;
    if !ctx.policy().sparse_texel.on {
        return; // no TEXEL_X pipelines on this device
    }
    let limits = ctx.info().limits;
    let p = ctx
        .pipeline(&PipelineDesc {
            shader: registry::SPARSE_CONV_ROWS_TEXEL.source(ctx.storage()),
            spec: &[],
            push_bytes: std::mem::size_of::<SparseConvPush>(),
        })
        .unwrap();
    let small = Tensor::new(ctx, "small", &[64], DType::U32).unwrap();
    let quads = Tensor::new(ctx, "quads", &[256], DType::F32).unwrap();
    let push = SparseConvPush::default();
    let texel = 4 * ctx.storage().dtype().size() as u64;
    let too_many = (u64::from(limits.max_texel_buffer_elements) + 1) * texel;
    let mut cases = vec![(
        "too many texels",
        Binding::range(quads.buffer(), 0, too_many),
    )];
    if limits.min_texel_buffer_offset_alignment > 8 {
        cases.push(("misaligned", Binding::range(quads.buffer(), 8, 64)));
    }
    for (what, x) in cases {
        let named: Vec<(&str, Bound)> = ["C", "map", "x", "W", "B", "res", "outv"]
            .into_iter()
            .map(|n| match n {
                "x" => (n, x.clone().into()),
                _ => (n, (&small).into()),
            })
            .collect();
        let e = Graph::new("texel")
            .dispatch(what, &p, &named, &push, Dispatch::Fixed([1, 1, 1]))
            .map(|_| ())
            .expect_err(what);
        let max = format!(
            "maxTexelBufferElements {}",
            limits.max_texel_buffer_elements
        );
        assert!(
            e.to_string().contains(&max) && e.to_string().contains("`x`"),
            "{what}: {e}"
        );
    }
    let msgs = ctx.validation_log().take();
    assert!(msgs.is_empty(), "{msgs:?}");
}

#[test]
fn every_registered_shader_reflects() {
    use cvrecon_engine::ops::registry;
    use cvrecon_engine::vk::Reflection;
    for s in registry::ALL {
        for mode in [StorageMode::F16, StorageMode::F32] {
            let r = Reflection::of(&s.source(mode)).unwrap_or_else(|e| panic!("{}: {e}", s.name));
            assert!(r.workgroup_size.iter().all(|&w| w > 0), "{}", s.name);
            assert!(!r.bindings.is_empty(), "{}", s.name);
            // What binding by name relies on: unique names, and Vulkan
            // bindings 0, 1, 2, ... without gaps.
            let mut next = 0;
            for (i, b) in r.bindings.iter().enumerate() {
                assert!(!b.name.is_empty(), "{}: binding {}", s.name, b.binding);
                assert!(
                    r.bindings[..i].iter().all(|o| o.name != b.name),
                    "{}: `{}` twice",
                    s.name,
                    b.name
                );
                for (n, _) in b.vk_bindings() {
                    assert_eq!(n, next, "{}: `{}`", s.name, b.name);
                    next += 1;
                }
            }
        }
    }
}

/// The column blocks `NAME_b0 ..` of a `SEGMENTED` build (shaders/seg.glsl)
/// are one binding `NAME` of 4 consecutive bindings, 8 in the `SEG8` build
/// (vk::SEG_BUILDS) but for the kernel map, 4 in both; the plain build has
/// `NAME` as one binding. The `SEG8` conv fits 31 storage descriptors (the
/// desktop baseline's per-stage limit).
#[test]
fn column_blocks_reflect_as_one_binding() {
    use cvrecon_engine::ops::registry;
    use cvrecon_engine::vk::{Reflection, SEG_BUILDS};
    let names = ["C", "map", "x", "W", "B", "res", "outv"];
    for (shader, map, blocks) in [
        (registry::SPARSE_CONV, 1, 1),
        (registry::SPARSE_CONV_SEG, SEG_BUILDS[0], SEG_BUILDS[0]),
        (registry::SPARSE_CONV_SEG8, SEG_BUILDS[0], SEG_BUILDS[1]),
    ] {
        let r = Reflection::of(&shader.source(StorageMode::F16)).unwrap();
        let got: Vec<&str> = r.bindings.iter().map(|b| b.name.as_str()).collect();
        assert_eq!(got, names, "{}", shader.name);
        assert_eq!(r.bindings[1].count as usize, map, "{} map", shader.name);
        let x = &r.bindings[2];
        assert_eq!((x.binding, x.count as usize), (1 + map as u32, blocks));
        assert_eq!(x.vk_bindings().count(), blocks);
        assert!(x.vk_bindings().all(|(_, n)| n == 1));
        for b in [5, 6] {
            assert_eq!(
                r.bindings[b].count as usize, blocks,
                "{}",
                r.bindings[b].name
            );
        }
        let storage: u32 = r.bindings.iter().map(|b| b.count).sum();
        assert!(
            storage <= 31,
            "{}: {storage} storage descriptors",
            shader.name
        );
    }
}

#[test]
fn validation_messages_are_caught() {
    // The harness must be able to fail: a zero-sized buffer is invalid usage.
    let gpu = Gpu::new();
    let info = ash::vk::BufferCreateInfo::default()
        .size(0)
        .usage(ash::vk::BufferUsageFlags::STORAGE_BUFFER);
    let d = gpu.ctx.ash_device();
    // SAFETY: deliberately invalid create info (size 0); the driver still
    // returns a handle or an error, and we destroy whatever it returns.
    if let Ok(b) = unsafe { d.create_buffer(&info, None) } {
        unsafe { d.destroy_buffer(b, None) };
    }
    let msgs = gpu.ctx.validation_log().take();
    assert!(
        msgs.iter()
            .any(|m| m.contains("VUID-VkBufferCreateInfo-size")),
        "{msgs:?}"
    );
}

#[test]
fn specialization_constants_and_bandwidth_kernel() {
    copy_on(Gpu::new());
    copy_on(Gpu::with_workgroup_128(StorageMode::F16));
}

fn copy_on(gpu: Gpu) {
    use cvrecon_engine::ops::copy;
    let ctx = &gpu.ctx;
    let n = 4 * 3001;
    let v = random_vec(&mut rng(5), n, -4.0, 4.0);
    let x = Tensor::from_f32(ctx, "x", &[n], DType::F16, &v).unwrap();
    for items in [1, 4] {
        let y = Tensor::activation(ctx, "y", &[n]).unwrap();
        let mut g = Graph::new("copy");
        copy::record(&mut g, ctx, "copy", &x, &y, items).unwrap();
        g.compile(ctx).unwrap().run().unwrap();
        assert_eq!(
            y.read_f32().unwrap(),
            x.read_f32().unwrap(),
            "ITEMS={items}"
        );
    }
}

#[test]
fn pipeline_cache_round_trip() {
    use cvrecon_engine::ops::copy;
    let dir = std::env::temp_dir().join(format!("cvrecon-pc-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let path = dir.join("pipelines.bin");
    for round in 0..2 {
        let mut o = options(StorageMode::F16);
        o.pipeline_cache = Some(path.clone());
        let ctx = Context::new(&o).unwrap();
        let log = ctx.validation_log();
        let x = Tensor::activation(&ctx, "x", &[16]).unwrap();
        let y = Tensor::activation(&ctx, "y", &[16]).unwrap();
        let mut g = Graph::new("pc");
        copy::record(&mut g, &ctx, "copy", &x, &y, 1).unwrap();
        g.compile(&ctx).unwrap().run().unwrap();
        drop((x, y));
        drop(ctx);
        assert!(log.is_empty(), "round {round}: {:?}", log.take());
        let len = std::fs::metadata(&path).map(|m| m.len()).unwrap_or(0);
        assert!(len > 0, "cache file written in round {round}");
    }
    let _ = std::fs::remove_dir_all(&dir);
}

#[test]
fn sync_validation_sees_missing_barriers() {
    // Without the derived barriers, axpy -> axpy on the same buffer is a
    // read-after-write hazard that synchronization validation reports; with
    // them (every other test) it is clean.
    let gpu = Gpu::new();
    let ctx = &gpu.ctx;
    let t: Vec<Tensor> = (0..3)
        .map(|i| Tensor::activation(ctx, &format!("t{i}"), &[512]).unwrap())
        .collect();
    let mut g = Graph::new("no-barriers").without_derived_barriers();
    axpy::record(&mut g, ctx, "first", 1.0, &t[0], &t[0], &t[1]).unwrap();
    axpy::record(&mut g, ctx, "second", 1.0, &t[1], &t[1], &t[2]).unwrap();
    g.compile(ctx).unwrap().run().unwrap();
    let msgs = ctx.validation_log().take();
    assert!(
        msgs.iter().any(|m| m.contains("SYNC-HAZARD")),
        "expected a sync hazard, got {msgs:?}"
    );
}

/// The kernel plan under each profile and on a 4-lane device (the plan is
/// pure: no context is created).
#[test]
fn plans_choose_kernels_that_fit_the_device() {
    use cvrecon_engine::vk::{enumerate_devices, DevicePlan};
    let devices = enumerate_devices().unwrap();
    // The device's features and limits with 8-lane subgroups (lavapipe's),
    // so the plans below do not depend on the lane count the run has.
    let mut eight = devices[0].clone();
    eight.subgroup_size = 8;
    eight.subgroup_sizes = (8, 8);
    let dev = &eight;
    let plan = |info: &cvrecon_engine::vk::DeviceInfo, profile: Option<&str>| {
        let mut o = ContextOptions::from_env();
        o.profile = profile.map(String::from);
        DevicePlan::new(info, &o).unwrap().policy
    };
    let a = plan(dev, Some("android-baseline"));
    assert_eq!(a.workgroup, 128, "{}", a.workgroup_why);
    assert!(!a.fusion_subgroups.on && !a.fast_conv.on && !a.winograd.on);
    // The subgroup sparse kernels follow the dense fast conv's needs.
    assert!(!a.sparse_fast.on, "{}", a.sparse_fast.why);
    let n = plan(dev, Some("no-subgroups"));
    assert!(!n.sparse_fast.on, "{}", n.sparse_fast.why);
    assert!(
        !n.fusion_subgroups.on && !n.fast_conv.on,
        "{}",
        n.fusion_subgroups.why
    );
    assert_eq!(n.workgroup, plan(dev, None).workgroup);
    let mut four = dev.clone();
    four.subgroup_size = 4;
    four.subgroup_sizes = (4, 4);
    let f = plan(&four, None);
    assert!(
        !f.sparse_fast.on && !f.sparse_fast_supported(),
        "{}",
        f.sparse_fast.why
    );
    let d = plan(dev, None);
    assert_eq!(
        d.sparse_fast.on, d.fast_conv_supported,
        "{}",
        d.sparse_fast.why
    );
    assert!(
        !f.fusion_subgroups.on && !f.fast_conv.on,
        "{}",
        f.fusion_subgroups.why
    );
    // Fusion weights from uniform windows: on wherever a stage takes the
    // windows (Vulkan's 12 uniform buffers, android-baseline included), off
    // when switched off or on a device with fewer.
    assert!(
        d.uniform_windows.on && a.uniform_windows.on,
        "{}",
        a.uniform_windows.why
    );
    let mut few = dev.clone();
    few.limits.max_per_stage_uniform_buffers = 8;
    let w = plan(&few, None);
    assert!(
        !w.uniform_windows.on && w.uniform_windows.why.contains("8 <"),
        "{}",
        w.uniform_windows.why
    );
    let mut o = ContextOptions::from_env();
    o.kernels.no_uniform_windows = true;
    let off = DevicePlan::new(dev, &o).unwrap().policy;
    assert!(!off.uniform_windows.on, "{}", off.uniform_windows.why);
    // Plane passes: on GPUs with the subgroup sparse kernels, off on CPU
    // devices and without those kernels; the switch forces either way.
    let planes = |info: &cvrecon_engine::vk::DeviceInfo, force: Option<bool>| {
        let mut o = ContextOptions::from_env();
        o.kernels.sparse_planes = force;
        DevicePlan::new(info, &o).unwrap().policy
    };
    assert!(
        !n.sparse_planes.on && !f.sparse_planes.on,
        "{}",
        n.sparse_planes.why
    );
    let own = planes(dev, None);
    assert_eq!(
        own.sparse_planes.on,
        own.sparse_fast.on && !dev.is_cpu(),
        "{}",
        own.sparse_planes.why
    );
    // the same device reported as an integrated GPU
    let mut igpu = dev.clone();
    igpu.device_type = "integrated GPU";
    let g = planes(&igpu, None);
    assert!(
        g.sparse_fast.on && g.sparse_planes.on,
        "{}",
        g.sparse_planes.why
    );
    let on = planes(dev, Some(true));
    assert_eq!(
        on.sparse_planes.on, on.sparse_fast.on,
        "{}",
        on.sparse_planes.why
    );
    let off = planes(dev, Some(false));
    assert!(
        !off.sparse_planes.on && off.sparse_planes.why.contains("CVRECON_SPARSE_PLANES=0"),
        "{}",
        off.sparse_planes.why
    );
    // Texel gathers: on CPU devices with the subgroup sparse kernels in
    // 64-bit words, off on GPUs, without those kernels, in 32-bit pairs and
    // under too few storage images; the switch forces either way.
    let texel = |info: &cvrecon_engine::vk::DeviceInfo, force: Option<bool>, no_int64: bool| {
        let mut o = ContextOptions::from_env();
        o.kernels.sparse_texel = force;
        o.kernels.no_int64 = no_int64;
        DevicePlan::new(info, &o).unwrap().policy
    };
    let own = texel(dev, None, false);
    assert_eq!(
        own.sparse_texel.on,
        own.sparse_fast.on && own.conv_words64.on && dev.is_cpu(),
        "{}",
        own.sparse_texel.why
    );
    assert!(!texel(&igpu, None, false).sparse_texel.on);
    let forced = texel(&igpu, Some(true), false);
    assert!(
        forced.sparse_texel.on && forced.sparse_texel.why.contains("forced"),
        "{}",
        forced.sparse_texel.why
    );
    let off = texel(dev, Some(false), false);
    assert!(
        !off.sparse_texel.on && off.sparse_texel.why.contains("CVRECON_SPARSE_TEXEL=0"),
        "{}",
        off.sparse_texel.why
    );
    let pairs = texel(dev, Some(true), true);
    assert!(!pairs.sparse_texel.on, "{}", pairs.sparse_texel.why);
    assert!(!a.sparse_texel.on && !n.sparse_texel.on && !f.sparse_texel.on);
    let mut few_images = igpu.clone();
    few_images.limits.max_per_stage_storage_images = 2;
    let few = texel(&few_images, Some(true), false);
    assert!(
        !few.sparse_texel.on && few.sparse_texel.why.contains("2 < 3"),
        "{}",
        few.sparse_texel.why
    );
    // 64-bit words: on here; without shaderInt64 (the desktop profile), on
    // MoltenVK or switched off, the fast conv, Winograd and the subgroup
    // sparse kernels take their 32-bit-pair builds.
    assert!(d.conv_words64.on && d.int64, "{}", d.conv_words64.why);
    let mut mvk = dev.clone();
    mvk.moltenvk = true;
    let mut o = ContextOptions::from_env();
    o.kernels.no_int64 = true;
    for (name, k, why) in [
        ("desktop", plan(dev, Some("desktop")), "no shaderInt64"),
        ("MoltenVK", plan(&mvk, None), "MoltenVK"),
        (
            "CVRECON_NO_INT64",
            DevicePlan::new(dev, &o).unwrap().policy,
            "CVRECON_NO_INT64",
        ),
    ] {
        println!("{name}: conv words: {}", k.conv_words64.why);
        assert!(k.fast_conv.on, "{name}: {}", k.fast_conv.why);
        assert!(
            !k.conv_words64.on && k.conv_words64.why.contains(why),
            "{name}"
        );
        assert!(
            k.winograd.on && k.winograd.why.contains("32-bit-pair"),
            "{name}: {}",
            k.winograd.why
        );
        assert!(
            k.sparse_fast.on
                && k.sparse_fast_supported()
                && k.sparse_fast.why.contains("32-bit pairs"),
            "{name}: {}",
            k.sparse_fast.why
        );
    }
    for (name, k) in [
        ("android-baseline", &a),
        ("no-subgroups", &n),
        ("4 lanes", &f),
    ] {
        println!(
            "{name}: workgroup {} ({}); fusion lanes: {}",
            k.workgroup, k.workgroup_why, k.fusion_subgroups.why
        );
    }
}

/// Required subgroup sizes in the plan (pure): a device whose default
/// subgroups are wider than the 8-lane kernels but that can require 8 runs
/// them on required 8-lane subgroups; one that cannot, or cannot go down to
/// 8, keeps the generic kernels; without subgroupSizeControl an 8-lane
/// default is relied on as it is.
#[test]
fn plans_require_the_subgroup_size_their_kernels_need() {
    use cvrecon_engine::vk::{enumerate_devices, DeviceInfo, DevicePlan};
    let devices = enumerate_devices().unwrap();
    let plan = |info: &DeviceInfo| {
        DevicePlan::new(info, &ContextOptions::from_env())
            .unwrap()
            .policy
    };
    let device = |default: u32, sizes: (u32, u32), control: bool| {
        let mut d = devices[0].clone();
        d.subgroup_size = default;
        d.subgroup_sizes = sizes;
        d.features.subgroup_size_control = control;
        d
    };
    // An Intel-like device: 32 by default, 8..32 on request.
    let wide = plan(&device(32, (8, 32), true));
    assert_eq!(
        wide.required_subgroup_size(),
        Some(8),
        "{}",
        wide.subgroup_size_control.why
    );
    assert_eq!(wide.subgroup_size, 8);
    assert!(
        wide.fast_conv.on && wide.sparse_fast.on,
        "{}",
        wide.fast_conv.why
    );
    assert!(
        wide.fast_conv.why.contains("required"),
        "{}",
        wide.fast_conv.why
    );
    // The same device without the feature, and one whose sizes start at 16.
    for (name, d) in [
        ("no control", device(32, (8, 32), false)),
        ("16..64", device(64, (16, 64), true)),
    ] {
        let k = plan(&d);
        assert_eq!(k.required_subgroup_size(), None, "{name}");
        assert!(
            !k.subgroup_size_control.on,
            "{name}: {}",
            k.subgroup_size_control.why
        );
        assert!(
            !k.fast_conv.on && !k.sparse_fast.on,
            "{name}: {}",
            k.fast_conv.why
        );
        assert!(
            k.fast_conv.why.contains("cannot be required"),
            "{name}: {}",
            k.fast_conv.why
        );
    }
    // 8 lanes by default without the feature: as before, nothing required.
    let eight = plan(&device(8, (0, 0), false));
    assert_eq!(eight.required_subgroup_size(), None);
    assert!(eight.fast_conv.on, "{}", eight.fast_conv.why);
    // The profiles that take the feature away.
    for profile in ["android-baseline", "no-subgroups"] {
        let mut o = ContextOptions::from_env();
        o.profile = Some(profile.into());
        let k = DevicePlan::new(&devices[0], &o).unwrap().policy;
        assert_eq!(k.required_subgroup_size(), None, "{profile}");
    }
}

/// On the device: the subgroup kernels' pipelines require the plan's
/// subgroup size (lavapipe takes 8..8), other pipelines none; with
/// subgroupSizeControl masked, none does. The validation layer checks the
/// create infos, and every subgroup kernel of the suite runs on them.
#[test]
fn subgroup_kernel_pipelines_require_their_size() {
    use cvrecon_engine::ops::registry;
    use cvrecon_engine::sparse::conv::SparseConvPush;
    use cvrecon_engine::vk::PipelineDesc;
    for masked in [false, true] {
        let mut o = options(StorageMode::F16);
        if masked {
            o.mask.push(Feature::SubgroupSizeControl);
        }
        let gpu = Gpu::with_options(&o);
        let ctx = &gpu.ctx;
        let want = (!masked && ctx.info().can_require_subgroup_size(8)).then_some(8);
        let k = ctx.policy();
        assert_eq!(
            k.required_subgroup_size(),
            want,
            "{}",
            k.subgroup_size_control.why
        );
        println!(
            "masked {masked}: required size {want:?} ({})",
            k.subgroup_size_control.why
        );
        let make = |s: &registry::OpShader| {
            ctx.pipeline(&PipelineDesc {
                shader: s.source(ctx.storage()),
                spec: &[],
                push_bytes: std::mem::size_of::<SparseConvPush>(),
            })
            .unwrap()
        };
        for s in [&registry::SPARSE_CONV_FAST, &registry::SPARSE_CONV_ROWS] {
            assert!(make(s).reflection().subgroup_ops, "{}", s.name);
            assert_eq!(make(s).required_subgroup_size(), want, "{}", s.name);
        }
        let generic = make(&registry::SPARSE_CONV);
        assert!(!generic.reflection().subgroup_ops);
        assert_eq!(generic.required_subgroup_size(), None);
    }
}

/// Graph transients (vk/graph.rs, "Transients"): in the chain
/// x → t0 → t1 → t2 → t3 → y each transient dies two nodes after it is
/// born, so t2 reuses t0's bytes and t3 reuses t1's: the arena holds two of
/// the four. `t0 = x + t0` reads t0 before writing it, so the zero fill
/// before its first use is what makes each run equal the CPU twin (over
/// memory that t2 and t3 left dirty in the first run). The host cannot read
/// a transient, and another graph cannot use it.
#[test]
fn transients_share_memory_by_lifetime() {
    let gpu = Gpu::with_storage(StorageMode::F32);
    let ctx = &gpu.ctx;
    let n = 1003;
    let xs = random_vec(&mut rng(7), n, -1.0, 1.0);
    let x = Tensor::from_f32(ctx, "x", &[n], DType::F32, &xs).unwrap();
    let y = Tensor::activation(ctx, "y", &[n]).unwrap();
    y.read_f32().unwrap(); // the staging buffers, before the arena is counted
    let mut g = Graph::new("transients");
    let t: Vec<Tensor> = (0..4)
        .map(|i| {
            g.transient(ctx, &format!("t{i}"), &[n], DType::F32)
                .unwrap()
        })
        .collect();
    axpy::record(&mut g, ctx, "t0 = x + t0", 1.0, &x, &t[0], &t[0]).unwrap();
    axpy::record(&mut g, ctx, "t1 = 2 t0 + x", 2.0, &t[0], &x, &t[1]).unwrap();
    axpy::record(&mut g, ctx, "t2 = t1 + t1", 1.0, &t[1], &t[1], &t[2]).unwrap();
    axpy::record(&mut g, ctx, "t3 = t2 / 2 + x", 0.5, &t[2], &x, &t[3]).unwrap();
    axpy::record(&mut g, ctx, "y = t3 + t2", 1.0, &t[3], &t[2], &y).unwrap();
    let e = t[0].read_f32().unwrap_err().to_string();
    assert!(e.contains("graph transient"), "{e}");
    let before = ctx.memory_bytes().0;
    let mut cg = g.compile(ctx).unwrap();
    let arena = ctx.memory_bytes().0 - before;
    let one = t[0].bytes();
    println!("arena {arena} bytes for 4 transients of {one} bytes");
    assert!(
        arena >= 2 * one && arena < 3 * one,
        "arena {arena}, tensor {one}"
    );
    // t0 = x, t1 = 3x, t2 = 6x, t3 = 4x, y = 10x
    let want: Vec<f32> = xs.iter().map(|v| 10.0 * v).collect();
    for run in 0..2 {
        cg.run().unwrap();
        check_close(
            &format!("run {run}"),
            &y.read_f32().unwrap(),
            &want,
            1e-6,
            1e-6,
        );
    }
    let mut other = Graph::new("other");
    axpy::record(&mut other, ctx, "borrow", 1.0, &x, &t[1], &y).unwrap();
    let e = other.compile(ctx).err().unwrap().to_string();
    assert!(e.contains("transient of another graph"), "{e}");
    drop(cg);
    drop(t);
    assert_eq!(
        ctx.memory_bytes().0,
        before,
        "the arena is freed with its transients"
    );
}

/// #17's 4-lane subset: lavapipe with `LP_NATIVE_VECTOR_WIDTH=128` is a real
/// device with 4-lane subgroups. The variable must be set before the driver
/// loads, so this test runs the test binary itself on a parity subset (the
/// front end, RCCV and sparse UNet against their goldens, the fusion and
/// the mesh against their twins), and checks from the
/// children's output that they saw 4-lane subgroups and fell back to the
/// kernels such a device gets. Skipped on other drivers.
#[test]
fn four_lane_lavapipe_passes_the_parity_subset() {
    let gpu = Gpu::new();
    if !gpu.ctx.info().driver.contains("llvmpipe") {
        println!("SKIPPED: not lavapipe ({})", gpu.ctx.info().driver);
        return;
    }
    drop(gpu);
    let subset = [
        "frontend::frontend_parity_fp16",
        "rccv::rccv_parity_fp16",
        "fusion::fusion_fused_fp16",
        "fusion::fusion_fused_case_a_weights",
        "sparse::sparse_unet_parity_fp16",
        "sparse::sparse_conv_fast_matches_twin",
        "mesh::mesh_gpu_matches_cpu_f16",
    ];
    let exe = std::env::current_exe().unwrap();
    let out = std::process::Command::new(exe)
        .args(subset)
        .args(["--exact", "--nocapture", "--test-threads", "1"])
        .env("LP_NATIVE_VECTOR_WIDTH", "128")
        .output()
        .unwrap();
    let stdout = String::from_utf8_lossy(&out.stdout);
    let stderr = String::from_utf8_lossy(&out.stderr);
    let passed = format!("test result: ok. {} passed", subset.len());
    assert!(
        out.status.success() && stdout.contains(&passed),
        "4-lane subset failed ({}):\n{stdout}\n{stderr}",
        out.status
    );
    // The children planned for 4-lane subgroups: no 8-lane kernels.
    assert!(
        stdout.contains("sparse subgroup kernels: false (4-lane subgroups"),
        "the children did not see 4-lane subgroups:\n{stdout}"
    );
    for line in stdout.lines().filter(|l| l.starts_with("test ")) {
        println!("4 lanes: {line}");
    }
}
