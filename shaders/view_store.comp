#version 450
// Copies one view (n4 vec4s) into view slot v = slot[0] of a view store
// (engine/src/vk/buffer.rs, Tensor::views): block v / per_block, at view
// v % per_block inside it. Built SEGMENTED only: an ordinary store is bound
// four times with per_block >= V. Host wrapper and CPU twin:
// engine/src/ops/view_store.rs.
#include "common.glsl"
layout(local_size_x = 64) in;
layout(std430, binding = 0) readonly buffer Slot { uint slot[]; };
layout(std430, binding = 1) readonly buffer Src { STORE_T4 src[]; };
#include "seg.glsl"
SEG_BUFFER(writeonly, STORE_T4, dst, 2)
SEG_STORER(STORE_T4, vec4, dst)
layout(push_constant) uniform Push { uint n4; uint per_block; } p;

void main() {
    uint v = slot[0];
    uint b = v / p.per_block;
    uint base = (v - b * p.per_block) * p.n4;
    uint stride = gl_NumWorkGroups.x * 64u;
    for (uint i = gl_GlobalInvocationID.x; i < p.n4; i += stride) {
        dst_st(b, base + i, vec4(src[i]));
    }
}
