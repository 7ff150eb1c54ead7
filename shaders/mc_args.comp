#version 450
// Indirect dispatch arguments for a grid-stride loop over min(count, cap)
// items: {clamp(ceil(n / per_group), 1, 65535), 1, 1}.
#include "mc_common.glsl"
layout(local_size_x = 1) in;
layout(std430, binding = 0) readonly buffer C { uint count[]; };
layout(std430, binding = 1) writeonly buffer A { uint args[]; };
layout(push_constant) uniform Push {
    uint per_group;
    uint count_index;
    uint cap;
} p;

void main() {
    uint n = min(count[p.count_index], p.cap);
    args[0] = clamp(DIV_UP(n, p.per_group), 1u, 65535u);
    args[1] = 1u;
    args[2] = 1u;
}
