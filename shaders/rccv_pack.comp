#version 450
// RCCV step 3 (docs/design.md §4.3-4.4) and the engine's compact layout
// (engine/model/src/layout.rs), for keyframe slot v = slot[0]:
//   ray[v][y][x][d]    = G[d][y][x]                        (F_cr, d < D)
//   ctx[v][g][y][x][c] = Yf[g*C + c][y][x] + bias[g*C + c]
//                        + sum_{q < C, taps} Wcv[q*9 + t][g*C + c] * CV_l[q][g][y + dy][x + dx]
// Yf is the refined-2D-feature part of the grouped conv (a dense conv2d
// shared by all groups); the CV part is added here, reading the 60x80 CV
// through the level's nearest resize (zero padding at the level border).
#include "common.glsl"
layout(local_size_x = 64) in;
layout(std430, binding = 0) readonly buffer G { STORE_T genc[]; };
layout(std430, binding = 1) readonly buffer Yf { STORE_T yf[]; };
layout(std430, binding = 2) readonly buffer Cv { STORE_T cv[]; };
layout(std430, binding = 3) readonly buffer Wcv { float wcv[]; };
layout(std430, binding = 4) readonly buffer Bias { float bias[]; };
layout(std430, binding = 5) readonly buffer Slot { uint slot[]; };
layout(std430, binding = 6) writeonly buffer Ray { STORE_T ray[]; };
layout(std430, binding = 7) writeonly buffer Ctx { STORE_T ctxo[]; };
layout(push_constant) uniform Push { uint d; uint c; uint h; uint w; uint cv_h; uint cv_w; uint _p0; uint _p1; } p;

void main() {
    uint i = gl_GlobalInvocationID.x;
    uint hw = p.h * p.w;
    if (i >= hw) return;
    uint y = i / p.w, x = i - y * p.w;
    uint v = slot[0];
    uint base_ray = (v * hw + i) * p.d;
    for (uint dd = 0u; dd < p.d; ++dd) {
        ray[base_ray + dd] = genc[dd * hw + i];
    }
    // Source rows/cols of the 3x3 neighbourhood in the CV (or invalid).
    int sy[3];
    int sx[3];
    float sh = float(p.cv_h) / float(p.h), sw = float(p.cv_w) / float(p.w);
    for (int k = 0; k < 3; ++k) {
        int yy = int(y) + k - 1, xx = int(x) + k - 1;
        sy[k] = (yy < 0 || yy >= int(p.h)) ? -1 : int(min(uint(floor(float(yy) * sh)), p.cv_h - 1u));
        sx[k] = (xx < 0 || xx >= int(p.w)) ? -1 : int(min(uint(floor(float(xx) * sw)), p.cv_w - 1u));
    }
    uint cvhw = p.cv_h * p.cv_w;
    uint cols = p.d * p.c;
    for (uint g = 0u; g < p.d; ++g) {
        for (uint c = 0u; c < p.c; ++c) {
            uint col = g * p.c + c;
            float acc = float(yf[col * hw + i]) + bias[col];
            for (uint q = 0u; q < p.c; ++q) {
                uint plane = (q * p.d + g) * cvhw;
                for (uint ky = 0u; ky < 3u; ++ky) {
                    if (sy[ky] < 0) continue;
                    for (uint kx = 0u; kx < 3u; ++kx) {
                        if (sx[kx] < 0) continue;
                        float vcv = float(cv[plane + uint(sy[ky]) * p.cv_w + uint(sx[kx])]);
                        acc += wcv[(q * 9u + ky * 3u + kx) * cols + col] * vcv;
                    }
                }
            }
            ctxo[(((v * p.d + g) * p.h + y) * p.w + x) * p.c + c] = STORE_T(acc);
        }
    }
}
