#version 450
// Global TSDF: the observed voxels (W > 0) of the listed blocks (entries
// [list_lo, list_lo + n_list), all in the pool page whose first block is
// page_lo) that fall in the box [lo, lo + dims), as rows of an i32 [cap, 3] coordinate buffer
// relative to lo and their T in storage precision, in any order; their
// number goes to count[0] (zeroed by the host), rows past cap are dropped
// (the host sizes cap from the list). One invocation per (block, voxel).
#include "common.glsl"
#include "global_tsdf_common.glsl"
#include "wg.glsl"
layout(std430, binding = 0) readonly buffer L { uint list[]; };
layout(std430, binding = 1) readonly buffer K { uint keys[]; };
layout(std430, binding = 2) readonly buffer B { vec2 pool[]; };
layout(std430, binding = 3) buffer N { uint count[]; };
layout(std430, binding = 4) writeonly buffer C { int coords[]; };
layout(std430, binding = 5) writeonly buffer V { STORE_T vals[]; };
layout(push_constant) uniform Push {
    int lox;
    int loy;
    int loz;
    uint dx;
    uint dy;
    uint dz;
    uint n_list;
    uint cap;
    uint page_lo;
    uint list_lo;
} p;

void main() {
    uint t = WG_LINEAR * wg_size() + gl_LocalInvocationID.x;
    uint j = t / GT_VOXELS;
    if (j >= p.n_list) {
        return;
    }
    uint v = t % GT_VOXELS;
    uint block = list[p.list_lo + j];
    vec2 tw = pool[(block - p.page_lo) * GT_VOXELS + v];
    if (tw.y <= 0.0) {
        return;
    }
    ivec3 r = gt_block_of_key(keys[block]) * 8 + gt_local_coord(v) - ivec3(p.lox, p.loy, p.loz);
    if (!sp_inside(r, uvec3(p.dx, p.dy, p.dz))) {
        return;
    }
    uint row = atomicAdd(count[0], 1u);
    if (row < p.cap) {
        coords[3u * row] = r.x;
        coords[3u * row + 1u] = r.y;
        coords[3u * row + 2u] = r.z;
        vals[row] = STORE_T(tw.x);
    }
}
