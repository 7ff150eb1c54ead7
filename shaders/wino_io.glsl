// Patch reads and the output transform of the Winograd kernels (wino.glsl).
// An includer declares, before including this file:
//  * WINO_X: buffers `x` (STORE_T) and `xq` (uint64_t), the same image
//    [C][h][w]; with WINO_PROLOGUE also `pro` (float, [scale(c) | shift(c)]);
//  * WINO_M: buffers `m` (STORE_T) and `mq` (uint64_t), the same M [16*c][th][tw].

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
// Patch row y (image row, may be outside), columns 8q-1 .. 8q+8 with xb = 8q:
// cm1 = x[xb - 1], q0 = x[xb .. xb+3], q1 = x[xb+4 .. xb+7], c8 = x[xb + 8].
void wino_load_row(uint plane, int y, int xb, uint ci, out float cm1, out vec4 q0, out vec4 q1, out float c8) {
    float rv = ROW_OK(y);
    uint row = plane + uint(clamp(y, 0, int(p.h) - 1)) * p.w;
    if (VEC_X != 0u) {
        // w % 4 == 0: a quad is wholly inside or outside the row.
        int W = int(p.w);
        q0 = wino_pro4(LOADQ(xq, row + uint(min(xb, W - 4))), ci) * (xb < W ? rv : 0.0);
        q1 = wino_pro4(LOADQ(xq, row + uint(min(xb + 4, W - 4))), ci) * (xb + 4 < W ? rv : 0.0);
    } else {
        q0 = vec4(wino_ld1(row, xb, rv, ci), wino_ld1(row, xb + 1, rv, ci), wino_ld1(row, xb + 2, rv, ci),
                  wino_ld1(row, xb + 3, rv, ci));
        q1 = vec4(wino_ld1(row, xb + 4, rv, ci), wino_ld1(row, xb + 5, rv, ci), wino_ld1(row, xb + 6, rv, ci),
                  wino_ld1(row, xb + 7, rv, ci));
    }
    cm1 = wino_ld1(row, xb - 1, rv, ci);
    c8 = wino_ld1(row, xb + 8, rv, ci);
}
#endif

#ifdef WINO_M
// Tiles 4q .. 4q+3 of M at element e (tiles past tw read as 0).
vec4 wino_load_m(uint e, uint q) {
    if (VEC_T != 0u) return LOADQ(mq, e);
    uint last = p.tw - 1u - 4u * q;   // >= 0: the quad holds at least one tile
    return vec4(float(m[e]), last >= 1u ? float(m[e + 1u]) : 0.0, last >= 2u ? float(m[e + 2u]) : 0.0,
                last >= 3u ? float(m[e + 3u]) : 0.0);
}
// Output channel co of tile row ty, tiles 4q .. 4q+3: the 2 x 8 output
// pixels (rows 2ty, 2ty+1; columns 8q .. 8q+7) as quads lo (8q..8q+3), hi.
void wino_out_tiles(uint co, uint ty, uint q, out vec4 lo0, out vec4 hi0, out vec4 lo1, out vec4 hi1) {
    uint T = p.th * p.tw;
    uint e = co * T + ty * p.tw + 4u * q;
    uint ps = p.c * T;   // stride between positions
#define MROW(a) vec4 s0_##a, s1_##a; { \
        vec4 m0_ = wino_load_m(e + (4u * uint(a) + 0u) * ps, q), m1_ = wino_load_m(e + (4u * uint(a) + 1u) * ps, q); \
        vec4 m2_ = wino_load_m(e + (4u * uint(a) + 2u) * ps, q), m3_ = wino_load_m(e + (4u * uint(a) + 3u) * ps, q); \
        AT4(m0_, m1_, m2_, m3_, s0_##a, s1_##a) }
    MROW(0) MROW(1) MROW(2) MROW(3)
#undef MROW
    // s{j}_{a}: column j of the horizontal transform, row a; now vertically.
    vec4 y00, y10, y01, y11;   // y{row}{column parity}
    AT4(s0_0, s0_1, s0_2, s0_3, y00, y10);
    AT4(s1_0, s1_1, s1_2, s1_3, y01, y11);
    INTERLEAVE(y00, y01, lo0, hi0);
    INTERLEAVE(y10, y11, lo1, hi1);
}
#endif
