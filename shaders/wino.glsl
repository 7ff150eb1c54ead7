// Winograd F(4x4, 3x3) for 3x3, stride-1, pad-1, zero-padded convolutions
// (engine/src/ops/conv2d_winograd.rs has the design and the measurements).
//
//   V[p][c][t] = (B^T d B)[p]   input transform of channel c, tile t (6x6 patch)
//   M[p][o][t] = sum_c U[c][p*cout + o] V[p][c][t]   (36 GEMMs, conv2d_fast)
//   y(tile t)  = A^T M[.][o][t] A   (4x4 outputs)
// p = 6a + b is the position in the 6x6 transformed tile, t = ty*(4 tq) + tx
// the tile (output pixels 4ty.., 4tx..); tile rows are padded to whole
// quads of tiles (4 tq >= tw), so V and M `[36*C][th][4 tq]` are always
// read and written 4 tiles per access. V, M and U are f32 in both storage
// modes: F(4x4, 3x3)'s transforms scale values by up to ~100 (B) and ~20
// per axis (A), which FP16 intermediates would not survive.
//
// One invocation handles 4 horizontally adjacent tiles of one channel, with
// the tiles in the components of vec4s: the input patch is 6 rows x 18
// columns (x = 16q-1 .. 16q+16), read as 4-element quads with one 64-bit
// load each (FP16; two in FP32) where the row width allows (VEC_X, w % 4 ==
// 0). llvmpipe runs every buffer access as a per-lane loop, so accesses are
// what the transforms cost.
#extension GL_EXT_shader_explicit_arithmetic_types_int64 : require

layout(push_constant) uniform Push {
    uint c;         // channels transformed here (input: cin of the conv; output: cout)
    uint h;         // image rows (input = output)
    uint w;         // image columns
    uint in_coff;   // channel offset of the input slice
    uint th;        // tile rows in this band (of ceil(h / 4))
    uint tw;        // tile columns = ceil(w / 4)
    uint tq;        // quads of tiles per tile row = ceil(tw / 4); the row stride is 4 tq
    uint out_coff;  // channel offset of the output slice
    uint res_coff;  // channel offset of the residual slice
    uint flags;     // WF_BIAS | WF_RESIDUAL | WF_PROLOGUE
    uint act;       // epilogue activation (ACT_*)
    float slope;    // its LeakyReLU slope
    uint pro_act;   // prologue activation
    float pro_slope;
    uint d;         // RCCV: depth planes
    uint cvc;       // RCCV: cost-volume channels C
    uint ty0;       // first tile row of this band (V and M hold th rows from here)
} p;

#define ACT_NONE 0u
#define ACT_RELU 1u
#define ACT_LEAKY 2u
#define WF_BIAS 1u
#define WF_RESIDUAL 2u
#define WF_PROLOGUE 4u

// 1: w % 4 == 0 (image rows are whole 64-bit quads).
layout(constant_id = 0) const uint VEC_X_SPEC = 0u;
uint VEC_X;   // (see SPEC_LOCALS in common.glsl)
#define WINO_SPEC_INIT() { VEC_X = VEC_X_SPEC; }

float wino_act(float v, uint a, float slope) {
    if (a == ACT_RELU) return max(v, 0.0);
    if (a == ACT_LEAKY) return v >= 0.0 ? v : v * slope;
    return v;
}
vec4 wino_act4(vec4 v, uint a, float slope) {
    if (a == ACT_RELU) return max(v, vec4(0.0));
    if (a == ACT_LEAKY) return mix(v * slope, v, greaterThanEqual(v, vec4(0.0)));
    return v;
}

// Quads of f32 (V, M) through a uint64_t view; e is an element index, a multiple of 4.
#define LOADF(arr, e) vec4(uintBitsToFloat(unpackUint2x32(arr[(e) >> 1u])), uintBitsToFloat(unpackUint2x32(arr[((e) >> 1u) + 1u])))
#define STOREF(arr, e, v) { vec4 v_ = (v); arr[(e) >> 1u] = packUint2x32(floatBitsToUint(v_.xy)); \
    arr[((e) >> 1u) + 1u] = packUint2x32(floatBitsToUint(v_.zw)); }
// A quad of f32 through a u64vec2 view (one access: llvmpipe pays per access).
#define LOADF2(arr, e) vec4(uintBitsToFloat(unpackUint2x32(arr[(e) >> 2u].x)), uintBitsToFloat(unpackUint2x32(arr[(e) >> 2u].y)))
#define STOREF2(arr, e, v) { vec4 v_ = (v); arr[(e) >> 2u] = u64vec2(packUint2x32(floatBitsToUint(v_.xy)), \
    packUint2x32(floatBitsToUint(v_.zw))); }
// Quads of the storage dtype (images) through a uint64_t view.
#ifdef STORAGE_F32
#define LOADQ(arr, e) LOADF(arr, e)
#define STOREQ(arr, e, v) STOREF(arr, e, v)
#else
#define LOADQ(arr, e) vec4(unpackHalf2x16(unpackUint2x32(arr[(e) >> 2u]).x), unpackHalf2x16(unpackUint2x32(arr[(e) >> 2u]).y))
#define STOREQ(arr, e, v) { vec4 v_ = (v); arr[(e) >> 2u] = packUint2x32(uvec2(packHalf2x16(v_.xy), packHalf2x16(v_.zw))); }
#endif

// 1D transforms over vec4s (components = 4 tiles): B^T (6 -> 6), A^T (6 -> 4).
#define BT6(d0, d1, d2, d3, d4, d5, o0, o1, o2, o3, o4, o5) { \
    o0 = 4.0 * d0 - 5.0 * d2 + d4; \
    o1 = d3 + d4 - 4.0 * (d1 + d2); \
    o2 = 4.0 * (d1 - d2) - d3 + d4; \
    o3 = 2.0 * (d3 - d1) - d2 + d4; \
    o4 = 2.0 * (d1 - d3) - d2 + d4; \
    o5 = 4.0 * d1 - 5.0 * d3 + d5; }
#define AT6(m0, m1, m2, m3, m4, m5, o0, o1, o2, o3) { \
    vec4 s12_ = m1 + m2, d12_ = m1 - m2, s34_ = m3 + m4, d34_ = m3 - m4; \
    o0 = m0 + s12_ + s34_; \
    o1 = d12_ + 2.0 * d34_; \
    o2 = s12_ + 4.0 * s34_; \
    o3 = d12_ + 8.0 * d34_ + m5; }

// The patch row x = 16q-1 .. 16q+16 as (cm1, q0 .. q3 = x 16q .. 16q+15, c16)
// gives the 4 tiles' 6 patch columns (tile k: x = 16q + 4k - 1 + i).
#define ROW_BT(cm1, q0, q1, q2, q3, c16, h0, h1, h2, h3, h4, h5) { \
    vec4 D0_ = vec4(cm1, q0.w, q1.w, q2.w), D1_ = vec4(q0.x, q1.x, q2.x, q3.x); \
    vec4 D2_ = vec4(q0.y, q1.y, q2.y, q3.y), D3_ = vec4(q0.z, q1.z, q2.z, q3.z); \
    vec4 D4_ = vec4(q0.w, q1.w, q2.w, q3.w), D5_ = vec4(q1.x, q2.x, q3.x, c16); \
    BT6(D0_, D1_, D2_, D3_, D4_, D5_, h0, h1, h2, h3, h4, h5) }

// Elements of a plane row outside [0, w) and rows outside [0, h) read as 0.
#define ROW_OK(y) ((y) >= 0 && (y) < int(p.h) ? 1.0 : 0.0)
#define COL_OK(x) ((x) >= 0 && (x) < int(p.w) ? 1.0 : 0.0)
