#version 450
// Fused cost volume (docs/design.md §2): warping, MLP inputs and the 3-layer MLP
// for blocks of 8 planes × 1 pixel. The 160-wide row input and the 128-wide
// hidden layers live in shared memory and registers only.
//
// One workgroup = 8 invocations, looping over blocks.
//  * Phase A, invocation = plane: geometry, bilinear warping of the 7
//    sources, the row inputs (below) → shared.
//  * Phases B1/B2, invocation l = output channels 16l..16l+15 of layers 1/2:
//    its weight columns stay in registers for the whole workgroup (loaded
//    once); activations are read from shared memory 16 at a time. Layer 3 is
//    summed per lane.
//  * Phase C, invocation = plane: sums the 8 layer-3 partials and writes.
//
// Row inputs (the per-pixel terms f0, mask, a0, pose distances and b1 are in
// the per-pixel base from cv_base.comp):
//   0..111 warped features (16k + c), 112..118 z_k, 119 plane depth,
//   120..126 dot products, 127..133 ray cosines, 134..154 source rays
//   (134 + 3k + axis), 155..159 zero.
//
// Everything is unrolled textually (macros): spirv-opt's loop unroller and
// large local arrays cost memory superlinear in their size, and on llvmpipe
// any dynamically indexed local array becomes per-lane scalar code.
#include "common.glsl"
#include "cv_common.glsl"

layout(local_size_x = 8) in;

layout(std430, binding = 0) readonly buffer Params { CvParams prm; };
layout(std430, binding = 1) readonly buffer Feat { PK_T feat[]; };   // [8][h·w][16 / PK_N]
layout(std430, binding = 2) readonly buffer Base { vec4 base[]; };   // [h·w][128 / 4]
layout(std430, binding = 3) readonly buffer Wts { vec4 wts[]; };     // f32, per lane: LANE_BLOCK values
layout(std430, binding = 4) writeonly buffer Out { STORE_T cv[]; };  // [C][D][h·w]
layout(push_constant) uniform Push {
    uint h;
    uint w;
    uint depth;
    uint n_blocks;       // h·w·depth / 8
    uint blocks_per_group;
    uint channels;       // C, the MLP output channels (1..8)
} pc;

// Per-lane weight block (values): W1 rows [160][16], W2 rows [128][16],
// W3 [16][8] (the lane's 16 hidden units × 8 outputs), b2 [16], b3 [8].
#define W1_OFF 0u
#define W2_OFF (CV_ROW_IN * 16u)
#define W3_OFF (W2_OFF + CV_HIDDEN * 16u)
#define B2_OFF (W3_OFF + 128u)
#define B3_OFF (B2_OFF + 16u)
#define LANE_BLOCK (B3_OFF + 8u)

// Shared rows are moved 16 values per access: on llvmpipe every shared load
// here is a per-lane loop, so the widest vector per access counts. FP16:
// one u64vec4 of 16 halves (INT64, the default) or two uvec4 (NO_INT64);
// FP32: four vec4.
#ifdef STORAGE_F32
#define SH_T vec4
#define SH_PER16 4u
#elif defined(NO_INT64)
#define SH_T uvec4
#define SH_PER16 2u
#else
#extension GL_EXT_shader_explicit_arithmetic_types_int64 : require
#define SH_T u64vec4
#define SH_PER16 1u
#endif

shared SH_T xs[8][(CV_ROW_IN / 16u) * SH_PER16];
shared SH_T hs[8][(CV_HIDDEN / 16u) * SH_PER16];
shared vec4 ps[8][8][2];

#define Q8(M) M(0) M(1) M(2) M(3) M(4) M(5) M(6) M(7)
#define Q16(M) Q8(M) M(8) M(9) M(10) M(11) M(12) M(13) M(14) M(15)
#define Q20(M) Q16(M) M(16) M(17) M(18) M(19)
#define I8(M, q) M(q, 0) M(q, 1) M(q, 2) M(q, 3) M(q, 4) M(q, 5) M(q, 6) M(q, 7)

// 8 weights at value offset `at` (a multiple of 4) as two vec4.
void load8(uint at, out vec4 a, out vec4 b) {
    a = wts[at / 4u];
    b = wts[at / 4u + 1u];
}

// The 16 features of slot `slot` at pixel `pix`.
void load_feat(uint slot, uint pix, uint hw, out vec4 f0, out vec4 f1, out vec4 f2, out vec4 f3) {
    uint b = (slot * hw + pix) * (CV_F / PK_N);
#ifdef STORAGE_F32
    f0 = feat[b];
    f1 = feat[b + 1u];
    f2 = feat[b + 2u];
    f3 = feat[b + 3u];
#else
    uvec4 u = feat[b];
    f0 = vec4(unpackHalf2x16(u.x), unpackHalf2x16(u.y));
    f1 = vec4(unpackHalf2x16(u.z), unpackHalf2x16(u.w));
    u = feat[b + 1u];
    f2 = vec4(unpackHalf2x16(u.x), unpackHalf2x16(u.y));
    f3 = vec4(unpackHalf2x16(u.z), unpackHalf2x16(u.w));
#endif
}

// Stores / loads 16 values (four vec4) as elements 16u..16u+15 of a shared row.
#define H2(v) packHalf2x16((v).xy), packHalf2x16((v).zw)
#define UH(x) unpackHalf2x16(x)
#if defined(STORAGE_F32)
#define STORE16(buf, r, u, a, b, c, d) { buf[r][4u * (u)] = (a); buf[r][4u * (u) + 1u] = (b); \
                                         buf[r][4u * (u) + 2u] = (c); buf[r][4u * (u) + 3u] = (d); }
#define LOAD16(buf, r, u, a, b, c, d) { a = buf[r][4u * (u)]; b = buf[r][4u * (u) + 1u]; \
                                        c = buf[r][4u * (u) + 2u]; d = buf[r][4u * (u) + 3u]; }
#elif defined(NO_INT64)
#define STORE16(buf, r, u, a, b, c, d) { buf[r][2u * (u)] = uvec4(H2(a), H2(b)); buf[r][2u * (u) + 1u] = uvec4(H2(c), H2(d)); }
#define LOAD16(buf, r, u, a, b, c, d) { uvec4 p_ = buf[r][2u * (u)], q_ = buf[r][2u * (u) + 1u]; \
    a = vec4(UH(p_.x), UH(p_.y)); b = vec4(UH(p_.z), UH(p_.w)); c = vec4(UH(q_.x), UH(q_.y)); d = vec4(UH(q_.z), UH(q_.w)); }
#else
#define P64(v) packUint2x32(uvec2(H2(v)))
#define STORE16(buf, r, u, a, b, c, d) { buf[r][u] = u64vec4(P64(a), P64(b), P64(c), P64(d)); }
#define U64H(val, out4) { uvec2 t_ = unpackUint2x32(val); out4 = vec4(UH(t_.x), UH(t_.y)); }
#define LOAD16(buf, r, u, a, b, c, d) { u64vec4 p_ = buf[r][u]; U64H(p_.x, a) U64H(p_.y, b) U64H(p_.z, c) U64H(p_.w, d) }
#endif

vec4 leaky4(vec4 x) { return mix(0.01 * x, x, greaterThan(x, vec4(0.0))); }

void main() {
    uint lane = gl_LocalInvocationID.x;
    uint hw = pc.h * pc.w;
    uint groups = pc.depth / 8u;

    // ---- Prologue: per-keyframe parameters (constant offsets) and this lane's weights.
    vec3 kinv0 = prm.kinv[0].xyz, kinv1 = prm.kinv[1].xyz, kinv2 = prm.kinv[2].xyz;
#define PROJ(k) vec4 pr##k##_0 = prm.proj[3 * k], pr##k##_1 = prm.proj[3 * k + 1], pr##k##_2 = prm.proj[3 * k + 2]; \
                vec3 q##k = prm.centre[k].xyz;
    PROJ(0) PROJ(1) PROJ(2) PROJ(3) PROJ(4) PROJ(5) PROJ(6)
    bool invalid = prm.flags.x != 0u;

    uint lb = lane * LANE_BLOCK;
#define W16(n, at) vec4 n##_0, n##_1, n##_2, n##_3; load8(at, n##_0, n##_1); load8((at) + 8u, n##_2, n##_3);
#define LOADW1(q, i) W16(w1_##q##_##i, lb + W1_OFF + (8u * q + i) * 16u)
#define LOADW1Q(q) I8(LOADW1, q)
#define LOADW2(q, i) W16(w2_##q##_##i, lb + W2_OFF + (8u * q + i) * 16u)
#define LOADW2Q(q) I8(LOADW2, q)
#define LOADW3(m) vec4 w3_##m##_0, w3_##m##_1; load8(lb + W3_OFF + m * 8u, w3_##m##_0, w3_##m##_1);
    Q20(LOADW1Q)
    Q16(LOADW2Q)
    Q16(LOADW3)
    W16(b2, lb + B2_OFF)
    vec4 b3_0, b3_1;
    load8(lb + B3_OFF, b3_0, b3_1);

    float wmax = float(pc.w) - 1.0;
    float hmax = float(pc.h) - 1.0;

    for (uint t = 0u; t < pc.blocks_per_group; t++) {
        uint blk = gl_WorkGroupID.x * pc.blocks_per_group + t;
        if (blk >= pc.n_blocks) {
            break;
        }
        uint pix = blk / groups;
        uint plane0 = (blk - pix * groups) * 8u;

        // ---- Phase A: invocation = plane plane0 + lane.
        {
            uint px = pix % pc.w;
            uint py = pix / pc.w;
            vec3 uv1 = vec3(float(px) + 0.5, float(py) + 0.5, 1.0);
            vec3 ray = vec3(dot(kinv0, uv1), dot(kinv1, uv1), dot(kinv2, uv1));
            float d = prm.depth[plane0 + lane];
            vec3 X = d * ray;
            vec4 Xh = vec4(X, 1.0);
            vec3 a0 = ray / max(length(ray), 1e-12);
            vec4 g0, g1, g2, g3;
            load_feat(0u, pix, hw, g0, g1, g2, g3);
            // Per-source scalars: z, dot, cos and the ray, packed later.
            vec4 zA, zB, dA, dB, cA, cB;
            vec3 ak0, ak1, ak2, ak3, ak4, ak5, ak6;
#define SOURCE(k, zc, dc, cc) { \
                float y0 = dot(pr##k##_0, Xh); \
                float y1 = dot(pr##k##_1, Xh); \
                float z = max(dot(pr##k##_2, Xh), 1e-5); \
                /* grid_sample, align_corners = False: array index = pixel - 0.5 */ \
                float ix = y0 / z - 0.5; \
                float iy = y1 / z - 0.5; \
                float fx = floor(ix); \
                float fy = floor(iy); \
                float ax = ix - fx; \
                float ay = iy - fy; \
                /* corner validity; NaN compares false, so non-finite => 0 */ \
                bool vx0 = fx >= 0.0 && fx <= wmax; \
                bool vx1 = fx >= -1.0 && fx <= wmax - 1.0; \
                bool vy0 = fy >= 0.0 && fy <= hmax; \
                bool vy1 = fy >= -1.0 && fy <= hmax - 1.0; \
                uint cx0 = uint(vx0 ? fx : 0.0); \
                uint cx1 = uint(vx1 ? fx + 1.0 : 0.0); \
                uint cy0 = uint(vy0 ? fy : 0.0); \
                uint cy1 = uint(vy1 ? fy + 1.0 : 0.0); \
                float w00 = (vx0 && vy0) ? (1.0 - ax) * (1.0 - ay) : 0.0; \
                float w10 = (vx1 && vy0) ? ax * (1.0 - ay) : 0.0; \
                float w01 = (vx0 && vy1) ? (1.0 - ax) * ay : 0.0; \
                float w11 = (vx1 && vy1) ? ax * ay : 0.0; \
                vec4 f0, f1, f2, f3; \
                load_feat(k + 1u, cy0 * pc.w + cx0, hw, f0, f1, f2, f3); \
                vec4 s0 = w00 * f0, s1 = w00 * f1, s2 = w00 * f2, s3 = w00 * f3; \
                load_feat(k + 1u, cy0 * pc.w + cx1, hw, f0, f1, f2, f3); \
                s0 += w10 * f0; s1 += w10 * f1; s2 += w10 * f2; s3 += w10 * f3; \
                load_feat(k + 1u, cy1 * pc.w + cx0, hw, f0, f1, f2, f3); \
                s0 += w01 * f0; s1 += w01 * f1; s2 += w01 * f2; s3 += w01 * f3; \
                load_feat(k + 1u, cy1 * pc.w + cx1, hw, f0, f1, f2, f3); \
                s0 += w11 * f0; s1 += w11 * f1; s2 += w11 * f2; s3 += w11 * f3; \
                STORE16(xs, lane, k, s0, s1, s2, s3); \
                vec3 r = X - q##k; \
                ak##k = r / max(length(r), 1e-12); \
                zc = z; \
                dc = dot(s0, g0) + dot(s1, g1) + dot(s2, g2) + dot(s3, g3); \
                cc = dot(a0, ak##k) / max(length(a0) * length(ak##k), 1e-5); \
            }
            SOURCE(0, zA.x, dA.x, cA.x)
            SOURCE(1, zA.y, dA.y, cA.y)
            SOURCE(2, zA.z, dA.z, cA.z)
            SOURCE(3, zA.w, dA.w, cA.w)
            SOURCE(4, zB.x, dB.x, cB.x)
            SOURCE(5, zB.y, dB.y, cB.y)
            SOURCE(6, zB.z, dB.z, cB.z)
            zB.w = d;
            // 112 z0..z6, d; 120 dot0..6; 127 cos0..6; 134 rays; 155.. zero.
            STORE16(xs, lane, 7u, zA, zB, dA, vec4(dB.xyz, cA.x));
            STORE16(xs, lane, 8u, vec4(cA.yzw, cB.x), vec4(cB.yz, ak0.xy), vec4(ak0.z, ak1), vec4(ak2, ak3.x));
            STORE16(xs, lane, 9u, vec4(ak3.yz, ak4.xy), vec4(ak4.z, ak5), vec4(ak6, 0.0), vec4(0.0));
        }
        barrier();

        // ---- Phase B1: layer 1 for the 8 rows; invocation = outputs 16·lane + 0..15.
        vec4 bv0 = base[pix * 32u + lane * 4u];
        vec4 bv1 = base[pix * 32u + lane * 4u + 1u];
        vec4 bv2 = base[pix * 32u + lane * 4u + 2u];
        vec4 bv3 = base[pix * 32u + lane * 4u + 3u];
        for (uint r = 0u; r < 8u; r++) {
            vec4 acc0 = bv0, acc1 = bv1, acc2 = bv2, acc3 = bv3;
#define MAC1(q, i) acc0 += e[i] * w1_##q##_##i##_0; acc1 += e[i] * w1_##q##_##i##_1; \
                   acc2 += e[i] * w1_##q##_##i##_2; acc3 += e[i] * w1_##q##_##i##_3;
#define HEX1(u, q0, q1) { vec4 ea, eb, ec, ed; LOAD16(xs, r, u, ea, eb, ec, ed); \
                  float e[8] = float[8](ea.x, ea.y, ea.z, ea.w, eb.x, eb.y, eb.z, eb.w); I8(MAC1, q0) \
                  e = float[8](ec.x, ec.y, ec.z, ec.w, ed.x, ed.y, ed.z, ed.w); I8(MAC1, q1) }
            HEX1(0u, 0, 1) HEX1(1u, 2, 3) HEX1(2u, 4, 5) HEX1(3u, 6, 7) HEX1(4u, 8, 9)
            HEX1(5u, 10, 11) HEX1(6u, 12, 13) HEX1(7u, 14, 15) HEX1(8u, 16, 17) HEX1(9u, 18, 19)
            acc0 = leaky4(acc0);
            acc1 = leaky4(acc1);
            acc2 = leaky4(acc2);
            acc3 = leaky4(acc3);
            STORE16(hs, r, lane, acc0, acc1, acc2, acc3);
        }
        barrier();

        // ---- Phase B2: layer 2 and this lane's share of layer 3.
        for (uint r = 0u; r < 8u; r++) {
            vec4 acc0 = b2_0, acc1 = b2_1, acc2 = b2_2, acc3 = b2_3;
#define MAC2(q, i) acc0 += e[i] * w2_##q##_##i##_0; acc1 += e[i] * w2_##q##_##i##_1; \
                   acc2 += e[i] * w2_##q##_##i##_2; acc3 += e[i] * w2_##q##_##i##_3;
#define HEX2(u, q0, q1) { vec4 ea, eb, ec, ed; LOAD16(hs, r, u, ea, eb, ec, ed); \
                  float e[8] = float[8](ea.x, ea.y, ea.z, ea.w, eb.x, eb.y, eb.z, eb.w); I8(MAC2, q0) \
                  e = float[8](ec.x, ec.y, ec.z, ec.w, ed.x, ed.y, ed.z, ed.w); I8(MAC2, q1) }
            HEX2(0u, 0, 1) HEX2(1u, 2, 3) HEX2(2u, 4, 5) HEX2(3u, 6, 7)
            HEX2(4u, 8, 9) HEX2(5u, 10, 11) HEX2(6u, 12, 13) HEX2(7u, 14, 15)
            acc0 = leaky4(acc0);
            acc1 = leaky4(acc1);
            acc2 = leaky4(acc2);
            acc3 = leaky4(acc3);
            vec4 p0 = acc0.x * w3_0_0 + acc0.y * w3_1_0 + acc0.z * w3_2_0 + acc0.w * w3_3_0
                    + acc1.x * w3_4_0 + acc1.y * w3_5_0 + acc1.z * w3_6_0 + acc1.w * w3_7_0
                    + acc2.x * w3_8_0 + acc2.y * w3_9_0 + acc2.z * w3_10_0 + acc2.w * w3_11_0
                    + acc3.x * w3_12_0 + acc3.y * w3_13_0 + acc3.z * w3_14_0 + acc3.w * w3_15_0;
            vec4 p1 = acc0.x * w3_0_1 + acc0.y * w3_1_1 + acc0.z * w3_2_1 + acc0.w * w3_3_1
                   + acc1.x * w3_4_1 + acc1.y * w3_5_1 + acc1.z * w3_6_1 + acc1.w * w3_7_1
                   + acc2.x * w3_8_1 + acc2.y * w3_9_1 + acc2.z * w3_10_1 + acc2.w * w3_11_1
                    + acc3.x * w3_12_1 + acc3.y * w3_13_1 + acc3.z * w3_14_1 + acc3.w * w3_15_1;
            ps[r][lane][0] = p0;
            ps[r][lane][1] = p1;
        }
        barrier();

        // ---- Phase C: invocation = plane again; sum the 8 partials and write.
        {
            vec4 s0 = b3_0 + ps[lane][0][0] + ps[lane][1][0] + ps[lane][2][0] + ps[lane][3][0]
                           + ps[lane][4][0] + ps[lane][5][0] + ps[lane][6][0] + ps[lane][7][0];
            vec4 s1 = b3_1 + ps[lane][0][1] + ps[lane][1][1] + ps[lane][2][1] + ps[lane][3][1]
                           + ps[lane][4][1] + ps[lane][5][1] + ps[lane][6][1] + ps[lane][7][1];
            if (invalid) {
                s0 = vec4(0.0);
                s1 = vec4(0.0);
            }
            uint at = (plane0 + lane) * hw + pix;
            uint cs = pc.depth * hw;
            cv[at] = STORE_T(s0.x);
            if (pc.channels > 1u) cv[at + cs] = STORE_T(s0.y);
            if (pc.channels > 2u) cv[at + 2u * cs] = STORE_T(s0.z);
            if (pc.channels > 3u) cv[at + 3u * cs] = STORE_T(s0.w);
            if (pc.channels > 4u) cv[at + 4u * cs] = STORE_T(s1.x);
            if (pc.channels > 5u) cv[at + 5u * cs] = STORE_T(s1.y);
            if (pc.channels > 6u) cv[at + 6u * cs] = STORE_T(s1.z);
            if (pc.channels > 7u) cv[at + 7u * cs] = STORE_T(s1.w);
        }
    }
}
