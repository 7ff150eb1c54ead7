#version 450
// Survivor flags for pruning: flags[i] = 1 if logit[i] > 0 (or, teacher-forced,
// if mask[i] != 0), else 0, for i < n.
#include "common.glsl"
#include "sparse_common.glsl"
layout(local_size_x = 64) in;
layout(std430, binding = 0) readonly buffer C { uint count[]; };
layout(std430, binding = 1) readonly buffer L { STORE_T logits[]; };
layout(std430, binding = 2) readonly buffer M { uint mask[]; };
layout(std430, binding = 3) writeonly buffer F { uint flags[]; };
layout(push_constant) uniform Push {
    uint count_index;
    uint l_stride;
    uint l_col;
    uint use_mask;
} p;

void main() {
    uint i = SP_WG * 64u + gl_LocalInvocationID.x;
    if (i >= count[p.count_index]) {
        return;
    }
    bool keep = p.use_mask != 0u ? mask[i] != 0u : float(logits[i * p.l_stride + p.l_col]) > 0.0;
    flags[i] = keep ? 1u : 0u;
}
