#version 450
// RCCV contextual-compensation epilogue of the Winograd unshared conv
// (wino.glsl; docs/design.md §4.3; the compact layout of engine/model/src/layout.rs),
// keyframe slot v = slot[0]:
//   ctx[v][g][y][x][c] = A^T M A + bias + sum_{q < C, 3x3} Wcv * CV_l[q][g]
// where M is the F'_l part of the grouped conv (a dense conv shared by all
// groups) and CV_l (the level-resized cost volume, planes q*D + g of `cvr`)
// its per-group part, done directly here.
//
// Invocation: one group g (= workgroup y, so the whole subgroup shares it)
// x one tile quad (4 x 16 output pixels; WINO6 6 x 24), all C <= 8 channels of the group:
//  * each CV tap patch is read once for the C channels;
//  * the group's 9 C^2 tap weights cost each lane 9 loads: lane j loads
//    channel j's weights and subgroup broadcasts (5 per channel: 4 of
//    64-bit pairs) hand them to every lane;
//  * with C = 7 and w % 4 == 0, 4 pixels x 7 channels (28 consecutive
//    values of the layout) go out as 7 64-bit stores; C = 1 as one quad.
// llvmpipe runs every buffer access as a per-lane loop, so accesses are the
// cost: 64x7 fine level, per 4 tiles x 1 channel, 311 -> 127 accesses.
//
// UP2 (spec 2): the level is the CV nearest-upsampled 2x (fine: h = 2 cv_h,
// w = 2 cv_w), so a 3x3 tap on the level is a 2x2 tap on the CV with merged
// weights (a level row 2m reads CV rows m-1 (kernel row 0) and m (rows 1 +
// 2), a row 2m+1 reads m (rows 0 + 1) and m+1 (row 2); columns alike): 4
// instead of 9 multiply-adds per output and CV channel, read straight from
// the CV. 0 off, 1 on with scalar reads, 2 on with quads (cv_w % 4 == 0).
#include "common.glsl"
#include "wino.glsl"
#extension GL_KHR_shader_subgroup_basic : require
#extension GL_KHR_shader_subgroup_ballot : require
#ifndef NO_INT64
#extension GL_EXT_shader_subgroup_extended_types_int64 : require
#endif
layout(local_size_x = 8) in;
layout(std430, binding = 0) readonly buffer Mq { W128 mq[]; };
layout(std430, binding = 1) readonly buffer Bias { float bias[]; };
layout(std430, binding = 2) readonly buffer Slot { uint slot[]; };
layout(std430, binding = 3) writeonly buffer Ctx { STORE_T ctxo[]; };
layout(std430, binding = 4) writeonly buffer CtxQ { W64 ctxq[]; };
layout(std430, binding = 5) readonly buffer Cvr { STORE_T x[]; };
layout(std430, binding = 6) readonly buffer CvrQ { W64 xq[]; };
layout(std430, binding = 7) readonly buffer Wcv { float wcv[]; };
// UP2: the cost volume itself [C][D][h/2][w/2].
layout(std430, binding = 8) readonly buffer Cv { STORE_T cvb[]; };
layout(std430, binding = 9) readonly buffer CvQ { W64 cvbq[]; };
#define WINO_M
#define WINO_X
#include "wino_io.glsl"

// C (<= 8), specialised: the per-channel blocks below fold away past C.
layout(constant_id = 1) const uint CVC_SPEC = 1u;
uint CVC;
layout(constant_id = 2) const uint UP2_SPEC = 0u;
uint UP2;

#ifdef WINO6
// CV row cy (may be outside), columns xb-1 .. xb+12 with xb = 12q: cm1,
// Q0..Q2 = xb..xb+11, c12 (zero outside the CV).
#else
// CV row cy (may be outside), columns xb-1 .. xb+8 with xb = 8q: cm1, Q0 =
// xb..xb+3, Q1 = xb+4..xb+7, c8 (zero outside the CV).
#endif
float cv1(uint row, int xx, float rv, int W2) {
    float ok = (xx >= 0 && xx < W2) ? rv : 0.0;
    return float(cvb[row + uint(clamp(xx, 0, W2 - 1))]) * ok;
}
vec4 cv4(uint row, int xs, float rv, int W2) {
    if (UP2 == 2u) return LOADQ(cvbq, row + uint(clamp(xs, 0, W2 - 4))) * (xs < W2 ? rv : 0.0);
    return vec4(cv1(row, xs, rv, W2), cv1(row, xs + 1, rv, W2), cv1(row, xs + 2, rv, W2), cv1(row, xs + 3, rv, W2));
}
#ifdef WINO6
void cv_row(uint plane, int cy, int xb, out float cm1, out vec4 q0, out vec4 q1, out vec4 q2, out float c12) {
#else
void cv_row(uint plane, int cy, int xb, out float cm1, out vec4 q0, out vec4 q1, out float c8) {
#endif
    int H2 = int(p.h / 2u), W2 = int(p.w / 2u);
    float rv = (cy >= 0 && cy < H2) ? 1.0 : 0.0;
    uint row = plane + uint(clamp(cy, 0, H2 - 1)) * uint(W2);
    q0 = cv4(row, xb, rv, W2);
    q1 = cv4(row, xb + 4, rv, W2);
#ifdef WINO6
    q2 = cv4(row, xb + 8, rv, W2);
#endif
    cm1 = cv1(row, xb - 1, rv, W2);
#ifdef WINO6
    c12 = cv1(row, xb + 12, rv, W2);
#else
    c8 = cv1(row, xb + 8, rv, W2);
#endif
}

// Channel c's output quad k (columns 16q + 4k ..; WINO6 24q + 4k ..) of tile row r.
#define AQ(c, r, k) a##c##_##r##_##k
// Channel c's tap weight at kernel row r, column s (r, s = 0 .. 2), current q.
#define KW(c, r, s) k##c##_##r##s
#define FOR_C(M) M(0) M(1) M(2) M(3) M(4) M(5) M(6) M(7)

// ---- UP2 taps: output quad k of one CV row with kernel-row weights (wa,
// wb, wc): even columns take wa at the CV column to the left and wb + wc at
// their own, odd ones wa + wb at their own and wc to the right.
#define HQ(acc, L, R, wa, wb, wc) acc += vec4(wa, wa + wb, wa, wa + wb) * L + vec4(wb + wc, wc, wb + wc, wc) * R;
#ifdef WINO6
#define HROW(c, o, r, wa, wb, wc) { \
    HQ(AQ(c, o, 0), vec4(cm1_##r, q0_##r.xx, q0_##r.y), vec4(q0_##r.xyy, q0_##r.z), wa, wb, wc) \
    HQ(AQ(c, o, 1), vec4(q0_##r.yzz, q0_##r.w), vec4(q0_##r.zww, q1_##r.x), wa, wb, wc) \
    HQ(AQ(c, o, 2), vec4(q0_##r.w, q1_##r.xxy), vec4(q1_##r.xyy, q1_##r.z), wa, wb, wc) \
    HQ(AQ(c, o, 3), vec4(q1_##r.yzz, q1_##r.w), vec4(q1_##r.zww, q2_##r.x), wa, wb, wc) \
    HQ(AQ(c, o, 4), vec4(q1_##r.w, q2_##r.xxy), vec4(q2_##r.xyy, q2_##r.z), wa, wb, wc) \
    HQ(AQ(c, o, 5), vec4(q2_##r.yzz, q2_##r.w), vec4(q2_##r.zww, c12_##r), wa, wb, wc) }
#define UP2_TAPS(c) if (uint(c) < C) { \
    float s0 = KW(c, 0, 0) + KW(c, 1, 0), s1 = KW(c, 0, 1) + KW(c, 1, 1), s2 = KW(c, 0, 2) + KW(c, 1, 2); \
    float t0 = KW(c, 1, 0) + KW(c, 2, 0), t1 = KW(c, 1, 1) + KW(c, 2, 1), t2 = KW(c, 1, 2) + KW(c, 2, 2); \
    HROW(c, 0, 0, KW(c, 0, 0), KW(c, 0, 1), KW(c, 0, 2)) HROW(c, 0, 1, t0, t1, t2) \
    HROW(c, 1, 1, s0, s1, s2) HROW(c, 1, 2, KW(c, 2, 0), KW(c, 2, 1), KW(c, 2, 2)) \
    HROW(c, 2, 1, KW(c, 0, 0), KW(c, 0, 1), KW(c, 0, 2)) HROW(c, 2, 2, t0, t1, t2) \
    HROW(c, 3, 2, s0, s1, s2) HROW(c, 3, 3, KW(c, 2, 0), KW(c, 2, 1), KW(c, 2, 2)) \
    HROW(c, 4, 2, KW(c, 0, 0), KW(c, 0, 1), KW(c, 0, 2)) HROW(c, 4, 3, t0, t1, t2) \
    HROW(c, 5, 3, s0, s1, s2) HROW(c, 5, 4, KW(c, 2, 0), KW(c, 2, 1), KW(c, 2, 2)) }
#else
#define HROW(c, o, r, wa, wb, wc) { \
    HQ(AQ(c, o, 0), vec4(cm1_##r, q0_##r.xx, q0_##r.y), vec4(q0_##r.xyy, q0_##r.z), wa, wb, wc) \
    HQ(AQ(c, o, 1), vec4(q0_##r.yzz, q0_##r.w), vec4(q0_##r.zww, q1_##r.x), wa, wb, wc) \
    HQ(AQ(c, o, 2), vec4(q0_##r.w, q1_##r.xxy), vec4(q1_##r.xyy, q1_##r.z), wa, wb, wc) \
    HQ(AQ(c, o, 3), vec4(q1_##r.yzz, q1_##r.w), vec4(q1_##r.zww, c8_##r), wa, wb, wc) }
#define UP2_TAPS(c) if (uint(c) < C) { \
    float s0 = KW(c, 0, 0) + KW(c, 1, 0), s1 = KW(c, 0, 1) + KW(c, 1, 1), s2 = KW(c, 0, 2) + KW(c, 1, 2); \
    float t0 = KW(c, 1, 0) + KW(c, 2, 0), t1 = KW(c, 1, 1) + KW(c, 2, 1), t2 = KW(c, 1, 2) + KW(c, 2, 2); \
    HROW(c, 0, 0, KW(c, 0, 0), KW(c, 0, 1), KW(c, 0, 2)) HROW(c, 0, 1, t0, t1, t2) \
    HROW(c, 1, 1, s0, s1, s2) HROW(c, 1, 2, KW(c, 2, 0), KW(c, 2, 1), KW(c, 2, 2)) \
    HROW(c, 2, 1, KW(c, 0, 0), KW(c, 0, 1), KW(c, 0, 2)) HROW(c, 2, 2, t0, t1, t2) \
    HROW(c, 3, 2, s0, s1, s2) HROW(c, 3, 3, KW(c, 2, 0), KW(c, 2, 1), KW(c, 2, 2)) }
#endif

// ---- Direct taps: one patch row's 3x3 taps (kernel row kr) into output row o.
#define TAP1(acc, L, Q, R, w0, w1, w2) acc += w0 * vec4(L, Q.x, Q.y, Q.z) + w1 * Q + w2 * vec4(Q.y, Q.z, Q.w, R);
#ifdef WINO6
#define ROWTAPS(c, o, kr) if (uint(c) < C) { \
    TAP1(AQ(c, o, 0), cm1, q0, q1.x, KW(c, kr, 0), KW(c, kr, 1), KW(c, kr, 2)) \
    TAP1(AQ(c, o, 1), q0.w, q1, q2.x, KW(c, kr, 0), KW(c, kr, 1), KW(c, kr, 2)) \
    TAP1(AQ(c, o, 2), q1.w, q2, q3.x, KW(c, kr, 0), KW(c, kr, 1), KW(c, kr, 2)) \
    TAP1(AQ(c, o, 3), q2.w, q3, q4.x, KW(c, kr, 0), KW(c, kr, 1), KW(c, kr, 2)) \
    TAP1(AQ(c, o, 4), q3.w, q4, q5.x, KW(c, kr, 0), KW(c, kr, 1), KW(c, kr, 2)) \
    TAP1(AQ(c, o, 5), q4.w, q5, c24, KW(c, kr, 0), KW(c, kr, 1), KW(c, kr, 2)) }
#else
#define ROWTAPS(c, o, kr) if (uint(c) < C) { \
    TAP1(AQ(c, o, 0), cm1, q0, q1.x, KW(c, kr, 0), KW(c, kr, 1), KW(c, kr, 2)) \
    TAP1(AQ(c, o, 1), q0.w, q1, q2.x, KW(c, kr, 0), KW(c, kr, 1), KW(c, kr, 2)) \
    TAP1(AQ(c, o, 2), q1.w, q2, q3.x, KW(c, kr, 0), KW(c, kr, 1), KW(c, kr, 2)) \
    TAP1(AQ(c, o, 3), q2.w, q3, c16, KW(c, kr, 0), KW(c, kr, 1), KW(c, kr, 2)) }
#endif
#define TAPS_ROW(o, kr) ROWTAPS(0, o, kr) ROWTAPS(1, o, kr) ROWTAPS(2, o, kr) ROWTAPS(3, o, kr) \
    ROWTAPS(4, o, kr) ROWTAPS(5, o, kr) ROWTAPS(6, o, kr) ROWTAPS(7, o, kr)

// One quad of channel c at output row yy, columns xs .. xs+3 (scalar layout).
void store1(uint base, uint c, uint xs, vec4 val) {
    uint C = CVC;
    ctxo[base * C + c] = STORE_T(val.x);
    if (xs + 1u < p.w) ctxo[(base + 1u) * C + c] = STORE_T(val.y);
    if (xs + 2u < p.w) ctxo[(base + 2u) * C + c] = STORE_T(val.z);
    if (xs + 3u < p.w) ctxo[(base + 3u) * C + c] = STORE_T(val.w);
}
// Output quad k of tile row r for every channel.
#define ST1(c, r, k) if (uint(c) < C) store1(base, uint(c), xs, AQ(c, r, k));
#define STQ(r, k) { uint yy = y0 + uint(r), xs = xb + 4u * uint(k); \
    if (live && yy < p.h && xs < p.w) { \
        uint base = ((v * p.d + g) * p.h + yy) * p.w + xs; \
        if (VEC_X != 0u && C == 7u) { \
            uint e = base * 7u; \
            STOREQ(ctxq, e, vec4(AQ(0, r, k).x, AQ(1, r, k).x, AQ(2, r, k).x, AQ(3, r, k).x)); \
            STOREQ(ctxq, e + 4u, vec4(AQ(4, r, k).x, AQ(5, r, k).x, AQ(6, r, k).x, AQ(0, r, k).y)); \
            STOREQ(ctxq, e + 8u, vec4(AQ(1, r, k).y, AQ(2, r, k).y, AQ(3, r, k).y, AQ(4, r, k).y)); \
            STOREQ(ctxq, e + 12u, vec4(AQ(5, r, k).y, AQ(6, r, k).y, AQ(0, r, k).z, AQ(1, r, k).z)); \
            STOREQ(ctxq, e + 16u, vec4(AQ(2, r, k).z, AQ(3, r, k).z, AQ(4, r, k).z, AQ(5, r, k).z)); \
            STOREQ(ctxq, e + 20u, vec4(AQ(6, r, k).z, AQ(0, r, k).w, AQ(1, r, k).w, AQ(2, r, k).w)); \
            STOREQ(ctxq, e + 24u, vec4(AQ(3, r, k).w, AQ(4, r, k).w, AQ(5, r, k).w, AQ(6, r, k).w)); \
        } else if (VEC_X != 0u && C == 1u) { \
            STOREQ(ctxq, base, AQ(0, r, k)); \
        } else { \
            FOR_C_RK(ST1, r, k) \
        } } }
#define FOR_C_RK(M, r, k) M(0, r, k) M(1, r, k) M(2, r, k) M(3, r, k) M(4, r, k) M(5, r, k) M(6, r, k) M(7, r, k)

void main() {
    WINO_SPEC_INIT();
    CVC = CVC_SPEC;
    UP2 = UP2_SPEC;
    uint C = CVC;
    uint n = p.th * p.tq;
    uint g = gl_WorkGroupID.y;
    uint i = gl_GlobalInvocationID.x;
    // Every lane stays to the end: the weight broadcasts read lanes 0..C-1.
    bool live = i < n;
    i = min(i, n - 1u);
    uint ty = i / p.tq, q = i - ty * p.tq;
    uint v = slot[0];
#ifdef WINO6
    uint y0 = 6u * (ty + p.ty0), xb = 24u * q;
#else
    uint y0 = 4u * (ty + p.ty0), xb = 16u * q;
#endif
    uint dc = p.d * C;

    // ---- A^T M A + bias per channel.
#ifdef WINO6
#define DECL_ROW(c, r) vec4 AQ(c, r, 0) = vec4(0.0), AQ(c, r, 1) = vec4(0.0), AQ(c, r, 2) = vec4(0.0), \
        AQ(c, r, 3) = vec4(0.0), AQ(c, r, 4) = vec4(0.0), AQ(c, r, 5) = vec4(0.0);
#define DECL_CH(c) DECL_ROW(c, 0) DECL_ROW(c, 1) DECL_ROW(c, 2) DECL_ROW(c, 3) DECL_ROW(c, 4) DECL_ROW(c, 5)
#else
#define DECL_CH(c) vec4 AQ(c, 0, 0) = vec4(0.0), AQ(c, 0, 1) = vec4(0.0), AQ(c, 0, 2) = vec4(0.0), AQ(c, 0, 3) = vec4(0.0), \
        AQ(c, 1, 0) = vec4(0.0), AQ(c, 1, 1) = vec4(0.0), AQ(c, 1, 2) = vec4(0.0), AQ(c, 1, 3) = vec4(0.0), \
        AQ(c, 2, 0) = vec4(0.0), AQ(c, 2, 1) = vec4(0.0), AQ(c, 2, 2) = vec4(0.0), AQ(c, 2, 3) = vec4(0.0), \
        AQ(c, 3, 0) = vec4(0.0), AQ(c, 3, 1) = vec4(0.0), AQ(c, 3, 2) = vec4(0.0), AQ(c, 3, 3) = vec4(0.0);
#endif
    FOR_C(DECL_CH)
#ifdef WINO6
#define OUT_ROW(c, r) ROWQ(y##r##0, y##r##1, y##r##2, y##r##3, y##r##4, y##r##5, \
        AQ(c, r, 0), AQ(c, r, 1), AQ(c, r, 2), AQ(c, r, 3), AQ(c, r, 4), AQ(c, r, 5)) \
        AQ(c, r, 0) += b_; AQ(c, r, 1) += b_; AQ(c, r, 2) += b_; AQ(c, r, 3) += b_; AQ(c, r, 4) += b_; AQ(c, r, 5) += b_;
#define MT_CH(c) if (uint(c) < C) { uint co = g * C + uint(c); WINO_OUT_DECL; WINO_OUT_CALL(co, ty, q); \
        float b_ = bias[co]; OUT_ROW(c, 0) OUT_ROW(c, 1) OUT_ROW(c, 2) OUT_ROW(c, 3) OUT_ROW(c, 4) OUT_ROW(c, 5) }
#else
#define OUT_ROW(c, r) ROWQ(y##r##0, y##r##1, y##r##2, y##r##3, AQ(c, r, 0), AQ(c, r, 1), AQ(c, r, 2), AQ(c, r, 3)) \
        AQ(c, r, 0) += b_; AQ(c, r, 1) += b_; AQ(c, r, 2) += b_; AQ(c, r, 3) += b_;
#define MT_CH(c) if (uint(c) < C) { uint co = g * C + uint(c); WINO_OUT_DECL; WINO_OUT_CALL(co, ty, q); \
        float b_ = bias[co]; OUT_ROW(c, 0) OUT_ROW(c, 1) OUT_ROW(c, 2) OUT_ROW(c, 3) }
#endif
    FOR_C(MT_CH)

    // ---- Cost-volume taps, one CV channel qq at a time.
    uint lane_c = min(gl_SubgroupInvocationID, C - 1u);   // the channel whose weights this lane loads
    for (uint qq = 0u; qq < C; ++qq) {
        uint kb = qq * 9u * dc + g * C + lane_c;
        float w0 = wcv[kb], w1 = wcv[kb + dc], w2 = wcv[kb + 2u * dc];
        float w3 = wcv[kb + 3u * dc], w4 = wcv[kb + 4u * dc], w5 = wcv[kb + 5u * dc];
        float w6 = wcv[kb + 6u * dc], w7 = wcv[kb + 7u * dc], w8 = wcv[kb + 8u * dc];
        // Every channel's taps, from the lane that loaded them: pairs as
        // 64-bit broadcasts (llvmpipe pays per broadcast value, not per byte;
        // NO_INT64: two-component 32-bit broadcasts).
        W64 w01 = PK2(floatBitsToUint(vec2(w0, w1))), w23 = PK2(floatBitsToUint(vec2(w2, w3)));
        W64 w45 = PK2(floatBitsToUint(vec2(w4, w5))), w67 = PK2(floatBitsToUint(vec2(w6, w7)));
#define BW(c) vec2 t01_##c = uintBitsToFloat(UPK2(subgroupBroadcast(w01, uint(c)))); \
        vec2 t23_##c = uintBitsToFloat(UPK2(subgroupBroadcast(w23, uint(c)))); \
        vec2 t45_##c = uintBitsToFloat(UPK2(subgroupBroadcast(w45, uint(c)))); \
        vec2 t67_##c = uintBitsToFloat(UPK2(subgroupBroadcast(w67, uint(c)))); \
        float KW(c, 0, 0) = t01_##c.x, KW(c, 0, 1) = t01_##c.y, KW(c, 0, 2) = t23_##c.x, KW(c, 1, 0) = t23_##c.y; \
        float KW(c, 1, 1) = t45_##c.x, KW(c, 1, 2) = t45_##c.y, KW(c, 2, 0) = t67_##c.x, KW(c, 2, 1) = t67_##c.y; \
        float KW(c, 2, 2) = subgroupBroadcast(w8, uint(c));
        FOR_C(BW)
        if (UP2 != 0u) {
#ifdef WINO6
            // Output rows 6ty .. 6ty+5 read CV rows 3ty-1 .. 3ty+3.
#else
            // Output rows 4ty .. 4ty+3 read CV rows 2ty-1 .. 2ty+2.
#endif
            uint cplane = (qq * p.d + g) * (p.h / 2u) * (p.w / 2u);
#ifdef WINO6
            int cy = int(3u * (ty + p.ty0)) - 1, cxb = int(12u * q);
#define CROW(r) float cm1_##r, c12_##r; vec4 q0_##r, q1_##r, q2_##r; \
            cv_row(cplane, cy + r, cxb, cm1_##r, q0_##r, q1_##r, q2_##r, c12_##r);
            CROW(0) CROW(1) CROW(2) CROW(3) CROW(4)
#else
            int cy = int(2u * (ty + p.ty0)) - 1, cxb = int(8u * q);
#define CROW(r) float cm1_##r, c8_##r; vec4 q0_##r, q1_##r; cv_row(cplane, cy + r, cxb, cm1_##r, q0_##r, q1_##r, c8_##r);
            CROW(0) CROW(1) CROW(2) CROW(3)
#endif
#undef CROW
            FOR_C(UP2_TAPS)
            continue;
        }
        uint plane = (qq * p.d + g) * p.h * p.w;
#ifdef WINO6
        WINO_ROW_DECL;
#else
        float cm1, c16;
        vec4 q0, q1, q2, q3;
#endif
        int py = int(y0) - 1;
#ifdef WINO6
        // Patch row r feeds output rows r (kernel row 0), r - 1 (1), r - 2 (2).
        wino_load_row(plane, py, int(xb), 0u, WINO_ROW_ARGS);
#else
        wino_load_row(plane, py, int(xb), 0u, cm1, q0, q1, q2, q3, c16);
#endif
        TAPS_ROW(0, 0)
#ifdef WINO6
        wino_load_row(plane, py + 1, int(xb), 0u, WINO_ROW_ARGS);
#else
        wino_load_row(plane, py + 1, int(xb), 0u, cm1, q0, q1, q2, q3, c16);
#endif
        TAPS_ROW(0, 1) TAPS_ROW(1, 0)
#ifdef WINO6
        wino_load_row(plane, py + 2, int(xb), 0u, WINO_ROW_ARGS);
#else
        wino_load_row(plane, py + 2, int(xb), 0u, cm1, q0, q1, q2, q3, c16);
#endif
        TAPS_ROW(0, 2) TAPS_ROW(1, 1) TAPS_ROW(2, 0)
#ifdef WINO6
        wino_load_row(plane, py + 3, int(xb), 0u, WINO_ROW_ARGS);
#else
        wino_load_row(plane, py + 3, int(xb), 0u, cm1, q0, q1, q2, q3, c16);
#endif
        TAPS_ROW(1, 2) TAPS_ROW(2, 1) TAPS_ROW(3, 0)
#ifdef WINO6
        wino_load_row(plane, py + 4, int(xb), 0u, WINO_ROW_ARGS);
        TAPS_ROW(2, 2) TAPS_ROW(3, 1) TAPS_ROW(4, 0)
        wino_load_row(plane, py + 5, int(xb), 0u, WINO_ROW_ARGS);
        TAPS_ROW(3, 2) TAPS_ROW(4, 1) TAPS_ROW(5, 0)
        wino_load_row(plane, py + 6, int(xb), 0u, WINO_ROW_ARGS);
        TAPS_ROW(4, 2) TAPS_ROW(5, 1)
        wino_load_row(plane, py + 7, int(xb), 0u, WINO_ROW_ARGS);
        TAPS_ROW(5, 2)
#else
        wino_load_row(plane, py + 4, int(xb), 0u, cm1, q0, q1, q2, q3, c16);
        TAPS_ROW(2, 2) TAPS_ROW(3, 1)
        wino_load_row(plane, py + 5, int(xb), 0u, cm1, q0, q1, q2, q3, c16);
        TAPS_ROW(3, 2)
#endif
    }

    // ---- Store.
#ifdef WINO6
#define STROW(r) STQ(r, 0) STQ(r, 1) STQ(r, 2) STQ(r, 3) STQ(r, 4) STQ(r, 5)
    STROW(0) STROW(1) STROW(2) STROW(3) STROW(4) STROW(5)
#else
    STQ(0, 0) STQ(0, 1) STQ(0, 2) STQ(0, 3)
    STQ(1, 0) STQ(1, 1) STQ(1, 2) STQ(1, 3)
    STQ(2, 0) STQ(2, 1) STQ(2, 2) STQ(2, 3)
    STQ(3, 0) STQ(3, 1) STQ(3, 2) STQ(3, 3)
#endif
}
