#version 450
// RCCV step 1 (docs/design.md §4.1): the cost volume [C][D] planes nearest-resized
// from the CV's (cv_h, cv_w) to the level's (h, w) with src = floor(dst *
// in/out), into channels [0, C*D) of `cat` [C*D + cha, h, w]. Its channels
// [(C-1)*D, C*D + cha) are the global encoder's input (the last CV channel
// over the D planes, then F_l, §4.2); planes q*D + g feed the per-group
// part of the contextual compensation (§4.3). (A level at the CV's own
// size is a plain buffer copy instead, engine/src/rccv.rs.)
//
// Planes [plane0, plane0 + planes) are written (the fine level needs only
// the last CV channel: its contextual taps read the CV itself).
//
// An invocation writes 4 consecutive pixels of a row: 4 gathered loads and,
// where w % 4 == 0, one 64-bit store (llvmpipe runs every access as a
// per-lane loop). -DNO_INT64 (devices without shaderInt64): the same
// 8-byte accesses through uvec2 views.
#include "common.glsl"
#ifndef NO_INT64
#extension GL_EXT_shader_explicit_arithmetic_types_int64 : require
#define WORD64 uint64_t
#else
#define WORD64 uvec2
#endif
layout(local_size_x = 64) in;
layout(std430, binding = 0) readonly buffer Cv { STORE_T cv[]; };
layout(std430, binding = 1) writeonly buffer Cat { STORE_T cat[]; };
layout(std430, binding = 2) writeonly buffer CatQ { WORD64 catq[]; };
layout(std430, binding = 3) readonly buffer CvQ { WORD64 cvq[]; };
// 1: the level is the CV's exact 2x upsampling (h = 2 cv_h, w = 2 cv_w, w % 8
// == 0): an invocation reads one CV quad and writes the 2 x 8 level pixels
// it covers (1 load and 4 stores instead of 16 gathered loads and 4 stores).
layout(constant_id = 0) const uint UP2_SPEC = 0u;
layout(push_constant) uniform Push { uint d; uint c; uint h; uint w; uint cv_h; uint cv_w; uint plane0; uint planes; } p;

#ifdef NO_INT64
#define TO2(w) (w)
#define FROM2(u) (u)
#else
#define TO2(w) unpackUint2x32(w)
#define FROM2(u) packUint2x32(u)
#endif
#ifdef STORAGE_F32
#define LOADQ(arr, e) vec4(uintBitsToFloat(TO2(arr[(e) >> 1u])), uintBitsToFloat(TO2(arr[((e) >> 1u) + 1u])))
#define STOREQ(arr, e, v) { vec4 v_ = (v); arr[(e) >> 1u] = FROM2(floatBitsToUint(v_.xy)); \
    arr[((e) >> 1u) + 1u] = FROM2(floatBitsToUint(v_.zw)); }
#else
#define LOADQ(arr, e) vec4(unpackHalf2x16(TO2(arr[(e) >> 2u]).x), unpackHalf2x16(TO2(arr[(e) >> 2u]).y))
#define STOREQ(arr, e, v) { vec4 v_ = (v); arr[(e) >> 2u] = FROM2(uvec2(packHalf2x16(v_.xy), packHalf2x16(v_.zw))); }
#endif

uint src_x(uint x, float sw) { return min(uint(floor(float(x) * sw)), p.cv_w - 1u); }

void main() {
    uint i = gl_GlobalInvocationID.x;
    uint up2 = UP2_SPEC;
    if (up2 != 0u) {
        uint cq = p.cv_w / 4u;
        if (i >= p.planes * p.cv_h * cq) return;
        uint r = i / cq;              // (plane - plane0) * cv_h + cv row
        uint k = i - r * cq;
        uint plane = p.plane0 + r / p.cv_h;
        uint m = r - (r / p.cv_h) * p.cv_h;
        vec4 q = LOADQ(cvq, (plane * p.cv_h + m) * p.cv_w + 4u * k);
        uint dst = (plane * p.h + 2u * m) * p.w + 8u * k;
        STOREQ(catq, dst, q.xxyy);
        STOREQ(catq, dst + 4u, q.zzww);
        STOREQ(catq, dst + p.w, q.xxyy);
        STOREQ(catq, dst + p.w + 4u, q.zzww);
        return;
    }
    uint wq = (p.w + 3u) / 4u;
    uint rows = p.planes * p.h;
    if (i >= rows * wq) return;
    uint r = i / wq;              // (plane - plane0) * h + y
    uint x0 = (i - r * wq) * 4u;
    uint plane = p.plane0 + r / p.h;
    uint y = r - (r / p.h) * p.h;
    uint row = plane * p.h + y;
    uint sy = min(uint(floor(float(y) * (float(p.cv_h) / float(p.h)))), p.cv_h - 1u);
    float sw = float(p.cv_w) / float(p.w);
    uint src = plane * p.cv_h * p.cv_w + sy * p.cv_w;
    uint lim = p.w - 1u;
    vec4 v = vec4(float(cv[src + src_x(x0, sw)]), float(cv[src + src_x(min(x0 + 1u, lim), sw)]),
                  float(cv[src + src_x(min(x0 + 2u, lim), sw)]), float(cv[src + src_x(min(x0 + 3u, lim), sw)]));
    uint dst = row * p.w + x0;
    if (p.w % 4u == 0u) {
        STOREQ(catq, dst, v);
        return;
    }
    cat[dst] = STORE_T(v.x);
    if (x0 + 1u < p.w) cat[dst + 1u] = STORE_T(v.y);
    if (x0 + 2u < p.w) cat[dst + 2u] = STORE_T(v.z);
    if (x0 + 3u < p.w) cat[dst + 3u] = STORE_T(v.w);
}
