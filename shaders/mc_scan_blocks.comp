#version 450
// Prefix sums, pass 2 of 3 (one workgroup): exclusive scan of the block
// sums into offs[], and the totals with the budget-overflow flags:
//   totals = {active points, vertices, triangles, flags}, flags bit 0 =
//   vertices > max_verts, bit 1 = triangles > max_faces, bit 2 = active
//   points > max_active. Emitters clamp to the budgets, so an overflow never
//   writes out of bounds; the host turns the flags into Error::Budget.
#include "mc_common.glsl"
#include "wg.glsl"
#include "scan.glsl"
layout(std430, binding = 0) readonly buffer B { uint blocks[]; };
layout(std430, binding = 1) writeonly buffer O { uint offs[]; };
layout(std430, binding = 2) writeonly buffer T { uint totals[]; };
layout(push_constant) uniform Push {
    uint n_blocks;
    uint max_verts;
    uint max_faces;
    uint max_active;
} p;

WG_SCAN(uvec3, uvec3(0u), sc)

void main() {
    uint lid = gl_LocalInvocationID.x;
    uint wg = wg_size();
    uint per = DIV_UP(p.n_blocks, wg);
    uint b0 = min(lid * per, p.n_blocks);
    uint b1 = min(b0 + per, p.n_blocks);
    uvec3 mine = uvec3(0u);
    for (uint b = b0; b < b1; b++) {
        mine += uvec3(blocks[4u * b], blocks[4u * b + 1u], blocks[4u * b + 2u]);
    }
    uvec3 incl = sc_inclusive(mine);
    uvec3 e = incl - mine;
    for (uint b = b0; b < b1; b++) {
        offs[4u * b] = e.x;
        offs[4u * b + 1u] = e.y;
        offs[4u * b + 2u] = e.z;
        offs[4u * b + 3u] = 0u;
        e += uvec3(blocks[4u * b], blocks[4u * b + 1u], blocks[4u * b + 2u]);
    }
    if (lid == wg - 1u) {
        uvec3 tot = incl; // the last invocation's inclusive sum: the total
        uint flags = 0u;
        if (tot.y > p.max_verts) { flags |= 1u; }
        if (tot.z > p.max_faces) { flags |= 2u; }
        if (tot.x > p.max_active) { flags |= 4u; }
        totals[0] = tot.x;
        totals[1] = tot.y;
        totals[2] = tot.z;
        totals[3] = flags;
    }
}
