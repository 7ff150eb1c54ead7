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
/// map is unchanged; a fragment with more blocks than one pool buffer holds
/// is a budget error.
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
    // one voxel in each of more blocks than the pool can hold
    let max = GpuTsdf::max_blocks(ctx);
    let side = (max as f64).cbrt().ceil() as i32 + 1;
    let mut spread = Vec::new();
    for x in 0..side {
        for y in 0..side {
            for z in 0..side {
                spread.push([8 * x, 8 * y, 8 * z]);
            }
        }
    }
    let vals = vec![0.5; spread.len()];
    match map.integrate(&spread, &vals, o, 1.0) {
        Err(Error::Budget {
            what,
            needed,
            budget,
        }) => {
            println!("refused: {what}: {needed} > {budget}");
            assert!(what.contains("maxStorageBufferRange"), "{what}");
            assert_eq!(budget as usize, max);
        }
        other => panic!("expected a budget error, got {:?}", other.map(|_| ())),
    }
    assert_eq!(map.to_sparse().unwrap(), before, "the map is unchanged");
    assert_eq!(map.len(), before.coords.len());
}
