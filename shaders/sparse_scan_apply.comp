#version 450
// Order-preserving exclusive prefix sum, pass 2 of 2: block b adds the sums
// of blocks 0..b-1 (read from pass 1) to the scan of its own 1024 items and
// writes out[i] for i < n; the last block writes the total to
// totals[total_index]. Same n and POPCOUNT rules as pass 1.
#include "sparse_common.glsl"
layout(local_size_x = 256) in;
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

shared uint red[256];
shared uint scan[256];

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

    uint pre = 0u;
    for (uint q = lid; q < b; q += 256u) {
        pre += sums[q];
    }
    red[lid] = pre;
    barrier();
    for (uint s = 128u; s > 0u; s >>= 1) {
        if (lid < s) {
            red[lid] += red[lid + s];
        }
        barrier();
    }
    uint block_base = red[0];

    uint i0 = b * 1024u + 4u * lid;
    uint v0 = item(i0, n);
    uint v1 = item(i0 + 1u, n);
    uint v2 = item(i0 + 2u, n);
    uint v3 = item(i0 + 3u, n);
    uint mine = v0 + v1 + v2 + v3;
    scan[lid] = mine;
    barrier();
    for (uint off = 1u; off < 256u; off <<= 1) {
        uint t = lid >= off ? scan[lid - off] : 0u;
        barrier();
        scan[lid] += t;
        barrier();
    }
    uint e = block_base + scan[lid] - mine;
    if (i0 < n) { outv[i0] = e; }
    e += v0;
    if (i0 + 1u < n) { outv[i0 + 1u] = e; }
    e += v1;
    if (i0 + 2u < n) { outv[i0 + 2u] = e; }
    e += v2;
    if (i0 + 3u < n) { outv[i0 + 3u] = e; }
    e += v3;
    if (b == blocks - 1u && lid == 255u) {
        totals[p.total_index] = e;
    }
}
