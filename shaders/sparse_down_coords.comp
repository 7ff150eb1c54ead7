#version 450
// Down-sampling, pass 3: one thread per bitmap word. Set bit l is the coarse
// voxel of rank prefix[word] + (set bits below it), so the output is
// deduplicated and sorted by (x, y, z) like torch.unique, without a sort.
// Writes its coordinate (cell * stride2) and inserts it in the coarse hash table.
#include "sparse_common.glsl"
layout(local_size_x = 64) in;
layout(std430, binding = 0) readonly buffer B { uint bitmap[]; };
layout(std430, binding = 1) readonly buffer X { uint prefix[]; };
layout(std430, binding = 2) writeonly buffer P { ivec4 coords2[]; };
layout(std430, binding = 3) buffer T { uint table[]; };
layout(std430, binding = 4) buffer S { uint status[]; };
layout(push_constant) uniform Push {
    uint n_words;
    uint cdx;
    uint cdy;
    uint cdz;
    uint stride2;
    uint cap;
    uint dims_x;
    uint dims_y;
    uint dims_z;
    uint mask;
    uint st_overflow;
} p;
#define SP_HASH_INSERT
#include "sparse_hash.glsl"

void main() {
    uint w = SP_WG * 64u + gl_LocalInvocationID.x;
    if (w >= p.n_words) {
        return;
    }
    uint bits = bitmap[w];
    uint j = prefix[w];
    uvec3 dims = uvec3(p.dims_x, p.dims_y, p.dims_z);
    while (bits != 0u) {
        uint b = uint(findLSB(bits));
        bits &= bits - 1u;
        uint l = w * 32u + b;
        uint z = l % p.cdz;
        uint t = l / p.cdz;
        uint y = t % p.cdy;
        uint x = t / p.cdy;
        ivec3 c = ivec3(uvec3(x, y, z) * p.stride2);
        if (j < p.cap) {
            coords2[j] = ivec4(c, 0);
            if (sp_insert(sp_key(c, dims), j, p.mask) == SP_OVERFLOW) {
                atomicAdd(status[p.st_overflow], 1u);
            }
        }
        j += 1u;
    }
}
