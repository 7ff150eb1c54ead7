#version 450
// Global TSDF: rebuilds the hash table (cleared by the host) from the block
// keys, block i < n at slot value i, after the table grows.
#include "global_tsdf_common.glsl"
#include "wg.glsl"
layout(std430, binding = 0) readonly buffer K { uint keys[]; };
layout(std430, binding = 1) buffer T { uint table[]; };
layout(std430, binding = 2) buffer S { uint status[]; };
layout(push_constant) uniform Push {
    uint n;
    uint mask;
} p;
#define SP_HASH_INSERT
#include "sparse_hash.glsl"

void main() {
    uint i = WG_LINEAR * wg_size() + gl_LocalInvocationID.x;
    if (i < p.n && sp_insert(keys[i], i, p.mask) != SP_INSERTED) {
        atomicAdd(status[GT_ST_OVERFLOW], 1u);
    }
}
