#version 450
// Sparse convolution over a kernel map for narrow outputs (cout <= 32), the
// lanes-own-rows sibling of sparse_conv_fast.comp (same maths, bindings,
// map modes and order; engine/src/sparse/conv.rs picks between them).
//
// Work split: a workgroup is one subgroup of 8 lanes and owns 64 output
// rows; lane l owns rows 8l .. 8l + 7 with all CQ = cout / 4 channel quads
// (8 CQ partial and 8 CQ total vec4 accumulators, named variables). Per
// offset and 4 input channels lane l gathers its own 8 rows' quads (no input
// broadcasts) and loads the 4 weight quads of output quad l (lanes past CQ
// load none); 4 CQ broadcasts give every lane all of them, for 32 CQ vec4
// FMAs. The 32-channel tile of sparse_conv_fast.comp would leave 25-75 % of
// its FMAs on padding at 24, 16 and 8 channels. The PLANES build runs the
// offsets as three z-plane passes over permuted rows (sparse_conv_sg.glsl,
// engine/src/sparse/planes.rs).
#include "sparse_conv_sg.glsl"
layout(local_size_x = 8) in;
// Channel quads of the output (1 .. 8).
layout(constant_id = 0) const uint CQ_SPEC = 2u;

// Code for channel quads 1..7 where the output has them (CQ folds after
// specialization).
#define QH(h, x) if (CQ > uint(h)) { x }
#define QALL(M, r) M(r, 0) QH(1, M(r, 1)) QH(2, M(r, 2)) QH(3, M(r, 3)) QH(4, M(r, 4)) \
    QH(5, M(r, 5)) QH(6, M(r, 6)) QH(7, M(r, 7))

// Row r's quad s into its partial sums of quad h (4 chained FMAs).
#define FMA_H(r, h) part##r##_##h = fma(vec4(s##r.w), b##h##_3, fma(vec4(s##r.z), b##h##_2, \
    fma(vec4(s##r.y), b##h##_1, fma(vec4(s##r.x), b##h##_0, part##r##_##h))));
#define FMA_ROW(r) QALL(FMA_H, r)
// Weight quad (input channel c + q, output quad h) from lane h, which loaded it.
#define BW(h, q) vec4 b##h##_##q = vec4(0.0); \
    if (uint(h) < CQ) { b##h##_##q = UNQ(subgroupBroadcast(w##q, h)); }
#define BW_Q(q) BW(0, q) BW(1, q) BW(2, q) BW(3, q) BW(4, q) BW(5, q) BW(6, q) BW(7, q)
// Row r of the lane: its quad of input channels c .. c + 3 (zero when the
// row has no input at this offset).
#define LOAD_X(r) vec4 s##r = vec4(0.0); \
    if (src##r != SP_NONE) { s##r = UNQ(x_ld(xb, (src##r * p.x_stride + lc) / 4u + d)); }

void main() {
    uint CQ = CQ_SPEC;         // (see SPEC_LOCALS in common.glsl)
    uint flags = FLAGS_SPEC;
    uint mode = flags >> 8;
    uint pass = p.pass;
    uint nall = count[p.count_index];        // rows
    uint n = min(nall, p.row_end);           // positions this dispatch covers
    uint j0 = p.row0 + SP_WG * 64u;
    if (j0 >= n) {
        return; // uniform: the whole workgroup leaves (no barriers here)
    }
    uint lane = gl_SubgroupInvocationID;
    uint cout4 = p.cout / 4u;
    uint jl = j0 + 8u * lane;  // the lane's first position

#define ZERO_ACC(r) vec4 acc##r##_0 = vec4(0.0), acc##r##_1 = vec4(0.0), acc##r##_2 = vec4(0.0), \
    acc##r##_3 = vec4(0.0), acc##r##_4 = vec4(0.0), acc##r##_5 = vec4(0.0), acc##r##_6 = vec4(0.0), \
    acc##r##_7 = vec4(0.0); vec4 part##r##_0, part##r##_1, part##r##_2, part##r##_3, part##r##_4, \
    part##r##_5, part##r##_6, part##r##_7;
    R8(ZERO_ACC)
    // The lane's rows (output rows of its 8 positions).
#ifdef PLANES
#define ROW(r) uint g##r = ROW_AT(jl + uint(r));
#define G(r) g##r
    R8(ROW)
#else
#define G(r) (jl + uint(r))
#endif
    // A later plane pass starts from the previous passes' sums.
#define LOAD_H(r, h) acc##r##_##h = sums_ld(G(r), uint(h), cout4);
#define LOAD_ROW(r) if (G(r) < ROWS_END) { QALL(LOAD_H, r) }
    if (sums_in(pass)) {
        R8(LOAD_ROW)
    }

    for (uint k = k_begin(pass); k < k_end(pass); ++k) {
        uint mb = seg_block(k, p.map_stride);
#define SRC(r) uint src##r = source(G(r), k, ROWS_END, mode, mb);
        R8(SRC)
        bool mine = src0 != SP_NONE || src1 != SP_NONE || src2 != SP_NONE || src3 != SP_NONE ||
            src4 != SP_NONE || src5 != SP_NONE || src6 != SP_NONE || src7 != SP_NONE;
        if (subgroupBallot(mine).x == 0u) {
            continue; // no row of the tile has this offset
        }
#define ZERO_H(r, h) part##r##_##h = vec4(0.0);
#define ZERO_PART(r) QALL(ZERO_H, r)
        R8(ZERO_PART)
        for (uint c0 = 0u; c0 < p.cin;) {
            uint cc = p.x_col + c0;
            uint xb = seg_block(cc, p.x_stride);
            uint lc = cc - xb * p.x_stride;
            uint c1 = min(p.cin, c0 + (p.x_stride - lc));
            for (uint c = c0; c < c1; c += 4u) {
                uint d = (c - c0) / 4u;
                // Output quad `lane` of input channels c .. c + 3.
                uint wrow = (k * p.cin + c) * cout4 + lane;
                QUAD_T z = QUAD_T(0);
                QUAD_T w0 = z, w1 = z, w2 = z, w3 = z;
                if (lane < cout4) {
                    w0 = W_LD(wrow);
                    w1 = W_LD(wrow + cout4);
                    w2 = W_LD(wrow + 2u * cout4);
                    w3 = W_LD(wrow + 3u * cout4);
                }
                BW_Q(0) BW_Q(1) BW_Q(2) BW_Q(3)
                R8(LOAD_X)
                R8(FMA_ROW)
            }
            c0 = c1;
        }
        // Rows without this offset have zero partials: adding them is exact.
#define ADD_H(r, h) acc##r##_##h += part##r##_##h;
#define ADD_PART(r) QALL(ADD_H, r)
        R8(ADD_PART)
    }
    // Epilogue: bias, residual, ReLU, store (the lane's rows, every quad);
    // the raw sums instead where a later plane pass follows.
#define EPI_H(r, h) if (sums_out(pass)) { sums_st(j, uint(h), cout4, acc##r##_##h); } else { \
        vec4 v = acc##r##_##h; \
        if ((flags & F_BIAS) != 0u) v += bias[h]; \
        uint rc = p.res_col + 4u * uint(h); \
        if ((flags & F_RES) != 0u) v += res_ld(seg_block(rc, p.res_stride), seg_index(j, rc, p.res_stride) / 4u); \
        if ((flags & F_RELU) != 0u) v = max(v, vec4(0.0)); \
        uint oc = p.out_col + 4u * uint(h); \
        outv_st(seg_block(oc, p.out_stride), seg_index(j, oc, p.out_stride) / 4u, v); }
#define EPI_ROW(r) { uint j = G(r); if (j < ROWS_END) { QALL(EPI_H, r) } }
    R8(EPI_ROW)
}
