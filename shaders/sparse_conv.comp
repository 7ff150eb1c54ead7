#version 450
// Sparse convolution as an implicit GEMM over a kernel map, with the
// folded-BN bias, residual add and ReLU fused:
//   out[j] = act( sum_k x[src(j, k)] . W[k] + bias + res[j] ),  j < n.
// W is [kvol, cin, cout] (torchsparse layout); f32 accumulation, storage in
// STORE_T. Per offset the partial product is summed on its own, then added
// (torchsparse's CPU order: offsets 0..kvol-1 in turn).
//
// Work split (tuned on lavapipe, where every buffer load inside a loop is a
// per-lane loop and so costs far more than an FMA): each invocation owns TM
// consecutive output rows x 4*TN4 output channels as a register tile; a
// workgroup owns 64*TM rows (x, y: SP_WG) and the channel tile
// gl_WorkGroupID.z. Per 4 input channels it loads TM gathered input vec4s
// and 4*TN4 weight vec4s (the same for the whole workgroup) for 16*TM*TN4
// FMAs (implicit GEMM beat gather-GEMM-scatter and a lanes-across-channels
// layout on lavapipe; the numbers are in engine/src/sparse/conv.rs).
// X_SCALAR: inputs whose stride, column or cin is not a multiple of 4 (the
// 137- / 73-channel UNet inputs) are read one channel at a time.
//
// Map modes (FLAGS_SPEC >> 8):
//   0 table:    src(j, k) = map[j * kvol + k] (SP_NONE = no input)
//   1 identity: src(j, 0) = j (1x1 convs)
//   2 single:   map[2j] = src, map[2j + 1] = the one offset k with an input
//               (the transposed k2 s2 conv, from the down conv's map)
// x, out and res are column slices: element c of row r is at
// r * stride + col + c (concatenation by offsets). Built with -DSEGMENTED,
// map, x, res and out may be column-blocked (shaders/seg.glsl): then the
// strides are the block widths and the channel loop walks block by block.
#include "common.glsl"
#include "sparse_common.glsl"
#include "seg.glsl"
layout(local_size_x = 64) in;
// Register tile (<= TM_MAX, TN4_MAX: arrays have literal sizes because the
// SPIR-V reflection takes no spec-constant array lengths).
layout(constant_id = 0) const uint TM = 8;
layout(constant_id = 1) const uint TN4 = 2;
// Map mode (<< 8) and epilogue flags, specialised so their branches fold.
layout(constant_id = 2) const uint FLAGS_SPEC = 0u;
#define TM_MAX 8
#define TN4_MAX 2
#define B_MAP 1
#define B_X (B_MAP + SEG_N_NARROW)
#define B_W (B_X + SEG_N)
#define B_BIAS (B_W + 1)
#define B_RES (B_BIAS + 1)
#define B_OUT (B_RES + SEG_N)
layout(std430, binding = 0) readonly buffer C { uint count[]; };
SEG_BUFFER_NARROW(readonly, uint, map, B_MAP)
SEG_LOADER_NARROW(uint, map)
#ifdef X_SCALAR
SEG_BUFFER(readonly, STORE_T, x, B_X)
#else
SEG_BUFFER(readonly, STORE_T4, x, B_X)
#endif
layout(std430, binding = B_W) readonly buffer W { STORE_T4 w[]; };
layout(std430, binding = B_BIAS) readonly buffer B { vec4 bias[]; };
SEG_BUFFER(readonly, STORE_T4, res, B_RES)
SEG_LOADER(vec4, res)
SEG_BUFFER(writeonly, STORE_T4, outv, B_OUT)
SEG_STORER(STORE_T4, vec4, outv)
layout(push_constant) uniform Push {
    uint count_index;
    uint kvol;
    uint cin;
    uint cout;
    uint x_stride;
    uint x_col;
    uint out_stride;
    uint out_col;
    uint res_stride;
    uint res_col;
    uint map_stride;
    // Row chunk of this dispatch: rows [row0, row_end) (one dispatch of a
    // conv split to bound its time, engine/src/sparse/conv.rs).
    uint row0;
    uint row_end;
    uint pass;      // z-plane pass of a PLANES build (sparse::planes), else 0
    uint map_block; // texels from one kernel-map block to the next (TEXEL_X builds)
    uint x_block;   // the same for the input
} p;

#define F_RELU 1u
#define F_RES 2u
#define F_BIAS 4u

// Channels [c0, c1) of one block of x: rb[m] + c indexes channel c of the
// tile's row m inside buffer BUF.
#ifdef X_SCALAR
#define X_BLOCK(BUF)                                                           \
    for (uint c = c0; c < c1; ++c) {                                           \
        float xs[TM_MAX];                                                      \
        for (uint m = 0u; m < TM; ++m) {                                       \
            xs[m] = float(BUF[rb[m] + c]);                                     \
        }                                                                      \
        for (uint t = 0u; t < TN4; ++t) {                                      \
            vec4 wv = vec4(w[wb + c * cout4 + t]);                             \
            for (uint m = 0u; m < TM; ++m) {                                   \
                part[m][t] += xs[m] * wv;                                      \
            }                                                                  \
        }                                                                      \
    }
#else
#define X_BLOCK(BUF)                                                           \
    for (uint c = c0; c < c1; c += 4u) {                                       \
        vec4 xv[TM_MAX];                                                       \
        for (uint m = 0u; m < TM; ++m) {                                       \
            xv[m] = vec4(BUF[(rb[m] + c) / 4u]);                               \
        }                                                                      \
        for (uint q = 0u; q < 4u; ++q) {                                       \
            for (uint t = 0u; t < TN4; ++t) {                                  \
                vec4 wv = vec4(w[wb + (c + q) * cout4 + t]);                   \
                for (uint m = 0u; m < TM; ++m) {                               \
                    part[m][t] += xv[m][q] * wv;                               \
                }                                                              \
            }                                                                  \
        }                                                                      \
    }
#endif

void main() {
    uint n = min(count[p.count_index], p.row_end);
    uint j0 = p.row0 + (SP_WG * 64u + gl_LocalInvocationID.x) * TM;
    if (j0 >= n) {
        return; // no barriers in this shader
    }
    uint o40 = gl_WorkGroupID.z * TN4;
    uint cout4 = p.cout / 4u;
    uint flags = FLAGS_SPEC;   // (see SPEC_LOCALS in common.glsl)
    uint mode = flags >> 8;
    vec4 acc[TM_MAX][TN4_MAX];
    for (uint m = 0u; m < TM; ++m) {
        for (uint t = 0u; t < TN4; ++t) {
            acc[m][t] = vec4(0.0);
        }
    }
    for (uint k = 0u; k < p.kvol; ++k) {
        uint xr[TM_MAX];
        bool ok[TM_MAX];
        bool any_ok = false;
        uint mb = seg_block(k, p.map_stride);
        for (uint m = 0u; m < TM; ++m) {
            uint j = j0 + m;
            uint s = SP_NONE;
            if (j < n) {
                if (mode == 0u) {
                    s = map_ld(mb, seg_index(j, k, p.map_stride));
                } else if (mode == 1u) {
                    s = j;
                } else if (map_ld(0u, 2u * j + 1u) == k) {
                    s = map_ld(0u, 2u * j);
                }
            }
            ok[m] = s != SP_NONE;
            any_ok = any_ok || ok[m];
            xr[m] = ok[m] ? s : 0u;
        }
        if (!any_ok) {
            continue;
        }
        vec4 part[TM_MAX][TN4_MAX];
        for (uint m = 0u; m < TM; ++m) {
            for (uint t = 0u; t < TN4; ++t) {
                part[m][t] = vec4(0.0);
            }
        }
        uint wb = k * p.cin * cout4 + o40;
        // One pass per column block of x (one pass for an ordinary tensor).
        for (uint c0 = 0u; c0 < p.cin;) {
            uint cc = p.x_col + c0;
            uint xb = seg_block(cc, p.x_stride);
            uint lc = cc - xb * p.x_stride;
            uint c1 = min(p.cin, c0 + (p.x_stride - lc));
            uint rb[TM_MAX];
            for (uint m = 0u; m < TM; ++m) {
                rb[m] = xr[m] * p.x_stride + lc - c0;
            }
#ifdef SEGMENTED
            if (xb == 0u) {
                X_BLOCK(x0)
            } else if (xb == 1u) {
                X_BLOCK(x1)
            } else if (xb == 2u) {
                X_BLOCK(x2)
#ifdef SEG8
            } else if (xb == 3u) {
                X_BLOCK(x3)
            } else if (xb == 4u) {
                X_BLOCK(x4)
            } else if (xb == 5u) {
                X_BLOCK(x5)
            } else if (xb == 6u) {
                X_BLOCK(x6)
            } else {
                X_BLOCK(x7)
            }
#else
            } else {
                X_BLOCK(x3)
            }
#endif
#else
            X_BLOCK(x0)
#endif
            c0 = c1;
        }
        for (uint m = 0u; m < TM; ++m) {
            if (ok[m]) {
                for (uint t = 0u; t < TN4; ++t) {
                    acc[m][t] += part[m][t];
                }
            }
        }
    }
    for (uint t = 0u; t < TN4; ++t) {
        uint o4 = o40 + t;
        uint oc = p.out_col + 4u * o4;
        uint ob = seg_block(oc, p.out_stride);
        uint rc = p.res_col + 4u * o4;
        uint rbk = seg_block(rc, p.res_stride);
        for (uint m = 0u; m < TM; ++m) {
            uint j = j0 + m;
            if (j < n) {
                vec4 v = acc[m][t];
                if ((flags & F_BIAS) != 0u) {
                    v += bias[o4];
                }
                if ((flags & F_RES) != 0u) {
                    v += (res_ld(rbk, seg_index(j, rc, p.res_stride) / 4u));
                }
                if ((flags & F_RELU) != 0u) {
                    v = max(v, vec4(0.0));
                }
                outv_st(ob, seg_index(j, oc, p.out_stride) / 4u, v);
            }
        }
    }
}
