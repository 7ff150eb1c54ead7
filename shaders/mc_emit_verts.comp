#version 450
// Emits vertices (indirect, grid-stride), in two specializations (MODE):
//
// 0: over the active points: for each owned edge (axis order x, y, z) the
//    zero of -T interpolated linearly between the two corners,
//    t = |v0| / (|v0| + |v1|) (scikit-image's 1/(eps + |v|) weighting,
//    eps -> 0);
// 1: over the Lewiner list (mc_classify), the cells with the interior
//    vertex: scikit-image's centre of mass of the 8 corners with weights
//    1 / (eps + |v|), summed in Lewiner's corner order
//    (tables::interior_vertex), at index vbase + owned edges.
//
// In world units origin + size * (base + index): `base` places the volume
// on a larger integer lattice, so that volumes meshed apart compute a
// shared vertex bit for bit alike. Binding 0 holds the count (active
// points / list length) at element 0, binding 1 the items (active points as
// (point, first triangle) pairs / listed points).
#include "mc_common.glsl"
#include "wg.glsl"
layout(constant_id = 0) const uint MODE = 0u;
layout(std430, binding = 0) readonly buffer T { uint totals[]; };
layout(std430, binding = 1) readonly buffer A { uint items[]; };
layout(std430, binding = 2) readonly buffer Code { uint code[]; };
layout(std430, binding = 3) readonly buffer VB { uint vbase[]; };
layout(std430, binding = 4) readonly buffer V { float vol[]; };
layout(std430, binding = 5) writeonly buffer Out { float verts[]; };
layout(push_constant) uniform Push {
    uint nx;
    uint ny;
    uint nz;
    uint max_active;
    uint max_verts;
    float ox;
    float oy;
    float oz;
    float voxel_size;
    int bx;
    int by;
    int bz;
} p;

void put(uint vb, vec3 q) {
    if (vb < p.max_verts) {
        vec3 w = vec3(p.ox, p.oy, p.oz) + p.voxel_size * q;
        verts[3u * vb] = w.x;
        verts[3u * vb + 1u] = w.y;
        verts[3u * vb + 2u] = w.z;
    }
}

void main() {
    uint mode = MODE;
    uint n = min(totals[0], p.max_active);
    uint step = gl_NumWorkGroups.x * wg_size();
    uvec3 strides = uvec3(p.ny * p.nz, p.nz, 1u);
    for (uint i = gl_GlobalInvocationID.x; i < n; i += step) {
        uint lin = mode == 0u ? items[2u * i] : items[i];
        uint c = code[lin];
        uint vb = vbase[lin];
        ivec3 idx3 = ivec3(uvec3(lin / (p.ny * p.nz), (lin / p.nz) % p.ny, lin % p.nz));
        vec3 pt = vec3(idx3 + ivec3(p.bx, p.by, p.bz));
        if (mode == 0u) {
            float v0 = abs(vol[lin]);
            for (uint a = 0u; a < 3u; a++) {
                if ((c & (1u << a)) == 0u) {
                    continue;
                }
                float v1 = abs(vol[lin + strides[a]]);
                vec3 q = pt;
                q[a] += v0 / (v0 + v1);
                put(vb, q);
                vb++;
            }
        } else if ((c & MC_INTERIOR) != 0u) {
            vec3 f = vec3(0.0);
            float ff = 0.0;
            for (uint j = 0u; j < 8u; j++) {
                uint k = MC_LEWINER_CORNER[j];
                uint idx = lin + (k & 1u) * strides.x + ((k >> 1) & 1u) * strides.y + (k >> 2) * strides.z;
                precise float w = 1.0 / (MC_EPS + abs(vol[idx]));
                ff += w;
                f += vec3(uvec3(k & 1u, (k >> 1) & 1u, k >> 2)) * w;
            }
            put(vb + uint(bitCount(c & 7u)), pt + f / ff);
        }
    }
}
