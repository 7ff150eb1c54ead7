// Winograd F(4x4, 3x3) and, in the WINO6 build, F(6x6, 3x3) for 3x3,
// stride-1, pad-1, zero-padded convolutions (engine/src/ops/conv2d_winograd.rs
// has the design, the choice between them and the measurements). With
// T = 4 (6) output pixels per tile side and N = T + 2 = 6 (8) points:
//
//   V[p][c][t] = (B^T d B)[p]   input transform of channel c, tile t (N x N patch)
//   M[p][o][t] = sum_c U[c][p*cout + o] V[p][c][t]   (N^2 = 36 (64) GEMMs, conv2d_fast)
//   y(tile t)  = A^T M[.][o][t] A   (T x T outputs)
// p = N a + b is the position in the transformed tile (points 0, +-1, +-2,
// inf; F(6x6) also +-1/2), t = ty*(4 tq) + tx the tile (output pixels
// T ty.., T tx..); tile rows are padded to whole quads of tiles (4 tq >=
// tw), so V and M `[N^2 C][th][4 tq]` are always read and written 4 tiles
// per access. V, M and U are f32 in both storage modes: the transforms
// scale values by up to ~100 (F(4x4) B) and ~20-30 per axis (A), which
// FP16 intermediates would not survive.
//
// One invocation handles 4 horizontally adjacent tiles of one channel, with
// the tiles in the components of vec4s: the input patch is N rows x 4T + 2
// columns (x = 4Tq-1 .. 4Tq+4T), read as 4-element quads with one 64-bit
// load each (FP16; a u64vec2 in FP32) where the row width allows (VEC_X,
// w % 4 == 0). llvmpipe runs every buffer access as a per-lane loop, so
// accesses are what the transforms cost.
//
// 64-bit words: W64 (a quad of halves, or two floats) and W128 (a quad of
// floats) are uint64_t / u64vec2 (shaderInt64). NO_INT64 (devices without
// it, and MoltenVK, which cannot compile 64-bit subgroup operations): the
// same bytes as uvec2 / uvec4, one access each all the same.
#ifdef NO_INT64
#define W64 uvec2
#define W128 uvec4
#define PK2(v) (v)
#define UPK2(w) (w)
#define LO128(q) (q).xy
#define HI128(q) (q).zw
#else
#extension GL_EXT_shader_explicit_arithmetic_types_int64 : require
#define W64 uint64_t
#define W128 u64vec2
#define PK2(v) packUint2x32(v)
#define UPK2(w) unpackUint2x32(w)
#define LO128(q) (q).x
#define HI128(q) (q).y
#endif

layout(push_constant) uniform Push {
    uint c;         // channels transformed here (input: cin of the conv; output: cout)
    uint h;         // image rows (input = output)
    uint w;         // image columns
    uint in_coff;   // channel offset of the input slice
    uint th;        // tile rows in this band (of ceil(h / T))
    uint tw;        // tile columns = ceil(w / T)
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

// Quads of f32 (V, M) through a W64 view; e is an element index, a multiple of 4.
#define LOADF(arr, e) vec4(uintBitsToFloat(UPK2(arr[(e) >> 1u])), uintBitsToFloat(UPK2(arr[((e) >> 1u) + 1u])))
#define STOREF(arr, e, v) { vec4 v_ = (v); arr[(e) >> 1u] = PK2(floatBitsToUint(v_.xy)); \
    arr[((e) >> 1u) + 1u] = PK2(floatBitsToUint(v_.zw)); }
// A quad of f32 through a W128 view (one access: llvmpipe pays per access).
#define LOADF2(arr, e) vec4(uintBitsToFloat(UPK2(LO128(arr[(e) >> 2u]))), uintBitsToFloat(UPK2(HI128(arr[(e) >> 2u]))))
#define STOREF2(arr, e, v) { vec4 v_ = (v); arr[(e) >> 2u] = W128(PK2(floatBitsToUint(v_.xy)), \
    PK2(floatBitsToUint(v_.zw))); }
// Quads of the storage dtype (images) through a W64 view.
#ifdef STORAGE_F32
#define LOADQ(arr, e) LOADF(arr, e)
#define STOREQ(arr, e, v) STOREF(arr, e, v)
#else
#define LOADQ(arr, e) vec4(unpackHalf2x16(UPK2(arr[(e) >> 2u]).x), unpackHalf2x16(UPK2(arr[(e) >> 2u]).y))
#define STOREQ(arr, e, v) { vec4 v_ = (v); arr[(e) >> 2u] = PK2(uvec2(packHalf2x16(v_.xy), packHalf2x16(v_.zw))); }
#endif

#ifdef WINO6
// 1D transforms over vec4s (components = 4 tiles): B^T (8 -> 8), A^T (8 -> 6).
#define BT8(d0, d1, d2, d3, d4, d5, d6, d7, o0, o1, o2, o3, o4, o5, o6, o7) { \
    vec4 a_ = d2 + d6 - 4.25 * d4, b_ = d1 + d5 - 4.25 * d3; \
    vec4 c_ = 0.25 * d2 - 1.25 * d4 + d6, e_ = 0.5 * d1 - 2.5 * d3 + 2.0 * d5; \
    vec4 f_ = 4.0 * d2 - 5.0 * d4 + d6, g_ = 2.0 * d1 - 2.5 * d3 + 0.5 * d5; \
    o0 = d0 - d6 + 5.25 * (d4 - d2); \
    o1 = a_ + b_; o2 = a_ - b_; o3 = c_ + e_; o4 = c_ - e_; o5 = f_ + g_; o6 = f_ - g_; \
    o7 = d7 - d1 + 5.25 * (d3 - d5); }
#define AT8(m0, m1, m2, m3, m4, m5, m6, m7, o0, o1, o2, o3, o4, o5) { \
    vec4 s12_ = m1 + m2, d12_ = m1 - m2, s34_ = m3 + m4, d34_ = m3 - m4, s56_ = m5 + m6, d56_ = m5 - m6; \
    o0 = m0 + s12_ + s34_ + s56_; \
    o1 = d12_ + 2.0 * d34_ + 0.5 * d56_; \
    o2 = s12_ + 4.0 * s34_ + 0.25 * s56_; \
    o3 = d12_ + 8.0 * d34_ + 0.125 * d56_; \
    o4 = s12_ + 16.0 * s34_ + 0.0625 * s56_; \
    o5 = d12_ + 32.0 * d34_ + 0.03125 * d56_ + m7; }
#else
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
#endif

#ifdef WINO6
// The patch row x = 24q-1 .. 24q+24 as (cm1, q0 .. q5 = x 24q .. 24q+23,
// c24) gives the 4 tiles' 8 patch columns (tile k: x = 24q + 6k - 1 + i).
#define ROW_BT(cm1, q0, q1, q2, q3, q4, q5, c24, h0, h1, h2, h3, h4, h5, h6, h7) { \
    vec4 D0_ = vec4(cm1, q1.y, q2.w, q4.y), D1_ = vec4(q0.x, q1.z, q3.x, q4.z); \
    vec4 D2_ = vec4(q0.y, q1.w, q3.y, q4.w), D3_ = vec4(q0.z, q2.x, q3.z, q5.x); \
    vec4 D4_ = vec4(q0.w, q2.y, q3.w, q5.y), D5_ = vec4(q1.x, q2.z, q4.x, q5.z); \
    vec4 D6_ = vec4(q1.y, q2.w, q4.y, q5.w), D7_ = vec4(q1.z, q3.x, q4.z, c24); \
    BT8(D0_, D1_, D2_, D3_, D4_, D5_, D6_, D7_, h0, h1, h2, h3, h4, h5, h6, h7) }
#else
// The patch row x = 16q-1 .. 16q+16 as (cm1, q0 .. q3 = x 16q .. 16q+15, c16)
// gives the 4 tiles' 6 patch columns (tile k: x = 16q + 4k - 1 + i).
#define ROW_BT(cm1, q0, q1, q2, q3, c16, h0, h1, h2, h3, h4, h5) { \
    vec4 D0_ = vec4(cm1, q0.w, q1.w, q2.w), D1_ = vec4(q0.x, q1.x, q2.x, q3.x); \
    vec4 D2_ = vec4(q0.y, q1.y, q2.y, q3.y), D3_ = vec4(q0.z, q1.z, q2.z, q3.z); \
    vec4 D4_ = vec4(q0.w, q1.w, q2.w, q3.w), D5_ = vec4(q1.x, q2.x, q3.x, c16); \
    BT6(D0_, D1_, D2_, D3_, D4_, D5_, h0, h1, h2, h3, h4, h5) }
#endif

// Elements of a plane row outside [0, w) and rows outside [0, h) read as 0.
#define ROW_OK(y) ((y) >= 0 && (y) < int(p.h) ? 1.0 : 0.0)
#define COL_OK(x) ((x) >= 0 && (x) < int(p.w) ? 1.0 : 0.0)
