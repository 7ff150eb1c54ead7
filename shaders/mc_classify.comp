#version 450
// Classifies the grid points, in three specializations (MODE):
//
// 0: every grid point: the vertex edges it owns and, if it is the minimum
//    corner of a processed cell, the cell's case, corner finite mask and
//    classic triangle count (code layout in mc_common.glsl); the processed
//    cells whose case has an ambiguous face are appended to a list.
// 1: the listed cells (grid-stride, indirect): Lewiner's tests; the joined
//    faces select the case's variant; a cell with the interior vertex gets
//    MC_INTERIOR, one that emits nothing (case 13) MC_EMPTY; the triangle
//    count is the variant's (without NaN vertices).
// 2: the listed empty cells: each of their edges keeps its vertex only if
//    another processed, non-empty cell contains it.
//
// The tests run apart from mode 0 because lavapipe executes both sides of
// every branch under a mask: inline they would cost every grid point.
//
// scikit-image rules (Lewiner, on -T, mask = !isnan(T)): the cell with
// minimum corner c is processed iff T[c + (1,1,1)] is finite. An edge gets a
// vertex iff its corners differ in sign, both are finite (a NaN corner would
// give a NaN vertex, which the reference drops) and at least one of the (up
// to 4) cells containing it is processed and not empty. A triangle is
// emitted iff its 3 edges have finite corners (the reference drops faces
// with NaN vertices).
#include "mc_common.glsl"
#include "wg.glsl"
layout(constant_id = 0) const uint MODE = 0u;
layout(std430, binding = 0) readonly buffer V { float vol[]; };
layout(std430, binding = 1) readonly buffer Tab { uint tab[]; };
layout(std430, binding = 2) buffer Code { uint code[]; };
layout(std430, binding = 3) buffer L { uint list[]; };
layout(std430, binding = 4) buffer LC { uint lcount[]; };
layout(push_constant) uniform Push {
    uint nx;
    uint ny;
    uint nz;
    uint n;
    uint cap;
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

bool processed(uvec3 c) {
    // c < dims - 1 on every axis and the far corner defined.
    if (c.x + 1u >= p.nx || c.y + 1u >= p.ny || c.z + 1u >= p.nz) {
        return false;
    }
    return mc_finite(vol[((c.x + 1u) * p.ny + c.y + 1u) * p.nz + c.z + 1u]);
}

uint corner_index(uint lin, uint k) {
    return lin + (k & 1u) * p.ny * p.nz + ((k >> 1) & 1u) * p.nz + (k >> 2);
}

void classify(uint lin) {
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
            float t = vol[corner_index(lin, k)];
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
        // An ambiguous face, or case 4.
        if ((tab[base + MC_LEWINER_WORD] & ((63u << 9) | 7u)) != 0u) {
            uint slot = atomicAdd(lcount[0], 1u);
            if (slot < p.cap) {
                list[slot] = lin;
            }
        }
    }
    code[lin] = c;
}

void decide(uint lin) {
    uint c = code[lin];
    uint cs = (c >> 3) & 255u;
    uint fin = (c >> 16) & 255u;
    float v[8];
    for (uint k = 0u; k < 8u; k++) {
        v[k] = -vol[corner_index(lin, k)];
    }
    uint base = cs * MC_WORDS_PER_CASE;
    uint w = tab[base + MC_LEWINER_WORD];
    uvec2 tj = mc_lewiner(cs, fin, v, w);
    uint t = tj.x;
    c = (c & ~(31u << 11)) | (tj.y << MC_JOINED_SHIFT);
    if (t == 2u) {
        code[lin] = c | MC_EMPTY;
        return;
    }
    if (t == 1u) {
        c |= MC_INTERIOR;
    }
    uvec2 src = mc_triangles(cs, c);
    uint nt = src.y;
    uint emitted = 0u;
    for (uint i = 0u; i < nt; i++) {
        bool ok = true;
        for (uint j = 0u; j < 3u; j++) {
            uint k = 3u * i + j;
            uint e = (tab[src.x + k / 8u] >> (4u * (k % 8u))) & 15u;
            if (e < 12u) {
                uint lo = mc_edge_lo(e);
                uint hi = lo | (1u << (e >> 2));
                ok = ok && ((fin >> lo) & 1u) != 0u && ((fin >> hi) & 1u) != 0u;
            }
        }
        emitted += ok ? 1u : 0u;
    }
    code[lin] = c | (emitted << 11);
}

void fix_edges(uint lin) {
    uint c = code[lin];
    if ((c & MC_EMPTY) == 0u) {
        return;
    }
    uint cs = (c >> 3) & 255u;
    uint fin = (c >> 16) & 255u;
    uvec3 pt = uvec3(lin / (p.ny * p.nz), (lin / p.nz) % p.ny, lin % p.nz);
    uint edges = (tab[cs * MC_WORDS_PER_CASE] >> 8) & 4095u;
    for (uint e = 0u; e < 12u; e++) {
        uint a = e >> 2;
        uint lo = mc_edge_lo(e);
        uint hi = lo | (1u << a);
        if (((edges >> e) & 1u) == 0u || ((fin >> lo) & 1u) == 0u || ((fin >> hi) & 1u) == 0u) {
            continue;
        }
        uvec3 owner = pt + uvec3(lo & 1u, (lo >> 1) & 1u, lo >> 2);
        uint u = mc_other0(a);
        uint v = mc_other1(a);
        bool keep = false;
        for (uint d = 0u; d < 4u; d++) {
            uint du = d & 1u;
            uint dv = d >> 1;
            if (owner[u] < du || owner[v] < dv) {
                continue;
            }
            uvec3 cell = owner;
            cell[u] -= du;
            cell[v] -= dv;
            uint cl = (cell.x * p.ny + cell.y) * p.nz + cell.z;
            keep = keep || (processed(cell) && (code[cl] & MC_EMPTY) == 0u);
        }
        if (!keep) {
            atomicAnd(code[(owner.x * p.ny + owner.y) * p.nz + owner.z], ~(1u << a));
        }
    }
}

void main() {
    uint mode = MODE;
    if (mode == 0u) {
        uint lin = mc_group() * wg_size() + gl_LocalInvocationID.x;
        if (lin < p.n) {
            classify(lin);
        }
        return;
    }
    uint n = min(lcount[0], p.cap);
    uint step = gl_NumWorkGroups.x * wg_size();
    for (uint i = gl_GlobalInvocationID.x; i < n; i += step) {
        if (mode == 1u) {
            decide(list[i]);
        } else {
            fix_edges(list[i]);
        }
    }
}
