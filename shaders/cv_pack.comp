#version 450
// Cost-volume prologue, invocation = pixel: packs the matching features of
// the keyframe and its 7 sources (channel-first [F, h, w] slices of the
// scene's feature buffer, chosen by the params' frame indices) into the
// pixel-major layout the warp reads ([8][h·w][16], one or two packed
// vectors per pixel), and writes the per-pixel inputs of cv_base.comp:
// [f0 (16), a0 (3), 1, rho (7), rho_R (7), rho_t (7), 0 (7)].
#include "common.glsl"
#include "cv_common.glsl"

layout(local_size_x = 64) in;

layout(std430, binding = 0) readonly buffer Params { CvParams prm; };
layout(std430, binding = 1) readonly buffer Src { STORE_T src[]; };   // [frames][16][h·w]
layout(std430, binding = 2) writeonly buffer Feat { PK_T feat[]; };   // [8][h·w][16 / PK_N]
layout(std430, binding = 3) writeonly buffer PixIn { vec4 pix_in[]; }; // [h·w][48 / 4]
layout(push_constant) uniform Push {
    uint h;
    uint w;
} pc;

void main() {
    uint hw = pc.h * pc.w;
    uint frames[CV_SLOTS] = uint[CV_SLOTS](prm.frames[0].x, prm.frames[0].y, prm.frames[0].z, prm.frames[0].w,
                                           prm.frames[1].x, prm.frames[1].y, prm.frames[1].z, prm.frames[1].w);
    vec3 kinv0 = prm.kinv[0].xyz, kinv1 = prm.kinv[1].xyz, kinv2 = prm.kinv[2].xyz;
    vec4 pose[6] = vec4[6](prm.pose[0], prm.pose[1], prm.pose[2], prm.pose[3], prm.pose[4], prm.pose[5]);
    uint n = gl_GlobalInvocationID.x;
    if (n >= hw) {
        return;
    }
    float f0[CV_F];
    [[unroll]] for (uint s = 0u; s < CV_SLOTS; s++) {
        float f[CV_F];
        uint b = frames[s] * CV_F * hw + n;
        [[unroll]] for (uint c = 0u; c < CV_F; c++) f[c] = float(src[b + c * hw]);
        [[unroll]] for (uint q = 0u; q < CV_F / PK_N; q++) feat[(s * hw + n) * (CV_F / PK_N) + q] = PK_PACK(f, q * PK_N);
        if (s == 0u) {
            f0 = f;
        }
    }
    uint px = n % pc.w;
    uint py = n / pc.w;
    vec3 uv1 = vec3(float(px) + 0.5, float(py) + 0.5, 1.0);
    vec3 ray = vec3(dot(kinv0, uv1), dot(kinv1, uv1), dot(kinv2, uv1));
    vec3 a0 = ray / max(length(ray), 1e-12);
    // pose[] holds rho[0..7), rho_R[7..14), rho_t[14..21) as 24 floats;
    // pix_in 20..40 takes them in the same order.
    uint o = n * 12u;
    pix_in[o + 0u] = vec4(f0[0], f0[1], f0[2], f0[3]);
    pix_in[o + 1u] = vec4(f0[4], f0[5], f0[6], f0[7]);
    pix_in[o + 2u] = vec4(f0[8], f0[9], f0[10], f0[11]);
    pix_in[o + 3u] = vec4(f0[12], f0[13], f0[14], f0[15]);
    pix_in[o + 4u] = vec4(a0, 1.0);
    pix_in[o + 5u] = pose[0];
    pix_in[o + 6u] = pose[1];
    pix_in[o + 7u] = pose[2];
    pix_in[o + 8u] = pose[3];
    pix_in[o + 9u] = pose[4];
    pix_in[o + 10u] = vec4(pose[5].x, 0.0, 0.0, 0.0);
    pix_in[o + 11u] = vec4(0.0);
}
