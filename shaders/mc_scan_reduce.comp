#version 450
// Prefix sums over the point codes, pass 1 of 3: per block of
// wg_size() * ITEMS points (the host reads the workgroup size), the number of active points, vertices and triangles.
#include "mc_common.glsl"
#include "wg.glsl"
#include "scan.glsl"
layout(constant_id = 0) const uint ITEMS = 4u;
layout(std430, binding = 0) readonly buffer Code { uint code[]; };
layout(std430, binding = 1) writeonly buffer B { uint blocks[]; };
layout(push_constant) uniform Push {
    uint n;
    uint n_blocks;
} p;

WG_SCAN(uvec3, uvec3(0u), red)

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
    uvec3 t = red_sum(s);
    if (lid == 0u) {
        blocks[4u * b] = t.x;
        blocks[4u * b + 1u] = t.y;
        blocks[4u * b + 2u] = t.z;
        blocks[4u * b + 3u] = 0u;
    }
}
