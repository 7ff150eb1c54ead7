#version 450
// Depth of a triangle mesh seen by a pinhole camera: one invocation per
// triangle (engine/src/eval/render.rs). The triangle is moved to the camera
// (x right, y down, z forward), clipped against z = near, projected (pixel
// centres at integer (u, v): the ray of (u, v) is K^-1 [u, v, 1]), and every
// pixel centre inside (edges included) gets the perspective-correct z-depth
// through atomicMin on the float bits (positive floats order like their
// bits). The target is filled with +inf first; no culling of back faces.
layout(local_size_x = 64) in;
#define EDGE_EPS 1e-5
layout(std430, binding = 0) readonly buffer V { float verts[]; };
layout(std430, binding = 1) readonly buffer F { uint faces[]; };
layout(std430, binding = 2) buffer D { uint depth[]; };
layout(push_constant) uniform Push {
    vec4 r0;        // world-to-camera rows: (R row, t)
    vec4 r1;
    vec4 r2;
    vec4 k;         // fx, fy, cx, cy
    uint w;
    uint h;
    uint n_faces;
    float near_z;
} p;

vec3 cam(uint vi) {
    vec3 x = vec3(verts[3u * vi], verts[3u * vi + 1u], verts[3u * vi + 2u]);
    precise vec3 c = vec3(dot(p.r0.xyz, x) + p.r0.w, dot(p.r1.xyz, x) + p.r1.w, dot(p.r2.xyz, x) + p.r2.w);
    return c;
}

// Signed doubled area of (a, b, c) in the image plane.
float edge(vec2 a, vec2 b, vec2 c) {
    precise float e = (b.x - a.x) * (c.y - a.y) - (b.y - a.y) * (c.x - a.x);
    return e;
}

void raster(vec3 a, vec3 b, vec3 c) {
    precise vec2 pa = vec2(p.k.x * a.x / a.z + p.k.z, p.k.y * a.y / a.z + p.k.w);
    precise vec2 pb = vec2(p.k.x * b.x / b.z + p.k.z, p.k.y * b.y / b.z + p.k.w);
    precise vec2 pc = vec2(p.k.x * c.x / c.z + p.k.z, p.k.y * c.y / c.z + p.k.w);
    float area = edge(pa, pb, pc);
    if (!(abs(area) > 0.0)) return;
    float s = area > 0.0 ? 1.0 : -1.0;
    vec2 lo = min(pa, min(pb, pc));
    vec2 hi = max(pa, max(pb, pc));
    if (hi.x < 0.0 || hi.y < 0.0 || lo.x > float(p.w - 1u) || lo.y > float(p.h - 1u)) return;
    int u0 = max(int(ceil(lo.x)), 0);
    int v0 = max(int(ceil(lo.y)), 0);
    int u1 = min(int(floor(hi.x)), int(p.w) - 1);
    int v1 = min(int(floor(hi.y)), int(p.h) - 1);
    float ia = 1.0 / a.z, ib = 1.0 / b.z, ic = 1.0 / c.z;
    // Edges are evaluated per triangle, so a pixel centre on an edge shared
    // by two triangles may round outside both; a margin of EDGE_EPS of the
    // area keeps the mesh watertight (overlap is harmless for a minimum).
    float tol = -EDGE_EPS * abs(area);
    for (int v = v0; v <= v1; ++v) {
        for (int u = u0; u <= u1; ++u) {
            vec2 q = vec2(float(u), float(v));
            float w0 = s * edge(pb, pc, q);
            float w1 = s * edge(pc, pa, q);
            float w2 = s * edge(pa, pb, q);
            if (w0 < tol || w1 < tol || w2 < tol) continue;
            precise float iz = (w0 * ia + w1 * ib + w2 * ic) / (s * area);
            float z = 1.0 / iz;
            if (z > 0.0) atomicMin(depth[uint(v) * p.w + uint(u)], floatBitsToUint(z));
        }
    }
}

// The point on segment a-b at z = near.
vec3 at_near(vec3 a, vec3 b) {
    precise float t = (p.near_z - a.z) / (b.z - a.z);
    precise vec3 r = a + t * (b - a);
    return vec3(r.xy, p.near_z);
}

void main() {
    uint f = gl_GlobalInvocationID.y * (gl_NumWorkGroups.x * 64u) + gl_GlobalInvocationID.x;
    if (f >= p.n_faces) return;
    vec3 t[3] = vec3[3](cam(faces[3u * f]), cam(faces[3u * f + 1u]), cam(faces[3u * f + 2u]));
    // Clip against z >= near (Sutherland-Hodgman): at most 4 vertices.
    vec3 o[4];
    uint n = 0u;
    for (uint i = 0u; i < 3u; ++i) {
        vec3 a = t[i];
        vec3 b = t[(i + 1u) % 3u];
        bool ia = a.z >= p.near_z;
        bool ib = b.z >= p.near_z;
        if (ia) { o[n] = a; n++; }
        if (ia != ib) { o[n] = at_near(a, b); n++; }
    }
    if (n >= 3u) raster(o[0], o[1], o[2]);
    if (n == 4u) raster(o[0], o[2], o[3]);
}
