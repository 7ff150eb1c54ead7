#version 450
// Down-sampling, pass 1: marks the cell floor(c / (2 ts)) of every voxel
// i < n in an occupancy bitmap over the coarse grid cdims (bit l of the
// x-major, z-fastest linear cell index l; cleared by an earlier fill).
#include "sparse_common.glsl"
layout(local_size_x = 64) in;
layout(std430, binding = 0) readonly buffer C { uint count[]; };
layout(std430, binding = 1) readonly buffer P { ivec4 coords[]; };
layout(std430, binding = 2) buffer B { uint bitmap[]; };
layout(push_constant) uniform Push {
    uint count_index;
    uint ts;
    uint cdx;
    uint cdy;
    uint cdz;
} p;

void main() {
    uint i = SP_WG * 64u + gl_LocalInvocationID.x;
    if (i >= count[p.count_index]) {
        return;
    }
    uvec3 q = uvec3(coords[i].xyz) / (2u * p.ts);
    if (any(greaterThanEqual(q, uvec3(p.cdx, p.cdy, p.cdz)))) {
        return; // invalid coordinate, already reported by the insert
    }
    uint l = (q.x * p.cdy + q.y) * p.cdz + q.z;
    atomicOr(bitmap[l >> 5], 1u << (l & 31u));
}
