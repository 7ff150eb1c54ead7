#version 450
// Order-preserving exclusive prefix sum, pass 2 of 2: block b adds the sums
// of blocks 0..b-1 (read from pass 1) to the scan of its own 1024 items
// (a contiguous run of 1024 / wg_size() per invocation) and
// writes out[i] for i < n; the last block writes the total to
// totals[total_index]. Same n and POPCOUNT rules as pass 1.
#include "sparse_common.glsl"
#include "wg.glsl"
#include "scan.glsl"
layout(constant_id = 0) const bool POPCOUNT = false;
layout(std430, binding = 0) readonly buffer C { uint count[]; };
layout(std430, binding = 1) readonly buffer D { uint data[]; };
layout(std430, binding = 2) readonly buffer S { uint sums[]; };
layout(std430, binding = 3) writeonly buffer O { uint outv[]; };
layout(std430, binding = 4) writeonly buffer T { uint totals[]; };
layout(push_constant) uniform Push {
    uint n_fixed;
    uint count_index;
    uint cap;
    uint total_index;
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
    uint blocks = max(1u, (n + 1023u) / 1024u);
    uint b = SP_WG;
    if (b >= blocks) {
        return; // the whole workgroup leaves: barriers stay in uniform control flow
    }
    uint lid = gl_LocalInvocationID.x;
    uint wg = wg_size();
    uint per = 1024u / wg;

    uint pre = 0u;
    for (uint q = lid; q < b; q += wg) {
        pre += sums[q];
    }
    uint block_base = red_sum(pre);

    uint i0 = b * 1024u + per * lid;
    uint v[1024 / WG_MIN];
    uint mine = 0u;
    for (uint k = 0u; k < per; k++) {
        v[k] = item(i0 + k, n);
        mine += v[k];
    }
    uint e = block_base + red_inclusive(mine) - mine;
    for (uint k = 0u; k < per; k++) {
        if (i0 + k < n) { outv[i0 + k] = e; }
        e += v[k];
    }
    if (b == blocks - 1u && lid == wg - 1u) {
        totals[p.total_index] = e;
    }
}
