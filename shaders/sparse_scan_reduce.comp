#version 450
// Order-preserving exclusive prefix sum, pass 1 of 2: block b (1024 items)
// writes the sum of its items to sums[b]. n = count[count_index] (clamped to
// cap) when count_index != SP_NONE, else n_fixed. POPCOUNT sums the set bits
// of each item (occupancy bitmaps) instead of the items.
#include "sparse_common.glsl"
layout(local_size_x = 256) in;
layout(constant_id = 0) const bool POPCOUNT = false;
layout(std430, binding = 0) readonly buffer C { uint count[]; };
layout(std430, binding = 1) readonly buffer D { uint data[]; };
layout(std430, binding = 2) writeonly buffer S { uint sums[]; };
layout(push_constant) uniform Push {
    uint n_fixed;
    uint count_index;
    uint cap;
} p;

shared uint red[256];

uint item(uint i, uint n) {
    if (i >= n) {
        return 0u;
    }
    uint v = data[i];
    return POPCOUNT ? uint(bitCount(v)) : v;
}

void main() {
    uint n = p.count_index == SP_NONE ? p.n_fixed : min(count[p.count_index], p.cap);
    uint b = SP_WG;
    uint lid = gl_LocalInvocationID.x;
    uint base = b * 1024u + 4u * lid;
    red[lid] = item(base, n) + item(base + 1u, n) + item(base + 2u, n) + item(base + 3u, n);
    barrier();
    for (uint s = 128u; s > 0u; s >>= 1) {
        if (lid < s) {
            red[lid] += red[lid + s];
        }
        barrier();
    }
    if (lid == 0u && b * 1024u < max(n, 1u)) {
        sums[b] = red[0];
    }
}
