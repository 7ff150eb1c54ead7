//! The GPU global TSDF (engine/src/global_tsdf.rs) against its CPU twin
//! (fragment::GlobalTsdf): integration with growth of the pool and the
//! table, incremental meshing by region, bad input.

use crate::common::*;
use cvrecon_engine::fragment::GlobalTsdf;
use cvrecon_engine::global_tsdf::{self, GpuTsdf};
use cvrecon_engine::vk::StorageMode;
use cvrecon_engine::Error;
use rand::Rng;

const VOXEL: f32 = 0.04;

/// A fragment: the voxels of a box (`lo`, `dims`, on the grid whose index 0
/// is `origin_vox` voxels from the map's) within the band of a sphere's
/// truncated SDF, a share `keep` of them, with noise.
fn sphere_fragment(
    seed: u64,
    origin_vox: [i32; 3],
    dims: [i32; 3],
    centre: [f32; 3],
    radius: f32,
    keep: f64,
) -> (Vec<[i32; 3]>, Vec<f32>) {
    let mut r = rng(seed);
    let (mut coords, mut tsdf) = (Vec::new(), Vec::new());
    for x in 0..dims[0] {
        for y in 0..dims[1] {
            for z in 0..dims[2] {
                let g = [x + origin_vox[0], y + origin_vox[1], z + origin_vox[2]];
                let d: f32 = (0..3)
                    .map(|a| (g[a] as f32 - centre[a]).powi(2))
                    .sum::<f32>()
                    .sqrt();
                let t = (d - radius) / 3.0;
                if t.abs() < 1.0 && r.random_bool(keep) {
                    coords.push([x, y, z]);
                    tsdf.push(t + r.random_range(-0.05..0.05));
                }
            }
        }
    }
    (coords, tsdf)
}

fn world(origin: [f32; 3], vox: [i32; 3]) -> [f32; 3] {
    [0, 1, 2].map(|a| origin[a] + VOXEL * vox[a] as f32)
}

/// Voxels, weights and averages equal the CPU twin's.
fn same_voxels(what: &str, gpu: &GpuTsdf, cpu: &GlobalTsdf) {
    let g = gpu.to_sparse().unwrap();
    let c = cpu.to_sparse();
    assert_eq!(gpu.len(), cpu.len(), "{what}: voxel count");
    assert_eq!(g.coords, c.coords, "{what}: voxels");
    let (gw, cw) = (g.weight.unwrap(), c.weight.unwrap());
    let wdiff = gw
        .iter()
        .zip(&cw)
        .map(|(a, b)| (a - b).abs())
        .fold(0f32, f32::max);
    assert!(wdiff <= 1e-6, "{what}: weights differ by {wdiff}");
    check_close(
        what,
        &g.tsdf,
        &c.tsdf,
        global_tsdf::TOLERANCE,
        global_tsdf::TOLERANCE,
    );
}

/// Two overlapping fragments (the second on another grid origin, weight 2,
/// negative coordinates, across region seams): the map equals the twin
/// after each, the pool and the table grow from their initial size, the
/// mesh equals the twin's, the second mesh re-meshes only the regions the
/// second fragment touched and equals a map meshed from scratch.
#[test]
fn global_tsdf_matches_the_cpu_twin() {
    for storage in [StorageMode::F16, StorageMode::F32] {
        let gpu = Gpu::with_storage(storage);
        let ctx = &gpu.ctx;
        let o = [0.3, -1.0, 0.52];
        let mut map = GpuTsdf::new(ctx, o, VOXEL).unwrap();
        let mut cpu = GlobalTsdf::new(o, VOXEL);
        let centre = [-3.5, 10.25, 60.75];
        let (oa, ob) = ([-50, -31, 17], [-9, -27, 21]);
        let a = sphere_fragment(1, oa, [83, 77, 85], centre, 37.0, 0.93);
        let b = sphere_fragment(2, ob, [45, 40, 30], centre, 37.0, 0.97);
        let t = std::time::Instant::now();
        map.integrate(&a.0, &a.1, world(o, oa), 1.0).unwrap();
        let ms = t.elapsed().as_secs_f64() * 1e3;
        cpu.integrate(&a.0, &a.1, world(o, oa), 1.0).unwrap();
        println!(
            "{storage:?}: fragment A {} voxels, {} blocks, {:.1} MiB on the device, {ms:.0} ms",
            a.0.len(),
            map.block_count(),
            map.device_bytes() as f64 / 1048576.0
        );
        assert!(map.block_count() > 64, "the pool grew");
        same_voxels("after A", &map, &cpu);
        let all = map.dirty_regions();
        let m1 = map.mesh().unwrap();
        same_surface("mesh after A", &m1, &twin_mesh(&cpu, storage), 1e-5);
        assert_eq!(map.dirty_regions(), 0);

        map.integrate(&b.0, &b.1, world(o, ob), 2.0).unwrap();
        cpu.integrate(&b.0, &b.1, world(o, ob), 2.0).unwrap();
        same_voxels("after B", &map, &cpu);
        let redo = map.dirty_regions();
        println!("regions re-meshed: {redo} of {all}");
        assert!(redo > 0 && redo < all, "{redo} of {all} regions");
        let t = std::time::Instant::now();
        let m2 = map.mesh().unwrap();
        println!(
            "incremental mesh: {:.0} ms",
            t.elapsed().as_secs_f64() * 1e3
        );
        same_surface("mesh after B", &m2, &twin_mesh(&cpu, storage), 1e-5);
        // from scratch: the same mesh (seams and kept regions bit for bit)
        let mut fresh = GpuTsdf::new(ctx, o, VOXEL).unwrap();
        fresh.integrate(&a.0, &a.1, world(o, oa), 1.0).unwrap();
        fresh.integrate(&b.0, &b.1, world(o, ob), 2.0).unwrap();
        let m3 = fresh.mesh().unwrap();
        assert_eq!(m3.faces, m2.faces, "from scratch: faces");
        let d = m3
            .vertices
            .iter()
            .zip(&m2.vertices)
            .map(|(p, q)| (0..3).map(|i| (p[i] - q[i]).abs()).fold(0f32, f32::max))
            .fold(0f32, f32::max);
        assert!(d <= 1e-7, "from scratch: vertices differ by {d}");
        // an empty fragment changes nothing
        map.integrate(&[], &[], o, 1.0).unwrap();
        assert_eq!(map.dirty_regions(), 0);
    }
}

/// Bad fragments are refused with an error that names the problem, and the
/// map is unchanged; so is a fragment whose new page the memory budget has
/// no room for; bad page sizes are refused.
#[test]
fn global_tsdf_refuses_bad_fragments() {
    let gpu = Gpu::new();
    let ctx = &gpu.ctx;
    let o = [0.0; 3];
    let mut map = GpuTsdf::new(ctx, o, VOXEL).unwrap();
    let (c, t) = sphere_fragment(3, [0; 3], [20, 20, 20], [10.0; 3], 6.0, 1.0);
    map.integrate(&c, &t, o, 1.0).unwrap();
    let before = map.to_sparse().unwrap();
    let far = world(o, [global_tsdf::KEY_RANGE * global_tsdf::BLOCK, 0, 0]);
    let mut dup = c.clone();
    dup[1] = dup[0];
    let mut nan = t.clone();
    nan[2] = f32::NAN;
    type Bad<'a> = (&'a str, Vec<[i32; 3]>, Vec<f32>, [f32; 3], f32);
    let bad: Vec<Bad> = vec![
        ("coordinates for", c.clone(), t[1..].to_vec(), o, 1.0),
        (
            "not a whole number",
            c.clone(),
            t.clone(),
            [0.01, 0.0, 0.0],
            1.0,
        ),
        ("has TSDF NaN", c.clone(), nan, o, 1.0),
        ("appears twice", dup, t.clone(), o, 1.0),
        ("spans ±4096 voxels", c.clone(), t.clone(), far, 1.0),
        ("weight 0 is not > 0", c.clone(), t.clone(), o, 0.0),
    ];
    for (want, c, t, origin, w) in bad {
        let e = map.integrate(&c, &t, origin, w).unwrap_err().to_string();
        println!("refused: {e}");
        assert!(e.contains(want), "{e}");
    }
    // past the memory budget: a new page cannot be allocated, the map is
    // unchanged
    let (c2, t2) = sphere_fragment(4, [600, 0, 0], [48, 48, 48], [624.0, 24.0, 24.0], 18.0, 1.0);
    {
        let live = ctx.memory_bytes().0;
        let _scope = ctx.memory_budget_scope(Some(live + 1024));
        match map.integrate(&c2, &t2, o, 1.0) {
            Err(Error::Budget { what, .. }) => {
                println!("refused under the budget: {what}");
                assert!(what.contains("global_tsdf"), "{what}");
            }
            other => panic!("expected a budget error, got {:?}", other.map(|_| ())),
        }
    }
    assert_eq!(map.to_sparse().unwrap(), before, "the map is unchanged");
    assert_eq!(map.len(), before.coords.len());
    let e = GpuTsdf::with_page_blocks(ctx, o, VOXEL, 0)
        .err()
        .unwrap()
        .to_string();
    assert!(e.contains("blocks per page"), "{e}");
    let most = GpuTsdf::max_page_blocks(ctx);
    let e = GpuTsdf::with_page_blocks(ctx, o, VOXEL, most + 1)
        .err()
        .unwrap()
        .to_string();
    assert!(e.contains("blocks per page"), "{e}");
}

/// One voxel in each of more blocks than one pool page (one descriptor's
/// range) holds: the pool takes a second page, and the map still equals its
/// twin. Before paging this was a budget error.
#[test]
fn global_tsdf_grows_past_one_buffer() {
    let gpu = Gpu::new();
    let ctx = &gpu.ctx;
    let o = [0.0; 3];
    let mut map = GpuTsdf::new(ctx, o, VOXEL).unwrap();
    let mut cpu = GlobalTsdf::new(o, VOXEL);
    let per = GpuTsdf::max_page_blocks(ctx);
    let side = (per as f64).cbrt().ceil() as i32 + 1;
    let mut spread = Vec::new();
    for x in 0..side {
        for y in 0..side {
            for z in 0..side {
                spread.push([8 * x - 40, 8 * y + 3, 8 * z - 7]);
            }
        }
    }
    let vals: Vec<f32> = (0..spread.len())
        .map(|i| (i % 19) as f32 / 19.0 - 0.5)
        .collect();
    map.integrate(&spread, &vals, o, 1.0).unwrap();
    cpu.integrate(&spread, &vals, o, 1.0).unwrap();
    println!(
        "{} blocks in {} pages of {per} blocks, {:.1} MiB",
        map.block_count(),
        map.page_count(),
        map.device_bytes() as f64 / 1048576.0
    );
    assert!(map.block_count() > per, "more blocks than one page");
    assert_eq!(map.page_count(), 2);
    same_voxels("spread", &map, &cpu);
}

/// Small pages (96 blocks, so the sphere's 541 blocks take six, the last
/// grown in place): the same voxels as the twin after each fragment, and
/// the same mesh as a map in one page, face for face.
#[test]
fn global_tsdf_small_pages_match_one_page() {
    let gpu = Gpu::new();
    let ctx = &gpu.ctx;
    let o = [0.3, -1.0, 0.52];
    let mut paged = GpuTsdf::with_page_blocks(ctx, o, VOXEL, 96).unwrap();
    let mut one = GpuTsdf::new(ctx, o, VOXEL).unwrap();
    let mut cpu = GlobalTsdf::new(o, VOXEL);
    let centre = [-3.5, 10.25, 60.75];
    let (oa, ob) = ([-50, -31, 17], [-9, -27, 21]);
    let a = sphere_fragment(1, oa, [83, 77, 85], centre, 37.0, 0.93);
    let b = sphere_fragment(2, ob, [45, 40, 30], centre, 37.0, 0.97);
    for (what, f, org, w) in [("A", &a, oa, 1.0), ("B", &b, ob, 2.0)] {
        for m in [&mut paged, &mut one] {
            m.integrate(&f.0, &f.1, world(o, org), w).unwrap();
        }
        cpu.integrate(&f.0, &f.1, world(o, org), w).unwrap();
        same_voxels(&format!("paged, after {what}"), &paged, &cpu);
        println!(
            "after {what}: {} blocks in {} pages",
            paged.block_count(),
            paged.page_count()
        );
        let (mp, mo) = (paged.mesh().unwrap(), one.mesh().unwrap());
        assert_eq!(mp.faces, mo.faces, "after {what}: faces");
        assert_eq!(mp.vertices, mo.vertices, "after {what}: vertices");
        assert!(!mp.faces.is_empty());
    }
    assert_eq!(paged.page_count(), paged.block_count().div_ceil(96));
    assert!(paged.page_count() >= 5, "{} pages", paged.page_count());
    assert_eq!(one.page_count(), 1);
}
