#version 450
// Submanifold 3x3x3 kernel map at tensor stride ts: nbr[j * 27 + k] = row of
// coords[j] + ts * (dx, dy, dz), k = 9 (dz + 1) + 3 (dy + 1) + (dx + 1)
// (torchsparse's order, x fastest), or SP_NONE. One thread per (j, k).
// -DSEGMENTED: nbr may be column-blocked (shaders/seg.glsl; row stride
// nbr_stride).
#include "sparse_common.glsl"
#include "seg.glsl"
layout(local_size_x = 64) in;
layout(std430, binding = 0) readonly buffer C { uint count[]; };
layout(std430, binding = 1) readonly buffer P { ivec4 coords[]; };
layout(std430, binding = 2) readonly buffer T { uint table[]; };
SEG_BUFFER(writeonly, uint, nbr, 3)
SEG_STORER(uint, uint, nbr)
layout(push_constant) uniform Push {
    uint count_index;
    uint ts;
    uint dims_x;
    uint dims_y;
    uint dims_z;
    uint mask;
    uint nbr_stride;
} p;
#include "sparse_hash.glsl"

void main() {
    uint t = SP_WG * 64u + gl_LocalInvocationID.x;
    uint n = count[p.count_index];
    if (t >= n * 27u) {
        return;
    }
    uint j = t / 27u;
    uint k = t - j * 27u;
    uint r = j;
    if (k != 13u) {
        ivec3 d = ivec3(int(k % 3u) - 1, int((k / 3u) % 3u) - 1, int(k / 9u) - 1);
        ivec3 q = coords[j].xyz + int(p.ts) * d;
        uvec3 dims = uvec3(p.dims_x, p.dims_y, p.dims_z);
        r = sp_inside(q, dims) ? sp_lookup(sp_key(q, dims), p.mask) : SP_NONE;
    }
    nbr_st(seg_block(k, p.nbr_stride), seg_index(j, k, p.nbr_stride), r);
}
