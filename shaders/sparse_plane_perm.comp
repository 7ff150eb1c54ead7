#version 450
// Plane orders of a k3 kernel map (engine/src/sparse/planes.rs). For z plane
// P of the 27 offsets (offsets 9P .. 9P + 8) and each window of WINDOW rows,
// the window's rows sorted by their 9-bit mask of present offsets (bit i:
// offset 9P + i has a source), by a counting sort in shared memory:
// perm[3 t + P] = the row at position t. One workgroup per (window, plane).
// Rows with equal masks come in the order the shared atomics give; a conv's
// result does not depend on it (each row's sum is its own, and a tile only
// skips offsets none of its rows has).
#include "common.glsl"
#include "sparse_common.glsl"
layout(local_size_x = 128) in;
// Rows per window (KernelPolicy::plane_window; a placeholder here, the
// host always specializes it).
layout(constant_id = 0) const uint WINDOW_SPEC = 1u;
layout(std430, binding = 0) readonly buffer C { uint count[]; };
layout(std430, binding = 1) readonly buffer M { uint nbr[]; };
layout(std430, binding = 2) writeonly buffer Perm { uint perm[]; };
layout(push_constant) uniform Push {
    uint count_index;
    uint cap;
    uint map_stride;
} p;

#define MASKS 512u
#define LANES 128u
shared uint bins[MASKS];

uint mask_of(uint j, uint plane) {
    uint b = j * p.map_stride + 9u * plane;
    uint m = 0u;
    for (uint i = 0u; i < 9u; ++i) {
        if (nbr[b + i] != SP_NONE) {
            m |= 1u << i;
        }
    }
    return m;
}

void main() {
    uint window = WINDOW_SPEC;
    uint n = min(count[p.count_index], p.cap);
    uint plane = SP_WG % 3u;
    uint base = (SP_WG / 3u) * window;
    if (base >= n) {
        return; // uniform: the whole workgroup leaves before any barrier
    }
    uint end = min(n, base + window);
    uint lid = gl_LocalInvocationID.x;
    for (uint i = lid; i < MASKS; i += LANES) {
        bins[i] = 0u;
    }
    barrier();
    for (uint j = base + lid; j < end; j += LANES) {
        atomicAdd(bins[mask_of(j, plane)], 1u);
    }
    barrier();
    // Exclusive prefix sum of the 512 bins (one lane: 512 adds).
    if (lid == 0u) {
        uint s = 0u;
        for (uint i = 0u; i < MASKS; ++i) {
            uint c = bins[i];
            bins[i] = s;
            s += c;
        }
    }
    barrier();
    for (uint j = base + lid; j < end; j += LANES) {
        uint at = atomicAdd(bins[mask_of(j, plane)], 1u);
        perm[3u * (base + at) + plane] = j;
    }
}
