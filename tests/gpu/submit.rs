//! Submissions and waits: a graph runs as node batches within the context's
//! submission budget, a wait that times out is a named error that leaves
//! the work pending (never freed under the GPU), and a mapped buffer the GPU
//! may still use refuses host access until the graph has settled.

use crate::common::*;
use cvrecon_engine::ops::peak;
use cvrecon_engine::vk::{Binding, Buffer, BufferUsage, Graph, ParamBuffer, StorageMode};
use cvrecon_engine::Error;
use rand::Rng;
use std::sync::Arc;
use std::time::{Duration, Instant};

/// FMA-peak work of a few hundred ms on lavapipe (≈ 2 GFLOP per node).
const GROUPS: u32 = 64;
const ITERS: u32 = 16_384;
/// Bytes an FMA-peak node of `GROUPS` writes (64-wide workgroups, with room).
const OUT_BYTES: u64 = GROUPS as u64 * 1024 * 4;

/// After a forced timeout: the staging area releases without waiting,
/// every wrapper object and allocation is gone, and the context drops.
fn assert_torn_down(gpu: Gpu, ctx: Arc<cvrecon_engine::vk::Context>, baseline: i64) {
    ctx.release_staging().unwrap();
    assert_eq!(ctx.live_objects(), baseline, "wrapper objects left alive");
    assert!(
        ctx.allocator_report().allocations.is_empty(),
        "allocations left"
    );
    drop(gpu);
    drop(ctx);
}

/// A staging copy whose wait times out keeps running on the device, and
/// its raw handles keep nothing alive: dropping the buffer it copies into
/// must wait for the device before the memory is freed (else lavapipe's
/// queue thread faults in the copy, which `cvrecon reconstruct
/// --fence-timeout-ms 1` did in 3 of 13 runs at load 4), and the transfer
/// path must work again afterwards. The validation layer reports memory
/// freed while in use.
#[test]
fn timed_out_staging_copy_is_settled_before_its_buffer_is_freed() {
    let mut o = options(StorageMode::F16);
    o.fence_timeout = Some(Duration::from_micros(1));
    let gpu = Gpu::with_options(&o);
    let ctx = gpu.ctx.clone();
    let baseline = ctx.live_objects();
    let bytes = 32 << 20;
    let data = vec![0x5au8; bytes];
    let mut timed_out = 0;
    for i in 0..4 {
        let b = Buffer::new(
            &ctx,
            &format!("upload{i}"),
            bytes as u64,
            BufferUsage::STORAGE,
        )
        .unwrap();
        match b.write_bytes(0, &data) {
            Err(Error::Timeout { .. }) => timed_out += 1,
            Err(e) => panic!("{e}"),
            Ok(()) => {}
        }
        drop(b);
    }
    assert!(timed_out > 0, "no 32 MiB copy outlasted a 1 µs fence wait");
    // The drop settled the pending copy: releasing the staging area waits
    // for nothing (with a copy still pending it would time out again).
    assert_torn_down(gpu, ctx, baseline);
    // A round trip in the same process, with the device's own policy.
    let gpu = Gpu::new();
    let b = Buffer::new(&gpu.ctx, "after", 256, BufferUsage::STORAGE).unwrap();
    let want: Vec<u8> = (0..=255u8).collect();
    b.write_bytes(0, &want).unwrap();
    assert_eq!(b.read_bytes(0, 256).unwrap(), want);
}

#[test]
fn forced_fence_timeout_is_an_error_and_teardown_waits_for_the_device() {
    let mut o = options(StorageMode::F16);
    o.fence_timeout = Some(Duration::from_millis(5));
    let gpu = Gpu::with_options(&o);
    let ctx = gpu.ctx.clone();
    assert_eq!(ctx.submit_policy().fence_timeout, Duration::from_millis(5));
    let baseline = ctx.live_objects();
    {
        // A mapped (host-visible) output, so the host-access guard is exercised.
        let out = ParamBuffer::new(&ctx, "timeout.out", OUT_BYTES).unwrap();
        let mut g = Graph::new("long");
        for i in 0..3 {
            let b = Binding::whole(out.buffer());
            peak::record(&mut g, &ctx, &format!("long.fma{i}"), b, GROUPS, ITERS).unwrap();
        }
        let mut cg = g.compile(&ctx).unwrap();
        let t0 = Instant::now();
        let err = cg.run().err().expect("a 5 ms fence timeout must fire");
        let text = err.to_string();
        println!("{text} (after {:.1} ms)", t0.elapsed().as_secs_f64() * 1e3);
        assert!(
            matches!(&err, Error::Timeout { limit_ms: 5, .. }),
            "{err:?}"
        );
        assert!(
            text.contains("graph `long`") && text.contains("long.fma0"),
            "{text}"
        );
        // The GPU may still write the buffer: the host may not touch it.
        let w = out
            .write(0, &[1.0f32])
            .err()
            .expect("write while in flight");
        assert!(w.to_string().contains("timeout.out"), "{w}");
        assert!(out.buffer().in_flight());
        // Teardown waits for the device before anything is freed.
        drop(cg);
        assert!(!out.buffer().in_flight(), "settled at teardown");
        out.write(0, &[1.0f32]).unwrap();
    }
    assert_torn_down(gpu, ctx, baseline);

    // A second run in the same process, with the device's own policy.
    let gpu = Gpu::new();
    let ctx = gpu.ctx.clone();
    let out = Arc::new(Buffer::new(&ctx, "rerun.out", OUT_BYTES, BufferUsage::STORAGE).unwrap());
    let mut g = Graph::new("rerun");
    peak::record(&mut g, &ctx, "rerun.fma", Binding::whole(&out), GROUPS, 64).unwrap();
    let mut cg = g.compile(&ctx).unwrap();
    cg.run().unwrap();
    let v: Vec<f32> = bytemuck::pod_collect_to_vec(&out.read_bytes(0, 64 * 4).unwrap());
    assert!(v.iter().all(|x| x.is_finite()), "{v:?}");
}

/// A chain of dependent copies, every node its own submission: the data
/// arrives intact (the derived barriers hold across submissions) and the
/// progress callback sees every node.
#[test]
fn one_node_submissions_keep_the_chain_of_dependencies() {
    let mut o = options(StorageMode::F16);
    o.submit_budget = Some(Duration::from_nanos(1));
    let gpu = Gpu::with_options(&o);
    let ctx = &gpu.ctx;
    let mut r = rng(20);
    let words: Vec<u32> = (0..4099).map(|_| r.random()).collect();
    let bytes = (words.len() * 4) as u64;
    let bufs: Vec<Arc<Buffer>> = (0..7)
        .map(|i| {
            Arc::new(Buffer::new(ctx, &format!("chain.{i}"), bytes, BufferUsage::STORAGE).unwrap())
        })
        .collect();
    bufs[0]
        .write_bytes(0, bytemuck::cast_slice(&words))
        .unwrap();
    let mut g = Graph::new("chain");
    for i in 0..6 {
        g.fill(
            &format!("chain.clear{}", i + 1),
            Binding::whole(&bufs[i + 1]),
            0,
        )
        .unwrap();
        g.copy(
            &format!("chain.copy{i}"),
            Binding::whole(&bufs[i]),
            Binding::whole(&bufs[i + 1]),
        )
        .unwrap();
    }
    let mut cg = g.compile(ctx).unwrap();
    for run in 0..2 {
        let mut seen = Vec::new();
        cg.run_with(&mut |done, total| seen.push((done, total)))
            .unwrap();
        assert_eq!(cg.batches().len(), 12, "run {run}: one node per submission");
        assert_eq!(seen.last(), Some(&(12, 12)), "{seen:?}");
        assert!(seen.windows(2).all(|w| w[0].0 < w[1].0), "{seen:?}");
        let got: Vec<u32> =
            bytemuck::pod_collect_to_vec(&bufs[6].read_bytes(0, bytes as usize).unwrap());
        assert_eq!(got, words, "run {run}");
    }
    let t = cg.timings().unwrap();
    assert!(t.is_none_or(|t| t.len() == 12));
}

/// With the device's budget a light graph runs as one submission once its
/// nodes are measured (the first run measures the first node of each kind
/// on its own).
#[test]
fn a_light_graph_runs_as_one_submission_once_measured() {
    let gpu = Gpu::new();
    let ctx = &gpu.ctx;
    let a = Arc::new(Buffer::new(ctx, "light.a", 4096, BufferUsage::STORAGE).unwrap());
    let b = Arc::new(Buffer::new(ctx, "light.b", 4096, BufferUsage::STORAGE).unwrap());
    let mut g = Graph::new("light");
    for i in 0..8 {
        g.fill(&format!("light.fill{i}"), Binding::whole(&a), i)
            .unwrap();
        g.copy(
            &format!("light.copy{i}"),
            Binding::whole(&a),
            Binding::whole(&b),
        )
        .unwrap();
    }
    let mut cg = g.compile(ctx).unwrap();
    cg.run().unwrap();
    let first = cg.batches().len();
    cg.run().unwrap();
    println!(
        "light graph: {first} submissions on the first run, {} on the second",
        cg.batches().len()
    );
    assert!(first >= 2, "the first run measures before it batches");
    assert_eq!(cg.batches().len(), 1);
    let covered: usize = cg.batches().iter().map(|b| b.nodes.len()).sum();
    assert_eq!(covered, 16);
    let got: Vec<u32> = bytemuck::pod_collect_to_vec(&b.read_bytes(0, 4096).unwrap());
    assert!(got.iter().all(|&v| v == 7));
}
