#version 450
// dst[dst_index] = min(src[src_index] * mul, cap); status[status_index] = the
// unclamped value, so the host can report a budget overrun after the submit
// while every later node stays inside its buffers.
layout(local_size_x = 1) in;
layout(std430, binding = 0) readonly buffer Src { uint src[]; };
layout(std430, binding = 1) writeonly buffer Dst { uint dst[]; };
layout(std430, binding = 2) writeonly buffer Status { uint status[]; };
layout(push_constant) uniform Push {
    uint src_index;
    uint dst_index;
    uint mul;
    uint cap;
    uint status_index;
} p;

void main() {
    uint raw = src[p.src_index] * p.mul;
    dst[p.dst_index] = min(raw, p.cap);
    status[p.status_index] = raw;
}
