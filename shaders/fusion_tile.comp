#version 450
// Multi-view fusion of docs/design.md §5 in one kernel: voxel projection and
// visibility, RCCV sampling, depth MLP, the pre-norm transformer encoder
// layers, softmax pooling and the level's LayerNorm, written straight into
// the UNet input slot. The (voxel, view) sequence never leaves registers.
//
// Layout (see engine/src/fusion/mod.rs for the why):
// * A workgroup is one subgroup of 8 lanes and one tile: the voxels whose
//   first row lies in [t * tile_rows, (t + 1) * tile_rows) of the plan
//   (fusion_count / fusion_scan / fusion_place). A tile packs the *visible*
//   (voxel, view) rows of whole voxels densely: row r lives in lane r % 8,
//   slot r / 8 (RB slots, up to 8·RB rows). Invisible views are skipped
//   entirely: they can attend only to themselves and have pooling weight 0,
//   so no visible row and no output depends on them (exact, §5.7–5.8).
// * Lavapipe (gallivm) ends every loop of an invocation once all loops
//   together have run 65535 iterations, silently. Hence one bounded tile per
//   workgroup, and inner loops unrolled by 4 or 8 (worst case ~55k).
// * Each lane keeps its rows' activations in a private array R
//   (RS floats per slot: sections X/O, H, T below).
// * Linear layers: a register-blocked microkernel (linear_step below); f32
//   accumulation.
// * The step list (program buffer) sequences linear / LayerNorm-statistics /
//   attention steps so each piece of code exists once.
// * -DNO_SUBGROUPS: the lanes exchange values through shared memory
//   (see LANE below), for devices whose subgroups lack these operations or
//   are narrower than the tile's 8 lanes (KernelPolicy::fusion_subgroups).
#ifndef NO_SUBGROUPS
#extension GL_KHR_shader_subgroup_basic : require
#extension GL_KHR_shader_subgroup_ballot : require
#extension GL_KHR_shader_subgroup_arithmetic : require
#endif
#extension GL_EXT_control_flow_attributes : require
#include "common.glsl"

layout(local_size_x = 8) in;
// Row slots per tile (8 or 16; 8 * RB > views).
layout(constant_id = 0) const uint RB = 16;
// Linear input widths: the depth-MLP input D + C + 1 padded to a multiple
// of 8, and cha (the 2 cha input of fc2 runs as two cha halves).
layout(constant_id = 1) const uint NIN = 40;
layout(constant_id = 2) const uint CHA = 80;

#define RB_MAX 16
#define MAX_IN 96        // widest linear input
#define RS 480u          // private floats per row slot
#define OFF_X 0u         // depth-MLP input [D + C + 1]; later the attention output O
#define OFF_H 96u        // residual stream [cha]
#define OFF_T 192u       // Q|K|V [3 cha], MLP hidden [2 cha], pooling logit [1]
#define MAX_ROWS 128
#define MAX_VOX 128
#define KEY_WIN 17       // key slots a query slot can see (voxel of <= 64 rows, both sides)

#define STEP_LINEAR 0u
#define STEP_STATS 1u
#define STEP_ATTN 2u
#define MODE_STORE 0u
#define MODE_ACC 1u
#define MODE_RELU 2u
#define STEP_WORDS 12u
// Ballot bit counts are done with bitCount on .x (naga cannot reflect
// OpGroupNonUniformBallotBitCount; the 8 lanes are bits 0..7).

layout(std430, binding = 0) readonly buffer Meta { uint meta[]; };      // listed voxels, rows, tiles
layout(std430, binding = 1) readonly buffer List { uint list[]; };      // voxel index per listed voxel
layout(std430, binding = 2) readonly buffer Starts { uint starts[]; };  // first row per listed voxel
layout(std430, binding = 3) readonly buffer Coords { int coords[]; };
layout(std430, binding = 4) readonly buffer Params { uint params[]; };
// -DSEGMENTED: the UNet input may be column-blocked (shaders/seg.glsl;
// dst_stride is then the block width), and the RCCV stores may be kept as
// blocks of views_per_block whole views (engine/src/vk/buffer.rs,
// Tensor::views): slot s is view s % views_per_block of block
// s / views_per_block in both; view v reads slot fp_slot(v). Bindings
// then shift by the extra blocks.
#include "seg.glsl"
#define B_RAY 5
#define B_CTX (B_RAY + SEG_N)
#define B_W (B_CTX + SEG_N)
SEG_BUFFER(readonly, STORE_T4, ray4, B_RAY)
SEG_LOADER(vec4, ray4)
SEG_BUFFER(readonly, STORE_T, cvx, B_CTX)
SEG_LOADER(float, cvx)
#ifdef WEIGHTS_UBO
// -DWEIGHTS_UBO: the linear weights as uniform-buffer windows
// (engine/src/fusion/weights.rs, `Windows`): step s reads window
// prog[s + 5] from its uvec4 prog[s + 11] on, 8 FP16 or 4 f32 weights per
// uvec4. Every lane reads the same weights at a uniform offset, which
// llvmpipe turns into one scalar load; the storage build loads one weight
// per lane (a per-lane loop) and broadcasts it 8 times.
#define UNIFORM_WINDOWS 12 // vk::UNIFORM_WINDOWS
layout(std140, binding = B_W) uniform Weights { uvec4 q[4096]; } wu[UNIFORM_WINDOWS];
#ifdef STORAGE_F32
#define WQ_PER 4u
#define WLOAD8(win, i, v) { uvec4 q0 = wu[win].q[i]; uvec4 q1 = wu[win].q[(i) + 1u];              \
    v[0] = uintBitsToFloat(q0.x); v[1] = uintBitsToFloat(q0.y); v[2] = uintBitsToFloat(q0.z);    \
    v[3] = uintBitsToFloat(q0.w); v[4] = uintBitsToFloat(q1.x); v[5] = uintBitsToFloat(q1.y);    \
    v[6] = uintBitsToFloat(q1.z); v[7] = uintBitsToFloat(q1.w); }
#else
#define WQ_PER 8u
#define WLOAD8(win, i, v) { uvec4 q0 = wu[win].q[i];                                               \
    vec2 h0 = unpackHalf2x16(q0.x), h1 = unpackHalf2x16(q0.y);                                  \
    vec2 h2 = unpackHalf2x16(q0.z), h3 = unpackHalf2x16(q0.w);                                  \
    v[0] = h0.x; v[1] = h0.y; v[2] = h1.x; v[3] = h1.y; v[4] = h2.x; v[5] = h2.y; v[6] = h3.x; v[7] = h3.y; }
#endif
// Step s's window and its first uvec4 there; the 8 weights of output o,
// inputs i0 .. i0 + 7, into v.
#define WEIGHT_WORDS(s) uint win = prog[(s) + 5u]; uint wq = prog[(s) + 11u];
#define WEIGHTS8(o, i0, IN, v) WLOAD8(win, wq + ((o) * (IN) + (i0)) / WQ_PER, v)
#else
layout(std430, binding = B_W) readonly buffer Weights { STORE_T wt[]; };
// Step s's first weight; lane l loads weight i0 + l of output o, and the
// broadcasts give every lane all 8.
#define WEIGHT_WORDS(s) uint wo = prog[(s) + 4u];
#define WEIGHTS8(o, i0, IN, v) { float wl = float(wt[wo + (o) * (IN) + lane + (i0)]); BCAST8(wl, v) }
#endif
layout(std430, binding = B_W + 1) readonly buffer Bias { float bias[]; };
layout(std430, binding = B_W + 2) readonly buffer Prog { uint prog[]; };
SEG_BUFFER(writeonly, STORE_T, dst, B_W + 3)
SEG_STORER(STORE_T, float, dst)

layout(push_constant) uniform Push {
    uint coord_stride;
    uint h;
    uint w;
    uint depth;
    uint cvc;
    uint cha;
    uint heads;
    uint n_steps;
    uint dst_stride;
    uint dst_col;
    uint ln;         // float offset of the final LayerNorm gamma, then beta, in Bias
    uint max_views;
    uint tile_rows;
    float ln_near;   // log-depth normalisation (fusion_common.glsl)
    float ln_range;
    uint tile0;      // first tile of this dispatch (one chunk of the tiles)
    uint views_per_block; // RCCV store blocking (>= max_views when unblocked)
} p;

#include "fusion_common.glsl"

shared uint sh_row_view[MAX_ROWS];
shared vec4 sh_row_geo[MAX_ROWS];  // (g_x, g_y, g_z, z)
shared uint sh_row_vox[MAX_ROWS];
shared uint sh_vox_start[MAX_VOX + 1];
shared uint sh_vox_id[MAX_VOX];

float R[RB_MAX * RS];
uint used_slots; // slots holding rows, rounded up to the 8-slot groups of the linear kernel
uint rvs[RB_MAX];
uint rve[RB_MAX];
float mu[RB_MAX];
float rsd[RB_MAX];

// Linear layer y = x·W + b over every row slot (§5.6, §5.7). W is stored
// transposed, [out][IN]; IN is a compile-time input width, so the input loop
// unrolls, the 8 slots' inputs and the 8 accumulators stay in registers.
// Per 8 inputs the lanes load one weight each (row o, inputs i0 + lane) and
// broadcast it: every loaded weight feeds 8 slots (WEIGHTS_UBO: every lane
// reads the 8 weights from the uniform window, see WEIGHTS8). (On lavapipe each memory
// load and each broadcast costs about as much as 10-30 FMAs; this blocking
// measured fastest among the variants that compile in seconds.)
// Lane exchange: BCAST8 puts every lane's x into v (lane l into v[l]);
// lanes_* reduce over the 8 lanes, lanes_ballot is the bit mask of the
// lanes whose b holds. All are called in uniform control flow.
#ifndef NO_SUBGROUPS
#define LANE gl_SubgroupInvocationID
// Literal lane ids: SPIR-V 1.3 (Vulkan 1.1) needs a constant id in
// OpGroupNonUniformBroadcast.
#define BCAST8(x, v) v[0] = subgroupBroadcast(x, 0u); v[1] = subgroupBroadcast(x, 1u); \
    v[2] = subgroupBroadcast(x, 2u); v[3] = subgroupBroadcast(x, 3u);                \
    v[4] = subgroupBroadcast(x, 4u); v[5] = subgroupBroadcast(x, 5u);                \
    v[6] = subgroupBroadcast(x, 6u); v[7] = subgroupBroadcast(x, 7u);
float lanes_max(float x) { return subgroupMax(x); }
float lanes_add(float x) { return subgroupAdd(x); }
uint lanes_min_u(uint x) { return subgroupMin(x); }
uint lanes_max_u(uint x) { return subgroupMax(x); }
uint lanes_ballot(bool b) { return subgroupBallot(b).x; }
#else
// Through shared memory: a barrier before each write (earlier reads are
// done) and one after it (the writes are visible).
#define LANE gl_LocalInvocationID.x
shared float sh_lane_f[8];
shared uint sh_lane_u[8];
#define BCAST8(x, v) barrier(); sh_lane_f[LANE] = (x); barrier();                  \
    [[unroll]] for (uint bq = 0u; bq < 8u; bq++) v[bq] = sh_lane_f[bq];
float lanes_f(float x, bool is_max) {
    barrier();
    sh_lane_f[LANE] = x;
    barrier();
    float r = sh_lane_f[0];
    [[unroll]] for (uint q = 1u; q < 8u; q++) r = is_max ? max(r, sh_lane_f[q]) : r + sh_lane_f[q];
    return r;
}
uint lanes_u(uint x, uint op) { // 0 min, 1 max, 2 or
    barrier();
    sh_lane_u[LANE] = x;
    barrier();
    uint r = sh_lane_u[0];
    [[unroll]] for (uint q = 1u; q < 8u; q++) {
        uint y = sh_lane_u[q];
        r = op == 0u ? min(r, y) : (op == 1u ? max(r, y) : (r | y));
    }
    return r;
}
float lanes_max(float x) { return lanes_f(x, true); }
float lanes_add(float x) { return lanes_f(x, false); }
uint lanes_min_u(uint x) { return lanes_u(x, 0u); }
uint lanes_max_u(uint x) { return lanes_u(x, 1u); }
uint lanes_ballot(bool b) { return lanes_u(b ? 1u << LANE : 0u, 2u); }
#endif

#define LINEAR_FN(NAME, IN)                                                      \
void NAME(uint s) {                                                              \
    uint src = prog[s + 1u];                                                     \
    bool norm = prog[s + 2u] != 0u;                                              \
    uint out_n = prog[s + 6u];                                                   \
    uint bo = prog[s + 7u];                                                      \
    uint dsto = prog[s + 8u];                                                    \
    uint mode = prog[s + 9u];                                                    \
    uint lane = LANE;                                                            \
    WEIGHT_WORDS(s)                                                              \
    for (uint g = 0u; g < used_slots; g += 8u) {                                 \
        float xa[8][MAX_IN];                                                     \
        [[unroll]] for (uint j = 0u; j < 8u; j++) {                              \
            uint b = g + j;                                                      \
            float m = norm ? mu[b] : 0.0;                                        \
            float sd = norm ? rsd[b] : 1.0;                                      \
            [[unroll]] for (uint i = 0u; i < IN; i++)                            \
                xa[j][i] = (R[b * RS + src + i] - m) * sd;                       \
        }                                                                        \
        for (uint o = 0u; o < out_n; o++) {                                      \
            float a[8];                                                          \
            [[unroll]] for (uint j = 0u; j < 8u; j++) a[j] = 0.0;                \
            [[unroll]] for (uint i0 = 0u; i0 < IN; i0 += 8u) {                   \
                float wl8[8];                                                    \
                WEIGHTS8(o, i0, IN, wl8)                                         \
                [[unroll]] for (uint k = 0u; k < 8u; k++) {                      \
                    float wb = wl8[k];                                           \
                    [[unroll]] for (uint j = 0u; j < 8u; j++)                    \
                        a[j] += xa[j][i0 + k] * wb;                              \
                }                                                                \
            }                                                                    \
            float bb = bias[bo + o];                                             \
            [[unroll]] for (uint j = 0u; j < 8u; j++) {                          \
                uint at = (g + j) * RS + dsto + o;                               \
                float v = a[j] + bb;                                             \
                if (mode == MODE_ACC) v += R[at];                                \
                if (mode == MODE_RELU) v = max(v, 0.0);                          \
                R[at] = v;                                                       \
            }                                                                    \
        }                                                                        \
    }                                                                            \
}

LINEAR_FN(linear_nin, NIN)
LINEAR_FN(linear_cha, CHA)

void linear_step(uint s) {
    if (prog[s + 10u] == 0u) linear_nin(s);
    else linear_cha(s);
}

// LayerNorm statistics of the residual stream of every slot (eps 1e-5).
void stats_step() {
    float inv_n = 1.0 / float(p.cha);
    for (uint b = 0u; b < used_slots; b++) {
        float sum = 0.0;
        for (uint c0 = 0u; c0 < p.cha; c0 += 8u)
            [[unroll]] for (uint q = 0u; q < 8u; q++) sum += R[b * RS + OFF_H + c0 + q];
        float mean = sum * inv_n;
        float sq = 0.0;
        for (uint c0 = 0u; c0 < p.cha; c0 += 8u) {
            [[unroll]] for (uint q = 0u; q < 8u; q++) {
                float d = R[b * RS + OFF_H + c0 + q] - mean;
                sq += d * d;
            }
        }
        mu[b] = mean;
        rsd[b] = inversesqrt(sq * inv_n + 1e-5);
    }
}

// Masked multi-head attention within each voxel (§5.7). Q is pre-scaled by
// 1/sqrt(head dim) (folded into the weights). Output -> section O.
void attention_step(uint nrows, uint nslots) {
    uint lane = LANE;
    uint cha = p.cha;
    uint dh = cha / p.heads;
    uint qo = OFF_T, ko = OFF_T + cha, vo = OFF_T + 2u * cha;
    float S[KEY_WIN * 8];
    for (uint b = 0u; b < nslots; b++) {
        bool valid = b * 8u + lane < nrows;
        uint vs = valid ? rvs[b] : 0u;
        uint ve = valid ? rve[b] : 0u;
        uint kb0 = lanes_min_u(valid ? vs / 8u : 0xffffffffu);
        uint kb1 = lanes_max_u(valid ? (ve + 7u) / 8u : 0u);
        for (uint hd = 0u; hd < p.heads; hd++) {
            uint c0 = hd * dh, c1 = c0 + dh;
            float m = NEG_FLT_MAX;
            for (uint kb = kb0; kb < kb1; kb++) {
                float sc[8];
                [[unroll]] for (uint l = 0u; l < 8u; l++) sc[l] = 0.0;
                for (uint c4 = c0; c4 < c1; c4 += 4u) {
                    [[unroll]] for (uint q = 0u; q < 4u; q++) {
                        float qc = R[b * RS + qo + c4 + q];
                        float kc = R[kb * RS + ko + c4 + q];
                        float kc8[8];
                        BCAST8(kc, kc8)
                        [[unroll]] for (uint l = 0u; l < 8u; l++) sc[l] += qc * kc8[l];
                    }
                }
                [[unroll]] for (uint l = 0u; l < 8u; l++) {
                    uint j = kb * 8u + l;
                    float v = (j >= vs && j < ve) ? sc[l] : NEG_FLT_MAX;
                    S[(kb - kb0) * 8u + l] = v;
                    m = max(m, v);
                }
            }
            float sum = 0.0;
            for (uint kb = kb0; kb < kb1; kb++) {
                [[unroll]] for (uint l = 0u; l < 8u; l++) {
                    uint t = (kb - kb0) * 8u + l;
                    float e = S[t] == NEG_FLT_MAX ? 0.0 : exp(S[t] - m);
                    S[t] = e;
                    sum += e;
                }
            }
            float inv = sum > 0.0 ? 1.0 / sum : 0.0;
            for (uint c4 = c0; c4 < c1; c4 += 4u)
                [[unroll]] for (uint q = 0u; q < 4u; q++) R[b * RS + OFF_X + c4 + q] = 0.0;
            for (uint kb = kb0; kb < kb1; kb++) {
                float pw[8];
                [[unroll]] for (uint l = 0u; l < 8u; l++) pw[l] = S[(kb - kb0) * 8u + l] * inv;
                for (uint c4 = c0; c4 < c1; c4 += 4u) {
                    [[unroll]] for (uint q = 0u; q < 4u; q++) {
                        float vc = R[kb * RS + vo + c4 + q];
                        float a = 0.0;
                        float vc8[8];
                        BCAST8(vc, vc8)
                        [[unroll]] for (uint l = 0u; l < 8u; l++) a += pw[l] * vc8[l];
                        R[b * RS + OFF_X + c4 + q] += a;
                    }
                }
            }
        }
    }
}

// Samples row r's RCCV into section X of slot b (§5.5–5.6).
void sample_row(uint b, uint r) {
    uint slot = fp_slot(sh_row_view[r]);
    uint blk = slot / p.views_per_block;
    uint v = slot - blk * p.views_per_block; // slot inside its block
    vec4 g = sh_row_geo[r];
    Taps k = make_taps(g);
    float wz = k.wz0 + k.wz1;
    uint d4n = p.depth / 4u;
    for (uint d4 = 0u; d4 < d4n; d4++) {
        vec4 acc = vec4(0.0);
        [[unroll]] for (int a = 0; a < 2; a++) {
            int y = k.y0 + a;
            float wy = a == 0 ? k.wy0 : k.wy1;
            [[unroll]] for (int e = 0; e < 2; e++) {
                int x = k.x0 + e;
                float wx = e == 0 ? k.wx0 : k.wx1;
                if (y >= 0 && y < int(p.h) && x >= 0 && x < int(p.w))
                    acc += (wy * wx) * ray4_ld(blk, ray_at(v, y, x) / 4u + d4);
            }
        }
        acc *= wz;
        R[b * RS + OFF_X + 4u * d4] = acc.x;
        R[b * RS + OFF_X + 4u * d4 + 1u] = acc.y;
        R[b * RS + OFF_X + 4u * d4 + 2u] = acc.z;
        R[b * RS + OFF_X + 4u * d4 + 3u] = acc.w;
    }
    for (uint c = 0u; c < p.cvc; c++) {
        float acc = 0.0;
        [[unroll]] for (int e = 0; e < 2; e++) {
            int z = k.z0 + e;
            float wzz = e == 0 ? k.wz0 : k.wz1;
            [[unroll]] for (int a = 0; a < 2; a++) {
                int y = k.y0 + a;
                float wy = a == 0 ? k.wy0 : k.wy1;
                [[unroll]] for (int f = 0; f < 2; f++) {
                    int x = k.x0 + f;
                    float wx = f == 0 ? k.wx0 : k.wx1;
                    if (z >= 0 && z < int(p.depth) && y >= 0 && y < int(p.h) && x >= 0 && x < int(p.w))
                        acc += wzz * wy * wx * cvx_ld(blk, ctx_at(v, z, y, x) + c);
                }
            }
        }
        R[b * RS + OFF_X + p.depth + c] = acc;
    }
    R[b * RS + OFF_X + p.depth + p.cvc] = depth_feature(g.w);
}

// Softmax pooling with the extra zero slot (§5.8), the level LayerNorm
// (§5.9), and the store into the UNet input row (§5.11).
void pool_and_store(uint nvox) {
    uint lane = LANE;
    uint cha = p.cha;
    float A[17];
    float P[96];
    for (uint u = 0u; u < nvox; u++) {
        uint vs = sh_vox_start[u], ve = sh_vox_start[u + 1u];
        uint kb0 = vs / 8u, kb1 = (ve + 7u) / 8u;
        float m = 0.0;
        for (uint kb = kb0; kb < kb1; kb++) {
            uint j = kb * 8u + lane;
            bool ok = j >= vs && j < ve;
            m = max(m, lanes_max(ok ? R[kb * RS + OFF_T] : NEG_FLT_MAX));
        }
        float sum = exp(-m);
        for (uint kb = kb0; kb < kb1; kb++) {
            uint j = kb * 8u + lane;
            bool ok = j >= vs && j < ve;
            float e = ok ? exp(R[kb * RS + OFF_T] - m) : 0.0;
            A[kb - kb0] = e;
            sum += lanes_add(e);
        }
        float inv = 1.0 / sum;
        float mean = 0.0;
        for (uint c4 = 0u; c4 < cha; c4 += 4u) {
            vec4 a = vec4(0.0);
            for (uint kb = kb0; kb < kb1; kb++) {
                [[unroll]] for (uint q = 0u; q < 4u; q++) a[q] += A[kb - kb0] * R[kb * RS + OFF_H + c4 + q];
            }
            [[unroll]] for (uint q = 0u; q < 4u; q++) {
                float pc = lanes_add(a[q]) * inv;
                P[c4 + q] = pc;
                mean += pc;
            }
        }
        mean /= float(cha);
        float sq = 0.0;
        for (uint c0 = 0u; c0 < cha; c0 += 8u) {
            [[unroll]] for (uint q = 0u; q < 8u; q++) {
                float d = P[c0 + q] - mean;
                sq += d * d;
            }
        }
        float rstd = inversesqrt(sq / float(cha) + 1e-5);
        uint row = sh_vox_id[u];
        for (uint c = lane; c < cha; c += 8u) {
            float gm = bias[p.ln + c];
            float bt = bias[p.ln + cha + c];
            uint dc = p.dst_col + c;
            dst_st(seg_block(dc, p.dst_stride), seg_index(row, dc, p.dst_stride),
                   (P[c] - mean) * rstd * gm + bt);
        }
    }
}

void main() {
    uint lane = LANE;
    uint t = p.tile0 + gl_WorkGroupID.x;
    if (t >= meta[2]) return;
    uint listed = meta[0];
    // Listed voxels whose first row lies in [lo, hi): two lower bounds.
    uint lo = t * p.tile_rows, hi = lo + p.tile_rows;
    uint k0 = 0u, k1 = 0u;
    {
        uint a = 0u, b = listed;
        while (a < b) { uint m = (a + b) / 2u; if (starts[m] < lo) a = m + 1u; else b = m; }
        k0 = a;
        b = listed;
        while (a < b) { uint m = (a + b) / 2u; if (starts[m] < hi) a = m + 1u; else b = m; }
        k1 = a;
    }
    uint views = min(params[FP_VIEWS], p.max_views);
    // Section X must be finite for every slot: padded linear inputs read it.
    for (uint b = 0u; b < RB; b++)
        [[unroll]] for (uint i = 0u; i < OFF_H; i++) R[b * RS + i] = 0.0;
    // Assemble the tile: the visible views of each voxel, in voxel order.
    uint nrows = 0u, nvox = 0u;
    for (uint k = k0; k < k1; k++) {
        uint vi = list[k];
        ivec3 idx = ivec3(coords[vi * p.coord_stride], coords[vi * p.coord_stride + 1u],
                          coords[vi * p.coord_stride + 2u]);
        vec3 pos = voxel_position(idx);
        uint base = nrows;
        for (uint vg = 0u; vg < views; vg += 8u) {
            vec4 g;
            bool vis = vg + lane < views && project(pos, vg + lane, g);
            uint bal = lanes_ballot(vis);
            if (vis) {
                uint r = base + bitCount(bal & ((1u << lane) - 1u));
                sh_row_view[r] = vg + lane;
                sh_row_geo[r] = g;
                sh_row_vox[r] = nvox;
            }
            base += bitCount(bal);
        }
        if (lane == 0u) {
            sh_vox_start[nvox] = nrows;
            sh_vox_id[nvox] = vi;
        }
        nrows = base;
        nvox += 1u;
    }
    if (lane == 0u) sh_vox_start[nvox] = nrows;
    barrier();
    uint nslots = (nrows + 7u) / 8u;
    used_slots = min(RB, (nslots + 7u) / 8u * 8u);
    for (uint b = 0u; b < nslots; b++) {
        uint r = b * 8u + lane;
        if (r < nrows) {
            uint u = sh_row_vox[r];
            rvs[b] = sh_vox_start[u];
            rve[b] = sh_vox_start[u + 1u];
            sample_row(b, r);
        } else {
            rvs[b] = 0u;
            rve[b] = 0u;
        }
    }
    for (uint s = 0u; s < p.n_steps; s++) {
        uint at = s * STEP_WORDS;
        uint kind = prog[at];
        if (kind == STEP_LINEAR) linear_step(at);
        else if (kind == STEP_STATS) stats_step();
        else attention_step(nrows, nslots);
    }
    pool_and_store(nvox);
}
