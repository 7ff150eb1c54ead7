// Shared definitions of the sparse 3D engine (engine/src/sparse).
//
// Coordinates are ivec4 (x, y, z, batch) with batch 0, at stride 1 inside
// the caller's grid [0, dims). Hash keys are the stride-1 linear index
// (x * dims.y + y) * dims.z + z (x-major, z fastest), so one u32 per key; the
// host checks that dims.x * dims.y * dims.z < 2^32 - 1 (SP_EMPTY is free).
//
// Dispatches may be two-dimensional (indirect arguments split counts above
// 65535 workgroups into x * y); SP_WG is the linear workgroup index.
#include "dispatch.glsl"

#define SP_NONE 0xFFFFFFFFu
#define SP_EMPTY 0xFFFFFFFFu
#define SP_WG WG_LINEAR

bool sp_inside(ivec3 c, uvec3 dims) {
    return all(greaterThanEqual(c, ivec3(0))) && all(lessThan(uvec3(c), dims));
}

uint sp_key(ivec3 c, uvec3 dims) {
    return (uint(c.x) * dims.y + uint(c.y)) * dims.z + uint(c.z);
}

// murmur3 finaliser: spreads consecutive linear indices over the table.
uint sp_hash(uint k) {
    k ^= k >> 16;
    k *= 0x85ebca6bu;
    k ^= k >> 13;
    k *= 0xc2b2ae35u;
    k ^= k >> 16;
    return k;
}
