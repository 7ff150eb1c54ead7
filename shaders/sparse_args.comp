#version 450
// VkDispatchIndirectCommand for ceil(ceil(n / div) * mul / per_group)
// workgroups (at least one), n = min(count[count_index], cap), times
// groups_z along z. Counts above 65535 workgroups are split into x * y;
// shaders use the linear index SP_WG.
layout(local_size_x = 1) in;
layout(std430, binding = 0) readonly buffer C { uint count[]; };
layout(std430, binding = 1) writeonly buffer A { uint args[]; };
layout(push_constant) uniform Push {
    uint count_index;
    uint cap;
    uint div;
    uint mul;
    uint per_group;
    uint groups_z;
} p;

void main() {
    uint n = min(count[p.count_index], p.cap);
    uint items = ((n + p.div - 1u) / p.div) * p.mul;
    uint groups = max(1u, (items + p.per_group - 1u) / p.per_group);
    uint gy = (groups + 65534u) / 65535u;
    uint gx = (groups + gy - 1u) / gy;
    args[0] = gx;
    args[1] = gy;
    args[2] = max(1u, p.groups_z);
}
