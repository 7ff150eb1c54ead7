#version 450
// RCCV step 1 (MODEL.md §4.1): the cost volume [C][D] planes nearest-resized
// from the CV's (cv_h, cv_w) to the level's (h, w) with src = floor(dst *
// in/out), into channels [0, C*D) of `cat` [C*D + cha, h, w]. Its channels
// [(C-1)*D, C*D + cha) are the global encoder's input (the last CV channel
// over the D planes, then F_l, §4.2); planes q*D + g feed the per-group
// part of the contextual compensation (§4.3).
#include "common.glsl"
layout(local_size_x = 256) in;
layout(std430, binding = 0) readonly buffer Cv { STORE_T cv[]; };
layout(std430, binding = 1) writeonly buffer Cat { STORE_T cat[]; };
layout(push_constant) uniform Push { uint d; uint c; uint h; uint w; uint cv_h; uint cv_w; uint _p0; uint _p1; } p;

void main() {
    uint i = gl_GlobalInvocationID.x;
    uint hw = p.h * p.w;
    if (i >= p.c * p.d * hw) return;
    uint plane = i / hw;
    uint r = i - plane * hw;
    uint y = r / p.w, x = r - y * p.w;
    uint sy = min(uint(floor(float(y) * (float(p.cv_h) / float(p.h)))), p.cv_h - 1u);
    uint sx = min(uint(floor(float(x) * (float(p.cv_w) / float(p.w)))), p.cv_w - 1u);
    cat[i] = cv[plane * p.cv_h * p.cv_w + sy * p.cv_w + sx];
}
