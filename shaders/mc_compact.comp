#version 450
// Prefix sums, pass 3 of 3: per block, the block offset plus a workgroup
// scan gives each active point its rank, first vertex and first triangle.
// Writes act[rank] = (point, first triangle) (order-preserving compaction)
// and vbase[point] = first vertex (dense, only at active points).
#include "mc_common.glsl"
#include "wg.glsl"
#include "scan.glsl"
layout(constant_id = 0) const uint ITEMS = 4u;
layout(std430, binding = 0) readonly buffer Code { uint code[]; };
layout(std430, binding = 1) readonly buffer O { uint offs[]; };
layout(std430, binding = 2) writeonly buffer A { uvec2 act[]; };
layout(std430, binding = 3) writeonly buffer VB { uint vbase[]; };
layout(push_constant) uniform Push {
    uint n;
    uint n_blocks;
    uint max_active;
} p;

WG_SCAN(uvec3, uvec3(0u), sc)

void main() {
    uint b = mc_group();
    if (b >= p.n_blocks) {
        return; // uniform per workgroup
    }
    uint items = ITEMS;
    uint lid = gl_LocalInvocationID.x;
    uint wg = wg_size();
    uint i0 = (b * wg + lid) * items;
    uvec3 mine = uvec3(0u);
    for (uint k = 0u; k < items; k++) {
        uint i = i0 + k;
        if (i < p.n) {
            uint c = code[i];
            mine += uvec3(mc_active(c), mc_nverts(c), mc_ntris(c));
        }
    }
    uvec3 e = uvec3(offs[4u * b], offs[4u * b + 1u], offs[4u * b + 2u]) + sc_inclusive(mine) - mine;
    for (uint k = 0u; k < items; k++) {
        uint i = i0 + k;
        if (i >= p.n) {
            break;
        }
        uint c = code[i];
        if (mc_active(c) != 0u) {
            if (e.x < p.max_active) {
                act[e.x] = uvec2(i, e.z);
            }
            vbase[i] = e.y;
        }
        e += uvec3(mc_active(c), mc_nverts(c), mc_ntris(c));
    }
}
