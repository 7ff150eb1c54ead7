#version 450
// Down-sampling, pass 4: the k=2, s=2 kernel map. Input voxel i < n sits in
// coarse voxel j (its cell's rank) at offset k = 4 bx + 2 by + bz, b = (c / ts)
// mod 2 (torchsparse's 2x2x2 order, z fastest). dmap[j * 8 + k] = i (rows
// pre-filled with SP_NONE); parent[i] = (j, k) is the map of the transposed
// conv that mirrors this one.
#include "sparse_common.glsl"
layout(local_size_x = 64) in;
layout(std430, binding = 0) readonly buffer C { uint count[]; };
layout(std430, binding = 1) readonly buffer P { ivec4 coords[]; };
layout(std430, binding = 2) readonly buffer B { uint bitmap[]; };
layout(std430, binding = 3) readonly buffer X { uint prefix[]; };
layout(std430, binding = 4) writeonly buffer D { uint dmap[]; };
layout(std430, binding = 5) writeonly buffer U { uvec2 parent[]; };
layout(push_constant) uniform Push {
    uint count_index;
    uint ts;
    uint cdx;
    uint cdy;
    uint cdz;
    uint cap2;
} p;

void main() {
    uint i = SP_WG * 64u + gl_LocalInvocationID.x;
    if (i >= count[p.count_index]) {
        return;
    }
    uvec3 c = uvec3(coords[i].xyz);
    uvec3 q = c / (2u * p.ts);
    uint j = SP_NONE;
    uint k = 0u;
    if (all(lessThan(q, uvec3(p.cdx, p.cdy, p.cdz)))) {
        uint l = (q.x * p.cdy + q.y) * p.cdz + q.z;
        uint w = l >> 5;
        uint below = bitmap[w] & ((1u << (l & 31u)) - 1u);
        j = prefix[w] + uint(bitCount(below));
        uvec3 b = (c / p.ts) & 1u;
        k = 4u * b.x + 2u * b.y + b.z;
    }
    if (j < p.cap2) {
        dmap[j * 8u + k] = i;
    } else {
        j = SP_NONE;
    }
    parent[i] = uvec2(j, k);
}
