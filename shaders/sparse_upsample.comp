#version 450
// 8-child upsampling of the survivors: one thread per (parent i, child o),
// i < n. A survivor of rank r (exclusive scan of the flags, so input order is
// kept) writes child row 8 r + o (parent-major) with coordinate 2 c + off[o],
// a copy of its features (f_out columns [o_fcol, o_fcol + channels)) and of
// its logit (column o_lcol). Rows at or past cap_out are dropped (the host
// reports the budget error). -DSEGMENTED: f_in and f_out may be
// column-blocked (shaders/seg.glsl; the strides are then block widths).
#include "common.glsl"
#include "sparse_common.glsl"
#include "seg.glsl"
layout(local_size_x = 64) in;
layout(std430, binding = 0) readonly buffer C { uint count[]; };
layout(std430, binding = 1) readonly buffer F { uint flags[]; };
layout(std430, binding = 2) readonly buffer K { uint rank[]; };
layout(std430, binding = 3) readonly buffer P { ivec4 coords_in[]; };
SEG_BUFFER(readonly, STORE_T, f_in, 4)
SEG_LOADER(float, f_in)
layout(std430, binding = 4 + SEG_N) readonly buffer LI { STORE_T l_in[]; };
layout(std430, binding = 5 + SEG_N) writeonly buffer PO { ivec4 coords_out[]; };
SEG_BUFFER(writeonly, STORE_T, f_out, 6 + SEG_N)
SEG_STORER(STORE_T, float, f_out)
layout(push_constant) uniform Push {
    uint count_index;
    uint cap_out;
    uint channels;
    uint f_stride;
    uint f_col;
    uint l_stride;
    uint l_col;
    uint o_stride;
    uint o_fcol;
    uint o_lcol;
} p;

const ivec3 CHILD[8] = ivec3[8](
    ivec3(0, 0, 0), ivec3(1, 0, 0), ivec3(0, 1, 0), ivec3(0, 0, 1),
    ivec3(1, 1, 0), ivec3(0, 1, 1), ivec3(1, 0, 1), ivec3(1, 1, 1));

void main() {
    uint t = SP_WG * 64u + gl_LocalInvocationID.x;
    uint n = count[p.count_index];
    if (t >= n * 8u) {
        return;
    }
    uint i = t >> 3;
    uint o = t & 7u;
    if (flags[i] == 0u) {
        return;
    }
    uint row = rank[i] * 8u + o;
    if (row >= p.cap_out) {
        return;
    }
    coords_out[row] = ivec4(2 * coords_in[i].xyz + CHILD[o], 0);
    for (uint c = 0u; c < p.channels; ++c) {
        uint sc = p.f_col + c;
        uint dc = p.o_fcol + c;
        f_out_st(seg_block(dc, p.o_stride), seg_index(row, dc, p.o_stride),
                 f_in_ld(seg_block(sc, p.f_stride), seg_index(i, sc, p.f_stride)));
    }
    f_out_st(seg_block(p.o_lcol, p.o_stride), seg_index(row, p.o_lcol, p.o_stride),
             float(l_in[i * p.l_stride + p.l_col]));
}
