#version 450
// Inserts the caller's coordinates (row i -> key of coords[i]) for i < n.
// Coordinates outside [0, dims) or with batch != 0 are counted in
// status[st_invalid], repeated coordinates in status[st_duplicate], failed
// inserts in status[st_overflow]; the host turns each into an error.
#include "sparse_common.glsl"
layout(local_size_x = 64) in;
layout(std430, binding = 0) readonly buffer C { uint count[]; };
layout(std430, binding = 1) readonly buffer P { ivec4 coords[]; };
layout(std430, binding = 2) buffer T { uint table[]; };
layout(std430, binding = 3) buffer S { uint status[]; };
layout(push_constant) uniform Push {
    uint dims_x;
    uint dims_y;
    uint dims_z;
    uint mask;
    uint count_index;
    uint st_overflow;
    uint st_invalid;
    uint st_duplicate;
} p;
#define SP_HASH_INSERT
#include "sparse_hash.glsl"

void main() {
    uint i = SP_WG * 64u + gl_LocalInvocationID.x;
    if (i >= count[p.count_index]) {
        return;
    }
    ivec4 c = coords[i];
    uvec3 dims = uvec3(p.dims_x, p.dims_y, p.dims_z);
    if (!sp_inside(c.xyz, dims) || c.w != 0) {
        atomicAdd(status[p.st_invalid], 1u);
        return;
    }
    uint r = sp_insert(sp_key(c.xyz, dims), i, p.mask);
    if (r == SP_OVERFLOW) {
        atomicAdd(status[p.st_overflow], 1u);
    } else if (r == SP_DUPLICATE) {
        atomicAdd(status[p.st_duplicate], 1u);
    }
}
