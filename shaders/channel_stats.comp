#version 450
// InstanceNorm statistics: for each channel c of [C, H, W], writes
// scale = 1/sqrt(var + eps) and shift = -mean * scale (biased variance) as
// out[c] and out[C + c], so the normalisation fuses into the consumer's
// prologue (or channel_affine). Two passes over the channel (mean, then
// centred variance) for accuracy; one workgroup per channel.
#include "common.glsl"
#include "wg.glsl"
layout(std430, binding = 0) readonly buffer X { STORE_T x[]; };
layout(std430, binding = 1) writeonly buffer O { float o[]; };
layout(push_constant) uniform Push { uint c; uint hw; float eps; uint _pad; } p;

shared float red[WG_MAX];

float block_sum(float v) {
    uint lid = gl_LocalInvocationID.x;
    red[lid] = v;
    barrier();
    for (uint s = wg_size() / 2u; s > 0u; s >>= 1) {
        if (lid < s) red[lid] += red[lid + s];
        barrier();
    }
    float r = red[0];
    barrier();
    return r;
}

void main() {
    uint c = gl_WorkGroupID.x;
    uint lid = gl_LocalInvocationID.x;
    uint base = c * p.hw;
    uint wg = wg_size();
    float s = 0.0;
    for (uint i = lid; i < p.hw; i += wg) s += float(x[base + i]);
    float mean = block_sum(s) / float(p.hw);
    float q = 0.0;
    for (uint i = lid; i < p.hw; i += wg) {
        float d = float(x[base + i]) - mean;
        q += d * d;
    }
    float var = block_sum(q) / float(p.hw);
    if (lid == 0u) {
        float scale = inversesqrt(var + p.eps);
        o[c] = scale;
        o[p.c + c] = -mean * scale;
    }
}
