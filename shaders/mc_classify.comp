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
// Lewiner's tests (mc_common.glsl) decide the cells with an interior vertex
// and the (case 13) cells that emit nothing, whose edges then need another
// processed cell.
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

// Reads a cell's corners: values v = -T, case and finite mask.
void corners(uint lin, out float v[8], out uint cs, out uint fin) {
    cs = 0u;
    fin = 0u;
    for (uint k = 0u; k < 8u; k++) {
        uint idx = lin + (k & 1u) * p.ny * p.nz + ((k >> 1) & 1u) * p.nz + (k >> 2);
        float t = vol[idx];
        v[k] = -t;
        if (mc_inside(t)) {
            cs |= 1u << k;
        }
        if (mc_finite(t)) {
            fin |= 1u << k;
        }
    }
}

// A processed cell contributes its edges unless Lewiner emits nothing there
// (case 13 only).
bool emits(uvec3 c) {
    if (!processed(c)) {
        return false;
    }
    float v[8];
    uint cs;
    uint fin;
    corners((c.x * p.ny + c.y) * p.nz + c.z, v, cs, fin);
    uint w9 = tab[cs * MC_WORDS_PER_CASE + 9u];
    if (((w9 >> 16) & 7u) != 4u) {
        return true;
    }
    return mc_lewiner(cs, fin, v, w9) != 2u;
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
            any_cell = any_cell || emits(cell);
        }
        if (any_cell) {
            c |= 1u << a;
        }
    }

    // The cell at this minimum corner.
    if (processed(pt)) {
        float v[8];
        uint cs;
        uint fin;
        corners(lin, v, cs, fin);
        uint base = cs * MC_WORDS_PER_CASE;
        uint tiling = mc_lewiner(cs, fin, v, tab[base + 9u]);
        uint nt = tiling == 0u ? tab[base] & 255u : 0u;
        uint emitted = 0u;
        if (tiling == 1u) {
            // Fan around the interior vertex: one triangle per edge.
            emitted = uint(bitCount((tab[base] >> 8) & 4095u));
            c |= MC_INTERIOR;
        }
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
