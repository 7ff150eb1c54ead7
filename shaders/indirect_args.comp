#version 450
// Writes VkDispatchIndirectCommand {ceil(count / per_group), 1, 1} (at least
// one group, so an empty set still dispatches a no-op) for a later node.
layout(local_size_x = 1) in;
layout(std430, binding = 0) readonly buffer C { uint count[]; };
layout(std430, binding = 1) writeonly buffer A { uint args[]; };
layout(push_constant) uniform Push { uint per_group; uint count_index; } p;

void main() {
    uint n = count[p.count_index];
    args[0] = max(1u, (n + p.per_group - 1u) / p.per_group);
    args[1] = 1u;
    args[2] = 1u;
}
