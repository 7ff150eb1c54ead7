#version 450
// RCCV epilogues of the Winograd convs (wino.glsl; MODEL.md §4.2-4.4; the
// compact layout of engine/src/layout.rs), keyframe slot v = slot[0].
// Invocation: (output channel, tile quad), flattened; 4 x 16 output pixels.
//
// RAY (global encoder, co < D + cha): G = LeakyReLU(A^T M A + bias);
//   co < D:  ray[v][y][x][co] = G (F_cr), co >= D: genc[co][y][x] = G (F'_l).
// CTX (contextual compensation, co = g*C + c < D*C):
//   ctx[v][g][y][x][c] = A^T M A + bias + sum_{q < C, 3x3} Wcv * CV_l[q][g]
//   where M is the F'_l part of the grouped conv (a dense conv shared by all
//   groups) and CV_l (the level-resized cost volume, planes q*D + g of
//   `cvr`) its per-group part, done directly here from the 6 x 18 patch.
#include "common.glsl"
#include "wino.glsl"
layout(local_size_x = 64) in;
layout(std430, binding = 0) readonly buffer Mq { uint64_t mq[]; };
layout(std430, binding = 1) readonly buffer Bias { float bias[]; };
layout(std430, binding = 2) readonly buffer Slot { uint slot[]; };
#ifdef CTX
layout(std430, binding = 3) writeonly buffer Ctx { STORE_T ctxo[]; };
layout(std430, binding = 4) writeonly buffer CtxQ { uint64_t ctxq[]; };
layout(std430, binding = 5) readonly buffer Cvr { STORE_T x[]; };
layout(std430, binding = 6) readonly buffer CvrQ { uint64_t xq[]; };
layout(std430, binding = 7) readonly buffer Wcv { float wcv[]; };
// UP2: the cost volume itself [C][D][h/2][w/2] (see UP2_SPEC).
layout(std430, binding = 8) readonly buffer Cv { STORE_T cvb[]; };
layout(std430, binding = 9) readonly buffer CvQ { uint64_t cvbq[]; };
#define WINO_X
#else
layout(std430, binding = 3) writeonly buffer Ray { STORE_T ray[]; };
layout(std430, binding = 4) writeonly buffer Genc { STORE_T genc[]; };
layout(std430, binding = 5) writeonly buffer GencQ { uint64_t gencq[]; };
#endif
#define WINO_M
#include "wino_io.glsl"

#ifdef CTX
// C, specialised: the loop over the CV channels gets a constant trip count
// and the C == 1 store path folds (llvmpipe pays for branches on push values).
layout(constant_id = 1) const uint CVC_SPEC = 1u;
uint CVC;
// UP2: the level is the cost volume nearest-upsampled 2x (the fine level: h
// = 2 cv_h, w = 2 cv_w), so a 3x3 tap on the level is a 2x2 tap on the CV
// with merged weights (a level row 2m reads CV rows m-1 (kernel row 0) and m
// (rows 1 + 2), a row 2m+1 reads m (rows 0 + 1) and m+1 (row 2); columns
// alike): 4 instead of 9 multiply-adds per output and CV channel, read
// straight from the CV. 0 off, 1 on with scalar reads, 2 on with quads
// (cv_w % 4 == 0).
layout(constant_id = 2) const uint UP2_SPEC = 0u;
uint UP2;
// CV row cy (may be outside), columns xb-1 .. xb+8 with xb = 8q: cm1, Q0 =
// xb..xb+3, Q1 = xb+4..xb+7, c8 (zero outside the CV).
float cv1(uint row, int xx, float rv, int W2) {
    float ok = (xx >= 0 && xx < W2) ? rv : 0.0;
    return float(cvb[row + uint(clamp(xx, 0, W2 - 1))]) * ok;
}
vec4 cv4(uint row, int xs, float rv, int W2) {
    if (UP2 == 2u) return LOADQ(cvbq, row + uint(clamp(xs, 0, W2 - 4))) * (xs < W2 ? rv : 0.0);
    return vec4(cv1(row, xs, rv, W2), cv1(row, xs + 1, rv, W2), cv1(row, xs + 2, rv, W2), cv1(row, xs + 3, rv, W2));
}
void cv_row(uint plane, int cy, int xb, out float cm1, out vec4 q0, out vec4 q1, out float c8) {
    int H2 = int(p.h / 2u), W2 = int(p.w / 2u);
    float rv = (cy >= 0 && cy < H2) ? 1.0 : 0.0;
    uint row = plane + uint(clamp(cy, 0, H2 - 1)) * uint(W2);
    q0 = cv4(row, xb, rv, W2);
    q1 = cv4(row, xb + 4, rv, W2);
    cm1 = cv1(row, xb - 1, rv, W2);
    c8 = cv1(row, xb + 8, rv, W2);
}
// Output quad k (level columns 16q + 4k ..; CV columns 8q + 2k ..) of one CV
// row with kernel-row weights (wa, wb, wc): even columns take wa at the CV
// column to the left and wb + wc at their own, odd ones wa + wb at their own
// and wc to the right.
#define HQ(acc, L, R, wa, wb, wc) acc += vec4(wa, wa + wb, wa, wa + wb) * L + vec4(wb + wc, wc, wb + wc, wc) * R;
#define HROW(o, r, wa, wb, wc) { \
    HQ(a##o##_0, vec4(cm1_##r, q0_##r.xx, q0_##r.y), vec4(q0_##r.xyy, q0_##r.z), wa, wb, wc) \
    HQ(a##o##_1, vec4(q0_##r.yzz, q0_##r.w), vec4(q0_##r.zww, q1_##r.x), wa, wb, wc) \
    HQ(a##o##_2, vec4(q0_##r.w, q1_##r.xxy), vec4(q1_##r.xyy, q1_##r.z), wa, wb, wc) \
    HQ(a##o##_3, vec4(q1_##r.yzz, q1_##r.w), vec4(q1_##r.zww, c8_##r), wa, wb, wc) }
// Adds one patch row's 3x3 taps (weights w0..w2 for kx = 0..2) to output
// row o's quads a{o}_0..3 (columns 16q + 4k ..).
#define TAP1(acc, L, Q, R, w0, w1, w2) acc += w0 * vec4(L, Q.x, Q.y, Q.z) + w1 * Q + w2 * vec4(Q.y, Q.z, Q.w, R);
#define ROWTAPS(o, w0, w1, w2) { TAP1(a##o##_0, cm1, q0, q1.x, w0, w1, w2) TAP1(a##o##_1, q0.w, q1, q2.x, w0, w1, w2) \
    TAP1(a##o##_2, q1.w, q2, q3.x, w0, w1, w2) TAP1(a##o##_3, q2.w, q3, c16, w0, w1, w2) }

// One quad of ctx at output row yy, column xs.
void store_ctx(uint v, uint g, uint c, uint yy, uint xs, vec4 val) {
    if (yy >= p.h || xs >= p.w) return;
    uint C = CVC;
    uint base = ((v * p.d + g) * p.h + yy) * p.w + xs;   // pixel index in plane g
    if (C == 1u && VEC_X != 0u) {
        STOREQ(ctxq, base, val);
        return;
    }
    ctxo[base * C + c] = STORE_T(val.x);
    if (xs + 1u < p.w) ctxo[(base + 1u) * C + c] = STORE_T(val.y);
    if (xs + 2u < p.w) ctxo[(base + 2u) * C + c] = STORE_T(val.z);
    if (xs + 3u < p.w) ctxo[(base + 3u) * C + c] = STORE_T(val.w);
}
#else
// One quad of the encoder output at row yy, column xs.
void store_g(uint v, uint co, uint yy, uint xs, vec4 val) {
    if (yy >= p.h || xs >= p.w) return;
    val = wino_act4(val + bias[co], p.act, p.slope);
    uint hw = p.h * p.w;
    if (co < p.d) {
        uint base = (v * hw + yy * p.w + xs) * p.d + co;
        ray[base] = STORE_T(val.x);
        if (xs + 1u < p.w) ray[base + p.d] = STORE_T(val.y);
        if (xs + 2u < p.w) ray[base + 2u * p.d] = STORE_T(val.z);
        if (xs + 3u < p.w) ray[base + 3u * p.d] = STORE_T(val.w);
        return;
    }
    uint row = co * hw + yy * p.w + xs;
    if (VEC_X != 0u) {
        STOREQ(gencq, row, val);
        return;
    }
    genc[row] = STORE_T(val.x);
    if (xs + 1u < p.w) genc[row + 1u] = STORE_T(val.y);
    if (xs + 2u < p.w) genc[row + 2u] = STORE_T(val.z);
    if (xs + 3u < p.w) genc[row + 3u] = STORE_T(val.w);
}
#endif

void main() {
    WINO_SPEC_INIT();
    uint n = p.th * p.tq;
    uint co = gl_GlobalInvocationID.x / n;   // (channel, tile quad) flattened: small levels fill the lanes
    uint i = gl_GlobalInvocationID.x - co * n;
    if (co >= p.c) return;
    uint ty = i / p.tq, q = i - ty * p.tq;
    WINO_OUT_DECL;
    WINO_OUT_CALL(co, ty, q);
    uint v = slot[0];
    uint y0 = 4u * ty, xb = 16u * q;
#define QUADS(r) vec4 a##r##_0, a##r##_1, a##r##_2, a##r##_3; ROWQ(y##r##0, y##r##1, y##r##2, y##r##3, a##r##_0, a##r##_1, a##r##_2, a##r##_3)
    QUADS(0) QUADS(1) QUADS(2) QUADS(3)
#ifdef CTX
    CVC = CVC_SPEC;
    uint C = CVC, cols = p.d * CVC;
    uint g = co / C, c = co - g * C;
    float b = bias[co];
#define ADDB(r) a##r##_0 += b; a##r##_1 += b; a##r##_2 += b; a##r##_3 += b;
    ADDB(0) ADDB(1) ADDB(2) ADDB(3)
    UP2 = UP2_SPEC;
    for (uint qq = 0u; qq < C; ++qq) {
        uint plane = (qq * p.d + g) * p.h * p.w;
        uint kb = qq * 9u * cols + co;   // named taps: llvmpipe keeps local arrays in memory
        float k0 = wcv[kb], k1 = wcv[kb + cols], k2 = wcv[kb + 2u * cols];
        float k3 = wcv[kb + 3u * cols], k4 = wcv[kb + 4u * cols], k5 = wcv[kb + 5u * cols];
        float k6 = wcv[kb + 6u * cols], k7 = wcv[kb + 7u * cols], k8 = wcv[kb + 8u * cols];
        if (UP2 != 0u) {
            // Output rows 4ty .. 4ty+3 read CV rows 2ty-1 .. 2ty+2.
            uint cplane = (qq * p.d + g) * (p.h / 2u) * (p.w / 2u);
            int cy = int(2u * ty) - 1, cxb = int(8u * q);
#define CROW(r) float cm1_##r, c8_##r; vec4 q0_##r, q1_##r; cv_row(cplane, cy + r, cxb, cm1_##r, q0_##r, q1_##r, c8_##r);
            CROW(0) CROW(1) CROW(2) CROW(3)
#undef CROW
            float s0 = k0 + k3, s1 = k1 + k4, s2 = k2 + k5;   // kernel rows 0 + 1
            float t0 = k3 + k6, t1 = k4 + k7, t2 = k5 + k8;   // kernel rows 1 + 2
            HROW(0, 0, k0, k1, k2) HROW(0, 1, t0, t1, t2)
            HROW(1, 1, s0, s1, s2) HROW(1, 2, k6, k7, k8)
            HROW(2, 1, k0, k1, k2) HROW(2, 2, t0, t1, t2)
            HROW(3, 2, s0, s1, s2) HROW(3, 3, k6, k7, k8)
            continue;
        }
        float cm1, c16;
        vec4 q0, q1, q2, q3;
        int py = int(y0) - 1;
        wino_load_row(plane, py, int(xb), 0u, cm1, q0, q1, q2, q3, c16);
        ROWTAPS(0, k0, k1, k2)
        wino_load_row(plane, py + 1, int(xb), 0u, cm1, q0, q1, q2, q3, c16);
        ROWTAPS(0, k3, k4, k5) ROWTAPS(1, k0, k1, k2)
        wino_load_row(plane, py + 2, int(xb), 0u, cm1, q0, q1, q2, q3, c16);
        ROWTAPS(0, k6, k7, k8) ROWTAPS(1, k3, k4, k5) ROWTAPS(2, k0, k1, k2)
        wino_load_row(plane, py + 3, int(xb), 0u, cm1, q0, q1, q2, q3, c16);
        ROWTAPS(1, k6, k7, k8) ROWTAPS(2, k3, k4, k5) ROWTAPS(3, k0, k1, k2)
        wino_load_row(plane, py + 4, int(xb), 0u, cm1, q0, q1, q2, q3, c16);
        ROWTAPS(2, k6, k7, k8) ROWTAPS(3, k3, k4, k5)
        wino_load_row(plane, py + 5, int(xb), 0u, cm1, q0, q1, q2, q3, c16);
        ROWTAPS(3, k6, k7, k8)
    }
#define SROW(r) { uint yy = y0 + uint(r); store_ctx(v, g, c, yy, xb, a##r##_0); store_ctx(v, g, c, yy, xb + 4u, a##r##_1); \
        store_ctx(v, g, c, yy, xb + 8u, a##r##_2); store_ctx(v, g, c, yy, xb + 12u, a##r##_3); }
#else
#define SROW(r) { uint yy = y0 + uint(r); store_g(v, co, yy, xb, a##r##_0); store_g(v, co, yy, xb + 4u, a##r##_1); \
        store_g(v, co, yy, xb + 8u, a##r##_2); store_g(v, co, yy, xb + 12u, a##r##_3); }
#endif
    SROW(0) SROW(1) SROW(2) SROW(3)
}
