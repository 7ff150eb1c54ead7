#version 450
// Prefix sums over the point codes, pass 1 of 3: per block of
// wg_size() * ITEMS points (the host reads the workgroup size), the number of active points, vertices and triangles.
#include "mc_common.glsl"
#include "wg.glsl"
layout(constant_id = 0) const uint ITEMS = 4u;
layout(std430, binding = 0) readonly buffer Code { uint code[]; };
layout(std430, binding = 1) writeonly buffer B { uint blocks[]; };
layout(push_constant) uniform Push {
    uint n;
    uint n_blocks;
} p;

shared uvec3 red[WG_MAX];

void main() {
    uint b = mc_group();
    if (b >= p.n_blocks) {
        return; // the whole workgroup leaves: barriers stay in uniform control flow
    }
    uint items = ITEMS;
    uint lid = gl_LocalInvocationID.x;
    uint wg = wg_size();
    uint i0 = (b * wg + lid) * items;
    uvec3 s = uvec3(0u);
    for (uint k = 0u; k < items; k++) {
        uint i = i0 + k;
        if (i < p.n) {
            uint c = code[i];
            s += uvec3(mc_active(c), mc_nverts(c), mc_ntris(c));
        }
    }
    red[lid] = s;
    barrier();
    for (uint h = wg / 2u; h > 0u; h >>= 1) {
        if (lid < h) {
            red[lid] += red[lid + h];
        }
        barrier();
    }
    if (lid == 0u) {
        blocks[4u * b] = red[0].x;
        blocks[4u * b + 1u] = red[0].y;
        blocks[4u * b + 2u] = red[0].z;
        blocks[4u * b + 3u] = 0u;
    }
}
