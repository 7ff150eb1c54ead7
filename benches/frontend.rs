//! 2D front end and cost-volume benchmarks at 640×480 on seeded models
//! (issues 4 and 5): matching encoder per frame, pyramid per keyframe, cost
//! volume and RCCV per keyframe in the reduced 32 × 1 and released 64 × 7
//! configurations.
//!
//! `cargo bench --profile dev --bench frontend` reuses the test build.

use criterion::{criterion_group, criterion_main, Criterion};
use cvrecon_engine::cost_volume::{CostVolume, CostVolumeConfig, CvWeights};
use cvrecon_engine::frontend::{FeaturePyramid, MatchingEncoder};
use cvrecon_engine::model::StorageDtype;
use cvrecon_engine::rccv::RccvStage;
use cvrecon_engine::vk::{Binding, Context, ContextOptions, Graph, Tensor};

fn stages(c: &mut Criterion) {
    let ctx = match Context::new(&ContextOptions::from_env()) {
        Ok(c) => c,
        Err(e) => panic!("no Vulkan device: {e}"),
    };
    let model = cvrecon_demo::seeded_model(0, StorageDtype::F32).expect("seeded model");
    let (h, w) = (480, 640);
    let rgb: Vec<u8> = (0..h * w * 3).map(|i| (i * 7 % 251) as u8).collect();
    let mut g = c.benchmark_group("frontend_640x480");
    g.sample_size(10)
        .measurement_time(std::time::Duration::from_secs(20));
    let mut enc = MatchingEncoder::new(&ctx, &model, h, w, 8).expect("encoder");
    g.bench_function("matching_encoder_per_frame", |b| {
        b.iter(|| enc.encode(&rgb, 0).expect("encode"))
    });
    let mut pyr = FeaturePyramid::new(&ctx, &model, h, w).expect("pyramid");
    let pose = [
        [1.0, 0.0, 0.0, 0.0],
        [0.0, 1.0, 0.0, 0.0],
        [0.0, 0.0, 1.0, 0.0],
        [0.0, 0.0, 0.0, 1.0],
    ];
    let k = [[577.87, 0.0, 319.5], [0.0, 577.87, 239.5], [0.0, 0.0, 1.0]];
    g.bench_function("pyramid_per_keyframe", |b| {
        b.iter(|| pyr.run(&rgb, &pose, &k).expect("pyramid"))
    });
    // The cost volume and RCCV for the reduced (32 × 1) and released (64 × 7)
    // configurations; the 2D features do not depend on D and C.
    for (d, cvc) in [(32, 1), (64, 7)] {
        let seed = cvrecon_demo::DEFAULT_MODEL_SEED;
        let m =
            cvrecon_demo::seeded_model_dxc(seed, StorageDtype::F32, d, cvc).expect("seeded model");
        let cv = CostVolume::new(
            &ctx,
            CostVolumeConfig {
                h: 60,
                w: 80,
                depth_planes: d,
                frames: 8,
            },
            &CvWeights::from_model(&m).expect("cv weights"),
        )
        .expect("cv");
        let out = Tensor::activation(&ctx, "cv", &[cvc, d, 60, 80]).expect("cv out");
        let mut gr = Graph::new("cv");
        cv.record(&mut gr, enc.output(), Binding::from(&out))
            .expect("record cv");
        let mut cg = gr.compile(&ctx).expect("compile");
        g.bench_function(format!("cost_volume_{d}x{cvc}_per_keyframe"), |b| {
            b.iter(|| cg.run().expect("cv"))
        });
        let rccv =
            RccvStage::new(&ctx, &m, 1, (60, 80), [(30, 40), (60, 80), (120, 160)]).expect("rccv");
        let mut gr = Graph::new("rccv");
        rccv.record(&mut gr, &out, pyr.all_features())
            .expect("record rccv");
        let mut rg = gr.compile(&ctx).expect("compile");
        g.bench_function(format!("rccv_3_levels_{d}x{cvc}_per_keyframe"), |b| {
            b.iter(|| rg.run().expect("rccv"))
        });
    }
    g.finish();
}

criterion_group!(benches, stages);
criterion_main!(benches);
