// Voxel projection and RCCV sampling of docs/design.md §5.1–5.5, shared by
// fusion_sample.comp (the per-pair debug/test kernel) and fusion_tile.comp
// (the fused per-tile kernel). CPU twins: engine/src/fusion/reference.rs.
//
// The including shader declares, before including this file:
//   buffer Params { uint params[]; };   header + per-view 4x4 matrices (FP_* below)
//   the RCCV stores Ray [V][h][w][D] and Ctx [V][D][h][w][C] (engine/model/src/layout.rs),
//   read by the includer (fusion_tile: per view block, shaders/seg.glsl)
// and the push-constant fields used here: p.h, p.w, p.depth, p.cvc and
// p.ln_near, p.ln_range (ln near and ln far - ln near of the model's depth
// range; engine/src/fusion/mod.rs LogDepth).

// Parameter-buffer layout (u32 words; floats stored as bits).
#define FP_ORIGIN 0u      // origin x, y, z (f32)
#define FP_VOXEL 3u       // voxel size (f32)
#define FP_VIEWS 4u       // number of views (u32)
#define FP_MATS 8u        // V x 16 f32, row-major P = K4_s * T_w2c
                          // then V u32: the RCCV slot of each view (fp_slot)

#define NEG_FLT_MAX -3.4028234663852886e38

float fp_f(uint i) { return uintBitsToFloat(params[i]); }

// The RCCV store slot view v reads (views come in keyframe order; a
// streaming session's slots rotate).
uint fp_slot(uint v) { return params[FP_MATS + 16u * params[FP_VIEWS] + v]; }

// Voxel centre (§5.1): index x voxel size + origin, in f32 (mul, then add).
vec3 voxel_position(ivec3 idx) {
    precise vec3 p = vec3(idx) * fp_f(FP_VOXEL);
    precise vec3 q = p + vec3(fp_f(FP_ORIGIN), fp_f(FP_ORIGIN + 1u), fp_f(FP_ORIGIN + 2u));
    return q;
}

// Projection of p into view v (§5.2–5.4). Returns (g_x, g_y, g_z, z) and
// whether the view sees the voxel.
bool project(vec3 pos, uint v, out vec4 g) {
    uint m = FP_MATS + 16u * v;
    precise float xt = fp_f(m + 0u) * pos.x + fp_f(m + 1u) * pos.y + fp_f(m + 2u) * pos.z + fp_f(m + 3u);
    precise float yt = fp_f(m + 4u) * pos.x + fp_f(m + 5u) * pos.y + fp_f(m + 6u) * pos.z + fp_f(m + 7u);
    precise float zt = fp_f(m + 8u) * pos.x + fp_f(m + 9u) * pos.y + fp_f(m + 10u) * pos.z + fp_f(m + 11u);
    precise float gx = 2.0 * (xt / zt) / float(p.w - 1u) - 1.0;
    precise float gy = 2.0 * (yt / zt) / float(p.h - 1u) - 1.0;
    // ±inf -> -2 (§5.2); NaN stays NaN and compares false below.
    if (isinf(gx)) gx = -2.0;
    if (isinf(gy)) gy = -2.0;
    float gz;
    if (zt > 0.0) {
        // Log-depth normalisation (§5.4): g_z = 2 (ln z - ln near) / ln(far / near) - 1.
        gz = 2.0 * (log(zt) - p.ln_near) / p.ln_range - 1.0;
    } else if (zt == 0.0) {
        gz = float(NEG_FLT_MAX);
    } else {
        gz = -1.0; // z < 0 or NaN
    }
    g = vec4(gx, gy, gz, zt);
    return zt > 0.0 && abs(gx) <= 1.0 && abs(gy) <= 1.0;
}

// Fractional sampling indices (align_corners = true): ((g + 1) / 2) (size - 1).
vec3 sample_index(vec4 g) {
    return vec3(((g.x + 1.0) * 0.5) * float(p.w - 1u),
                ((g.y + 1.0) * 0.5) * float(p.h - 1u),
                ((g.z + 1.0) * 0.5) * float(p.depth - 1u));
}

// Trilinear corners along one axis: lower index, the two weights with
// out-of-range corners (zero padding) set to 0.
void axis_corners(float t, int n, out int i0, out float w0, out float w1) {
    float f = floor(t);
    // Non-finite or far outside: both corners out of range.
    if (!(abs(t) < 1.0e8)) { i0 = -2; w0 = 0.0; w1 = 0.0; return; }
    i0 = int(f);
    float fr = t - f;
    w0 = (i0 >= 0 && i0 < n) ? 1.0 - fr : 0.0;
    w1 = (i0 + 1 >= 0 && i0 + 1 < n) ? fr : 0.0;
}

uint ray_at(uint v, int y, int x) {
    return ((v * p.h + uint(y)) * p.w + uint(x)) * p.depth;
}
uint ctx_at(uint v, int z, int y, int x) {
    return (((v * p.depth + uint(z)) * p.h + uint(y)) * p.w + uint(x)) * p.cvc;
}

// The 8 trilinear corners of a sampling position: lower indices and the
// per-axis weights (0 for corners outside the volume, docs/design.md §5.5).
struct Taps {
    int x0; int y0; int z0;
    float wx0; float wx1; float wy0; float wy1; float wz0; float wz1;
};

Taps make_taps(vec4 g) {
    vec3 t = sample_index(g);
    Taps k;
    axis_corners(t.x, int(p.w), k.x0, k.wx0, k.wx1);
    axis_corners(t.y, int(p.h), k.y0, k.wy0, k.wy1);
    axis_corners(t.z, int(p.depth), k.z0, k.wz0, k.wz1);
    return k;
}

// Depth-MLP depth feature (z - 1.85) / 0.85 (§5.6).
float depth_feature(float z) { return (z - 1.85) / 0.85; }
