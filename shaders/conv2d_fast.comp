#version 450
// Dense / grouped 2D convolution, fast path (engine/src/ops/conv2d.rs has the
// design notes and measurements): an implicit GEMM over M = output pixels,
// N = output channels of a group, K = cin_g*kh*kw, K in PyTorch (ci, ky, kx)
// order, weights [K][cout] (the converter's layout).
//
// On llvmpipe every buffer or shared-memory load costs a per-lane loop per
// component (~10 cycles per lane, even at a uniform address) and a subgroup
// broadcast a few cycles; but the measured limit of a big register tile is
// the FMAs themselves: the accumulators do not fit the 16 AVX registers, so
// each FMA also loads and stores its accumulator. Hence:
//  * a workgroup is one subgroup of 8 lanes and owns 32 output pixels x
//    32 NH output channels (NH = 1, 2, 3 channel quads per lane, see
//    below); lane l owns channels 4 NH l .. 4 NH l + 4 NH - 1 for all 32
//    pixels: 32 NH vec4 accumulators as named variables, only ever touched
//    with constant names;
//  * per K element lane l gathers the input of pixels 4l .. 4l+3 (stride,
//    padding mode and prologue resolved here) and its own 4 NH weights (NH
//    quad loads when the weight columns are aligned), then 8 subgroup
//    broadcasts hand every lane all 32 inputs (NH = 2: 6 per-lane loads, 3
//    for a 1x1 conv's quad input, feed 256 FMAs per lane);
//  * four K elements per loop iteration, so that each accumulator takes 4
//    chained FMAs per spill load / store (2 and 6-8 measured slower).
// No shared memory, no barriers. f32 accumulation; fused prologue / epilogue
// as in conv2d.comp.
#include "common.glsl"
#include "conv_common.glsl"
#extension GL_KHR_shader_subgroup_basic : require
#extension GL_KHR_shader_subgroup_ballot : require
// 64-bit words: memory quads as 64-bit scalars and vectors and 64-bit
// broadcasts (shaderInt64, shaderSubgroupExtendedTypes). NO_INT64 (devices
// without them, and MoltenVK, which cannot compile 64-bit subgroup
// operations): the same bytes as uvec2 / uvec4 and two-component 32-bit
// broadcasts.
#ifdef NO_INT64
#define W64 uvec2
#define W128 uvec4
#define TO2(x) (x)
#define FROM2(v) (v)
#define LO(q) (q).xy
#define HI(q) (q).zw
#else
#extension GL_EXT_shader_explicit_arithmetic_types_int64 : require
#extension GL_EXT_shader_subgroup_extended_types_int64 : require
#define W64 uint64_t
#define W128 u64vec2
#define TO2(x) unpackUint2x32(x)
#define FROM2(v) packUint2x32(v)
#define LO(q) (q).x
#define HI(q) (q).y
#endif

layout(local_size_x = 8) in;

// Channel quads per lane NH (CO4: 1, default 2, CO12: 3): CPL = 4 NH
// output channels per lane, TILE_N = 32 NH per workgroup (fast_plan in
// engine/src/ops/conv2d.rs picks the widths from a measured cost model).
#if defined(CO4)
#define NH 1
#elif defined(CO12)
#define NH 3
#else
#define NH 2
#endif
#define CPL (4u * uint(NH))
#define TILE_N (32u * uint(NH))
// Code for channel quads 1, 2, 3 where the lane has them.
#if NH >= 2
#define H1(x) x
#else
#define H1(x)
#endif
#if NH >= 3
#define H2(x) x
#else
#define H2(x)
#endif

// 1: weight columns are aligned to quads (cout_total_w and cout_g multiples
// of 4): the weights are read through `wq` (WEIGHTS_UBO: `wu`), a quad per
// access.
layout(constant_id = 3) const uint WVEC_SPEC = 0u;
// The weight buffer again, as quads: 64-bit words (FP16), u64vec2 (FP32).
#if defined(WEIGHTS_UBO)
// The weights as uniform-buffer blocks (engine/src/ops/conv2d.rs,
// `UniformWeights`): wu[gl_WorkGroupID.z] is this group's `[K][blk_cols]`
// block of the dispatch's channels from co_base. llvmpipe gathers
// lane-varying uniform loads branch-free, while a storage-buffer load is a
// loop over the lanes with a bounds check per component: 64x7 RCCV
// Winograd GEMMs 155 -> 141 ms (alternating runs, same machine). A
// descriptor holds at most maxUniformBufferRange (64 KiB) and a stage 15
// uniform buffers, hence the blocks and 12 groups per dispatch.
#define UBO_GROUPS 12
layout(std140, binding = 6) uniform Wq { W128 q[4096]; } wu[UBO_GROUPS];
#elif defined(STORAGE_F32)
layout(std430, binding = 6) readonly buffer Wq { W128 wq[]; };
#else
layout(std430, binding = 6) readonly buffer Wq { W64 wq[]; };
#endif
uint WVEC;   // WVEC_SPEC (see SPEC_LOCALS in common.glsl)
// Quad accesses of 4 consecutive pixels (engine/src/ops/conv2d.rs decides):
// bit 0 (QIN): a 1x1, stride-1, unpadded conv with hout*wout % 4 == 0 reads
// a lane's 4 pixels of a channel with one 64-bit load (FP16; a u64vec2 in FP32);
// bit 1 (QOUT): hout*wout % 4 == 0, the epilogue writes (and reads the
// residual) 4 pixels of a channel per 64-bit access.
layout(constant_id = 4) const uint QUAD_SPEC = 0u;
uint QUAD;
// The quad epilogue's flags, specialised so that its per-output branches
// fold away: bit 0 bias, bit 1 residual, bits 2-3 the activation code.
layout(constant_id = 5) const uint EPI_SPEC = 0u;
uint EPI;
#ifdef STORAGE_F32
// A quad of f32 per u64vec2 access (llvmpipe pays per access, not per byte):
// the Winograd GEMM's V loads and M stores.
layout(std430, binding = 7) readonly buffer Xq { W128 xq[]; };
layout(std430, binding = 8) readonly buffer ResQ { W128 resq[]; };
layout(std430, binding = 9) writeonly buffer Yq { W128 yq[]; };
#define LOADQ(arr, e) vec4(uintBitsToFloat(TO2(LO(arr[(e) >> 2u]))), uintBitsToFloat(TO2(HI(arr[(e) >> 2u]))))
#define STOREQ(arr, e, v) { vec4 v_ = (v); arr[(e) >> 2u] = W128(FROM2(floatBitsToUint(v_.xy)), \
    FROM2(floatBitsToUint(v_.zw))); }
#else
layout(std430, binding = 7) readonly buffer Xq { W64 xq[]; };
layout(std430, binding = 8) readonly buffer ResQ { W64 resq[]; };
layout(std430, binding = 9) writeonly buffer Yq { W64 yq[]; };
#define LOADQ(arr, e) vec4(unpackHalf2x16(TO2(arr[(e) >> 2u]).x), unpackHalf2x16(TO2(arr[(e) >> 2u]).y))
#define STOREQ(arr, e, v) { vec4 v_ = (v); arr[(e) >> 2u] = FROM2(uvec2(packHalf2x16(v_.xy), packHalf2x16(v_.zw))); }
#endif

#define VPU 4u
#ifdef STORAGE_F32
vec4 unpack_quad(W128 q) {
    return vec4(uintBitsToFloat(TO2(LO(q))), uintBitsToFloat(TO2(HI(q))));
}
#else
vec4 unpack_quad(W64 q) {
    uvec2 t = TO2(q);
    return vec4(unpackHalf2x16(t.x), unpackHalf2x16(t.y));
}
#endif

// Pixel i (component comp of the broadcast vectors s_0..s_3) times the lane's
// 8 channels, over the 4 K elements of an iteration.
#define FMA_PX(i, comp) \
    FMA_H(i, comp, 0) H1(FMA_H(i, comp, 1)) H2(FMA_H(i, comp, 2))
#define FMA_H(i, comp, h) \
    acc##i##_##h = fma(vec4(s_3.comp), b##h##_3, fma(vec4(s_2.comp), b##h##_2, fma(vec4(s_1.comp), b##h##_1, \
        fma(vec4(s_0.comp), b##h##_0, acc##i##_##h))));
// A vec4 from lane j as 64-bit broadcasts: llvmpipe pays per broadcast
// value, not per byte, and the broadcasts, not the FMAs, bounded this loop
// (64x7 RCCV, `cvrecon bench --seeded 64x7 --stage rccv`, same machine,
// alternating runs: 274 -> 255 ms with two 64-bit broadcasts per vec4 of
// f32 instead of four 32-bit ones). FP16 storage without a prologue: the
// inputs are FP16 values, exact as halves, so a vec4 is one broadcast.
#define BC4(v, j) vec4(uintBitsToFloat(TO2(subgroupBroadcast(FROM2(floatBitsToUint((v).xy)), j))), \
    uintBitsToFloat(TO2(subgroupBroadcast(FROM2(floatBitsToUint((v).zw)), j))))
#ifdef STORAGE_F32
#define BCAST_IN(s, v, j) s = BC4(v, j);
#else
vec4 unpack_h4(W64 t) {
    uvec2 u = TO2(t);
    return vec4(unpackHalf2x16(u.x), unpackHalf2x16(u.y));
}
#define BC4H(v, j) unpack_h4(subgroupBroadcast(FROM2(uvec2(packHalf2x16((v).xy), packHalf2x16((v).zw))), j))
#define BCAST_IN(s, v, j) if (PROLOGUE == 0u) { s = BC4H(v, j); } else { s = BC4(v, j); }
#endif
// Pixels p0..p3 come from lane j.
#define BCAST(j, p0, p1, p2, p3) { \
    vec4 s_0, s_1, s_2, s_3; \
    BCAST_IN(s_0, a_0, j) BCAST_IN(s_1, a_1, j) BCAST_IN(s_2, a_2, j) BCAST_IN(s_3, a_3, j) \
    FMA_PX(p0, x) FMA_PX(p1, y) FMA_PX(p2, z) FMA_PX(p3, w) }
#define R8(M) M(0) M(1) M(2) M(3) M(4) M(5) M(6) M(7)
#define R32(M) R8(M) M(8) M(9) M(10) M(11) M(12) M(13) M(14) M(15) M(16) M(17) M(18) M(19) \
    M(20) M(21) M(22) M(23) M(24) M(25) M(26) M(27) M(28) M(29) M(30) M(31)

struct KState {
    uint c;       // input channel (all groups)
    uint plane;   // its plane in the input buffer
    int ky;
    int kx;
};

// Channel quad h of the lane's weights at row `row` (zero past cout_g;
// WEIGHTS_UBO with WVEC: `qrow`, the quad of row k in the group's block).
vec4 load_w(uint row, uint qrow, uint co, uint h) {
    uint lim = p.cout_g - min(p.cout_g, co + 4u * h);   // valid channels from quad h
    if (WVEC != 0u) {
        // Whole quads (cout_g % 4 == 0): all valid or none.
#if defined(WEIGHTS_UBO)
        // FP16 blocks hold two quads per u64vec2.
        uint qi = lim > 0u ? qrow + h : 0u;
#ifdef STORAGE_F32
        W128 wv = wu[gl_WorkGroupID.z].q[qi];
#else
        W128 wq2 = wu[gl_WorkGroupID.z].q[qi >> 1u];
        W64 wv = (qi & 1u) == 0u ? LO(wq2) : HI(wq2);
#endif
        return lim > 0u ? unpack_quad(wv) : vec4(0.0);
#else
        return lim > 0u ? unpack_quad(wq[lim > 0u ? row / VPU + h : 0u]) : vec4(0.0);
#endif
    }
    uint r = row + 4u * h;
    return vec4(lim > 0u ? float(w[r]) : 0.0, lim > 1u ? float(w[r + 1u]) : 0.0,
                lim > 2u ? float(w[r + 2u]) : 0.0, lim > 3u ? float(w[r + 3u]) : 0.0);
}

// K element k (zero past K): the input of this lane's 4 pixels (a) and its
// CPL weights (b0 .. b{NH-1}, the rest zero); advances st to element k + 1.
void load_row(uint k, uint K, uint cin, uint HW, uint co, uint wcol, int iy0, int ix0, int iy1, int ix1,
              int iy2, int ix2, int iy3, int ix3, inout KState st,
              out vec4 a, out vec4 b0, out vec4 b1, out vec4 b2) {
    bool live = k < K;
    int ky = live ? st.ky : 0;
    int kx = live ? st.kx : 0;
    uint plane = live ? st.plane : 0u;
    vec4 valid;
    if ((QUAD & 1u) != 0u) {
        // 1x1 stride 1 unpadded: the lane's 4 pixels are consecutive (iy0 * win + ix0 ..).
        uint pix = uint(iy0) * p.win + uint(ix0);
        valid = vec4(pix + 3u < HW ? 1.0 : 0.0);
        a = LOADQ(xq, plane + min(pix, HW - 4u));
    } else {
        uint o0 = tap_offset(iy0 + ky, ix0 + kx, valid.x);
        uint o1 = tap_offset(iy1 + ky, ix1 + kx, valid.y);
        uint o2 = tap_offset(iy2 + ky, ix2 + kx, valid.z);
        uint o3 = tap_offset(iy3 + ky, ix3 + kx, valid.w);
        a = vec4(float(x[plane + o0]), float(x[plane + o1]), float(x[plane + o2]), float(x[plane + o3]));
    }
    if (PROLOGUE != 0u) {
        uint c = live ? st.c : 0u;
        a = a * pro[c] + pro[cin + c];
        uint pa = PROLOGUE - 1u;
        if (pa == ACT_RELU) a = max(a, vec4(0.0));
        if (pa == ACT_LEAKY) a = mix(a * p.pro_slope, a, greaterThanEqual(a, vec4(0.0)));
    }
    a *= live ? valid : vec4(0.0);
    uint row = min(k, K - 1u) * p.cout_total_w + wcol;
#if defined(WEIGHTS_UBO)
    uint qrow = (min(k, K - 1u) * p.blk_cols + co - p.co_base) / VPU;
#else
    uint qrow = 0u;
#endif
    b0 = load_w(row, qrow, co, 0u);
    b1 = vec4(0.0);
    b2 = vec4(0.0);
    H1(b1 = load_w(row, qrow, co, 1u);)
    H2(b2 = load_w(row, qrow, co, 2u);)
    st.kx += 1;
    if (st.kx == int(p.kw)) {
        st.kx = 0;
        st.ky += 1;
        if (st.ky == int(p.kh)) {
            st.ky = 0;
            st.c += 1u;
            st.plane += HW;
        }
    }
}

void main() {
    CONV_SPEC_INIT();
    WVEC = WVEC_SPEC;
    QUAD = QUAD_SPEC;
    EPI = EPI_SPEC;
    uint lane = gl_SubgroupInvocationID;
    uint P = p.hout * p.wout;
    uint HW = p.hin * p.win;
    uint g = p.g0 + gl_WorkGroupID.z;
    uint m0 = gl_WorkGroupID.x * 32u;
    uint co = p.co_base + gl_WorkGroupID.y * TILE_N + lane * CPL;   // the lane's first channel in the group
    uint taps = p.kh * p.kw;
    uint K = p.cin_g * taps;
    uint cin = p.cin_g * p.groups;

    // Input origins of the 4 pixels this lane gathers.
#define ORIGIN(j) int iy##j, ix##j; { uint pp = min(m0 + lane * 4u + j, P - 1u); uint oy = pp / p.wout; \
        iy##j = int(oy * p.stride) - int(p.pad_t); ix##j = int((pp - oy * p.wout) * p.stride) - int(p.pad_l); }
    ORIGIN(0) ORIGIN(1) ORIGIN(2) ORIGIN(3)

    uint wcol = g * p.cout_g + co;

    // 32 NH accumulators as named variables (acc<pixel>_<quad>): llvmpipe
    // keeps even a constant-indexed local array in memory.
#define ZERO_H(i, h) vec4 acc##i##_##h = vec4(0.0);
#define ZERO2(i) ZERO_H(i, 0) H1(ZERO_H(i, 1)) H2(ZERO_H(i, 2))
    R32(ZERO2)

    // Running position (c, ky, kx) of the next K element, PyTorch order.
    KState st;
    st.c = g * p.cin_g;
    st.plane = (p.in_coff + st.c) * HW;
    st.ky = 0;
    st.kx = 0;
    for (uint k = 0u; k < K; k += 4u) {
        // Four K elements per iteration: each accumulator takes 4 FMAs per
        // load/store (llvmpipe spills the 64 of them).
        vec4 a_0, b0_0, b1_0, b2_0, a_1, b0_1, b1_1, b2_1, a_2, b0_2, b1_2, b2_2, a_3, b0_3, b1_3, b2_3;
        load_row(k, K, cin, HW, co, wcol, iy0, ix0, iy1, ix1, iy2, ix2, iy3, ix3, st, a_0, b0_0, b1_0, b2_0);
        load_row(k + 1u, K, cin, HW, co, wcol, iy0, ix0, iy1, ix1, iy2, ix2, iy3, ix3, st, a_1, b0_1, b1_1, b2_1);
        load_row(k + 2u, K, cin, HW, co, wcol, iy0, ix0, iy1, ix1, iy2, ix2, iy3, ix3, st, a_2, b0_2, b1_2, b2_2);
        load_row(k + 3u, K, cin, HW, co, wcol, iy0, ix0, iy1, ix1, iy2, ix2, iy3, ix3, st, a_3, b0_3, b1_3, b2_3);
        // ---- 32 x 8 outer products, the inputs broadcast from their lanes.
        BCAST(0, 0, 1, 2, 3) BCAST(1, 4, 5, 6, 7) BCAST(2, 8, 9, 10, 11) BCAST(3, 12, 13, 14, 15)
        BCAST(4, 16, 17, 18, 19) BCAST(5, 20, 21, 22, 23) BCAST(6, 24, 25, 26, 27) BCAST(7, 28, 29, 30, 31)
    }
    // ---- Epilogue: bias, residual, activation, store.
    if ((QUAD & 2u) != 0u) {
        // Pixels m0 + 4j .. m0 + 4j + 3 of one channel per access (P % 4 == 0).
#define EQ(j, a, b, c, d, ch, comp, h) if (ch < p.cout_g && m0 + 4u * j < P) { \
            uint oc = g * p.cout_g + ch; \
            vec4 v = vec4(acc##a##_##h.comp, acc##b##_##h.comp, acc##c##_##h.comp, acc##d##_##h.comp); \
            if ((EPI & 1u) != 0u) v += bias[oc]; \
            if ((EPI & 2u) != 0u) v += LOADQ(resq, (p.res_coff + oc) * P + m0 + 4u * j); \
            if ((EPI >> 2u) == ACT_RELU) v = max(v, vec4(0.0)); \
            if ((EPI >> 2u) == ACT_LEAKY) v = mix(v * p.slope, v, greaterThanEqual(v, vec4(0.0))); \
            STOREQ(yq, (p.out_coff + oc) * P + m0 + 4u * j, v); }
#define EQ_Q(j, a, b, c, d, h) EQ(j, a, b, c, d, co + 4u * uint(h), x, h) EQ(j, a, b, c, d, co + 4u * uint(h) + 1u, y, h) \
        EQ(j, a, b, c, d, co + 4u * uint(h) + 2u, z, h) EQ(j, a, b, c, d, co + 4u * uint(h) + 3u, w, h)
#define EQ_CH(j, a, b, c, d) EQ_Q(j, a, b, c, d, 0) H1(EQ_Q(j, a, b, c, d, 1)) H2(EQ_Q(j, a, b, c, d, 2))
        EQ_CH(0u, 0, 1, 2, 3) EQ_CH(1u, 4, 5, 6, 7) EQ_CH(2u, 8, 9, 10, 11) EQ_CH(3u, 12, 13, 14, 15)
        EQ_CH(4u, 16, 17, 18, 19) EQ_CH(5u, 20, 21, 22, 23) EQ_CH(6u, 24, 25, 26, 27) EQ_CH(7u, 28, 29, 30, 31)
        return;
    }
#define EPI1(pix, ch, v) if (ch < p.cout_g) store_out(g * p.cout_g + ch, pix, v);
#define EPI_Q(pix, i, h) EPI1(pix, co + 4u * uint(h), acc##i##_##h.x) EPI1(pix, co + 4u * uint(h) + 1u, acc##i##_##h.y) \
        EPI1(pix, co + 4u * uint(h) + 2u, acc##i##_##h.z) EPI1(pix, co + 4u * uint(h) + 3u, acc##i##_##h.w)
#define EPI_PX(i) { uint pix = m0 + uint(i); if (pix < P) { \
        EPI_Q(pix, i, 0) H1(EPI_Q(pix, i, 1)) H2(EPI_Q(pix, i, 2)) } }
    R32(EPI_PX)
}
