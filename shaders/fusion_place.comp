#version 450
// Fusion planning, pass 3 of 3: every voxel with at least one visible view
// gets its place in voxel order: list[k] = voxel index, starts[k] = its
// first row (k and the row start are exclusive prefix sums).

layout(local_size_x = 256) in;

layout(std430, binding = 0) readonly buffer Count { uint count[]; };
layout(std430, binding = 1) readonly buffer Cnt { uint cnt[]; };
layout(std430, binding = 2) readonly buffer Offsets { uint offsets[]; };
layout(std430, binding = 3) writeonly buffer List { uint list[]; };
layout(std430, binding = 4) writeonly buffer Starts { uint starts[]; };

layout(push_constant) uniform Push {
    uint count_index;
    uint cap;
    uint nb;
} p;

shared uint s_rows[256];
shared uint s_vox[256];

void main() {
    uint i = gl_GlobalInvocationID.x;
    uint l = gl_LocalInvocationID.x;
    uint n = min(count[p.count_index], p.cap);
    uint c = i < n ? cnt[i] : 0u;
    s_rows[l] = c;
    s_vox[l] = c > 0u ? 1u : 0u;
    barrier();
    // Inclusive Hillis-Steele scan over the block.
    for (uint s = 1u; s < 256u; s <<= 1) {
        uint ar = l >= s ? s_rows[l - s] : 0u;
        uint av = l >= s ? s_vox[l - s] : 0u;
        barrier();
        s_rows[l] += ar;
        s_vox[l] += av;
        barrier();
    }
    if (c > 0u) {
        uint wg = gl_WorkGroupID.x;
        uint k = offsets[p.nb + wg] + s_vox[l] - 1u;
        list[k] = i;
        starts[k] = offsets[wg] + s_rows[l] - c;
    }
}
