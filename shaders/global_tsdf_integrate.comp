#version 450
// Global TSDF, pass 2 of an integration, one pass per pool page: folds
// voxel i < n of a fragment (global voxel = coords row i + offset, value
// vals[i]) whose block lies in this page (blocks [lo, lo + cap)) into it
// with weight w: W' = W + w, T' = T + w (t - T) / W'. The fragment's voxels
// are distinct (the host checks), so no two invocations share an element.
#include "global_tsdf_common.glsl"
#include "wg.glsl"
layout(std430, binding = 0) readonly buffer C { int coords[]; };
layout(std430, binding = 1) readonly buffer V { float vals[]; };
layout(std430, binding = 2) readonly buffer T { uint table[]; };
layout(std430, binding = 3) buffer B { vec2 pool[]; };
layout(std430, binding = 4) buffer S { uint status[]; };
layout(push_constant) uniform Push {
    int ox;
    int oy;
    int oz;
    uint n;
    uint mask;
    uint lo;
    uint cap;
    float weight;
} p;
#include "sparse_hash.glsl"

void main() {
    uint i = WG_LINEAR * wg_size() + gl_LocalInvocationID.x;
    if (i >= p.n) {
        return;
    }
    ivec3 g = GT_COORD(coords, i, ivec3(p.ox, p.oy, p.oz));
    ivec3 b = g >> 3;
    if (!gt_in_range(b)) {
        return;
    }
    uint block = sp_lookup(gt_key(b), p.mask);
    if (block < p.lo || block - p.lo >= p.cap) {
        return;
    }
    uint s = (block - p.lo) * GT_VOXELS + gt_local(g);
    vec2 tw = pool[s];
    if (tw.y <= 0.0) {
        atomicAdd(status[GT_ST_VOXELS], 1u);
    }
    float w = tw.y + p.weight;
    pool[s] = vec2(tw.x + p.weight * (vals[i] - tw.x) / w, w);
}
