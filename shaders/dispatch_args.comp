#version 450
// The one indirect-argument builder (engine/src/ops/indirect.rs):
// VkDispatchIndirectCommand for ceil(ceil(n / div) * mul / per_group)
// workgroups (at least one), n = min(count[count_index], cap), times
// groups_z along z. Counts above 65535 workgroups are split into x * y
// (shaders use the linear index WG_LINEAR, shaders/dispatch.glsl), or with
// grid_stride clamped to 65535 along x (shaders loop over the items).
//
// Chunked (chunks > 1): one command per chunk c, `slot_words` words apart,
// for the items of rows [c * chunk_len, (c + 1) * chunk_len) of the n; an
// empty chunk after the first gets zero workgroups (a no-op dispatch).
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
    uint chunks;
    uint chunk_len;
    uint slot_words;
    uint grid_stride;
} p;

void main() {
    uint total = min(count[p.count_index], p.cap);
    for (uint c = 0u; c < max(p.chunks, 1u); ++c) {
        uint base = c * p.chunk_len;
        uint n = min(total - min(total, base), p.chunk_len);
        uint items = ((n + p.div - 1u) / p.div) * p.mul;
        uint groups = (items + p.per_group - 1u) / p.per_group;
        if (c == 0u) {
            groups = max(groups, 1u);
        }
        uint gy = p.grid_stride != 0u ? 1u : max((groups + 65534u) / 65535u, 1u);
        uint gx = p.grid_stride != 0u ? min(groups, 65535u) : (groups + gy - 1u) / gy;
        uint o = c * p.slot_words;
        args[o] = gx;
        args[o + 1u] = groups == 0u ? 0u : gy;
        args[o + 2u] = max(1u, p.groups_z);
    }
}
