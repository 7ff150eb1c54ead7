//! The small dense ops of the 2D front end against their CPU twins.

use crate::common::*;
use cvrecon_engine::ops::conv2d::Act;
use cvrecon_engine::ops::{image, norm, pool, resize, round_f16, view_encoding};
use cvrecon_engine::vk::{DType, Graph, ParamBuffer, StorageMode, Tensor};

fn q(v: Vec<f32>) -> Vec<f32> {
    v.into_iter().map(round_f16).collect()
}

#[test]
fn maxpool_upsample_image() {
    maxpool_upsample_image_on(Gpu::new());
}

/// The same elementwise maps in workgroups of 128.
#[test]
fn maxpool_upsample_image_workgroup_128() {
    maxpool_upsample_image_on(Gpu::with_workgroup_128(StorageMode::F16));
}

fn maxpool_upsample_image_on(gpu: Gpu) {
    let ctx = &gpu.ctx;
    let mut r = rng(11);
    let (c, h, w) = (5, 13, 21);
    let xs = q(random_vec(&mut r, c * h * w, -2.0, 2.0));
    let x = Tensor::from_f32(ctx, "x", &[c, h, w], DType::F16, &xs).unwrap();
    let mp = Tensor::activation(ctx, "mp", &[c, h - 1, w - 1]).unwrap();
    let up = Tensor::activation(ctx, "up", &[c, 2 * h, 2 * w]).unwrap();
    let (ih, iw) = (7, 9);
    let rgb: Vec<u8> = (0..ih * iw * 3)
        .map(|_| rand::Rng::random::<u8>(&mut r))
        .collect();
    let packed = Tensor::from_ints(ctx, "rgba", &[ih * iw], &image::pack_rgb(&rgb)).unwrap();
    let img = Tensor::activation(ctx, "img", &[3, ih, iw]).unwrap();
    let mut g = Graph::new("small-ops");
    pool::MAX2.record(&mut g, ctx, "maxpool", &x, &mp).unwrap();
    resize::UP2.record(&mut g, ctx, "up2", &x, &up).unwrap();
    // Not the released model's statistics: the push constants must carry them.
    let norm = image::PixelNorm {
        mean: [90.5, 130.25, 60.0],
        std: [40.0, 95.5, 20.25],
    };
    image::record(&mut g, ctx, "normalize", &packed, &img, &norm).unwrap();
    g.compile(ctx).unwrap().run().unwrap();
    check_close(
        "maxpool2",
        &mp.read_f32().unwrap(),
        &pool::reference_max2(&xs, c, h, w),
        1e-6,
        1e-6,
    );
    let (mx, mn) = resize::TOLERANCE_F16;
    check_close(
        "upsample2x",
        &up.read_f32().unwrap(),
        &resize::reference_up2(&xs, c, h, w),
        mx,
        mn,
    );
    check_close(
        "normalize_image",
        &img.read_f32().unwrap(),
        &image::reference(&rgb, ih, iw, &norm),
        2e-3,
        5e-4,
    );
}

#[test]
fn instance_norm_stats_and_affine() {
    instance_norm_on(Gpu::new());
}

/// channel_stats' per-channel reductions over 128 invocations.
#[test]
fn instance_norm_stats_and_affine_workgroup_128() {
    instance_norm_on(Gpu::with_workgroup_128(StorageMode::F16));
}

fn instance_norm_on(gpu: Gpu) {
    let ctx = &gpu.ctx;
    let mut r = rng(12);
    let (c, h, w) = (7, 19, 23);
    // offset mean to exercise the two-pass variance
    let xs = q(random_vec(&mut r, c * h * w, 3.0, 5.0));
    let x = Tensor::from_f32(ctx, "x", &[c, h, w], DType::F16, &xs).unwrap();
    let aff = Tensor::new(ctx, "aff", &[2 * c], DType::F32).unwrap();
    let slots = ParamBuffer::new(ctx, "slots", 16).unwrap();
    slots.write(0, &[0u32, 2, 0, 0]).unwrap();
    let y = Tensor::activation(ctx, "y", &[3, c, h, w]).unwrap();
    let mut g = Graph::new("instnorm");
    norm::record_stats(&mut g, ctx, "stats", &x, &aff).unwrap();
    norm::record_affine(
        &mut g,
        ctx,
        "affine",
        &x,
        &aff,
        Act::Leaky(0.2),
        slots.buffer(),
        1,
        &y,
    )
    .unwrap();
    g.compile(ctx).unwrap().run().unwrap();
    let got = y.read_f32().unwrap();
    let n = c * h * w;
    let (mx, mn) = norm::TOLERANCE_F16;
    check_close(
        "instance norm + leaky into slot 2",
        &got[2 * n..3 * n],
        &norm::reference_instance_norm(&xs, c, h * w, Act::Leaky(0.2)),
        mx,
        mn,
    );
    assert!(
        got[..2 * n].iter().all(|v| *v == 0.0),
        "other slots untouched"
    );
}

#[test]
fn view_encoding_matches_twin() {
    let gpu = Gpu::new();
    let ctx = &gpu.ctx;
    let k = [[577.87, 0.0, 319.5], [0.0, 577.87, 239.5], [0.0, 0.0, 1.0]];
    let a: f64 = 0.3;
    let pose = [
        [a.cos(), 0.0, a.sin(), 1.0],
        [0.0, 1.0, 0.0, 2.0],
        [-a.sin(), 0.0, a.cos(), 0.5],
        [0.0, 0.0, 0.0, 1.0],
    ];
    let m = view_encoding::ray_matrix(&pose, &k, 1.0 / 8.0);
    let mats = ParamBuffer::new(ctx, "mats", 96).unwrap();
    mats.write(48, &m).unwrap();
    let (h, w, ctot, coff) = (11, 17, 40, 9);
    let y = Tensor::activation(ctx, "y", &[ctot, h, w]).unwrap();
    let mut g = Graph::new("view-enc");
    view_encoding::record(&mut g, ctx, "enc", mats.buffer(), 1, &y, coff).unwrap();
    g.compile(ctx).unwrap().run().unwrap();
    let got = y.read_f32().unwrap();
    let mut want = Vec::new();
    let mut sel = Vec::new();
    for ch in 0..view_encoding::CHANNELS {
        for v in 0..h {
            for u in 0..w {
                want.push(view_encoding::reference(&m, u, v)[ch]);
                sel.push(got[((coff + ch) * h + v) * w + u]);
            }
        }
    }
    let (mx, mn) = view_encoding::TOLERANCE_F16;
    check_close("view encoding", &sel, &want, mx, mn);
    let outside: f32 = got[..coff * h * w]
        .iter()
        .chain(&got[(coff + 27) * h * w..])
        .map(|v| v.abs())
        .sum();
    assert_eq!(outside, 0.0);
}

/// One view into its slot of a view store, blocked (4 blocks of 2 views:
/// the 4-binding build; 7 blocks of 1 view: the 8-binding one) and
/// ordinary, against the twin; slots written out of order with one recorded
/// graph; a store past MAX_BLOCKS blocks is a named budget error.
#[test]
fn view_store_matches_twin() {
    use cvrecon_engine::ops::view_store;
    use cvrecon_engine::vk::{StorageMode, MAX_BLOCKS};
    // 7 views of [3, 5, 12] = 180 elements (360 bytes in FP16).
    let (views, shape) = (7usize, [3usize, 5, 12]);
    let per_view: usize = shape.iter().product();
    let gpu = Gpu::with_binding_limit(StorageMode::F16, 2 * 360 + 100);
    let ctx = &gpu.ctx;
    let per_block = Tensor::views_per_block(ctx, 360);
    assert_eq!(per_block, 2);
    let full: Vec<usize> = [views].iter().chain(&shape).copied().collect();
    let mut r = rng(21);
    for (per_block, want_blocks) in [(per_block, Some(4)), (1, Some(7)), (views, None)] {
        let store = Tensor::views(ctx, "store", &full, DType::F16, per_block).unwrap();
        let blocks = store.blocks().map(|b| b.count);
        assert_eq!(blocks, want_blocks);
        let src = Tensor::activation(ctx, "src", &shape).unwrap();
        let slot = ParamBuffer::new(ctx, "slot", 16).unwrap();
        let mut g = Graph::new("view_store");
        let sb = cvrecon_engine::vk::Binding::range(slot.buffer(), 0, 4);
        view_store::record(&mut g, ctx, "store", sb, &src, &store).unwrap();
        let mut cg = g.compile(ctx).unwrap();
        let mut want = q(random_vec(&mut r, views * per_view, -1.0, 1.0));
        store.write_f32(&want).unwrap();
        for v in [5usize, 0, 6, 3, 1] {
            let data = q(random_vec(&mut r, per_view, -3.0, 3.0));
            src.write_f32(&data).unwrap();
            slot.write(0, &[v as u32]).unwrap();
            cg.run().unwrap();
            view_store::reference(&mut want, &data, v);
        }
        let got = store.read_f32().unwrap();
        check_close(
            &format!("view_store, {per_block} views per block"),
            &got,
            &want,
            view_store::TOLERANCE,
            view_store::TOLERANCE,
        );
    }
    // one view per block of MAX_BLOCKS + 1 views
    let over: Vec<usize> = [MAX_BLOCKS + 1].iter().chain(&shape).copied().collect();
    let err = Tensor::views(ctx, "too_many", &over, DType::F16, 1)
        .err()
        .expect("budget");
    let text = err.to_string();
    assert!(
        text.contains("too_many") && text.contains(&MAX_BLOCKS.to_string()),
        "{text}"
    );
    // a view that no descriptor covers
    let err = Tensor::views(ctx, "too_big", &[2, 4096], DType::F16, 1)
        .err()
        .expect("range");
    assert!(err.to_string().contains("too_big"), "{err}");
    // a source that is not one view
    let store = Tensor::views(ctx, "s", &full, DType::F16, 2).unwrap();
    let src = Tensor::activation(ctx, "wrong_src", &[per_view]).unwrap();
    let slot = ParamBuffer::new(ctx, "slot", 16).unwrap();
    let sb = cvrecon_engine::vk::Binding::range(slot.buffer(), 0, 4);
    let err = view_store::record(&mut Graph::new("g"), ctx, "x", sb, &src, &store)
        .err()
        .expect("shape");
    assert!(err.to_string().contains("wrong_src"), "{err}");
}
