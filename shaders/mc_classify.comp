#version 450
// Classifies every grid point: the vertex edges it owns and, if it is the
// minimum corner of a processed cell, the cell's case, corner finite mask and
// emitted-triangle count (code layout in mc_common.glsl).
//
// scikit-image rules (Lewiner, on -T, mask = !isnan(T)): the cell with
// minimum corner c is processed iff T[c + (1,1,1)] is finite. An edge gets a
// vertex iff its corners differ in sign, both are finite (a NaN corner would
// give a NaN vertex, which the reference drops) and at least one of the (up
// to 4) cells containing it is processed. A triangle is emitted iff its 3
// edges have finite corners (the reference drops faces with NaN vertices).
#include "mc_common.glsl"
layout(local_size_x = 256) in;
layout(std430, binding = 0) readonly buffer V { float vol[]; };
layout(std430, binding = 1) readonly buffer Tab { uint tab[]; };
layout(std430, binding = 2) writeonly buffer Code { uint code[]; };
layout(push_constant) uniform Push {
    uint nx;
    uint ny;
    uint nz;
    uint n;
} p;

bool processed(uvec3 c) {
    // c < dims - 1 on every axis and the far corner defined.
    if (c.x + 1u >= p.nx || c.y + 1u >= p.ny || c.z + 1u >= p.nz) {
        return false;
    }
    return mc_finite(vol[((c.x + 1u) * p.ny + c.y + 1u) * p.nz + c.z + 1u]);
}

void main() {
    uint lin = mc_group() * gl_WorkGroupSize.x + gl_LocalInvocationID.x;
    if (lin >= p.n) {
        return;
    }
    uvec3 dims = uvec3(p.nx, p.ny, p.nz);
    uvec3 pt = uvec3(lin / (p.ny * p.nz), (lin / p.nz) % p.ny, lin % p.nz);
    uvec3 strides = uvec3(p.ny * p.nz, p.nz, 1u);
    float t0 = vol[lin];
    bool f0 = mc_finite(t0);
    uint c = 0u;

    // Vertex edges owned by this point.
    for (uint a = 0u; a < 3u; a++) {
        if (!f0 || pt[a] + 1u >= dims[a]) {
            continue;
        }
        float t1 = vol[lin + strides[a]];
        if (!mc_finite(t1) || mc_inside(t0) == mc_inside(t1)) {
            continue;
        }
        uint u = mc_other0(a);
        uint v = mc_other1(a);
        bool any_cell = false;
        for (uint d = 0u; d < 4u; d++) {
            uint du = d & 1u;
            uint dv = d >> 1;
            if (pt[u] < du || pt[v] < dv) {
                continue;
            }
            uvec3 cell = pt;
            cell[u] -= du;
            cell[v] -= dv;
            any_cell = any_cell || processed(cell);
        }
        if (any_cell) {
            c |= 1u << a;
        }
    }

    // The cell at this minimum corner.
    if (processed(pt)) {
        uint cs = 0u;
        uint fin = 0u;
        for (uint k = 0u; k < 8u; k++) {
            uint idx = lin + (k & 1u) * strides.x + ((k >> 1) & 1u) * strides.y + (k >> 2) * strides.z;
            float t = vol[idx];
            if (mc_inside(t)) {
                cs |= 1u << k;
            }
            if (mc_finite(t)) {
                fin |= 1u << k;
            }
        }
        uint base = cs * MC_WORDS_PER_CASE;
        uint nt = tab[base] & 255u;
        uint emitted = 0u;
        for (uint t = 0u; t < nt; t++) {
            bool ok = true;
            for (uint j = 0u; j < 3u; j++) {
                uint n = 3u * t + j;
                uint e = (tab[base + 1u + n / 8u] >> (4u * (n % 8u))) & 15u;
                uint lo = mc_edge_lo(e);
                uint hi = lo | (1u << (e >> 2));
                ok = ok && ((fin >> lo) & 1u) != 0u && ((fin >> hi) & 1u) != 0u;
            }
            emitted += ok ? 1u : 0u;
        }
        c |= (cs << 3) | (emitted << 11) | (fin << 16);
    }
    code[lin] = c;
}
