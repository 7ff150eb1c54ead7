//! Sparse 3D engine benchmarks (issue 6): one level's SPVCNN UNet plus the
//! output layer (kernel maps included, as in torchsparse's timed forward) on
//! the sparse-a voxel sets with the case-a weights, per level.
//!
//! `cargo bench --profile dev --bench sparse` reuses the test build. The
//! figures in the report come from the ignored test
//! `cargo test --test gpu sparse_bench -- --ignored --nocapture`.
//! Needs the shared fixtures (`$CVRECON_SHARED` or `../shared`); without
//! them it benchmarks nothing.

use criterion::{criterion_group, criterion_main, Criterion, Throughput};
use cvrecon_engine::golden::Golden;
use cvrecon_engine::model::{HostModel, Level, StorageDtype};
use cvrecon_engine::sparse::{SparseBudget, SparseUnet};
use cvrecon_engine::vk::{Context, ContextOptions, DType, Graph, Tensor};
use std::path::Path;
use std::sync::Arc;

fn fixtures() -> Option<(Golden, HostModel)> {
    let shared = cvrecon_engine::golden::shared_dir(Path::new(env!("CARGO_MANIFEST_DIR")))?;
    let golden = Golden::open(shared.join("fixtures/sparse-a.safetensors")).ok()?;
    let ckpt = cvrecon_tools::Checkpoint::open(shared.join("fixtures/case-a/model.ckpt")).ok()?;
    let model = cvrecon_tools::convert(&ckpt, StorageDtype::F32).ok()?.model;
    Some((golden, model))
}

fn unet_levels(c: &mut Criterion) {
    let Some((golden, model)) = fixtures() else {
        eprintln!("sparse bench: no shared fixtures (set CVRECON_SHARED); nothing to measure");
        return;
    };
    let ctx: Arc<Context> = match Context::new(&ContextOptions::from_env()) {
        Ok(c) => c,
        Err(e) => panic!("no Vulkan device: {e}"),
    };
    let mut group = c.benchmark_group("sparse_unet");
    group.sample_size(10);
    for level in Level::ALL {
        let l = level.name();
        let coords = golden.int(&format!("{l}.coords")).expect("coords");
        let input = golden.f32(&format!("{l}.input")).expect("input");
        let n = coords.shape[0];
        let mut grid = [1u32; 3];
        let mut c4 = vec![0i32; n * 4];
        for (i, v) in coords.data.chunks(3).enumerate() {
            for a in 0..3 {
                c4[4 * i + a] = v[a] as i32;
                grid[a] = grid[a].max(v[a] as u32 + 3);
            }
        }
        let budget = SparseBudget::new(n, grid);
        let unet = SparseUnet::new(&ctx, &model, level, &budget).expect("unet");
        let ct = Tensor::from_ints(&ctx, "coords", &[n, 4], &c4).expect("coords");
        let nt = Tensor::from_ints(&ctx, "n", &[1], &[n as u32]).expect("count");
        let it = Tensor::activation(&ctx, "input", &[n, unet.in_channels()]).expect("input");
        it.write_f32(&input.data).expect("write");
        let ot = Tensor::activation(&ctx, "out", &[n, unet.out_channels()]).expect("out");
        let lt = Tensor::new(
            &ctx,
            "logits",
            &[n],
            match ctx.storage() {
                cvrecon_engine::vk::StorageMode::F16 => DType::F16,
                cvrecon_engine::vk::StorageMode::F32 => DType::F32,
            },
        )
        .expect("logits");
        let mut g = Graph::new(l);
        unet.record(&mut g, &ct, &nt, &it, &ot, &lt)
            .expect("record");
        let mut cg = g.compile(&ctx).expect("compile");
        group.throughput(Throughput::Elements(n as u64));
        group.bench_function(format!("{l}_{n}_voxels"), |b| {
            b.iter(|| cg.run().expect("run"))
        });
    }
    group.finish();
}

criterion_group!(benches, unet_levels);
criterion_main!(benches);
