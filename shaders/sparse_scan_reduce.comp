#version 450
// Order-preserving exclusive prefix sum, pass 1 of 2: block b (1024 items)
// writes the sum of its items to sums[b]. n = count[count_index] (clamped to
// cap) when count_index != SP_NONE, else n_fixed. POPCOUNT sums the set bits
// of each item (occupancy bitmaps) instead of the items.
#include "sparse_common.glsl"
#include "wg.glsl"
#include "scan.glsl"
layout(constant_id = 0) const bool POPCOUNT = false;
layout(std430, binding = 0) readonly buffer C { uint count[]; };
layout(std430, binding = 1) readonly buffer D { uint data[]; };
layout(std430, binding = 2) writeonly buffer S { uint sums[]; };
layout(push_constant) uniform Push {
    uint n_fixed;
    uint count_index;
    uint cap;
} p;

WG_SCAN(uint, 0u, red)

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
    // Each invocation sums a contiguous run of the block's 1024 items (4 at
    // 256 invocations, 8 at 128).
    uint wg = wg_size();
    uint per = 1024u / wg;
    uint base = b * 1024u + per * lid;
    uint sum = 0u;
    for (uint k = 0u; k < per; k++) {
        sum += item(base + k, n);
    }
    uint total = red_sum(sum);
    if (lid == 0u && b * 1024u < max(n, 1u)) {
        sums[b] = total;
    }
}
