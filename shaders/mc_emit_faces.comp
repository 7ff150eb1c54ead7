#version 450
// Emits the triangles of the active cells (indirect, grid-stride) in case
// table order, skipping those with an edge that has a NaN corner. A vertex
// on edge e of the cell at point P is owned by P + offset(low corner of e);
// its index is vbase[owner] + the number of lower axes the owner emits.
#include "mc_common.glsl"
#include "wg.glsl"
layout(std430, binding = 0) readonly buffer T { uint totals[]; };
layout(std430, binding = 1) readonly buffer A { uvec2 act[]; };
layout(std430, binding = 2) readonly buffer Code { uint code[]; };
layout(std430, binding = 3) readonly buffer VB { uint vbase[]; };
layout(std430, binding = 4) readonly buffer Tab { uint tab[]; };
layout(std430, binding = 5) writeonly buffer Out { uint faces[]; };
layout(push_constant) uniform Push {
    uint nx;
    uint ny;
    uint nz;
    uint max_active;
    uint max_faces;
} p;

// First word and count of a cell's triangles: the classic ones, or its
// variant's (plain or with the interior vertex).
uvec2 mc_triangles(uint cs, uint c) {
    uint base = cs * MC_WORDS_PER_CASE;
    uint vw = tab[base + MC_VARIANT_WORD];
    if (vw == 0xffffffffu) {
        return uvec2(base + 1u, tab[base] & 255u);
    }
    uint vb = mc_variant_base(c, vw);
    return (c & MC_INTERIOR) != 0u ? uvec2(vb + 6u, (tab[vb] >> 8) & 255u) : uvec2(vb + 1u, tab[vb] & 255u);
}

void main() {
    uint n = min(totals[0], p.max_active);
    uint step = gl_NumWorkGroups.x * wg_size();
    uvec3 strides = uvec3(p.ny * p.nz, p.nz, 1u);
    for (uint i = gl_GlobalInvocationID.x; i < n; i += step) {
        uvec2 e = act[i];
        uint lin = e.x;
        uint tb = e.y;
        uint c = code[lin];
        if (mc_ntris(c) == 0u) {
            continue;
        }
        uint cs = (c >> 3) & 255u;
        uint fin = (c >> 16) & 255u;
        uint base = cs * MC_WORDS_PER_CASE;
        // The classic triangles, or the case's variant for the faces Lewiner
        // joins, plain or around the interior vertex (edge 12 = the centre,
        // owned by this point after its edges).
        uvec2 src = mc_triangles(cs, c);
        uint first = src.x;
        uint nt = src.y;
        uint centre = vbase[lin] + uint(bitCount(c & 7u));
        for (uint t = 0u; t < nt; t++) {
            uint idx[3];
            bool ok = true;
            for (uint j = 0u; j < 3u; j++) {
                uint k = 3u * t + j;
                uint edge = (tab[first + k / 8u] >> (4u * (k % 8u))) & 15u;
                if (edge >= 12u) {
                    idx[j] = centre;
                    continue;
                }
                uint a = edge >> 2;
                uint lo = mc_edge_lo(edge);
                uint hi = lo | (1u << a);
                ok = ok && ((fin >> lo) & 1u) != 0u && ((fin >> hi) & 1u) != 0u;
                uint owner = lin + (lo & 1u) * strides.x + ((lo >> 1) & 1u) * strides.y + (lo >> 2) * strides.z;
                uint oc = code[owner];
                idx[j] = vbase[owner] + uint(bitCount(oc & ((1u << a) - 1u)));
            }
            if (!ok) {
                continue;
            }
            if (tb < p.max_faces) {
                faces[3u * tb] = idx[0];
                faces[3u * tb + 1u] = idx[1];
                faces[3u * tb + 2u] = idx[2];
            }
            tb++;
        }
    }
}
