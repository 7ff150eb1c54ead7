// Shared definitions of the marching-cubes shaders (engine/src/mesh/).
//
// Grid points are numbered lin = (x * ny + y) * nz + z (x slowest, as the
// dense volume T[x, y, z] in C order). Corner c of a cell sits at offset
// (c & 1, (c >> 1) & 1, (c >> 2) & 1); edge e runs along axis a = e >> 2 and
// k = e & 3 gives the offsets on the two other axes (see mesh/tables.rs).
//
// The per-point code word written by mc_classify:
//   bits  0..3   vertex edges owned by the point (axis x, y, z)
//   bits  3..11  cell case (bit c = corner c inside, T < 0), 0 if not processed
//   bits 11..16  number of emitted triangles of the cell
//   bits 16..24  finite mask of the cell's 8 corners
#include "common.glsl"

#define MC_WORDS_PER_CASE 8u

// Not NaN (compared on the bits, immune to fast-math folding of isnan).
bool mc_finite(float v) {
    return (floatBitsToUint(v) & 0x7fffffffu) <= 0x7f800000u;
}

// Corner inside the surface: -T > 0 (NaN is outside).
bool mc_inside(float t) {
    return -t > 0.0;
}

uint mc_other0(uint a) { return a == 0u ? 1u : 0u; }
uint mc_other1(uint a) { return a == 2u ? 1u : 2u; }

// Low corner of edge e.
uint mc_edge_lo(uint e) {
    uint a = e >> 2;
    uint k = e & 3u;
    return ((k & 1u) << mc_other0(a)) | (((k >> 1) & 1u) << mc_other1(a));
}

// Linear workgroup index of a 2D grid of workgroups.
uint mc_group() {
    return gl_WorkGroupID.y * gl_NumWorkGroups.x + gl_WorkGroupID.x;
}

uint mc_active(uint code) {
    return ((code & 7u) != 0u || ((code >> 11) & 31u) != 0u) ? 1u : 0u;
}
uint mc_nverts(uint code) { return uint(bitCount(code & 7u)); }
uint mc_ntris(uint code) { return (code >> 11) & 31u; }
