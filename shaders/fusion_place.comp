#version 450
// Fusion planning, pass 3 of 3: every voxel with at least one visible view
// gets its place in voxel order: list[k] = voxel index, starts[k] = its
// first row (k and the row start are exclusive prefix sums). Each
// invocation takes a contiguous run of 256 / wg_size() voxels of the block.

#include "wg.glsl"
#include "scan.glsl"
#include "dispatch.glsl"

layout(std430, binding = 0) readonly buffer Count { uint count[]; };
layout(std430, binding = 1) readonly buffer Cnt { uint cnt[]; };
layout(std430, binding = 2) readonly buffer Offsets { uint offsets[]; };
layout(std430, binding = 3) writeonly buffer List { uint list[]; };
layout(std430, binding = 4) writeonly buffer Starts { uint starts[]; };

layout(push_constant) uniform Push {
    uint count_index;
    uint cap;
    uint nb;
} p;

// Per invocation (rows, voxels with rows).
WG_SCAN(uvec2, uvec2(0u), red)

void main() {
    uint l = gl_LocalInvocationID.x;
    uint wg = wg_size();
    uint per = 256u / wg;
    uint i0 = WG_LINEAR * 256u + l * per;
    uint n = min(count[p.count_index], p.cap);
    uint c[WG_SPAN];
    uint rows = 0u, vox = 0u;
    for (uint k = 0u; k < per; k++) {
        uint i = i0 + k;
        c[k] = i < n ? cnt[i] : 0u;
        rows += c[k];
        vox += c[k] > 0u ? 1u : 0u;
    }
    uvec2 incl = red_inclusive(uvec2(rows, vox));
    uint g = WG_LINEAR;
    uint r = offsets[g] + incl.x - rows;
    uint v = offsets[p.nb + g] + incl.y - vox;
    for (uint k = 0u; k < per; k++) {
        if (c[k] > 0u) {
            list[v] = i0 + k;
            starts[v] = r;
            v += 1u;
            r += c[k];
        }
    }
}
