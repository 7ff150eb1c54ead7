#version 450
// Scatters min(count[0], cap) sparse voxels (x, y, z) with their TSDF into
// the dense f32 volume T (filled with NaN by an earlier node). Coordinates
// outside [0, dims) are flagged in st[] and skipped:
//   st[0] |= 1 (beyond dims; st[1 + axis] = max coordinate + 1 of those),
//   st[0] |= 2 (negative), st[0] |= 4 (count > cap; st[4] = count).
#include "mc_common.glsl"
#include "wg.glsl"
layout(std430, binding = 0) readonly buffer C { uint count[]; };
layout(std430, binding = 1) readonly buffer X { int coords[]; };
layout(std430, binding = 2) readonly buffer S { STORE_T tsdf[]; };
layout(std430, binding = 3) writeonly buffer V { float vol[]; };
layout(std430, binding = 4) buffer St { uint st[]; };
layout(push_constant) uniform Push {
    uint nx;
    uint ny;
    uint nz;
    uint cap;
    uint stride;
} p;

void main() {
    uint raw = count[0];
    uint n = min(raw, p.cap);
    uint gid = gl_GlobalInvocationID.x;
    if (gid == 0u && raw > p.cap) {
        atomicOr(st[0], 4u);
        st[4] = raw;
    }
    uint step = gl_NumWorkGroups.x * wg_size();
    for (uint i = gid; i < n; i += step) {
        int x = coords[i * p.stride];
        int y = coords[i * p.stride + 1u];
        int z = coords[i * p.stride + 2u];
        if (x < 0 || y < 0 || z < 0) {
            atomicOr(st[0], 2u);
            continue;
        }
        uvec3 c = uvec3(x, y, z);
        if (c.x >= p.nx || c.y >= p.ny || c.z >= p.nz) {
            atomicOr(st[0], 1u);
            atomicMax(st[1], c.x + 1u);
            atomicMax(st[2], c.y + 1u);
            atomicMax(st[3], c.z + 1u);
            continue;
        }
        vol[(c.x * p.ny + c.y) * p.nz + c.z] = float(tsdf[i]);
    }
}
