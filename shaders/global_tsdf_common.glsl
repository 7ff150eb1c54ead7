// The global TSDF (engine/src/global_tsdf.rs): fine voxels in blocks of
// 8 x 8 x 8, allocated on first touch. A block is found through the sparse
// hash table (sparse_hash.glsl) keyed by its packed block coordinate; its
// voxels are `pool[block * 512 + local]`, vec2 (running average T, weight W),
// W = 0 where the voxel was never observed.
//
// Keys: block coordinates in [-GT_BIAS, GT_BIAS) per axis, biased and packed
// 10 bits each (x highest), so a key is below 2^30 and never SP_EMPTY.
//
// Status words (u32, persistent): GT_ST_BLOCKS blocks allocated (the next
// block index; may pass the pool's capacity, see GT_ST_FULL), GT_ST_VOXELS
// voxels observed, GT_ST_OVERFLOW inserts that found no slot, GT_ST_FULL
// blocks past the pool's capacity, GT_ST_RANGE voxels whose block is out of
// the key range. The host mirrors these indices (global_tsdf.rs, Status).
#include "sparse_common.glsl"

#define GT_BIAS 512
#define GT_VOXELS 512u

#define GT_ST_BLOCKS 0u
#define GT_ST_VOXELS 1u
#define GT_ST_OVERFLOW 2u
#define GT_ST_FULL 3u
#define GT_ST_RANGE 4u

bool gt_in_range(ivec3 b) {
    return all(greaterThanEqual(b, ivec3(-GT_BIAS))) && all(lessThan(b, ivec3(GT_BIAS)));
}

uint gt_key(ivec3 b) {
    uvec3 u = uvec3(b + GT_BIAS);
    return (u.x << 20) | (u.y << 10) | u.z;
}

ivec3 gt_block_of_key(uint key) {
    return ivec3(uvec3(key >> 20, (key >> 10) & 1023u, key & 1023u)) - GT_BIAS;
}

// Index inside its block of global voxel g (x slowest, z fastest); the
// arithmetic shift and mask floor negative coordinates.
uint gt_local(ivec3 g) {
    ivec3 l = g & 7;
    return uint((l.x * 8 + l.y) * 8 + l.z);
}

ivec3 gt_local_coord(uint v) {
    return ivec3(int(v >> 6), int((v >> 3) & 7u), int(v & 7u));
}

// Row i of an i32 [n, 3] coordinate buffer `coords`, shifted by `offset`.
#define GT_COORD(coords, i, offset) \
    (ivec3(coords[3u * (i)], coords[3u * (i) + 1u], coords[3u * (i) + 2u]) + (offset))
