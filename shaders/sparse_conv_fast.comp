#version 450
// Sparse convolution over a kernel map, subgroup-broadcast micro-kernel (the
// class of conv2d_fast.comp; engine/src/sparse/conv.rs has the design notes,
// the cost model that picks it and the measurements). Same maths, layouts,
// map modes, column slices and column blocks as sparse_conv.comp:
//   out[j] = act( sum_k x[src(j, k)] . W[k] + bias + res[j] ),  j < n,
// each offset's product summed on its own and then added (torchsparse's CPU
// order), f32 accumulation.
//
// Work split: a workgroup is one subgroup of 8 lanes and owns 32 output rows
// x 32 NH output channels; lane l owns channels 4 NH l .. 4 NH l + 4 NH - 1
// of all 32 rows (32 NH partial and 32 NH total vec4 accumulators, named
// variables: llvmpipe keeps even constant-indexed local arrays in memory).
// Per offset and 4 input channels lane l gathers the 4-channel quads of
// rows 4l .. 4l + 3 (one 64-bit load each in FP16) and its 4 x NH weight
// quads; 32 subgroup broadcasts hand every lane all 32 rows' quads, for
// 128 NH vec4 FMAs per lane (the generic kernel: 16 four-component loads
// for 64 vec4 FMAs). An offset that no row of the tile has is skipped
// (a ballot, so the branch is uniform). The inputs need 4-aligned columns
// (the generic kernel's X_SCALAR build takes the rest). The PLANES build
// runs the offsets as three z-plane passes over permuted rows
// (sparse_conv_sg.glsl, engine/src/sparse/planes.rs).
#include "sparse_conv_sg.glsl"
layout(local_size_x = 8) in;
// Channel quads per lane (1, 2 or 3): 32 NH output channels per workgroup.
layout(constant_id = 0) const uint NH_SPEC = 2u;

// Code for channel quads 1 and 2 where the lane has them (NH folds after
// specialization).
#define H1(x) if (NH >= 2u) { x }
#define H2(x) if (NH >= 3u) { x }

// Row r's quad s (4 input channels) into its partial sums of quad h: 4
// chained FMAs per accumulator (llvmpipe spills them; one load and store
// per 4 FMAs).
#define FMA_H(r, s, h) part##r##_##h = fma(vec4(s.w), b##h##_3, fma(vec4(s.z), b##h##_2, \
    fma(vec4(s.y), b##h##_1, fma(vec4(s.x), b##h##_0, part##r##_##h))));
#define FMA_ROW(r, s) FMA_H(r, s, 0) H1(FMA_H(r, s, 1)) H2(FMA_H(r, s, 2))
// Rows r0..r3 are lane j's.
#define BCAST(j, r0, r1, r2, r3) { \
    vec4 s0 = UNQ(subgroupBroadcast(q0, j)); vec4 s1 = UNQ(subgroupBroadcast(q1, j)); \
    vec4 s2 = UNQ(subgroupBroadcast(q2, j)); vec4 s3 = UNQ(subgroupBroadcast(q3, j)); \
    FMA_ROW(r0, s0) FMA_ROW(r1, s1) FMA_ROW(r2, s2) FMA_ROW(r3, s3) }

// Weight quad h of input channel c + q at offset k (zero past cout and for
// the quads the lane does not have).
#define LOAD_W(h, q) vec4 b##h##_##q = vec4(0.0); \
    if (uint(h) < NH && co4 + uint(h) < cout4) { b##h##_##q = UNQ(W_LD(wrow + uint(q) * cout4 + uint(h))); }
#define LOAD_WQ(q) LOAD_W(0, q) LOAD_W(1, q) LOAD_W(2, q)

void main() {
    uint NH = NH_SPEC;         // (see SPEC_LOCALS in common.glsl)
    uint flags = FLAGS_SPEC;
    uint mode = flags >> 8;
    uint pass = p.pass;
    uint nall = count[p.count_index];        // rows
    uint n = min(nall, p.row_end);           // positions this dispatch covers
    uint j0 = p.row0 + SP_WG * 32u;
    if (j0 >= n) {
        return; // uniform: the whole workgroup leaves (no barriers here)
    }
    uint lane = gl_SubgroupInvocationID;
    uint cout4 = p.cout / 4u;
    uint co4 = gl_WorkGroupID.z * 8u * NH + NH * lane;   // the lane's first channel quad
    uint jl = j0 + 4u * lane;                            // the lane's first gathered position

#define ZERO_ACC(r) vec4 acc##r##_0 = vec4(0.0), acc##r##_1 = vec4(0.0), acc##r##_2 = vec4(0.0); \
    vec4 part##r##_0, part##r##_1, part##r##_2;
    R32(ZERO_ACC)
    // A later plane pass starts from the previous passes' sums.
#define LOAD_H(r, h) if (co4 + uint(h) < cout4) { acc##r##_##h = sums_ld(j, co4 + uint(h), cout4); }
#define LOAD_ROW(r) { uint j = ROW_AT(j0 + uint(r)); \
        if (j < ROWS_END) { LOAD_H(r, 0) H1(LOAD_H(r, 1)) H2(LOAD_H(r, 2)) } }
    if (sums_in(pass)) {
        R32(LOAD_ROW)
    }
    // The rows (output rows) of the lane's 4 gathered positions.
    uint g0 = ROW_AT(jl), g1 = ROW_AT(jl + 1u), g2 = ROW_AT(jl + 2u), g3 = ROW_AT(jl + 3u);

    for (uint k = k_begin(pass); k < k_end(pass); ++k) {
        uint mb = seg_block(k, p.map_stride);
        uint s0 = source(g0, k, ROWS_END, mode, mb);
        uint s1 = source(g1, k, ROWS_END, mode, mb);
        uint s2 = source(g2, k, ROWS_END, mode, mb);
        uint s3 = source(g3, k, ROWS_END, mode, mb);
        bool mine = s0 != SP_NONE || s1 != SP_NONE || s2 != SP_NONE || s3 != SP_NONE;
        if (subgroupBallot(mine).x == 0u) {
            continue; // no row of the tile has this offset
        }
#define ZERO_PART(r) part##r##_0 = vec4(0.0); part##r##_1 = vec4(0.0); part##r##_2 = vec4(0.0);
        R32(ZERO_PART)
        // One pass per column block of x (one pass for an ordinary tensor);
        // the block index is uniform.
        for (uint c0 = 0u; c0 < p.cin;) {
            uint cc = p.x_col + c0;
            uint xb = seg_block(cc, p.x_stride);
            uint lc = cc - xb * p.x_stride;
            uint c1 = min(p.cin, c0 + (p.x_stride - lc));
            // Quad index of channel c0 in each gathered row (row 0 stands in
            // for a missing one; its quads are replaced by zeros).
            uint i0 = ((s0 != SP_NONE ? s0 : 0u) * p.x_stride + lc) / 4u;
            uint i1 = ((s1 != SP_NONE ? s1 : 0u) * p.x_stride + lc) / 4u;
            uint i2 = ((s2 != SP_NONE ? s2 : 0u) * p.x_stride + lc) / 4u;
            uint i3 = ((s3 != SP_NONE ? s3 : 0u) * p.x_stride + lc) / 4u;
            for (uint c = c0; c < c1; c += 4u) {
                uint d = (c - c0) / 4u;
                QUAD_T z = QUAD_T(0);
                QUAD_T q0 = s0 != SP_NONE ? x_ld(xb, i0 + d) : z;
                QUAD_T q1 = s1 != SP_NONE ? x_ld(xb, i1 + d) : z;
                QUAD_T q2 = s2 != SP_NONE ? x_ld(xb, i2 + d) : z;
                QUAD_T q3 = s3 != SP_NONE ? x_ld(xb, i3 + d) : z;
                uint wrow = (k * p.cin + c) * cout4 + co4;
                LOAD_WQ(0) LOAD_WQ(1) LOAD_WQ(2) LOAD_WQ(3)
                BCAST(0, 0, 1, 2, 3) BCAST(1, 4, 5, 6, 7) BCAST(2, 8, 9, 10, 11) BCAST(3, 12, 13, 14, 15)
                BCAST(4, 16, 17, 18, 19) BCAST(5, 20, 21, 22, 23) BCAST(6, 24, 25, 26, 27) BCAST(7, 28, 29, 30, 31)
            }
            c0 = c1;
        }
        // Rows without this offset have zero partials: adding them is exact.
#define ADD_PART(r) acc##r##_0 += part##r##_0; H1(acc##r##_1 += part##r##_1;) H2(acc##r##_2 += part##r##_2;)
        R32(ADD_PART)
    }
    // Epilogue: bias, residual, ReLU, store (the row at position j0 + r, the
    // lane's quads); the raw sums instead where a later plane pass follows.
#define EPI_H(r, h) if (co4 + uint(h) < cout4) { \
        uint o4 = co4 + uint(h); \
        vec4 v = acc##r##_##h; \
        if (sums_out(pass)) { sums_st(j, o4, cout4, v); } else { \
        if ((flags & F_BIAS) != 0u) v += bias[o4]; \
        uint rc = p.res_col + 4u * o4; \
        if ((flags & F_RES) != 0u) v += res_ld(seg_block(rc, p.res_stride), seg_index(j, rc, p.res_stride) / 4u); \
        if ((flags & F_RELU) != 0u) v = max(v, vec4(0.0)); \
        uint oc = p.out_col + 4u * o4; \
        outv_st(seg_block(oc, p.out_stride), seg_index(j, oc, p.out_stride) / 4u, v); } }
#define EPI_ROW(r) { uint j = ROW_AT(j0 + uint(r)); \
        if (j < ROWS_END) { EPI_H(r, 0) H1(EPI_H(r, 1)) H2(EPI_H(r, 2)) } }
    R32(EPI_ROW)
}
