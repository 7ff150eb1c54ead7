// Patch reads and the output transform of the Winograd kernels (wino.glsl).
// An includer declares, before including this file:
//  * WINO_X: buffers `x` (STORE_T) and `xq` (W64), the same image
//    [C][h][w]; with WINO_PROLOGUE also `pro` (float, [scale(c) | shift(c)]);
//  * WINO_M: buffer `mq` (W128: one 4-tile quad per access), M [36*c (64*c)][th][4 tq] in f32.

#ifdef WINO_X
float wino_pro1(float v, uint ci) {
#ifdef WINO_PROLOGUE
    if ((p.flags & WF_PROLOGUE) != 0u) return wino_act(v * pro[ci] + pro[p.c + ci], p.pro_act, p.pro_slope);
#endif
    return v;
}
vec4 wino_pro4(vec4 v, uint ci) {
#ifdef WINO_PROLOGUE
    if ((p.flags & WF_PROLOGUE) != 0u) return wino_act4(v * pro[ci] + pro[p.c + ci], p.pro_act, p.pro_slope);
#endif
    return v;
}
// One element (zero outside the image; the prologue applies inside only).
float wino_ld1(uint row, int xx, float rv, uint ci) {
    float ok = COL_OK(xx) * rv;
    return wino_pro1(float(x[row + uint(clamp(xx, 0, int(p.w) - 1))]), ci) * ok;
}
// The quad x[xs .. xs+3] of a row (xs a multiple of 4).
vec4 wino_ld4(uint row, int xs, float rv, uint ci) {
    if (VEC_X != 0u) {
        // w % 4 == 0: a quad is wholly inside or outside the row.
        int W = int(p.w);
        return wino_pro4(LOADQ(xq, row + uint(clamp(xs, 0, W - 4))), ci) * (xs < W ? rv : 0.0);
    }
    return vec4(wino_ld1(row, xs, rv, ci), wino_ld1(row, xs + 1, rv, ci), wino_ld1(row, xs + 2, rv, ci),
                wino_ld1(row, xs + 3, rv, ci));
}
#ifdef WINO6
// Patch row y (image row, may be outside), columns xb-1 .. xb+24 with xb = 24q:
// cm1 = x[xb - 1], q0..q5 = x[xb .. xb+23], c24 = x[xb + 24].
#define WINO_ROW_DECL float cm1, c24; vec4 q0, q1, q2, q3, q4, q5
#define WINO_ROW_ARGS cm1, q0, q1, q2, q3, q4, q5, c24
#else
// Patch row y (image row, may be outside), columns xb-1 .. xb+16 with xb = 16q:
// cm1 = x[xb - 1], q0..q3 = x[xb .. xb+15], c16 = x[xb + 16].
#endif
void wino_load_row(uint plane, int y, int xb, uint ci, out float cm1, out vec4 q0, out vec4 q1,
#ifdef WINO6
                   out vec4 q2, out vec4 q3, out vec4 q4, out vec4 q5, out float c24) {
#else
                   out vec4 q2, out vec4 q3, out float c16) {
#endif
    float rv = ROW_OK(y);
    uint row = plane + uint(clamp(y, 0, int(p.h) - 1)) * p.w;
    q0 = wino_ld4(row, xb, rv, ci);
    q1 = wino_ld4(row, xb + 4, rv, ci);
    q2 = wino_ld4(row, xb + 8, rv, ci);
    q3 = wino_ld4(row, xb + 12, rv, ci);
#ifdef WINO6
    q4 = wino_ld4(row, xb + 16, rv, ci);
    q5 = wino_ld4(row, xb + 20, rv, ci);
#endif
    cm1 = wino_ld1(row, xb - 1, rv, ci);
#ifdef WINO6
    c24 = wino_ld1(row, xb + 24, rv, ci);
#else
    c16 = wino_ld1(row, xb + 16, rv, ci);
#endif
}
#endif

#ifdef WINO_M
#ifdef WINO6
// Output channel co of tile row ty, tiles 4q .. 4q+3: the 6 x 24 output
// pixels (rows 6ty + i, columns 24q .. 24q+23) as y{i}{j} (vec4 over the
// tiles: column 24q + 6k + j in component k).
#define WINO_OUT_DECL vec4 y00, y01, y02, y03, y04, y05, y10, y11, y12, y13, y14, y15, \
    y20, y21, y22, y23, y24, y25, y30, y31, y32, y33, y34, y35, \
    y40, y41, y42, y43, y44, y45, y50, y51, y52, y53, y54, y55
#define WINO_OUT_PARAMS(Q) Q vec4 y00, Q vec4 y01, Q vec4 y02, Q vec4 y03, Q vec4 y04, Q vec4 y05, \
    Q vec4 y10, Q vec4 y11, Q vec4 y12, Q vec4 y13, Q vec4 y14, Q vec4 y15, \
    Q vec4 y20, Q vec4 y21, Q vec4 y22, Q vec4 y23, Q vec4 y24, Q vec4 y25, \
    Q vec4 y30, Q vec4 y31, Q vec4 y32, Q vec4 y33, Q vec4 y34, Q vec4 y35, \
    Q vec4 y40, Q vec4 y41, Q vec4 y42, Q vec4 y43, Q vec4 y44, Q vec4 y45, \
    Q vec4 y50, Q vec4 y51, Q vec4 y52, Q vec4 y53, Q vec4 y54, Q vec4 y55
#define WINO_OUT_NAMES y00, y01, y02, y03, y04, y05, y10, y11, y12, y13, y14, y15, \
    y20, y21, y22, y23, y24, y25, y30, y31, y32, y33, y34, y35, \
    y40, y41, y42, y43, y44, y45, y50, y51, y52, y53, y54, y55
void wino_out_tiles(uint co, uint ty, uint q, WINO_OUT_PARAMS(out)) {
#else
// Output channel co of tile row ty, tiles 4q .. 4q+3: the 4 x 16 output
// pixels (rows 4ty + i, columns 16q .. 16q+15) as y{i}{j} (vec4 over the
// tiles: column 16q + 4k + j in component k).
#define WINO_OUT_DECL vec4 y00, y01, y02, y03, y10, y11, y12, y13, y20, y21, y22, y23, y30, y31, y32, y33
void wino_out_tiles(uint co, uint ty, uint q, out vec4 y00, out vec4 y01, out vec4 y02, out vec4 y03,
                    out vec4 y10, out vec4 y11, out vec4 y12, out vec4 y13, out vec4 y20, out vec4 y21,
                    out vec4 y22, out vec4 y23, out vec4 y30, out vec4 y31, out vec4 y32, out vec4 y33) {
#endif
    uint T = p.th * 4u * p.tq;
    uint e = co * T + (ty * p.tq + q) * 4u;
    uint ps = p.c * T;   // stride between positions
#ifdef WINO6
    // Horizontal A^T of each of the 8 rows a: s{j}_{a}.
#define MROW(a) vec4 s0_##a, s1_##a, s2_##a, s3_##a, s4_##a, s5_##a; { uint r_ = e + 8u * uint(a) * ps; \
        vec4 m0_ = LOADF2(mq, r_), m1_ = LOADF2(mq, r_ + ps), m2_ = LOADF2(mq, r_ + 2u * ps); \
        vec4 m3_ = LOADF2(mq, r_ + 3u * ps), m4_ = LOADF2(mq, r_ + 4u * ps), m5_ = LOADF2(mq, r_ + 5u * ps); \
        vec4 m6_ = LOADF2(mq, r_ + 6u * ps), m7_ = LOADF2(mq, r_ + 7u * ps); \
        AT8(m0_, m1_, m2_, m3_, m4_, m5_, m6_, m7_, s0_##a, s1_##a, s2_##a, s3_##a, s4_##a, s5_##a) }
    MROW(0) MROW(1) MROW(2) MROW(3) MROW(4) MROW(5) MROW(6) MROW(7)
#else
    // Horizontal A^T of each of the 6 rows a: s{j}_{a}.
#define MROW(a) vec4 s0_##a, s1_##a, s2_##a, s3_##a; { uint r_ = e + 6u * uint(a) * ps; \
        vec4 m0_ = LOADF2(mq, r_), m1_ = LOADF2(mq, r_ + ps), m2_ = LOADF2(mq, r_ + 2u * ps); \
        vec4 m3_ = LOADF2(mq, r_ + 3u * ps), m4_ = LOADF2(mq, r_ + 4u * ps), m5_ = LOADF2(mq, r_ + 5u * ps); \
        AT6(m0_, m1_, m2_, m3_, m4_, m5_, s0_##a, s1_##a, s2_##a, s3_##a) }
    MROW(0) MROW(1) MROW(2) MROW(3) MROW(4) MROW(5)
#endif
#undef MROW
#ifdef WINO6
#define MCOL(j) AT8(s##j##_0, s##j##_1, s##j##_2, s##j##_3, s##j##_4, s##j##_5, s##j##_6, s##j##_7, \
        y0##j, y1##j, y2##j, y3##j, y4##j, y5##j);
    MCOL(0) MCOL(1) MCOL(2) MCOL(3) MCOL(4) MCOL(5)
#undef MCOL
#else
    AT6(s0_0, s0_1, s0_2, s0_3, s0_4, s0_5, y00, y10, y20, y30);
    AT6(s1_0, s1_1, s1_2, s1_3, s1_4, s1_5, y01, y11, y21, y31);
    AT6(s2_0, s2_1, s2_2, s2_3, s2_4, s2_5, y02, y12, y22, y32);
    AT6(s3_0, s3_1, s3_2, s3_3, s3_4, s3_5, y03, y13, y23, y33);
#endif
}
#ifdef WINO6
#define WINO_OUT_CALL(co, ty, q) wino_out_tiles(co, ty, q, WINO_OUT_NAMES)
// Output row i as 6 quads (columns 24q + 4m .. 24q + 4m + 3; pixel 4m + t is
// tile (4m + t) / 6, column (4m + t) % 6).
#define ROWQ(yi0, yi1, yi2, yi3, yi4, yi5, o0, o1, o2, o3, o4, o5) { \
    o0 = vec4(yi0.x, yi1.x, yi2.x, yi3.x); o1 = vec4(yi4.x, yi5.x, yi0.y, yi1.y); \
    o2 = vec4(yi2.y, yi3.y, yi4.y, yi5.y); o3 = vec4(yi0.z, yi1.z, yi2.z, yi3.z); \
    o4 = vec4(yi4.z, yi5.z, yi0.w, yi1.w); o5 = vec4(yi2.w, yi3.w, yi4.w, yi5.w); }
#else
#define WINO_OUT_CALL(co, ty, q) wino_out_tiles(co, ty, q, y00, y01, y02, y03, y10, y11, y12, y13, \
    y20, y21, y22, y23, y30, y31, y32, y33)
// Output row i as 4 quads (columns 16q + 4k .. 16q + 4k + 3).
#define ROWQ(yi0, yi1, yi2, yi3, o0, o1, o2, o3) { \
    o0 = vec4(yi0.x, yi1.x, yi2.x, yi3.x); o1 = vec4(yi0.y, yi1.y, yi2.y, yi3.y); \
    o2 = vec4(yi0.z, yi1.z, yi2.z, yi3.z); o3 = vec4(yi0.w, yi1.w, yi2.w, yi3.w); }
#endif
#endif
