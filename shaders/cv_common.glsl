// Shared definitions of the cost-volume shaders (cv_*.comp).
//
// Per-keyframe parameters are written by the host (CvParams in
// engine/src/cost_volume/params.rs; the two layouts must agree) and read at
// constant offsets in each shader's prologue: on llvmpipe only loads at
// constant offsets outside control flow are scalar loads + broadcasts, every
// other load is a per-lane loop. The same reason makes the MLP keep its
// weights in registers and move activations as packed vectors.
#extension GL_EXT_control_flow_attributes : require

#define CV_SOURCES 7
#define CV_SLOTS 8
#define CV_MAX_DEPTH 256

struct CvParams {
    uvec4 frames[2];           // slot 0 = keyframe, 1..7 = sources (indices into the feature buffer)
    vec4 kinv[3];              // rows of (K8)^-1 (xyz used)
    vec4 proj[CV_SOURCES * 3]; // rows of (K8 · E_k)[0:3] per source
    vec4 centre[CV_SOURCES];   // q_k (xyz): source camera centre in current-camera coordinates
    vec4 pose[6];              // rho[7], rho_R[7], rho_t[7], pad (24 floats)
    uvec4 flags;               // x: invalid (zero the whole volume)
    float depth[CV_MAX_DEPTH];
};

// Packed activation / weight vectors: 8 halves in a uvec4 (FP16 storage) or
// 4 floats in a vec4 (FP32 storage).
#ifdef STORAGE_F32
#define PK_T vec4
#define PK_N 4
#define PK_UNPACK(v, a, o) { a[(o) + 0] = (v).x; a[(o) + 1] = (v).y; a[(o) + 2] = (v).z; a[(o) + 3] = (v).w; }
#define PK_PACK(a, o) vec4(a[(o) + 0], a[(o) + 1], a[(o) + 2], a[(o) + 3])
#else
#define PK_T uvec4
#define PK_N 8
#define PK_UNPACK(v, a, o) { \
    vec2 p0_ = unpackHalf2x16((v).x), p1_ = unpackHalf2x16((v).y); \
    vec2 p2_ = unpackHalf2x16((v).z), p3_ = unpackHalf2x16((v).w); \
    a[(o) + 0] = p0_.x; a[(o) + 1] = p0_.y; a[(o) + 2] = p1_.x; a[(o) + 3] = p1_.y; \
    a[(o) + 4] = p2_.x; a[(o) + 5] = p2_.y; a[(o) + 6] = p3_.x; a[(o) + 7] = p3_.y; }
#define PK_PACK(a, o) uvec4(packHalf2x16(vec2(a[(o) + 0], a[(o) + 1])), packHalf2x16(vec2(a[(o) + 2], a[(o) + 3])), \
                            packHalf2x16(vec2(a[(o) + 4], a[(o) + 5])), packHalf2x16(vec2(a[(o) + 6], a[(o) + 7])))
#endif

// Matching-feature channels (F) and the MLP widths (docs/design.md §2).
#define CV_F 16
#define CV_HIDDEN 128
// Per-row MLP inputs after the per-pixel terms are folded into the base (see cost_volume/mod.rs).
#define CV_ROW_IN 160
// Per-pixel inputs of the base: f0 (16), a0 (3), one (1), pose (21), pad.
#define CV_PIX_IN 48
