#version 450
// Cost-volume prologue: the per-pixel part of the MLP's first layer,
// base[n][o] = Σ_j pix_in[n][j]·Wb[j][o] over the 48 per-pixel inputs of
// cv_pack.comp (f0, a0, 1, pose distances); row "1" holds b1 plus the mask
// rows (the mask channels are identically 1, docs/design.md §2).
//
// Invocation l = outputs 16l..16l+15 (weights in registers, as cv_mlp.comp);
// one workgroup loops over `pixels_per_group` pixels.
#include "common.glsl"
#include "cv_common.glsl"

layout(local_size_x = 8) in;

layout(std430, binding = 0) readonly buffer PixIn { vec4 pix_in[]; }; // [h·w][12]
layout(std430, binding = 1) readonly buffer Wts { vec4 wts[]; };      // per lane [48][16] f32
layout(std430, binding = 2) writeonly buffer Base { vec4 base[]; };   // [h·w][32]
layout(push_constant) uniform Push {
    uint hw;
    uint pixels_per_group;
} pc;

#define Q6(M) M(0) M(1) M(2) M(3) M(4) M(5)
#define I8(M, q) M(q, 0) M(q, 1) M(q, 2) M(q, 3) M(q, 4) M(q, 5) M(q, 6) M(q, 7)

void main() {
    uint lane = gl_LocalInvocationID.x;
    uint lb = lane * (CV_PIX_IN * 4u);
#define LOADW(q, i) vec4 w_##q##_##i##_0 = wts[lb + (8u * q + i) * 4u], w_##q##_##i##_1 = wts[lb + (8u * q + i) * 4u + 1u], \
                         w_##q##_##i##_2 = wts[lb + (8u * q + i) * 4u + 2u], w_##q##_##i##_3 = wts[lb + (8u * q + i) * 4u + 3u];
#define LOADWQ(q) I8(LOADW, q)
    Q6(LOADWQ)
    for (uint t = 0u; t < pc.pixels_per_group; t++) {
        uint n = gl_WorkGroupID.x * pc.pixels_per_group + t;
        if (n >= pc.hw) {
            break;
        }
        vec4 acc0 = vec4(0.0), acc1 = vec4(0.0), acc2 = vec4(0.0), acc3 = vec4(0.0);
#define MAC(q, i) acc0 += e[i] * w_##q##_##i##_0; acc1 += e[i] * w_##q##_##i##_1; \
                  acc2 += e[i] * w_##q##_##i##_2; acc3 += e[i] * w_##q##_##i##_3;
#define OCT(q) { vec4 ea = pix_in[n * 12u + 2u * q], eb = pix_in[n * 12u + 2u * q + 1u]; \
                 float e[8] = float[8](ea.x, ea.y, ea.z, ea.w, eb.x, eb.y, eb.z, eb.w); I8(MAC, q) }
        Q6(OCT)
        uint o = n * 32u + lane * 4u;
        base[o] = acc0;
        base[o + 1u] = acc1;
        base[o + 2u] = acc2;
        base[o + 3u] = acc3;
    }
}
