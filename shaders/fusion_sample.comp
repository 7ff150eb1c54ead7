#version 450
// Voxel projection, visibility and RCCV sampling (docs/design.md §5.1–5.5), one
// invocation per voxel over all views. Always writes the visible-view count;
// with p.want_pairs it also writes, per (voxel, view), the projection
// (g_x, g_y, g_z, z, visible) and the sampled vector phi [D + C] of the
// view's RCCV slot (fp_slot).
// The fused kernel (fusion_tile.comp) uses the same functions; this one is
// the testable, per-pair view of them.
#include "common.glsl"
#include "dispatch.glsl"

#define LOCAL_X 64
layout(local_size_x = LOCAL_X) in;

layout(std430, binding = 0) readonly buffer Count { uint count[]; };
layout(std430, binding = 1) readonly buffer Coords { int coords[]; };
layout(std430, binding = 2) readonly buffer Params { uint params[]; };
layout(std430, binding = 3) readonly buffer Ray { STORE_T ray[]; };
layout(std430, binding = 4) readonly buffer Ctx { STORE_T cvx[]; };
layout(std430, binding = 5) writeonly buffer VisCount { uint vis_count[]; };
layout(std430, binding = 6) writeonly buffer Geo { float geo[]; };
layout(std430, binding = 7) writeonly buffer Phi { float phi[]; };

layout(push_constant) uniform Push {
    uint count_index;
    uint coord_stride;
    uint cap;
    uint h;
    uint w;
    uint depth;
    uint cvc;
    uint want_pairs;
    uint view_stride; // views per voxel in geo / phi
    float ln_near;    // log-depth normalisation (fusion_common.glsl)
    float ln_range;
} p;

#include "fusion_common.glsl"

void main() {
    uint i = WG_LINEAR * uint(LOCAL_X) + gl_LocalInvocationID.x;
    uint n = min(count[p.count_index], p.cap);
    if (i >= n) return;
    ivec3 idx = ivec3(coords[i * p.coord_stride], coords[i * p.coord_stride + 1u],
                      coords[i * p.coord_stride + 2u]);
    vec3 pos = voxel_position(idx);
    uint views = min(params[FP_VIEWS], p.view_stride);
    uint nc = p.depth + p.cvc;
    uint seen = 0u;
    for (uint v = 0u; v < views; v++) {
        vec4 g;
        bool vis = project(pos, v, g);
        seen += vis ? 1u : 0u;
        if (p.want_pairs == 0u) continue;
        uint pair = i * p.view_stride + v;
        geo[pair * 5u + 0u] = g.x;
        geo[pair * 5u + 1u] = g.y;
        geo[pair * 5u + 2u] = g.z;
        geo[pair * 5u + 3u] = g.w;
        geo[pair * 5u + 4u] = vis ? 1.0 : 0.0;
        Taps k = make_taps(g);
        float wz = k.wz0 + k.wz1;
        uint slot = fp_slot(v);
        // Ray feature: bilinear in (x, y), times the in-range z weight (§5.5).
        for (uint d = 0u; d < p.depth; d++) {
            float acc = 0.0;
            for (int a = 0; a < 2; a++) {
                float wy = a == 0 ? k.wy0 : k.wy1;
                int y = k.y0 + a;
                if (y < 0 || y >= int(p.h)) continue;
                for (int b = 0; b < 2; b++) {
                    float wx = b == 0 ? k.wx0 : k.wx1;
                    int x = k.x0 + b;
                    if (x < 0 || x >= int(p.w)) continue;
                    acc += wy * wx * float(ray[ray_at(slot, y, x) + d]);
                }
            }
            phi[pair * nc + d] = acc * wz;
        }
        // Contextual part: trilinear over the 8 corners.
        for (uint c = 0u; c < p.cvc; c++) {
            float acc = 0.0;
            for (int e = 0; e < 2; e++) {
                float wz1 = e == 0 ? k.wz0 : k.wz1;
                int z = k.z0 + e;
                if (z < 0 || z >= int(p.depth)) continue;
                for (int a = 0; a < 2; a++) {
                    float wy = a == 0 ? k.wy0 : k.wy1;
                    int y = k.y0 + a;
                    if (y < 0 || y >= int(p.h)) continue;
                    for (int b = 0; b < 2; b++) {
                        float wx = b == 0 ? k.wx0 : k.wx1;
                        int x = k.x0 + b;
                        if (x < 0 || x >= int(p.w)) continue;
                        acc += wz1 * wy * wx * float(cvx[ctx_at(slot, z, y, x) + c]);
                    }
                }
            }
            phi[pair * nc + p.depth + c] = acc;
        }
    }
    vis_count[i] = seen;
}
