// Winograd F(2x2, 3x3) for 3x3, stride-1, pad-1, zero-padded convolutions
// (engine/src/ops/conv2d_winograd.rs has the design and the measurements).
//
//   V[p][c][t] = (B^T d B)[p]   input transform of channel c, tile t
//   M[p][o][t] = sum_c U[c][p*cout + o] V[p][c][t]   (16 GEMMs, conv2d_fast)
//   y(tile t)  = A^T M[.][o][t] A   (2x2 outputs)
// p = 4a + b is the position in the 4x4 transformed tile, t = ty*tw + tx the
// tile (output pixels 2ty.., 2tx..). Tensors V and M are [16*C][th][tw].
//
// One invocation handles 4 horizontally adjacent tiles of one channel, with
// the tiles in the components of vec4s: the input patch is 4 rows x 10
// columns (x = 8q-1 .. 8q+8), read as 4-element quads with one 64-bit load
// each (FP16; two in FP32) where the row width allows (VEC_X), and V / M are
// read and written as quads of 4 tiles (VEC_T). llvmpipe runs every buffer
// access as a per-lane loop, so the quads cut the accesses per tile from 32
// to 8 (input) and from 20 to 5 (output).
#extension GL_EXT_shader_explicit_arithmetic_types_int64 : require

layout(push_constant) uniform Push {
    uint c;         // channels transformed here (input: cin of the conv; output: cout)
    uint h;         // image rows (input = output)
    uint w;         // image columns
    uint in_coff;   // channel offset of the input slice
    uint th;        // tile rows  = ceil(h / 2)
    uint tw;        // tile columns = ceil(w / 2)
    uint tq;        // quads of tiles per tile row = ceil(tw / 4)
    uint out_coff;  // channel offset of the output slice
    uint res_coff;  // channel offset of the residual slice
    uint flags;     // WF_BIAS | WF_RESIDUAL | WF_PROLOGUE
    uint act;       // epilogue activation (ACT_*)
    float slope;    // its LeakyReLU slope
    uint pro_act;   // prologue activation
    float pro_slope;
    uint d;         // RCCV: depth planes
    uint cvc;       // RCCV: cost-volume channels C
} p;

#define ACT_NONE 0u
#define ACT_RELU 1u
#define ACT_LEAKY 2u
#define WF_BIAS 1u
#define WF_RESIDUAL 2u
#define WF_PROLOGUE 4u

// 1: w % 4 == 0 (image rows are whole 64-bit quads); 1: tw % 4 == 0 (tile rows are whole quads).
layout(constant_id = 0) const uint VEC_X_SPEC = 0u;
layout(constant_id = 1) const uint VEC_T_SPEC = 0u;
uint VEC_X;   // (see SPEC_LOCALS in common.glsl)
uint VEC_T;
#define WINO_SPEC_INIT() { VEC_X = VEC_X_SPEC; VEC_T = VEC_T_SPEC; }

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

// Quads through a uint64_t view of a storage-dtype buffer; e is an element
// index, a multiple of 4.
#ifdef STORAGE_F32
#define LOADQ(arr, e) vec4(uintBitsToFloat(unpackUint2x32(arr[(e) >> 1u])), uintBitsToFloat(unpackUint2x32(arr[((e) >> 1u) + 1u])))
#define STOREQ(arr, e, v) { vec4 v_ = (v); arr[(e) >> 1u] = packUint2x32(floatBitsToUint(v_.xy)); \
    arr[((e) >> 1u) + 1u] = packUint2x32(floatBitsToUint(v_.zw)); }
#else
#define LOADQ(arr, e) vec4(unpackHalf2x16(unpackUint2x32(arr[(e) >> 2u]).x), unpackHalf2x16(unpackUint2x32(arr[(e) >> 2u]).y))
#define STOREQ(arr, e, v) { vec4 v_ = (v); arr[(e) >> 2u] = packUint2x32(uvec2(packHalf2x16(v_.xy), packHalf2x16(v_.zw))); }
#endif

// 1D transforms over 4 vec4s (components = 4 tiles).
#define BT4(d0, d1, d2, d3, o0, o1, o2, o3) { o0 = d0 - d2; o1 = d1 + d2; o2 = d2 - d1; o3 = d1 - d3; }
#define AT4(m0, m1, m2, m3, o0, o1) { o0 = m0 + m1 + m2; o1 = m1 - m2 - m3; }

// The patch row x = 8q-1 .. 8q+8 as (cm1, q0 = x 8q..8q+3, q1 = 8q+4..8q+7,
// c8) gives, per transformed column b, the 4 tiles' horizontal transforms.
#define ROW_BT(cm1, q0, q1, c8, h0, h1, h2, h3) { \
    vec4 D0_ = vec4(cm1, q0.y, q0.w, q1.y), D1_ = vec4(q0.x, q0.z, q1.x, q1.z); \
    vec4 D2_ = vec4(q0.y, q0.w, q1.y, q1.w), D3_ = vec4(q0.z, q1.x, q1.z, c8); \
    BT4(D0_, D1_, D2_, D3_, h0, h1, h2, h3) }

// Output row of 8 pixels (two quads) from the 4 tiles' column pair (y0 at
// even, y1 at odd columns).
#define INTERLEAVE(y0, y1, lo, hi) { lo = vec4(y0.x, y1.x, y0.y, y1.y); hi = vec4(y0.z, y1.z, y0.w, y1.w); }

// Elements of a plane row outside [0, w) and rows outside [0, h) read as 0.
#define ROW_OK(y) ((y) >= 0 && (y) < int(p.h) ? 1.0 : 0.0)
#define COL_OK(x) ((x) >= 0 && (x) < int(p.w) ? 1.0 : 0.0)
