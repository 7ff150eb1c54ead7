//! The sparse 3D engine: hash table, kernel maps, prefix sum, sparse conv,
//! pruning/upsampling against their CPU twins (awkward sizes), the UNet
//! against the torchsparse goldens of sparse-a (FP16 and FP32 storage),
//! budget errors, three levels in one graph, and the benchmark
//! (`cargo test --test gpu sparse_bench -- --ignored --nocapture`).

use crate::common::*;
use cvrecon_engine::golden::Golden;
use cvrecon_engine::model::{HostModel, Level};
use cvrecon_engine::ops::round_f16;
use cvrecon_engine::sparse::conv::{self, ConvWeights, HostMap, HostSlice, MapRef};
use cvrecon_engine::sparse::hash::{self, CpuTable, HashTable, InsertStatus};
use cvrecon_engine::sparse::kmap::{self, DownOutput, Downsample, K3_VOL};
use cvrecon_engine::sparse::planes;
use cvrecon_engine::sparse::scan::{self, ScanLen};
use cvrecon_engine::sparse::{
    prune, unet, ArgsPool, Cols, Coord, PruneSource, Pruner, Recorder, Rows, SparseBudget,
    SparseUnet, Survivors, UpsampleDest, NONE,
};
use cvrecon_engine::vk::{CompiledGraph, Context, DType, Graph, StorageMode, Tensor};
use cvrecon_engine::Error;
use rand::seq::SliceRandom;
use rand::Rng;
use std::collections::HashSet;
use std::sync::Arc;

/// A noisy thick spherical shell with holes (like sparse-a), shuffled.
fn shell(r: &mut impl Rng, radius: f32, thick: f32, centre: [f32; 3]) -> Vec<Coord> {
    let mut set = HashSet::new();
    let lo = |c: f32| (c - radius - thick - 1.0).floor().max(0.0) as i32;
    let hi = |c: f32| (c + radius + thick + 1.0).ceil() as i32;
    for x in lo(centre[0])..=hi(centre[0]) {
        for y in lo(centre[1])..=hi(centre[1]) {
            for z in lo(centre[2])..=hi(centre[2]) {
                let d = ((x as f32 - centre[0]).powi(2)
                    + (y as f32 - centre[1]).powi(2)
                    + (z as f32 - centre[2]).powi(2))
                .sqrt();
                let noise: f32 = r.random_range(-1.0..1.0);
                let hole = ((x / 7 + y / 5 + z / 6) % 5) == 0;
                if (d - radius).abs() < thick * 0.5 + noise && !hole {
                    set.insert([x, y, z]);
                }
            }
        }
    }
    let mut v: Vec<Coord> = set.into_iter().collect();
    v.sort();
    v.shuffle(r);
    v
}

fn grid_of(coords: &[Coord], pad: u32) -> [u32; 3] {
    let mut g = [1u32; 3];
    for c in coords {
        for a in 0..3 {
            g[a] = g[a].max(c[a] as u32 + 1 + pad);
        }
    }
    g
}

/// Coordinates as an i32 `[cap, 4]` tensor (rows past the set are zero).
fn coords_tensor(ctx: &Arc<Context>, name: &str, coords: &[Coord], cap: usize) -> Tensor {
    let mut v = vec![0i32; cap * 4];
    for (i, c) in coords.iter().enumerate() {
        v[4 * i..4 * i + 3].copy_from_slice(c);
    }
    Tensor::from_ints(ctx, name, &[cap, 4], &v).unwrap()
}

fn count_tensor(ctx: &Arc<Context>, name: &str, n: usize) -> Tensor {
    Tensor::from_ints(ctx, name, &[1], &[n as u32]).unwrap()
}

fn read_coords(t: &Tensor, n: usize) -> Vec<Coord> {
    let v: Vec<i32> = t.read_pod().unwrap();
    (0..n)
        .map(|i| [v[4 * i], v[4 * i + 1], v[4 * i + 2]])
        .collect()
}

fn q(storage: StorageMode, v: Vec<f32>) -> Vec<f32> {
    match storage {
        StorageMode::F16 => v.into_iter().map(round_f16).collect(),
        StorageMode::F32 => v,
    }
}

#[test]
fn sparse_scan_matches_twin() {
    scan_on(Gpu::new());
}

/// The scan's 1024-item blocks as 8 items per invocation of 128.
#[test]
fn sparse_scan_matches_twin_workgroup_128() {
    scan_on(Gpu::with_workgroup_128(StorageMode::F16));
}

fn scan_on(gpu: Gpu) {
    let ctx = &gpu.ctx;
    let mut r = rng(11);
    let cap = 10_007usize;
    let pool = ArgsPool::new(ctx, "pool", 8).unwrap();
    let data: Vec<u32> = (0..cap).map(|_| r.random_range(0..5u32)).collect();
    let words: Vec<u32> = (0..3001).map(|_| r.random::<u32>()).collect();
    let d = Tensor::from_ints(ctx, "data", &[cap], &data).unwrap();
    let w = Tensor::from_ints(ctx, "words", &[words.len()], &words).unwrap();
    let out = Tensor::new(ctx, "out", &[cap], DType::U32).unwrap();
    let wout = Tensor::new(ctx, "wout", &[words.len()], DType::U32).unwrap();
    let sums = Tensor::new(ctx, "sums", &[scan::sums_len(cap)], DType::U32).unwrap();
    let wsums = Tensor::new(ctx, "wsums", &[scan::sums_len(words.len())], DType::U32).unwrap();
    let totals = Tensor::new(ctx, "totals", &[2], DType::U32).unwrap();
    let count = Tensor::new(ctx, "count", &[1], DType::U32).unwrap();
    let mut g = Graph::new("scan");
    {
        let mut rec = Recorder::new(&mut g, ctx, &pool, "t");
        let len = ScanLen::Gpu {
            count: &count,
            index: 0,
            cap: cap as u32,
        };
        scan::record(&mut rec, "values", &d, len, false, &sums, &out, &totals, 0).unwrap();
        scan::record(
            &mut rec,
            "bits",
            &w,
            ScanLen::Fixed(words.len() as u32),
            true,
            &wsums,
            &wout,
            &totals,
            1,
        )
        .unwrap();
    }
    let mut cg = g.compile(ctx).unwrap();
    for n in [cap, 1, 0, 1024, 1025, 5000] {
        count.write_pod(&[n as u32]).unwrap();
        cg.run().unwrap();
        let (want, total) = scan::reference(&data[..n], false);
        let got: Vec<u32> = out.read_pod().unwrap();
        assert_eq!(&got[..n], &want[..], "exclusive scan of {n} items");
        let t: Vec<u32> = totals.read_pod().unwrap();
        assert_eq!(t[0], total, "scan total of {n} items");
        let (wwant, wtotal) = scan::reference(&words, true);
        assert_eq!(wout.read_pod::<u32>().unwrap(), wwant, "popcount scan");
        assert_eq!(t[1], wtotal);
        println!(
            "scan: n = {n}, total {total} exact; popcount scan of {} words exact",
            words.len()
        );
    }
}

/// Hash insert + k3 queries at stride 1, down-sampling to stride 2 and the
/// stride-2 k3 map, against the CPU twins (integers: exact).
#[test]
fn sparse_hash_kmap_downsample_match_twins() {
    let gpu = Gpu::new();
    let ctx = &gpu.ctx;
    let mut r = rng(5);
    let coords = shell(&mut r, 13.3, 3.0, [17.5, 15.2, 16.1]);
    let n = coords.len();
    let cap = n + 13;
    let dims = grid_of(&coords, 3);
    println!("kmap: {n} voxels in grid {dims:?}");
    let ct = coords_tensor(ctx, "coords", &coords, cap);
    let nt = count_tensor(ctx, "n", n);
    let counts = Tensor::new(ctx, "counts", &[4], DType::U32).unwrap();
    let totals = Tensor::new(ctx, "totals", &[4], DType::U32).unwrap();
    let status = Tensor::new(ctx, "status", &[8], DType::U32).unwrap();
    let slots = SparseBudget::slots_for(cap);
    let t1 = HashTable::new(ctx, "t1", slots, dims).unwrap();
    let t2 = HashTable::new(ctx, "t2", slots, dims).unwrap();
    let nbr1 = Tensor::new(ctx, "nbr1", &[cap * 27], DType::U32).unwrap();
    let nbr2 = Tensor::new(ctx, "nbr2", &[cap * 27], DType::U32).unwrap();
    let c2 = Tensor::new(ctx, "c2", &[cap, 4], DType::I32).unwrap();
    let dmap = Tensor::new(ctx, "dmap", &[cap * 8], DType::U32).unwrap();
    let parent = Tensor::new(ctx, "parent", &[cap * 2], DType::U32).unwrap();
    let down = Downsample::new(ctx, "down", dims, 1).unwrap();
    let pool = ArgsPool::new(ctx, "pool", 16).unwrap();
    let mut g = Graph::new("kmap");
    {
        let mut rec = Recorder::new(&mut g, ctx, &pool, "t");
        let c = cap as u32;
        rec.clamp("count", &nt, 0, &counts, 0, 1, c, &status, 0)
            .unwrap();
        t1.record_clear(&mut rec, "clear").unwrap();
        let st = InsertStatus {
            overflow: 3,
            invalid: 6,
            duplicate: 7,
        };
        t1.record_insert(
            &mut rec,
            "insert",
            &ct,
            Rows::new(&counts, 0, c),
            &status,
            st,
        )
        .unwrap();
        kmap::record_kmap3(&mut rec, "k3.ts1", &ct, &counts, 0, c, 1, &t1, &nbr1).unwrap();
        let out = DownOutput {
            coords: &c2,
            count: &counts,
            count_index: 1,
            cap: c,
            table: &t2,
            dmap: &dmap,
            parent: &parent,
            totals: &totals,
            total_index: 0,
            status: &status,
            st_count: 1,
            st_overflow: 4,
        };
        down.record(&mut rec, "down", &ct, Rows::new(&counts, 0, c), &out)
            .unwrap();
        kmap::record_kmap3(&mut rec, "k3.ts2", &c2, &counts, 1, c, 2, &t2, &nbr2).unwrap();
    }
    let mut cg = g.compile(ctx).unwrap();
    for submit in 0..2 {
        cg.run().unwrap();
        let st: Vec<u32> = status.read_pod().unwrap();
        assert_eq!(
            &st[3..8],
            &[0, 0, 0, 0, 0],
            "no overflow / invalid / duplicate"
        );
        let want1 = kmap::reference_kmap3(&coords, 1);
        let got1: Vec<u32> = nbr1.read_pod().unwrap();
        assert_eq!(
            &got1[..n * 27],
            &want1[..],
            "k3 map at ts 1 (submit {submit})"
        );
        // the GPU table is a valid table for the CPU twin's probing
        let table = CpuTable::from_words(t1.table.read_pod().unwrap());
        assert_eq!(table.len(), n);
        for (i, c) in coords.iter().enumerate() {
            assert_eq!(table.lookup(hash::key(*c, dims)), i as u32);
        }
        let d = kmap::reference_down(&coords, 1);
        let n2 = d.coords.len();
        assert_eq!(st[1] as usize, n2, "stride-2 count");
        assert_eq!(counts.read_pod::<u32>().unwrap()[1] as usize, n2);
        assert_eq!(
            read_coords(&c2, n2),
            d.coords,
            "down-sampled coords, sorted like torch.unique"
        );
        let got_d: Vec<u32> = dmap.read_pod().unwrap();
        assert_eq!(&got_d[..n2 * 8], &d.dmap[..], "k2 map");
        let got_p: Vec<u32> = parent.read_pod().unwrap();
        let want_p: Vec<u32> = d.parent.iter().flatten().copied().collect();
        assert_eq!(&got_p[..n * 2], &want_p[..], "transposed map");
        let want2 = kmap::reference_kmap3(&d.coords, 2);
        let got2: Vec<u32> = nbr2.read_pod().unwrap();
        assert_eq!(&got2[..n2 * 27], &want2[..], "k3 map at ts 2");
        let filled = want1.iter().filter(|v| **v != NONE).count();
        println!(
            "kmap submit {submit}: ts1 {n} voxels ({:.1} neighbours each), ts2 {n2} voxels: all maps exact",
            filled as f64 / n as f64
        );
    }
}

/// Voxel sets of the conv cases.
#[derive(Clone, Copy)]
enum Voxels {
    /// A shuffled noisy shell (holes, every offset count).
    Shell,
    /// One voxel: every offset but the centre is empty.
    Single,
    /// A dense 5×6×7 block in order: interior rows have all 27 offsets.
    Dense,
}

fn conv_voxels(r: &mut impl Rng, v: Voxels) -> Vec<Coord> {
    match v {
        Voxels::Shell => shell(r, 9.7, 2.5, [12.0, 11.0, 12.5]),
        Voxels::Single => vec![[3, 4, 5]],
        Voxels::Dense => (0..5)
            .flat_map(|x| (0..6).flat_map(move |y| (0..7).map(move |z| [x + 2, y + 2, z + 2])))
            .collect(),
    }
}

struct ConvCase {
    name: &'static str,
    voxels: Voxels,
    mode: u8, // 0 table (k3), 1 identity, 2 single (transposed)
    cin: usize,
    cout: usize,
    bias: bool,
    res: bool,
    relu: bool,
    /// (input stride, input col, output stride, output col)
    slices: (usize, usize, usize, usize),
    /// Widest output of the lanes-own-rows kernel, if not the device plan's.
    rows_max: Option<u32>,
}

/// The kernel a conv case runs on (checked against what the test asked
/// for) and the rows one of its workgroups owns.
/// Which kernels a conv case plans: the generic one, the device's choice,
/// or the device's choice with the subgroup kernels' `NO_INT64` builds
/// (32-bit pairs, `KernelOverrides::no_int64`).
#[derive(Clone, Copy, PartialEq)]
enum Kernels {
    Generic,
    Device,
    Pairs,
    /// The device's choice with the k3 map's plane orders (random
    /// permutations: a conv's result must not depend on them).
    Planes,
    /// The device's choice with storage-buffer gathers (no `TEXEL_X` builds).
    Storage,
}

fn expected_kernel(
    ctx: &Arc<Context>,
    c: &ConvCase,
    x_vec4: bool,
    tile: u32,
    kernels: Kernels,
    texel: bool,
) -> (conv::Kernel, usize) {
    let chosen = conv::Kernel::choose(ctx.policy(), x_vec4, c.cout, tile);
    if kernels == Kernels::Generic {
        assert!(matches!(chosen, conv::Kernel::Generic { .. }), "{}", c.name);
    } else if ctx.policy().sparse_fast_supported() && x_vec4 {
        assert!(
            !matches!(chosen, conv::Kernel::Generic { .. }),
            "{}",
            c.name
        );
        // The build the plan's word size names, read back from the kernel.
        let build = chosen.builds(ctx.policy(), x_vec4, texel)[0].name;
        let pairs = !ctx.policy().conv_words64.on;
        assert!(pairs || kernels != Kernels::Pairs, "{}", c.name);
        assert_eq!(build.ends_with("_NO64"), pairs, "{}: {build}", c.name);
        // Texel gathers where the plan has them (these tensors fit a view).
        assert_eq!(texel, ctx.policy().sparse_texel.on, "{}", c.name);
        assert!(!texel || kernels != Kernels::Storage, "{}", c.name);
        assert_eq!(build.ends_with("_TEXEL"), texel, "{}: {build}", c.name);
    }
    let rows = match chosen {
        conv::Kernel::Fast { .. } => conv::FAST_ROWS as usize,
        conv::Kernel::Rows { .. } => conv::ROWS_ROWS as usize,
        conv::Kernel::Generic { tile, .. } => 64 * tile as usize,
    };
    (chosen, rows)
}

/// [`conv_case`] in FP16 and FP32, and in FP16 as row chunks.
fn conv_storages(c: &ConvCase, seed: u64, kernels: Kernels) {
    conv_case(StorageMode::F16, c, seed, false, kernels);
    conv_case(StorageMode::F32, c, seed, false, kernels);
    conv_case(StorageMode::F16, c, seed, true, kernels);
}

/// One conv case against the CPU twin, on the kernels `kernels` names. `chunked`: a context whose submission budget
/// is so small that the conv runs as row chunks of one workgroup's rows each
/// (checked through the node count).
fn conv_case(storage: StorageMode, c: &ConvCase, seed: u64, chunked: bool, kernels: Kernels) {
    let mut o = options(storage);
    if chunked {
        o.submit_budget = Some(std::time::Duration::from_micros(10));
    }
    let generic = kernels == Kernels::Generic;
    o.kernels.no_fast_sparse = generic;
    o.kernels.no_int64 = kernels == Kernels::Pairs;
    o.kernels.sparse_rows_max_cout = c.rows_max;
    if kernels == Kernels::Planes {
        o.kernels.sparse_planes = Some(true);
    }
    if kernels == Kernels::Storage {
        o.kernels.sparse_texel = Some(false);
    }
    let gpu = Gpu::with_options(&o);
    let ctx = &gpu.ctx;
    let mut r = rng(seed);
    let coords = conv_voxels(&mut r, c.voxels);
    let d = kmap::reference_down(&coords, 1);
    let (n_out, n_in) = match c.mode {
        2 => (coords.len(), d.coords.len()),
        _ => (coords.len(), coords.len()),
    };
    let kvol = match c.mode {
        0 => 27,
        1 => 1,
        _ => 8,
    };
    let nbr = kmap::reference_kmap3(&coords, 1);
    let parent: Vec<u32> = d.parent.iter().flatten().copied().collect();
    let (xs, xc, os, oc) = c.slices;
    let cap = n_out + 5;
    // Plane orders: one random permutation of the rows per plane; the
    // positions past the rows are never read.
    let mut perm = vec![0u32; planes::PLANES * cap];
    for plane in 0..planes::PLANES {
        let mut order: Vec<u32> = (0..n_out as u32).collect();
        order.shuffle(&mut r);
        for (t, j) in order.into_iter().enumerate() {
            perm[planes::PLANES * t + plane] = j;
        }
    }
    let perm_t = Tensor::from_ints(ctx, "perm", &[perm.len()], &perm).unwrap();
    let acc_t = Tensor::new(ctx, "sums", &[cap * c.cout], DType::F32).unwrap();
    let x_all = q(storage, random_vec(&mut r, n_in.max(cap) * xs, -1.0, 1.0));
    let scale = (1.0 / (kvol * c.cin) as f32).sqrt() * 1.7;
    let w = q(
        storage,
        random_vec(&mut r, kvol * c.cin * c.cout, -scale, scale),
    );
    let bias = random_vec(&mut r, c.cout, -0.5, 0.5);
    let res = q(storage, random_vec(&mut r, cap * c.cout, -1.0, 1.0));
    let xt = Tensor::activation(ctx, "x", &[n_in.max(cap), xs]).unwrap();
    xt.write_f32(&x_all).unwrap();
    let rt = Tensor::activation(ctx, "res", &[cap, c.cout]).unwrap();
    rt.write_f32(&res).unwrap();
    let ot = Tensor::activation(ctx, "out", &[cap, os]).unwrap();
    // maps cover the capacity; rows past n_out are never read
    let mut nbr_cap = nbr.clone();
    nbr_cap.resize(cap * 27, NONE);
    let mut parent_cap = parent.clone();
    parent_cap.resize(cap * 2, NONE);
    let mt = match c.mode {
        0 => Tensor::from_ints(ctx, "map", &[nbr_cap.len()], &nbr_cap).unwrap(),
        _ => Tensor::from_ints(ctx, "map", &[parent_cap.len()], &parent_cap).unwrap(),
    };
    let wt = ConvWeights::from_host(
        ctx,
        "w",
        &w,
        c.bias.then_some(&bias[..]),
        kvol,
        c.cin,
        c.cout,
    )
    .unwrap();
    let count = count_tensor(ctx, "n", n_out);
    let pool = ArgsPool::new(ctx, "pool", 4).unwrap();
    let map = match c.mode {
        0 if kernels == Kernels::Planes => MapRef::Planes(planes::Planes {
            map: &mt,
            perm: &perm_t,
            acc: &acc_t,
        }),
        0 => MapRef::Table { map: &mt, kvol: 27 },
        1 => MapRef::Identity,
        _ => MapRef::Single(&mt),
    };
    let hmap = match c.mode {
        0 => HostMap::Table {
            map: &nbr,
            kvol: 27,
        },
        1 => HostMap::Identity,
        _ => HostMap::Single(&d.parent),
    };
    let x_host = HostSlice {
        data: &x_all,
        stride: xs,
        col: xc,
    };
    let res_host = c.res.then_some(HostSlice::whole(&res, c.cout));
    let bias_host = c.bias.then_some(&bias[..]);
    let want = conv::reference(
        n_out, hmap, x_host, &w, kvol, c.cin, c.cout, bias_host, res_host, c.relu,
    );
    let x_vec4 = c.cin % 4 == 0 && xs % 4 == 0 && xc % 4 == 0;
    let tiles: &[u32] = match generic {
        true => &[conv::DEFAULT_TILE, 3],
        false => &[conv::DEFAULT_TILE],
    };
    for &tile in tiles {
        let texel = conv::texel_input(ctx, &[&mt, &xt, &wt.w]);
        let (chosen, rows_per_wg) = expected_kernel(ctx, c, x_vec4, tile, kernels, texel);
        let mut g = Graph::new("conv");
        {
            let mut rec = Recorder::new(&mut g, ctx, &pool, "t");
            conv::record(
                &mut rec,
                c.name,
                Rows::new(&count, 0, cap as u32),
                map,
                Cols {
                    t: &xt,
                    stride: xs,
                    col: xc,
                },
                &wt,
                c.res.then_some(Cols::whole(&rt)),
                c.relu,
                Cols {
                    t: &ot,
                    stride: os,
                    col: oc,
                },
                tile,
            )
            .unwrap();
        }
        // Plane passes run where asked for on a subgroup kernel's k3 conv.
        let passes = g.labels().filter(|l| l.contains(".z2")).count();
        let planes_ran = kernels == Kernels::Planes
            && c.mode == 0
            && !matches!(chosen, conv::Kernel::Generic { .. })
            && ctx.policy().sparse_planes.on;
        assert_eq!(
            passes > 0,
            planes_ran,
            "{}: {:?}",
            c.name,
            g.labels().collect::<Vec<_>>()
        );
        let mut cg = g.compile(ctx).unwrap();
        cg.run().unwrap();
        if chunked {
            // One args node, then a conv node per chunk of rows (and plane).
            let per_pass = cap.div_ceil(rows_per_wg);
            let convs = if planes_ran {
                planes::PLANES * per_pass
            } else {
                per_pass
            };
            assert_eq!(cg.node_count(), 1 + convs, "{}", c.name);
        }
        let got_all = ot.read_f32().unwrap();
        let got: Vec<f32> = (0..n_out)
            .flat_map(|j| got_all[j * os + oc..j * os + oc + c.cout].to_vec())
            .collect();
        check_close(
            &format!(
                "sparse conv {} [{storage:?}] {chosen:?} ({n_out} rows, {}→{}{})",
                c.name,
                c.cin,
                c.cout,
                if chunked { ", row chunks" } else { "" }
            ),
            &got,
            &want,
            conv::TOLERANCE,
            conv::TOLERANCE,
        );
    }
}

const CONV_CASES: [ConvCase; 3] = [
    ConvCase {
        name: "k3_bias_res_relu_slices",
        voxels: Voxels::Shell,
        mode: 0,
        cin: 13,
        cout: 20,
        bias: true,
        res: true,
        relu: true,
        slices: (17, 3, 28, 8),
        rows_max: None,
    },
    ConvCase {
        name: "k1_identity",
        voxels: Voxels::Shell,
        mode: 1,
        cin: 37,
        cout: 8,
        bias: true,
        res: false,
        relu: false,
        slices: (37, 0, 8, 0),
        rows_max: None,
    },
    ConvCase {
        name: "k2_transposed_relu",
        voxels: Voxels::Shell,
        mode: 2,
        cin: 24,
        cout: 12,
        bias: false,
        res: false,
        relu: true,
        slices: (29, 5, 16, 4),
        rows_max: None,
    },
];

/// Quad-aligned inputs, which the fast kernel takes: every map mode, output
/// widths that leave lanes and channel quads of a tile empty (36, 100, 24, 8),
/// one of each channel-quad count (nh 1–3), one voxel, a dense block.
const FAST_CONV_CASES: [ConvCase; 13] = [
    ConvCase {
        name: "fast_k3_bias_res_relu_slices",
        voxels: Voxels::Shell,
        mode: 0,
        cin: 20,
        cout: 36,
        bias: true,
        res: true,
        relu: true,
        slices: (28, 4, 44, 8),
        rows_max: None,
    },
    ConvCase {
        name: "fast_k1_identity_wide",
        voxels: Voxels::Shell,
        mode: 1,
        cin: 16,
        cout: 100,
        bias: true,
        res: false,
        relu: false,
        slices: (16, 0, 100, 0),
        rows_max: None,
    },
    ConvCase {
        name: "fast_k2_transposed_relu",
        voxels: Voxels::Shell,
        mode: 2,
        cin: 8,
        cout: 24,
        bias: false,
        res: false,
        relu: true,
        slices: (12, 4, 28, 4),
        rows_max: None,
    },
    ConvCase {
        name: "fast_k3_dense_block_96",
        voxels: Voxels::Dense,
        mode: 0,
        cin: 4,
        cout: 96,
        bias: true,
        res: true,
        relu: false,
        slices: (4, 0, 96, 0),
        rows_max: None,
    },
    ConvCase {
        name: "fast_k3_one_voxel",
        voxels: Voxels::Single,
        mode: 0,
        cin: 12,
        cout: 8,
        bias: false,
        res: true,
        relu: true,
        slices: (12, 0, 8, 0),
        rows_max: None,
    },
    ConvCase {
        name: "rows_k3_res_12",
        voxels: Voxels::Shell,
        mode: 0,
        cin: 8,
        cout: 12,
        bias: true,
        res: true,
        relu: true,
        slices: (16, 8, 20, 4),
        rows_max: None,
    },
    ConvCase {
        name: "rows_k1_identity_16",
        voxels: Voxels::Shell,
        mode: 1,
        cin: 28,
        cout: 16,
        bias: false,
        res: false,
        relu: true,
        slices: (28, 0, 16, 0),
        rows_max: None,
    },
    ConvCase {
        name: "rows_k2_transposed_4",
        voxels: Voxels::Shell,
        mode: 2,
        cin: 40,
        cout: 4,
        bias: true,
        res: true,
        relu: false,
        slices: (40, 0, 4, 0),
        rows_max: None,
    },
    ConvCase {
        name: "rows_k3_dense_block_16",
        voxels: Voxels::Dense,
        mode: 0,
        cin: 16,
        cout: 16,
        bias: true,
        res: false,
        relu: true,
        slices: (16, 0, 16, 0),
        rows_max: None,
    },
    ConvCase {
        name: "rows_k3_24",
        voxels: Voxels::Shell,
        mode: 0,
        cin: 32,
        cout: 24,
        bias: true,
        res: true,
        relu: true,
        slices: (40, 8, 24, 0),
        rows_max: None,
    },
    ConvCase {
        name: "rows_k3_28_seven_quads",
        voxels: Voxels::Shell,
        mode: 0,
        cin: 12,
        cout: 28,
        bias: false,
        res: true,
        relu: false,
        slices: (12, 0, 32, 4),
        rows_max: Some(32),
    },
    ConvCase {
        name: "rows_k2_transposed_32_eight_quads",
        voxels: Voxels::Shell,
        mode: 2,
        cin: 16,
        cout: 32,
        bias: true,
        res: false,
        relu: true,
        slices: (16, 0, 32, 0),
        rows_max: Some(32),
    },
    ConvCase {
        name: "fast_k3_dense_block_sliced_input",
        voxels: Voxels::Dense,
        mode: 0,
        cin: 32,
        cout: 64,
        bias: false,
        res: false,
        relu: false,
        slices: (40, 8, 64, 0),
        rows_max: None,
    },
];

#[test]
fn sparse_conv_matches_twin_fp16() {
    for (i, c) in CONV_CASES.iter().chain(&FAST_CONV_CASES).enumerate() {
        conv_case(StorageMode::F16, c, 100 + i as u64, false, Kernels::Generic);
    }
}

/// A conv split into row chunks (one dispatch per workgroup's rows) computes
/// what the CPU twin does: the chunks cover every row once.
#[test]
fn sparse_conv_in_row_chunks_matches_twin() {
    for (i, c) in CONV_CASES.iter().chain(&FAST_CONV_CASES).enumerate() {
        conv_case(StorageMode::F16, c, 300 + i as u64, true, Kernels::Generic);
    }
}

#[test]
fn sparse_conv_matches_twin_fp32() {
    for (i, c) in CONV_CASES.iter().chain(&FAST_CONV_CASES).enumerate() {
        conv_case(StorageMode::F32, c, 200 + i as u64, false, Kernels::Generic);
    }
}

/// The subgroup kernels (wide and lanes-own-rows) against the CPU twin:
/// FP16 and FP32, whole and in row chunks; unaligned inputs fall back to the
/// generic kernel.
#[test]
fn sparse_conv_fast_matches_twin() {
    let gpu = Gpu::new();
    let plan = gpu.ctx.policy().clone();
    drop(gpu);
    println!(
        "sparse subgroup kernels: {} ({})",
        plan.sparse_fast.on, plan.sparse_fast.why
    );
    if plan.subgroup_size != 8 {
        assert!(
            !plan.sparse_fast_supported(),
            "{}-lane subgroups",
            plan.subgroup_size
        );
    }
    for (i, c) in FAST_CONV_CASES.iter().chain(&CONV_CASES).enumerate() {
        conv_storages(c, 400 + i as u64, Kernels::Device);
    }
}

/// The subgroup kernels with storage-buffer gathers (their builds on GPUs;
/// on CPU devices the plan takes the `TEXEL_X` builds, which
/// [`sparse_conv_fast_matches_twin`] runs) against the CPU twin, FP16 and FP32.
#[test]
fn sparse_conv_fast_storage_gathers_match_twin() {
    for (i, c) in FAST_CONV_CASES.iter().chain(&CONV_CASES).enumerate() {
        conv_case(StorageMode::F16, c, 450 + i as u64, false, Kernels::Storage);
        conv_case(StorageMode::F32, c, 450 + i as u64, false, Kernels::Storage);
    }
}

/// The subgroup kernels' `NO_INT64` builds (32-bit pairs and two- or
/// four-component broadcasts: devices without shaderInt64 or 64-bit
/// broadcasts, and MoltenVK) against the CPU twin, planned under
/// `KernelOverrides::no_int64`: FP16 and FP32, whole and in row chunks.
#[test]
fn sparse_conv_fast_32bit_pairs_match_twin() {
    let mut o = options(StorageMode::F16);
    o.kernels.no_int64 = true;
    let plan = Gpu::with_options(&o).ctx.policy().clone();
    println!(
        "sparse subgroup kernels without int64: {} ({})",
        plan.sparse_fast.on, plan.sparse_fast.why
    );
    assert!(!plan.conv_words64.on, "{}", plan.conv_words64.why);
    if plan.subgroup_size == 8 {
        assert!(
            plan.sparse_fast.on && plan.sparse_fast.why.contains("32-bit pairs"),
            "{}",
            plan.sparse_fast.why
        );
    }
    for (i, c) in FAST_CONV_CASES.iter().chain(&CONV_CASES).enumerate() {
        conv_storages(c, 500 + i as u64, Kernels::Pairs);
    }
}

/// The k3 convs as z-plane passes (sparse::planes) over random row orders,
/// on the subgroup kernels (wide and lanes-own-rows, 64-bit words and
/// 32-bit pairs) against the CPU twin: FP16 and FP32, whole and in row
/// chunks (the chunks of one pass cover positions, not rows). Another map
/// mode and the generic kernel ignore the orders.
#[test]
fn sparse_conv_plane_passes_match_twin() {
    let mut o = options(StorageMode::F16);
    o.kernels.sparse_planes = Some(true);
    let plan = Gpu::with_options(&o).ctx.policy().clone();
    println!(
        "plane passes: {} ({})",
        plan.sparse_planes.on, plan.sparse_planes.why
    );
    assert_eq!(
        plan.sparse_planes.on, plan.sparse_fast.on,
        "{}",
        plan.sparse_planes.why
    );
    // The k3 cases, and one of another map mode (it runs its map in one pass).
    let cases = FAST_CONV_CASES.iter().chain(&CONV_CASES);
    let k3 = cases.clone().filter(|c| c.mode == 0);
    for (i, c) in k3.chain(cases.filter(|c| c.mode == 1).take(1)).enumerate() {
        conv_storages(c, 600 + i as u64, Kernels::Planes);
    }
}

/// The GPU's plane orders against the twin's on maps of several windows
/// (a shell of 8,721 rows: the plan's windows of 4096 and a partial one,
/// and 137 windows of 64), one voxel, a dense block and empty planes,
/// under the plan's window and a forced one of 64: within each window and plane a
/// permutation of its rows, masks non-decreasing, and the twin's stable
/// order once each run of equal masks is sorted (the GPU's order inside a
/// run is the shared atomics'). On the shuffled shell they also cut the
/// executed pairs.
#[test]
fn sparse_plane_orders_match_twin() {
    for window in [None, Some(64)] {
        let mut o = options(StorageMode::F16);
        o.kernels.plane_window = window;
        let gpu = Gpu::with_options(&o);
        let want = window.unwrap_or(cvrecon_engine::vk::policy::PLANE_WINDOW);
        assert_eq!(gpu.ctx.policy().plane_window, want);
        plane_orders_case(&gpu.ctx);
    }
}

fn plane_orders_case(ctx: &Arc<Context>) {
    let mut r = rng(77);
    let sets: Vec<(&str, Vec<Coord>)> = vec![
        ("shell", shell(&mut r, 17.0, 3.0, [20.0, 20.0, 20.0])),
        ("single", vec![[3, 4, 5]]),
        ("dense", conv_voxels(&mut r, Voxels::Dense)),
        // one z layer: planes 0 and 2 have no offsets
        (
            "flat",
            (0..40)
                .flat_map(|x| (0..9).map(move |y| [x, y, 2]))
                .collect(),
        ),
    ];
    for (name, coords) in sets {
        let n = coords.len();
        let cap = n + 3;
        let mut nbr = kmap::reference_kmap3(&coords, 1);
        nbr.resize(cap * K3_VOL, NONE);
        let mt = Tensor::from_ints(ctx, "map", &[nbr.len()], &nbr).unwrap();
        let pt = Tensor::new(ctx, "perm", &[planes::PLANES * cap], DType::U32).unwrap();
        let count = count_tensor(ctx, "n", n);
        let pool = ArgsPool::new(ctx, "pool", 4).unwrap();
        let mut g = Graph::new("planes");
        {
            let mut rec = Recorder::new(&mut g, ctx, &pool, "t");
            planes::record_perm(&mut rec, "perm", Rows::new(&count, 0, cap as u32), &mt, &pt)
                .unwrap();
        }
        g.compile(ctx).unwrap().run().unwrap();
        let got: Vec<u32> = pt.read_pod().unwrap();
        let window = ctx.policy().plane_window;
        let want = planes::reference_perm(&nbr, n, window);
        let w = window as usize;
        for plane in 0..planes::PLANES {
            let col =
                |p: &[u32]| -> Vec<u32> { (0..n).map(|t| p[planes::PLANES * t + plane]).collect() };
            let (mut g_col, w_col) = (col(&got), col(&want));
            for base in (0..n).step_by(w) {
                let win = &mut g_col[base..n.min(base + w)];
                let masks: Vec<u32> = win
                    .iter()
                    .map(|&j| planes::mask(&nbr, j as usize, plane))
                    .collect();
                assert!(
                    masks.windows(2).all(|m| m[0] <= m[1]),
                    "{name} plane {plane}: masks not sorted"
                );
                // runs of equal masks in row order: the stable order
                let mut i = 0;
                while i < win.len() {
                    let e = (i..win.len())
                        .find(|&e| masks[e] != masks[i])
                        .unwrap_or(win.len());
                    win[i..e].sort_unstable();
                    i = e;
                }
            }
            assert_eq!(g_col, w_col, "{name} plane {plane}");
        }
        let useful = planes::useful_pairs(&nbr, n);
        let before = planes::executed_pairs(&nbr, n, None, conv::FAST_ROWS as usize);
        let after = planes::executed_pairs(&nbr, n, Some(&want), conv::FAST_ROWS as usize);
        println!(
            "{name}: {n} rows, executed / useful pairs {:.3} in row order, {:.3} with plane orders",
            before as f64 / useful.max(1) as f64,
            after as f64 / useful.max(1) as f64
        );
        // the shuffled shell is where the caller's order wastes most
        if name == "shell" {
            assert!(after < before, "{name}: {after} ≥ {before}");
        }
    }
}

/// The channel quads per lane: the fewest padded channels, the wider tile
/// on a tie; and the rule's choice.
#[test]
fn sparse_conv_fast_tiles() {
    let want = [
        (4, 1),
        (8, 1),
        (24, 1),
        (32, 1),
        (36, 2),
        (64, 2),
        (96, 3),
        (100, 2),
        (128, 2),
        (192, 3),
    ];
    for (cout, nh) in want {
        assert_eq!(conv::fast_quads(cout), nh, "cout {cout}");
    }
}

/// Pruning (GPU decision and teacher-forced) and 8-child upsampling against
/// the CPU twin: copies, so exact; plus the child-budget error.
#[test]
fn sparse_prune_upsample_matches_twin() {
    let gpu = Gpu::new();
    let ctx = &gpu.ctx;
    let mut r = rng(21);
    let n = 3001usize;
    let cap_in = n + 7;
    let ch = 12usize;
    let (os, fcol, lcol) = (21usize, 0usize, 20usize);
    let coords: Vec<Coord> = (0..n)
        .map(|_| {
            [
                r.random_range(0..40),
                r.random_range(0..40),
                r.random_range(0..40),
            ]
        })
        .collect();
    let feats = q(StorageMode::F16, random_vec(&mut r, cap_in * ch, -1.0, 1.0));
    let logits = q(StorageMode::F16, random_vec(&mut r, cap_in, -1.0, 1.0));
    let keep: Vec<bool> = (0..cap_in).map(|_| r.random_range(0..3) == 0).collect();
    let mask: Vec<u32> = keep.iter().map(|k| u32::from(*k)).collect();
    let ct = coords_tensor(ctx, "coords", &coords, cap_in);
    let nt = count_tensor(ctx, "n", n);
    let ft = Tensor::activation(ctx, "f", &[cap_in, ch]).unwrap();
    ft.write_f32(&feats).unwrap();
    let lt = Tensor::activation(ctx, "l", &[cap_in]).unwrap();
    lt.write_f32(&logits).unwrap();
    let mt = Tensor::from_ints(ctx, "mask", &[cap_in], &mask).unwrap();
    for (forced, cap_out) in [(false, 8 * n), (true, 8 * n + 3), (false, 64)] {
        let c2 = Tensor::new(ctx, "c2", &[cap_out, 4], DType::I32).unwrap();
        let n2 = Tensor::new(ctx, "n2", &[1], DType::U32).unwrap();
        let f2 = Tensor::activation(ctx, "f2", &[cap_out, os]).unwrap();
        let pr = Pruner::new(ctx, ch, cap_in, cap_out).unwrap();
        let mut g = Graph::new("prune");
        let surv = if forced {
            Survivors::Mask(&mt)
        } else {
            Survivors::Logits
        };
        pr.record(
            &mut g,
            "prune",
            &PruneSource {
                coords: &ct,
                n_voxels: &nt,
                features: &ft,
                logits: &lt,
            },
            surv,
            &UpsampleDest {
                coords: &c2,
                n_voxels: &n2,
                features: &f2,
                feature_col: fcol,
                logit_col: lcol,
            },
        )
        .unwrap();
        g.compile(ctx).unwrap().run().unwrap();
        let (wc, wf, wl) = prune::reference(
            &coords,
            &feats[..n * ch],
            ch,
            &logits[..n],
            forced.then_some(&keep[..n]),
        );
        let m = wc.len();
        if cap_out < m {
            match pr.check() {
                Err(Error::Budget { needed, budget, .. }) => {
                    assert_eq!((needed as usize, budget as usize), (m, cap_out));
                    println!("prune: {m} children over a budget of {cap_out}: Error::Budget, as expected");
                }
                other => panic!("expected Error::Budget, got {other:?}"),
            }
            assert_eq!(
                n2.read_pod::<u32>().unwrap()[0] as usize,
                cap_out,
                "count clamped"
            );
            continue;
        }
        pr.check().unwrap();
        assert_eq!(pr.survivors().unwrap() as usize, m / 8);
        assert_eq!(n2.read_pod::<u32>().unwrap()[0] as usize, m);
        assert_eq!(
            read_coords(&c2, m),
            wc,
            "child coordinates (forced {forced})"
        );
        let got = f2.read_f32().unwrap();
        let gf: Vec<f32> = (0..m)
            .flat_map(|j| got[j * os + fcol..j * os + fcol + ch].to_vec())
            .collect();
        let gl: Vec<f32> = (0..m).map(|j| got[j * os + lcol]).collect();
        assert_eq!(gf, wf, "child features");
        assert_eq!(gl, wl, "child logits");
        println!(
            "prune (forced {forced}): {} of {n} survive, {m} children: exact",
            m / 8
        );
    }
}

fn sparse_a() -> Option<Golden> {
    let p = shared()?.join("fixtures/sparse-a.safetensors");
    if !p.exists() {
        println!("SKIPPED: no sparse-a.safetensors");
        return None;
    }
    Some(Golden::open(p).unwrap())
}

struct LevelSet {
    coords: Vec<Coord>,
    input: Vec<f32>,
    features: Vec<f32>,
    logits: Vec<f32>,
}

fn level_set(g: &Golden, level: Level) -> LevelSet {
    let l = level.name();
    let c = g.int(&format!("{l}.coords")).unwrap();
    let coords = c
        .data
        .chunks(3)
        .map(|v| [v[0] as i32, v[1] as i32, v[2] as i32])
        .collect();
    LevelSet {
        coords,
        input: g.f32(&format!("{l}.input")).unwrap().data,
        features: g.f32(&format!("{l}.features")).unwrap().data,
        logits: g.f32(&format!("{l}.logits")).unwrap().data,
    }
}

fn rms(v: &[f32]) -> f64 {
    (v.iter().map(|x| f64::from(*x).powi(2)).sum::<f64>() / v.len().max(1) as f64).sqrt()
}

/// Signs of logits agree wherever |logit| > 1e-2·RMS.
fn check_signs(what: &str, got: &[f32], want: &[f32]) {
    let thr = 1e-2 * rms(want);
    let mut checked = 0;
    let mut bad = 0;
    for (g, w) in got.iter().zip(want) {
        if f64::from(w.abs()) > thr {
            checked += 1;
            if (*g > 0.0) != (*w > 0.0) {
                bad += 1;
            }
        }
    }
    let flips_all = got
        .iter()
        .zip(want)
        .filter(|(g, w)| (**g > 0.0) != (**w > 0.0))
        .count();
    println!("{what}: logit signs agree on {checked}/{} voxels with |logit| > 1e-2·RMS ({bad} disagree; {flips_all} flips overall)", want.len());
    assert_eq!(bad, 0, "{what}: {bad} sign flips above threshold");
}

/// The CPU twin against torchsparse (a check of the semantics themselves).
#[test]
fn sparse_cpu_twin_matches_torchsparse() {
    let (Some(g), Some(model)) = (sparse_a(), case_a_model()) else {
        println!("SKIPPED: sparse-a fixture or case-a model missing");
        return;
    };
    for level in Level::ALL {
        let s = level_set(&g, level);
        let out = unet::reference(model, level, &s.coords, &s.input, None).unwrap();
        println!(
            "cpu twin {}: counts at ts 1/2/4 = {:?}",
            level.name(),
            out.counts
        );
        check_close(
            &format!("cpu twin {} features", level.name()),
            &out.features,
            &s.features,
            1e-4,
            1e-5,
        );
        check_close(
            &format!("cpu twin {} logits", level.name()),
            &out.logits,
            &s.logits,
            1e-4,
            1e-5,
        );
        check_signs(
            &format!("cpu twin {}", level.name()),
            &out.logits,
            &s.logits,
        );
    }
}

/// `blocks`: with `Some(n)` every row tensor wider than 1/n of the widest
/// (the UNet input or the stride-2 concat, 5b) is column-blocked, so the
/// `SEGMENTED` shader builds run: with n = 4 the 4-binding builds (2–4
/// blocks per tensor), with n = 8 the 8-binding `SEG8` builds (5–8 blocks on
/// the widest); block widths that cut the 8-channel output tiles and the
/// 73/137-channel scalar inputs at awkward places.
/// The plan a parity run takes besides its blocks: the device's, the
/// subgroup kernels' 32-bit-pair builds (`no_int64`), or a device profile's.
#[derive(Clone, Copy, PartialEq)]
enum Plan {
    Device,
    Pairs,
    Profile(&'static str),
    /// The device's plan with plane passes forced on.
    Planes,
}

fn parity(storage: StorageMode, blocks: Option<usize>, plan: Plan) {
    let blocked = blocks.is_some();
    // most blocks of any level's input: past 4 the SEG8 builds ran
    let mut most = 0;
    let (Some(g), Some(model)) = (sparse_a(), case_a_model()) else {
        println!("SKIPPED: sparse-a fixture or case-a model missing");
        return;
    };
    for level in Level::ALL {
        let s = level_set(&g, level);
        let n = s.coords.len();
        let cap = n + 17;
        let cfg = model.config();
        let elem = storage.dtype().size() as u64;
        let widest = cfg.unet_in_channels(level).max(5 * cfg.base(level));
        let mut o = options(storage);
        match plan {
            Plan::Device => {}
            Plan::Pairs => o.kernels.no_int64 = true,
            Plan::Profile(p) => o.profile = Some(p.into()),
            Plan::Planes => o.kernels.sparse_planes = Some(true),
        }
        if let Some(b) = blocks {
            o.binding_limit = Some(blocked_limit(cap, elem, widest, b));
        }
        let gpu = Gpu::with_options(&o);
        let ctx = &gpu.ctx;
        assert!(plan != Plan::Pairs || !ctx.policy().conv_words64.on);
        let budget = SparseBudget::new(cap, grid_of(&s.coords, 5));
        let unet = SparseUnet::new(ctx, model, level, &budget).unwrap();
        let cin = unet.in_channels();
        let cout = unet.out_channels();
        let ct = coords_tensor(ctx, "coords", &s.coords, cap);
        let nt = count_tensor(ctx, "n", n);
        // Unblocked runs take the input as it is ([cap, cin]: the scalar stem
        // for 137 / 73 channels); blocked runs pad it to a multiple of 4
        // columns, as the pipeline does (the vec4 stem with zero weight rows).
        let width = if blocked {
            unet::padded_width(cin)
        } else {
            cin
        };
        let it = Tensor::activation_rows(ctx, "input", cap, width).unwrap();
        let got = it.blocks().map(|b| b.count);
        match blocks {
            None => assert_eq!(got, None),
            Some(b) => assert!(got.is_some_and(|n| n <= b), "input blocks {got:?} for {b}"),
        }
        most = most.max(got.unwrap_or(0));
        let mut inp = vec![0f32; cap * width];
        for (r, row) in s.input.chunks(cin).enumerate() {
            inp[r * width..r * width + cin].copy_from_slice(row);
        }
        it.write_f32(&inp).unwrap();
        let ot = Tensor::activation_rows(ctx, "features", cap, cout).unwrap();
        let lt = Tensor::activation(ctx, "logits", &[cap]).unwrap();
        let mut gr = Graph::new(&format!("unet.{}", level.name()));
        unet.record(&mut gr, &ct, &nt, &it, &ot, &lt).unwrap();
        // Plane passes ran (a k3 conv's last pass) exactly where planned.
        let planes_ran = gr.labels().any(|l| l.contains(".z2"));
        assert_eq!(
            planes_ran,
            ctx.policy().sparse_planes.on,
            "{}",
            ctx.policy().sparse_planes.why
        );
        assert!(plan != Plan::Planes || planes_ran || !ctx.policy().sparse_fast.on);
        let mut cg = gr.compile(ctx).unwrap();
        cg.run().unwrap();
        unet.check().unwrap();
        let f = ot.read_f32().unwrap();
        let l = lt.read_f32().unwrap();
        let name = format!(
            "sparse-a {} [{storage:?}{}]",
            level.name(),
            match it.blocks() {
                Some(b) => format!(", input in {} blocks of {} columns", b.count, b.width),
                None => String::new(),
            }
        );
        println!(
            "{name}: {n} voxels, counts at ts 1/2/4 = {:?}, {} nodes",
            unet.counts().unwrap(),
            cg.node_count()
        );
        check_close(
            &format!("{name} features"),
            &f[..n * cout],
            &s.features,
            5e-2,
            5e-3,
        );
        check_close(&format!("{name} logits"), &l[..n], &s.logits, 5e-2, 5e-3);
        check_signs(&name, &l[..n], &s.logits);
    }
    if blocks == Some(8) {
        assert!(
            most > 4,
            "no input past 4 blocks: the SEG8 builds did not run"
        );
    }
}

/// A binding limit that splits a `widest`-column tensor of `cap` rows into
/// at most `blocks` column blocks while each kernel map (27 u32 columns)
/// keeps the 4 blocks the sparse conv binds (blocks of at least 8 columns).
fn blocked_limit(cap: usize, elem: u64, widest: usize, blocks: usize) -> u64 {
    let width = widest.div_ceil(blocks).next_multiple_of(4) as u64;
    let map = K3_VOL.div_ceil(4).next_multiple_of(4) as u64 * 4;
    cap as u64 * (elem * width).max(map)
}

/// A kernel map with more column blocks than the sparse conv binds (4) is a
/// named budget error at record time, not a wrong result: the fine level of
/// sparse-a in FP16 with a binding limit of 12 columns per block of the
/// widest (the map then takes 7 blocks).
#[test]
fn kernel_map_past_its_blocks_is_a_named_error() {
    let (Some(g), Some(model)) = (sparse_a(), case_a_model()) else {
        println!("SKIPPED: sparse-a fixture or case-a model missing");
        return;
    };
    let level = Level::Fine;
    let s = level_set(&g, level);
    let cap = s.coords.len() + 17;
    let cfg = model.config();
    let widest = cfg.unet_in_channels(level).max(5 * cfg.base(level));
    let width = widest.div_ceil(8).next_multiple_of(4);
    // u32 map columns per block of 2-byte rows `width` wide, in whole vec4s
    let map_width = width * 2 / 4 / 4 * 4;
    assert!(
        map_width * 4 < K3_VOL,
        "the map would fit: {map_width} columns per block"
    );
    // The storage builds bind at most 4 map blocks: a named error. The
    // TEXEL_X builds (where the plan has them) take the map as one view over
    // all its blocks, so the same UNet records.
    for texel in [false, true] {
        let mut o = options(StorageMode::F16);
        o.binding_limit = Some((cap * 2 * width) as u64);
        o.kernels.sparse_texel = Some(texel);
        let gpu = Gpu::with_options(&o);
        let ctx = &gpu.ctx;
        if texel && !ctx.policy().sparse_texel.on {
            continue;
        }
        let budget = SparseBudget::new(cap, grid_of(&s.coords, 5));
        let unet = SparseUnet::new(ctx, model, level, &budget).unwrap();
        let ct = coords_tensor(ctx, "coords", &s.coords, cap);
        let nt = count_tensor(ctx, "n", s.coords.len());
        let cin = unet::padded_width(unet.in_channels());
        let it = Tensor::activation_rows(ctx, "input", cap, cin).unwrap();
        let ot = Tensor::activation_rows(ctx, "features", cap, unet.out_channels()).unwrap();
        let lt = Tensor::activation(ctx, "logits", &[cap]).unwrap();
        let mut gr = Graph::new("unet.fine");
        let got = unet.record(&mut gr, &ct, &nt, &it, &ot, &lt);
        if texel {
            got.unwrap();
            continue;
        }
        let text = got.err().expect("a map in 7 blocks").to_string();
        assert!(
            text.contains("fine.k3.ts1") && text.contains("`map`") && text.contains("SPARSE_CONV"),
            "{text}"
        );
    }
}

#[test]
fn sparse_unet_parity_fp16() {
    parity(StorageMode::F16, None, Plan::Device);
}

#[test]
fn sparse_unet_parity_fp32() {
    parity(StorageMode::F32, None, Plan::Device);
}

/// With the k3 convs as z-plane passes (`sparse::planes`, forced on: the
/// plan keeps them off on CPU devices), within the same bounds.
#[test]
fn sparse_unet_parity_plane_passes_fp16() {
    parity(StorageMode::F16, None, Plan::Planes);
}

/// The subgroup kernels' 32-bit-pair builds within the same bounds.
#[test]
fn sparse_unet_parity_32bit_pairs_fp16() {
    parity(StorageMode::F16, None, Plan::Pairs);
}

/// Under android-baseline (#17's CI parity subset): the generic kernel,
/// 128-invocation workgroups, FP32 storage (the profile has no 16-bit
/// storage).
#[test]
fn sparse_unet_parity_android_baseline() {
    parity(StorageMode::F32, None, Plan::Profile("android-baseline"));
}

#[test]
fn sparse_unet_parity_column_blocked_fp16() {
    parity(StorageMode::F16, Some(4), Plan::Device);
}

#[test]
fn sparse_unet_parity_column_blocked_fp32() {
    parity(StorageMode::F32, Some(4), Plan::Device);
}

#[test]
fn sparse_unet_parity_eight_column_blocks_fp16() {
    parity(StorageMode::F16, Some(8), Plan::Device);
}

#[test]
fn sparse_unet_parity_eight_column_blocks_fp32() {
    parity(StorageMode::F32, Some(8), Plan::Device);
}

/// Budget overruns, a too-small hash table and bad coordinates are clear
/// errors after the submit; nothing is written out of bounds (validation on).
#[test]
fn sparse_budget_errors_are_reported() {
    let Some(model) = case_a_model() else {
        println!("SKIPPED: case-a model missing");
        return;
    };
    let gpu = Gpu::new();
    let ctx = &gpu.ctx;
    let mut r = rng(9);
    let coords = shell(&mut r, 8.2, 2.0, [10.0, 10.0, 10.0]);
    let n = coords.len();
    let dims = grid_of(&coords, 1);
    let run =
        |budget: &SparseBudget, coords: &[Coord], n_claim: usize| -> cvrecon_engine::Result<()> {
            let cap = budget.max_voxels[0];
            let unet = SparseUnet::new(ctx, model, Level::Fine, budget)?;
            let ct = coords_tensor(ctx, "coords", &coords[..coords.len().min(cap)], cap);
            let nt = count_tensor(ctx, "n", n_claim);
            let it = Tensor::activation(ctx, "input", &[cap, unet.in_channels()])?;
            let ot = Tensor::activation(ctx, "out", &[cap, unet.out_channels()])?;
            let lt = Tensor::activation(ctx, "logits", &[cap])?;
            let mut g = Graph::new("budget");
            unet.record(&mut g, &ct, &nt, &it, &ot, &lt)?;
            g.compile(ctx)?.run()?;
            unet.check()
        };
    // fits
    run(&SparseBudget::new(n, dims), &coords, n).unwrap();
    // the GPU count exceeds the stride-1 capacity
    match run(&SparseBudget::new(n - 100, dims), &coords, n) {
        Err(e @ Error::Budget { .. }) => println!("over capacity: {e}"),
        other => panic!("expected Error::Budget, got {other:?}"),
    }
    // stride-2 capacity too small
    let mut b = SparseBudget::new(n, dims);
    b.max_voxels[1] = 50;
    match run(&b, &coords, n) {
        Err(e @ Error::Budget { .. }) => println!("stride 2 over capacity: {e}"),
        other => panic!("expected Error::Budget, got {other:?}"),
    }
    // hash table too small
    let mut b = SparseBudget::new(n, dims);
    b.hash_slots[0] = 256;
    match run(&b, &coords, n) {
        Err(e @ Error::Budget { .. }) => println!("hash overflow: {e}"),
        other => panic!("expected Error::Budget, got {other:?}"),
    }
    // a coordinate outside the grid
    let mut bad = coords.clone();
    bad[7] = [dims[0] as i32, 0, 0];
    match run(&SparseBudget::new(n, dims), &bad, n) {
        Err(e @ Error::Invalid { .. }) => println!("outside the grid: {e}"),
        other => panic!("expected Error::Invalid, got {other:?}"),
    }
    // a grid too large for u32 keys is refused up front
    match SparseBudget::new(10, [70_000, 70_000, 2]).validate() {
        Err(e @ Error::Budget { .. }) => println!("grid too large: {e}"),
        other => panic!("expected Error::Budget, got {other:?}"),
    }
}

/// The CPU twin chain of the three levels: per level the coordinates, the
/// UNet input and the UNet output (medium and fine on the pruned survivors).
struct CpuLevels {
    coords: Vec<Vec<Coord>>,
    input: Vec<Vec<f32>>,
    out: Vec<unet::Reference>,
}

/// Coarse → prune → medium → prune → fine on the CPU twins; each pruned
/// level's input is the survivors' features with the logit in the last
/// column (fused columns left at zero).
fn cpu_three_levels(model: &HostModel, coords_c: &[Coord], input_c: &[f32]) -> CpuLevels {
    let cfg = model.config();
    let mut cpu_coords = vec![coords_c.to_vec()];
    let mut cpu_in = vec![input_c.to_vec()];
    let mut cpu_out = Vec::new();
    for (li, level) in Level::ALL.into_iter().enumerate() {
        let o = unet::reference(model, level, &cpu_coords[li], &cpu_in[li], None).unwrap();
        if li < 2 {
            let next = Level::ALL[li + 1];
            let cin = cfg.unet_in_channels(next);
            let ch = cfg.unet_out_channels(level);
            let (c, f, l) = prune::reference(&cpu_coords[li], &o.features, ch, &o.logits, None);
            let mut inp = vec![0f32; c.len() * cin];
            for j in 0..c.len() {
                inp[j * cin..j * cin + ch].copy_from_slice(&f[j * ch..(j + 1) * ch]);
                inp[j * cin + cin - 1] = l[j];
            }
            cpu_coords.push(c);
            cpu_in.push(inp);
        }
        cpu_out.push(o);
    }
    CpuLevels {
        coords: cpu_coords,
        input: cpu_in,
        out: cpu_out,
    }
}

/// The three levels on the GPU: per level its UNet and its coordinates,
/// count, input, output and logit tensors.
struct GpuLevels {
    unets: Vec<SparseUnet>,
    coords_t: Vec<Tensor>,
    n_t: Vec<Tensor>,
    in_t: Vec<Tensor>,
    out_t: Vec<Tensor>,
    logit_t: Vec<Tensor>,
}

/// The UNets and tensors of the three levels at capacities `caps` on grids
/// `grids`; only the coarse level's coordinates, count and input are
/// uploaded (the CPU chain's), the others are the graph's to write.
fn gpu_three_levels(
    ctx: &Arc<Context>,
    model: &HostModel,
    cpu: &CpuLevels,
    caps: &[usize; 3],
    grids: &[[u32; 3]; 3],
) -> GpuLevels {
    let (coords_c, input_c) = (&cpu.coords[0], &cpu.input[0]);
    let nc = coords_c.len();
    let mut unets = Vec::new();
    let mut coords_t = Vec::new();
    let mut n_t = Vec::new();
    let mut in_t = Vec::new();
    let mut out_t = Vec::new();
    let mut logit_t = Vec::new();
    for (li, level) in Level::ALL.into_iter().enumerate() {
        let budget = SparseBudget::new(caps[li], grids[li]);
        let u = SparseUnet::new(ctx, model, level, &budget).unwrap();
        let name = level.name();
        coords_t.push(if li == 0 {
            coords_tensor(ctx, "coords.coarse", coords_c, caps[0])
        } else {
            Tensor::new(ctx, &format!("coords.{name}"), &[caps[li], 4], DType::I32).unwrap()
        });
        n_t.push(if li == 0 {
            count_tensor(ctx, "n.coarse", nc)
        } else {
            Tensor::new(ctx, &format!("n.{name}"), &[1], DType::U32).unwrap()
        });
        let it =
            Tensor::activation(ctx, &format!("in.{name}"), &[caps[li], u.in_channels()]).unwrap();
        if li == 0 {
            let mut v = input_c.clone();
            v.resize(caps[0] * u.in_channels(), 0.0);
            it.write_f32(&v).unwrap();
        }
        in_t.push(it);
        out_t.push(
            Tensor::activation(ctx, &format!("out.{name}"), &[caps[li], u.out_channels()]).unwrap(),
        );
        logit_t.push(Tensor::activation(ctx, &format!("logit.{name}"), &[caps[li]]).unwrap());
        unets.push(u);
    }
    GpuLevels {
        unets,
        coords_t,
        n_t,
        in_t,
        out_t,
        logit_t,
    }
}

/// Records the three UNets and the two prunes between them into ONE graph
/// (coarse→medium on the GPU's own logits, medium→fine on `mask_m`),
/// compiles it and prints its size.
fn record_three_levels(
    ctx: &Arc<Context>,
    gl: &GpuLevels,
    pruners: &[Pruner; 2],
    mask_m: &Tensor,
) -> CompiledGraph {
    let GpuLevels {
        unets,
        coords_t,
        n_t,
        in_t,
        out_t,
        logit_t,
    } = gl;
    let mut g = Graph::new("three levels");
    for li in 0..3 {
        unets[li]
            .record(
                &mut g,
                &coords_t[li],
                &n_t[li],
                &in_t[li],
                &out_t[li],
                &logit_t[li],
            )
            .unwrap();
        if li < 2 {
            let surv = if li == 0 {
                Survivors::Logits
            } else {
                Survivors::Mask(mask_m)
            };
            pruners[li]
                .record(
                    &mut g,
                    &format!("{}.prune", Level::ALL[li].name()),
                    &PruneSource {
                        coords: &coords_t[li],
                        n_voxels: &n_t[li],
                        features: &out_t[li],
                        logits: &logit_t[li],
                    },
                    surv,
                    &UpsampleDest {
                        coords: &coords_t[li + 1],
                        n_voxels: &n_t[li + 1],
                        features: &in_t[li + 1],
                        feature_col: 0,
                        logit_col: unets[li + 1].in_channels() - 1,
                    },
                )
                .unwrap();
        }
    }
    let cg = g.compile(ctx).unwrap();
    println!(
        "three levels: one graph of {} nodes, {} barriers",
        cg.node_count(),
        cg.barrier_count()
    );
    cg
}

/// After the run, level by level: no UNet or prune error, and the voxel
/// count, coordinates, features and logits of the CPU chain.
fn check_three_levels(gl: &GpuLevels, pruners: &[Pruner; 2], cpu: &CpuLevels, counts: &[usize]) {
    for li in 0..3 {
        gl.unets[li].check().unwrap();
        if li < 2 {
            pruners[li].check().unwrap();
        }
        let n = counts[li];
        let name = Level::ALL[li].name();
        assert_eq!(
            gl.n_t[li].read_pod::<u32>().unwrap()[0] as usize,
            n,
            "{name} voxel count"
        );
        assert_eq!(
            read_coords(&gl.coords_t[li], n),
            cpu.coords[li],
            "{name} coordinates"
        );
        let ch = gl.unets[li].out_channels();
        let f = gl.out_t[li].read_f32().unwrap();
        let l = gl.logit_t[li].read_f32().unwrap();
        check_close(
            &format!("three levels {name} features"),
            &f[..n * ch],
            &cpu.out[li].features,
            1e-4,
            1e-5,
        );
        check_close(
            &format!("three levels {name} logits"),
            &l[..n],
            &cpu.out[li].logits,
            1e-4,
            1e-5,
        );
    }
}

/// Coarse → prune → medium → prune → fine in ONE recorded graph, one submit,
/// no host readback between levels: the coarse→medium survivors are the
/// GPU's own logit > 0 decision, medium→fine is teacher-forced with the CPU
/// twin's survivor set. Checked level by level against the CPU twin chain
/// (FP32 storage, fused columns left at zero).
#[test]
fn sparse_three_levels_in_one_graph() {
    let Some(model) = case_a_model() else {
        println!("SKIPPED: case-a model missing");
        return;
    };
    let gpu = Gpu::with_storage(StorageMode::F32);
    let ctx = &gpu.ctx;
    let cfg = model.config();
    let mut r = rng(77);
    let coords_c = shell(&mut r, 7.3, 2.2, [11.0, 10.0, 9.0]);
    let nc = coords_c.len();
    let input_c = random_vec(&mut r, nc * cfg.unet_in_channels(Level::Coarse), -1.5, 1.5);

    // CPU chain
    let cpu = cpu_three_levels(model, &coords_c, &input_c);
    let counts: Vec<usize> = cpu.coords.iter().map(|c| c.len()).collect();
    println!("three levels: voxels {counts:?}");

    // GPU: budgets with slack, grids doubling per level
    let g0 = grid_of(&coords_c, 2);
    let grids = [g0, g0.map(|d| 2 * d), g0.map(|d| 4 * d)];
    let caps = [nc + 3, counts[1] + 40, counts[2] + 80];
    let gl = gpu_three_levels(ctx, model, &cpu, &caps, &grids);
    let mut keep_m: Vec<u32> = cpu.out[1]
        .logits
        .iter()
        .map(|l| u32::from(*l > 0.0))
        .collect();
    keep_m.resize(caps[1], 0);
    let mask_m = Tensor::from_ints(ctx, "keep.medium", &[caps[1]], &keep_m).unwrap();
    let pruners = [
        Pruner::new(ctx, gl.unets[0].out_channels(), caps[0], caps[1]).unwrap(),
        Pruner::new(ctx, gl.unets[1].out_channels(), caps[1], caps[2]).unwrap(),
    ];
    let mut cg = record_three_levels(ctx, &gl, &pruners, &mask_m);
    cg.run().unwrap();
    check_three_levels(&gl, &pruners, &cpu, &counts);
    if let Some(t) = cg.timings().unwrap() {
        for lv in Level::ALL {
            let (m, c, o) = cvrecon_engine::sparse::timing_split(&t, lv.name());
            println!(
                "three levels {}: maps {m:.2} ms, convs {c:.2} ms, other {o:.2} ms",
                lv.name()
            );
        }
    }
}

// ---------------------------------------------------------------------------
// Benchmark: `cargo test --test gpu sparse_bench -- --ignored --nocapture`.

/// torchsparse 1.4 CPU (BASELINES.md §6): (voxels, ms) per level.
const BASELINE_MS: [(usize, f64); 3] = [(5551, 446.6), (5315, 253.1), (11803, 315.5)];

struct Timed {
    ms: f64,
    map_ms: f64,
    conv_ms: f64,
    other_ms: f64,
    top: Vec<(String, f64)>,
}

/// Median wall time of `runs` submits of one level's UNet (+ output layer)
/// and the per-node GPU time split of the last one.
fn time_level(
    ctx: &Arc<Context>,
    model: &cvrecon_engine::model::HostModel,
    level: Level,
    coords: &[Coord],
    input: &[f32],
    tile: u32,
    runs: usize,
) -> Timed {
    let n = coords.len();
    let budget = SparseBudget::new(n, grid_of(coords, 2));
    let unet = SparseUnet::with_tile(ctx, model, level, &budget, tile).unwrap();
    let ct = coords_tensor(ctx, "coords", coords, n);
    let nt = count_tensor(ctx, "n", n);
    // Padded to a multiple of 4 columns, as the pipeline feeds it
    // (`CVRECON_BENCH_UNPADDED=1`: the raw width, for the scalar stem).
    let cin = unet.in_channels();
    let width = if std::env::var_os("CVRECON_BENCH_UNPADDED").is_some() {
        cin
    } else {
        unet::padded_width(cin)
    };
    let it = Tensor::activation(ctx, "input", &[n, width]).unwrap();
    let mut padded = vec![0f32; n * width];
    for (r, row) in input.chunks(cin).enumerate() {
        padded[r * width..r * width + cin].copy_from_slice(row);
    }
    it.write_f32(&padded).unwrap();
    let ot = Tensor::activation(ctx, "features", &[n, unet.out_channels()]).unwrap();
    let lt = Tensor::activation(ctx, "logits", &[n]).unwrap();
    let mut g = Graph::new("bench");
    unet.record(&mut g, &ct, &nt, &it, &ot, &lt).unwrap();
    let mut cg = g.compile(ctx).unwrap();
    cg.run().unwrap(); // warm-up (pipeline JIT)
    unet.check().unwrap();
    let mut ms: Vec<f64> = (0..runs)
        .map(|_| {
            let t = std::time::Instant::now();
            cg.run().unwrap();
            t.elapsed().as_secs_f64() * 1e3
        })
        .collect();
    ms.sort_by(f64::total_cmp);
    let t = cg.timings().unwrap().unwrap_or_default();
    let (map_ms, conv_ms, other_ms) = cvrecon_engine::sparse::timing_split(&t, level.name());
    let mut top: Vec<(String, f64)> = t
        .iter()
        .map(|n| (n.label.clone(), n.nanos * 1e-6))
        .collect();
    top.sort_by(|a, b| b.1.total_cmp(&a.1));
    // `SPARSE_TOP=<n>`: how many of the slowest nodes to list (default 6).
    let n_top = std::env::var("SPARSE_TOP")
        .ok()
        .and_then(|v| v.parse().ok())
        .unwrap_or(6);
    top.truncate(n_top);
    Timed {
        ms: ms[ms.len() / 2],
        map_ms,
        conv_ms,
        other_ms,
        top,
    }
}

/// Useful multiply-adds of one level (valid map pairs × cin × cout), from the CPU maps.
#[test]
#[ignore]
fn sparse_bench() {
    let (Some(g), Some(model)) = (sparse_a(), case_a_model()) else {
        println!("SKIPPED: sparse-a fixture or case-a model missing");
        return;
    };
    let ctx = Context::new(&cvrecon_engine::vk::ContextOptions::from_env()).unwrap();
    // `SPARSE_AB=1`: every level also on the generic kernel, `SPARSE_AB=planes`:
    // also in one pass instead of z-plane passes, `SPARSE_AB=texel`: also with
    // storage-buffer input gathers, in alternating runs with the device's
    // choice (same-run pairs).
    let generic = std::env::var("SPARSE_AB").ok().map(|v| {
        let mut o = cvrecon_engine::vk::ContextOptions::from_env();
        let which = if v == "planes" {
            // the device's kernels then run with plane passes
            o.kernels.sparse_planes = Some(false);
            "one pass (no plane passes)"
        } else if v == "texel" {
            // the device's plan against storage-buffer input gathers
            o.kernels.sparse_texel = Some(false);
            "storage-buffer inputs (no texel gathers)"
        } else {
            o.kernels.no_fast_sparse = true;
            "generic kernel"
        };
        (Context::new(&o).unwrap(), which)
    });
    let cfg = model.config();
    let peak = || {
        cvrecon_engine::ops::peak::measure_standard(&ctx)
            .unwrap()
            .unwrap_or(f64::NAN)
    };
    println!(
        "device: {} ({:?} storage, timestamps {}), FMA peak {:.1} GFLOP/s",
        ctx.info().name,
        ctx.storage(),
        ctx.timestamps(),
        peak()
    );
    let tiles: Vec<u32> = std::env::var("SPARSE_TILES")
        .ok()
        .map(|s| s.split(',').filter_map(|v| v.parse().ok()).collect())
        .unwrap_or_else(|| vec![conv::DEFAULT_TILE]);
    for (li, level) in Level::ALL.into_iter().enumerate() {
        let s = level_set(&g, level);
        let n = s.coords.len();
        let macs = unet::useful_macs(cfg, level, &s.coords);
        let nbr = kmap::reference_kmap3(&s.coords, 1);
        let useful = planes::useful_pairs(&nbr, n).max(1) as f64;
        let tile = conv::FAST_ROWS as usize;
        let perm = planes::reference_perm(&nbr, n, ctx.policy().plane_window);
        println!(
            "sparse-a {}: executed / useful (row, offset) pairs at stride 1 in {tile}-row tiles: {:.3} in row order, {:.3} with plane orders",
            level.name(),
            planes::executed_pairs(&nbr, n, None, tile) as f64 / useful,
            planes::executed_pairs(&nbr, n, Some(&perm), tile) as f64 / useful,
        );
        let runs: Vec<(&Arc<Context>, u32, &str)> = match &generic {
            Some((gc, which)) => [(gc, *which), (&ctx, "device's kernels")]
                .repeat(2)
                .into_iter()
                .map(|(c, k)| (c, conv::DEFAULT_TILE, k))
                .collect(),
            None => tiles
                .iter()
                .map(|&t| (&ctx, t, "device's kernels"))
                .collect(),
        };
        for (run_ctx, tile, which) in runs {
            let t = time_level(run_ctx, model, level, &s.coords, &s.input, tile, 5);
            let (bn, bms) = BASELINE_MS[li];
            assert_eq!(bn, n);
            println!(
                "sparse-a {:6}: {n} voxels, {which}, generic tile {tile}: {:.1} ms = {:.3e} vox/s (torchsparse CPU {bms} ms = {:.3e} vox/s, {:.2}x); GPU time: maps {:.1} ms, convs {:.1} ms, other {:.1} ms; {:.2} GMAC useful, {:.2} GFLOP/s in convs",
                level.name(),
                t.ms,
                n as f64 / t.ms * 1e3,
                n as f64 / bms * 1e3,
                bms / t.ms,
                t.map_ms,
                t.conv_ms,
                t.other_ms,
                macs * 1e-9,
                2.0 * macs / (t.conv_ms * 1e-3) * 1e-9,
            );
            for (l, ms) in &t.top {
                println!("    {l}: {ms:.2} ms");
            }
        }
    }
    println!("FMA peak after the levels: {:.1} GFLOP/s", peak());
    // Scaling: noisy shells of growing radius, the level chosen by SPARSE_SCALE_LEVEL (default fine).
    let level = match std::env::var("SPARSE_SCALE_LEVEL").as_deref() {
        Ok("coarse") => Level::Coarse,
        Ok("medium") => Level::Medium,
        _ => Level::Fine,
    };
    let targets: Vec<f64> = std::env::var("SPARSE_SCALE")
        .ok()
        .map(|s| s.split(',').filter_map(|v| v.parse().ok()).collect())
        .unwrap_or_else(|| vec![1e4, 3e4, 1e5, 3e5, 8e5]);
    let mut r = rng(3);
    for target in targets {
        // a shell of thickness 4 has ≈ 0.85·4π·R²·4 voxels (holes, noise)
        let radius = (target / (0.85 * 4.0 * std::f64::consts::PI * 4.0)).sqrt() as f32;
        let c = radius + 8.0;
        let coords = shell(&mut r, radius, 4.0, [c, c * 0.9, c * 1.1]);
        let n = coords.len();
        let input = random_vec(&mut r, n * cfg.unet_in_channels(level), -1.0, 1.0);
        let runs = if n < 200_000 { 3 } else { 1 };
        let t = time_level(
            &ctx,
            model,
            level,
            &coords,
            &input,
            conv::DEFAULT_TILE,
            runs,
        );
        let macs = unet::useful_macs(cfg, level, &coords);
        println!(
            "scaling {}: {n} voxels: {:.1} ms = {:.3e} vox/s; GPU maps {:.1} ms, convs {:.1} ms, other {:.1} ms; {:.2} GFLOP/s in convs; FMA peak now {:.1} GFLOP/s",
            level.name(),
            t.ms,
            n as f64 / t.ms * 1e3,
            t.map_ms,
            t.conv_ms,
            t.other_ms,
            2.0 * macs / (t.conv_ms * 1e-3) * 1e-9,
            peak()
        );
    }
}
