#version 450
// Fusion planning, pass 1 of 3 (see engine/src/fusion/mod.rs): per voxel
// the number of views that see it (docs/design.md §5.3), per 256-voxel block the
// sums of rows (visible pairs) and of voxels with at least one row (each
// invocation takes 256 / wg_size() voxels of the block, strided). A voxel
// no view sees gets its fused feature right here: pooling gives 0, and the
// level LayerNorm of 0 is its bias beta (§5.9).
#include "common.glsl"

#include "wg.glsl"
#include "scan.glsl"
#include "dispatch.glsl"

layout(std430, binding = 0) readonly buffer Count { uint count[]; };
layout(std430, binding = 1) readonly buffer Coords { int coords[]; };
layout(std430, binding = 2) readonly buffer Params { uint params[]; };
layout(std430, binding = 3) readonly buffer Bias { float bias[]; };
layout(std430, binding = 4) writeonly buffer Cnt { uint cnt[]; };
layout(std430, binding = 5) writeonly buffer Blocks { uint blocks[]; }; // [2 * NB]: rows, voxels
// -DSEGMENTED: the UNet input may be column-blocked (shaders/seg.glsl).
#include "seg.glsl"
SEG_BUFFER(writeonly, STORE_T, dst, 6)
SEG_STORER(STORE_T, float, dst)

layout(push_constant) uniform Push {
    uint count_index;
    uint coord_stride;
    uint cap;
    uint h;
    uint w;
    uint depth;
    uint cvc;
    uint max_views;
    uint cha;
    uint beta;       // float index of the LayerNorm beta in Bias
    uint dst_stride;
    uint dst_col;
    uint nb;         // block count of the capacity (offset of the voxel sums)
    float ln_near;   // log-depth normalisation (fusion_common.glsl)
    float ln_range;
} p;

#include "fusion_common.glsl"

// Per invocation (rows, voxels with rows).
WG_SCAN(uvec2, uvec2(0u), red)

// Counts voxel i's views and writes the unseen voxel's feature; returns the count.
uint count_voxel(uint i, uint n) {
    uint seen = 0u;
    if (i < n) {
        ivec3 idx = ivec3(coords[i * p.coord_stride], coords[i * p.coord_stride + 1u],
                          coords[i * p.coord_stride + 2u]);
        vec3 pos = voxel_position(idx);
        uint views = min(params[FP_VIEWS], p.max_views);
        for (uint v = 0u; v < views; v++) {
            vec4 g;
            seen += project(pos, v, g) ? 1u : 0u;
        }
        cnt[i] = seen;
        if (seen == 0u) {
            for (uint c = 0u; c < p.cha; c++) {
                uint dc = p.dst_col + c;
                dst_st(seg_block(dc, p.dst_stride), seg_index(i, dc, p.dst_stride),
                       bias[p.beta + c]);
            }
        }
    }
    return seen;
}

void main() {
    uint l = gl_LocalInvocationID.x;
    uint wg = wg_size();
    uint n = min(count[p.count_index], p.cap);
    uint rows = 0u, vox = 0u;
    for (uint k = l; k < 256u; k += wg) {
        uint seen = count_voxel(WG_LINEAR * 256u + k, n);
        rows += seen;
        vox += seen > 0u ? 1u : 0u;
    }
    uvec2 t = red_sum(uvec2(rows, vox));
    if (l == 0u && WG_LINEAR < p.nb) {
        blocks[WG_LINEAR] = t.x;
        blocks[p.nb + WG_LINEAR] = t.y;
    }
}
