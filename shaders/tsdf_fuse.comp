#version 450
// TSDF fusion of depth maps into a dense grid (engine/src/eval/fuse.rs),
// Zeng's tsdf-fusion-python integration as ScanNet-style GT builders use it.
// One invocation per voxel; the frames of a chunk are folded in order.
// MODE 0: integrate. Voxel i at origin + i * voxel_size (x slowest); its
// camera point (x, y, z) with z > 0 takes pixel (round(fx (x/z) + cx),
// round(fy (y/z) + cy)) (round half away from zero); a depth d in
// (0, max_depth] gives diff = d - z; diff >= -trunc adds min(1, diff/trunc)
// to the running average with weight 1.
// MODE 1: finalise: T = NaN where no frame observed the voxel.
layout(local_size_x = 64) in;
layout(constant_id = 0) const uint MODE = 0u;
layout(std430, binding = 0) readonly buffer D { float depth[]; };
// Per frame 16 floats: world-to-camera rows (R row, t) x 3, fx, fy, cx, cy.
layout(std430, binding = 1) readonly buffer C { float cams[]; };
layout(std430, binding = 2) buffer T { float tsdf[]; };
layout(std430, binding = 3) buffer W { float weight[]; };
layout(push_constant) uniform Push {
    uint nx;
    uint ny;
    uint nz;
    uint frames;
    vec3 origin;
    float voxel_size;
    float trunc;
    float max_depth;
    uint w;
    uint h;
} p;

float round_away(float x) { return sign(x) * floor(abs(x) + 0.5); }

void main() {
    uint mode = MODE;
    uint i = gl_GlobalInvocationID.y * (gl_NumWorkGroups.x * 64u) + gl_GlobalInvocationID.x;
    uint n = p.nx * p.ny * p.nz;
    if (i >= n) return;
    if (mode == 1u) {
        if (!(weight[i] > 0.0)) tsdf[i] = uintBitsToFloat(0x7fc00000u);
        return;
    }
    uint ix = i / (p.ny * p.nz);
    uint iy = (i / p.nz) % p.ny;
    uint iz = i % p.nz;
    precise vec3 x = p.origin + vec3(float(ix), float(iy), float(iz)) * p.voxel_size;
    float t = tsdf[i];
    float wt = weight[i];
    uint hw = p.w * p.h;
    for (uint f = 0u; f < p.frames; ++f) {
        uint c = 16u * f;
        precise float cz = cams[c + 8u] * x.x + cams[c + 9u] * x.y + cams[c + 10u] * x.z + cams[c + 11u];
        if (!(cz > 0.0)) continue;
        precise float cx = cams[c] * x.x + cams[c + 1u] * x.y + cams[c + 2u] * x.z + cams[c + 3u];
        precise float cy = cams[c + 4u] * x.x + cams[c + 5u] * x.y + cams[c + 6u] * x.z + cams[c + 7u];
        precise float fu = cams[c + 12u] * (cx / cz) + cams[c + 14u];
        precise float fv = cams[c + 13u] * (cy / cz) + cams[c + 15u];
        float u = round_away(fu);
        float v = round_away(fv);
        if (!(u >= 0.0 && v >= 0.0 && u < float(p.w) && v < float(p.h))) continue;
        float d = depth[f * hw + uint(v) * p.w + uint(u)];
        if (!(d > 0.0 && d <= p.max_depth)) continue;
        precise float diff = d - cz;
        if (diff < -p.trunc) continue;
        float dist = min(1.0, diff / p.trunc);
        precise float wn = wt + 1.0;
        t = (t * wt + dist) / wn;
        wt = wn;
    }
    tsdf[i] = t;
    weight[i] = wt;
}
