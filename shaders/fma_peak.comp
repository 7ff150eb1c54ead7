#version 450
// FMA peak microbenchmark: each invocation runs ITERS x 16 independent f32
// FMA chains in registers and writes one value (so nothing is optimised away).
layout(local_size_x = 64) in;
layout(std430, binding = 0) writeonly buffer O { float o[]; };
layout(push_constant) uniform Push { uint iters; float a; float b; uint _pad; } p;

void main() {
    float f = float(gl_GlobalInvocationID.x);
    vec4 a0 = vec4(f, f + 1.0, f + 2.0, f + 3.0), a1 = a0 + 4.0, a2 = a0 + 8.0, a3 = a0 + 12.0;
    for (uint i = 0u; i < p.iters; ++i) {
        a0 = fma(a0, vec4(p.a), vec4(p.b));
        a1 = fma(a1, vec4(p.a), vec4(p.b));
        a2 = fma(a2, vec4(p.a), vec4(p.b));
        a3 = fma(a3, vec4(p.a), vec4(p.b));
    }
    vec4 s = a0 + a1 + a2 + a3;
    o[gl_GlobalInvocationID.x] = s.x + s.y + s.z + s.w;
}
