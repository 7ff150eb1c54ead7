#version 450
// Global TSDF, pass 1 of an integration: allocates the blocks of a
// fragment's voxels (rows i < n of an i32 [n, 3] coordinate buffer, global
// voxel = row + offset). The first thread to claim a block's key takes the
// next block index (status[GT_ST_BLOCKS]) and records the block's key.
#include "global_tsdf_common.glsl"
#include "wg.glsl"
layout(std430, binding = 0) readonly buffer C { int coords[]; };
layout(std430, binding = 1) buffer T { uint table[]; };
layout(std430, binding = 2) writeonly buffer K { uint keys[]; };
layout(std430, binding = 3) buffer S { uint status[]; };
layout(push_constant) uniform Push {
    int ox;
    int oy;
    int oz;
    uint n;
    uint mask;
    uint cap;
} p;
#define SP_HASH_INSERT
#include "sparse_hash.glsl"

void main() {
    uint i = WG_LINEAR * wg_size() + gl_LocalInvocationID.x;
    if (i >= p.n) {
        return;
    }
    ivec3 b = GT_COORD(coords, i, ivec3(p.ox, p.oy, p.oz)) >> 3;
    if (!gt_in_range(b)) {
        atomicAdd(status[GT_ST_RANGE], 1u);
        return;
    }
    uint key = gt_key(b);
    uint slot;
    uint r = sp_claim(key, p.mask, slot);
    if (r == SP_INSERTED) {
        uint block = atomicAdd(status[GT_ST_BLOCKS], 1u);
        table[2u * slot + 1u] = block;
        if (block < p.cap) {
            keys[block] = key;
        } else {
            atomicAdd(status[GT_ST_FULL], 1u);
        }
    } else if (r == SP_OVERFLOW) {
        atomicAdd(status[GT_ST_OVERFLOW], 1u);
    }
}
