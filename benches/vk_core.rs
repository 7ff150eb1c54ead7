//! Vulkan core benchmarks (issue 2): submit overhead of a recorded graph vs
//! re-recording the same work, and the bandwidth of a memory-bound FP16
//! kernel next to a host memcpy of the same bytes.
//!
//! `cargo bench --profile dev --bench vk_core` reuses the test build (the GPU
//! side is Mesa's compiled lavapipe either way); `cargo bench` builds release.

use criterion::{criterion_group, criterion_main, BenchmarkId, Criterion, Throughput};
use cvrecon_engine::ops::{axpy, copy};
use cvrecon_engine::vk::{Context, ContextOptions, Graph, Tensor};
use std::sync::Arc;

fn ctx() -> Arc<Context> {
    match Context::new(&ContextOptions::from_env()) {
        Ok(c) => c,
        Err(e) => panic!("no Vulkan device: {e}"),
    }
}

fn small_graph(ctx: &Arc<Context>, t: &[Tensor]) -> Graph {
    let mut g = Graph::new("submit-bench");
    for i in 0..16 {
        let (a, b) = (&t[i % 2], &t[2 + i % 2]);
        if let Err(e) = axpy::record(&mut g, ctx, &format!("axpy{i}"), 1.0, a, a, b) {
            panic!("{e}");
        }
    }
    g
}

fn submit_overhead(c: &mut Criterion) {
    let ctx = ctx();
    let t: Vec<Tensor> = (0..4)
        .map(|i| Tensor::activation(&ctx, &format!("t{i}"), &[1024]).expect("tensor"))
        .collect();
    let mut group = c.benchmark_group("submit_16_dispatches");
    let mut recorded = small_graph(&ctx, &t).compile(&ctx).expect("compile");
    group.bench_function("recorded_once", |b| b.iter(|| recorded.run().expect("run")));
    group.bench_function("rerecorded_each_time", |b| {
        b.iter(|| {
            let mut g = small_graph(&ctx, &t).compile(&ctx).expect("compile");
            g.run().expect("run")
        })
    });
    group.finish();
}

fn bandwidth(c: &mut Criterion) {
    let ctx = ctx();
    let mut group = c.benchmark_group("bandwidth");
    for mib in [4usize, 32] {
        let n = mib << 19; // f16 elements
        let x = Tensor::activation(&ctx, "x", &[n]).expect("x");
        let y = Tensor::activation(&ctx, "y", &[n]).expect("y");
        let mut g = Graph::new("copy");
        copy::record(&mut g, &ctx, "copy", &x, &y, 4).expect("record");
        let mut cg = g.compile(&ctx).expect("compile");
        // read + write
        group.throughput(Throughput::Bytes(2 * (mib as u64) << 20));
        group.bench_with_input(BenchmarkId::new("gpu_fp16_copy", mib), &mib, |b, _| {
            b.iter(|| cg.run().expect("run"))
        });
        let src = vec![1u8; mib << 20];
        let mut dst = vec![0u8; mib << 20];
        group.bench_with_input(BenchmarkId::new("host_memcpy", mib), &mib, |b, _| {
            b.iter(|| {
                dst.copy_from_slice(std::hint::black_box(&src));
                std::hint::black_box(&dst);
            })
        });
    }
    group.finish();
}

criterion_group! {
    name = benches;
    config = Criterion::default().sample_size(20).measurement_time(std::time::Duration::from_secs(3));
    targets = submit_overhead, bandwidth
}
criterion_main!(benches);
