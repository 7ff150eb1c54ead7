// Shared interface of the subgroup sparse conv kernels
// (sparse_conv_fast.comp, sparse_conv_rows.comp): the bindings and push
// constants of sparse_conv.comp (sparse::conv::SparseConvPush, one binding list
// for the host), quad accesses and the kernel-map lookup.
#include "common.glsl"
#include "sparse_common.glsl"
#include "seg.glsl"
#extension GL_KHR_shader_subgroup_basic : require
#extension GL_KHR_shader_subgroup_ballot : require
// Map mode (<< 8) and epilogue flags, as in sparse_conv.comp.
layout(constant_id = 2) const uint FLAGS_SPEC = 0u;
#define B_MAP 1
#ifdef TEXEL_X
// One texel view each over the whole kernel map and input, blocks and all.
#define B_X (B_MAP + 1)
#define B_W (B_X + 1)
#else
#define B_X (B_MAP + SEG_N_NARROW)
#define B_W (B_X + SEG_N)
#endif
#define B_BIAS (B_W + 1)
#define B_RES (B_BIAS + 1)
#define B_OUT (B_RES + SEG_N)
// A quad of 4 channels per access: 4 halves in a 64-bit word (FP16), 4
// floats in two (FP32); llvmpipe pays per access and component, not per byte.
// NO_INT64 (devices without shaderInt64 or 64-bit subgroup broadcasts, and
// MoltenVK, which cannot compile them): the same bytes as uvec2 / uvec4,
// loaded and broadcast as 32-bit components. Same values, same order.
#ifdef NO_INT64
#ifdef STORAGE_F32
#define QUAD_T uvec4
#define UNQ(v) uintBitsToFloat(v)
#else
#define QUAD_T uvec2
#define UNQ(v) vec4(unpackHalf2x16((v).x), unpackHalf2x16((v).y))
#endif
#else
#extension GL_EXT_shader_explicit_arithmetic_types_int64 : require
#extension GL_EXT_shader_subgroup_extended_types_int64 : require
#ifdef STORAGE_F32
#define QUAD_T u64vec2
#define UNQ(v) vec4(uintBitsToFloat(unpackUint2x32((v).x)), uintBitsToFloat(unpackUint2x32((v).y)))
#else
#define QUAD_T uint64_t
vec4 unq_h(uint64_t v) {
    uvec2 u = unpackUint2x32(v);
    return vec4(unpackHalf2x16(u.x), unpackHalf2x16(u.y));
}
#define UNQ(v) unq_h(v)
#endif
#endif
layout(std430, binding = 0) readonly buffer C { uint count[]; };
#ifdef TEXEL_X
// The kernel map, input rows and weights as storage texel buffers (a u32 or
// one channel quad per texel: rgba16ui for FP16, rgba32ui for FP32; none
// needs shaderStorageImageExtendedFormats): llvmpipe fetches a texel for
// all lanes as one gather, where a storage-buffer load is a loop over the
// lanes (vk::policy, sparse_texel). A column-blocked map or input is one
// view over all its blocks (no texel limit is near maxStorageBufferRange),
// block b starting p.map_block / p.x_block texels after block b - 1, so a
// load needs no chain of per-block branches.
// The texel builds are 64-bit-word builds only (KernelPolicy::sparse_texel).
#ifdef NO_INT64
#error "TEXEL_X builds take 64-bit words"
#endif
#ifdef STORAGE_F32
#define X_FMT rgba32ui
#define X_CONV(t) u64vec2(packUint2x32((t).xy), packUint2x32((t).zw))
#else
#define X_FMT rgba16ui
#define X_PAIRS(t) uvec2((t).x | ((t).y << 16), (t).z | ((t).w << 16))
#define X_CONV(t) packUint2x32(X_PAIRS(t))
#endif
layout(r32ui, binding = B_MAP) uniform readonly uimageBuffer map;
layout(X_FMT, binding = B_X) uniform readonly uimageBuffer x;
layout(X_FMT, binding = B_W) uniform readonly uimageBuffer W;
#define W_LD(i) X_CONV(imageLoad(W, int(i)))
// (Any build: the plain one runs too where only the map or input is blocked.)
#define map_ld(b, i) imageLoad(map, int((b) * p.map_block + (i))).x
#define x_ld(b, i) X_CONV(imageLoad(x, int((b) * p.x_block + (i))))
#else
SEG_BUFFER_NARROW(readonly, uint, map, B_MAP)
SEG_LOADER_NARROW(uint, map)
SEG_BUFFER(readonly, QUAD_T, x, B_X)
SEG_LOADER(QUAD_T, x)
layout(std430, binding = B_W) readonly buffer W { QUAD_T wq[]; };
#define W_LD(i) wq[i]
#endif
layout(std430, binding = B_BIAS) readonly buffer B { vec4 bias[]; };
SEG_BUFFER(readonly, STORE_T4, res, B_RES)
SEG_LOADER(vec4, res)
SEG_BUFFER(writeonly, STORE_T4, outv, B_OUT)
SEG_STORER(STORE_T4, vec4, outv)
#ifdef PLANES
// Plane passes (engine/src/sparse/planes.rs): a dispatch walks one z plane
// of the 27 offsets (pass P: offsets 9P .. 9P + 8) over its tiles in the
// pass's row order, `perm[3 t + P]` = the row at position t (each plane's
// rows sorted by their 9-bit offset mask, so a tile's rows share offsets).
// Passes 0 and 1 leave their f32 sums in `accb` (row-major [rows, cout]);
// passes 1 and 2 start from them, pass 2 runs the epilogue. The sums and
// their order are those of one pass over the 27 offsets.
layout(std430, binding = B_OUT + SEG_N) readonly buffer Perm { uint perm[]; };
layout(std430, binding = B_OUT + SEG_N + 1) buffer Acc { vec4 accb[]; };
#endif
// The generic kernel's push constants (sparse::conv::SparseConvPush).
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
    uint row0;
    uint row_end;
    uint pass;      // z-plane pass of a PLANES build (sparse::planes), else 0
    uint map_block; // texels from one kernel-map block to the next (TEXEL_X builds)
    uint x_block;   // the same for the input
} p;

// Unrolled rows: M(0) .. M(7) and M(0) .. M(31) (named accumulators).
#define R8(M) M(0) M(1) M(2) M(3) M(4) M(5) M(6) M(7)
#define R32(M) R8(M) M(8) M(9) M(10) M(11) M(12) M(13) M(14) M(15) M(16) M(17) M(18) M(19) \
    M(20) M(21) M(22) M(23) M(24) M(25) M(26) M(27) M(28) M(29) M(30) M(31)

#define F_RELU 1u
#define F_RES 2u
#define F_BIAS 4u

#define PLANE_OFFSETS 9u
#define LAST_PASS 2u

// The output row at tile position t of a dispatch that covers positions
// below n: t itself, or in a PLANES build the pass's permutation; SP_NONE
// past n.
uint row_at(uint t, uint n, uint pass) {
    if (t >= n) {
        return SP_NONE;
    }
#ifdef PLANES
    return perm[3u * t + pass];
#else
    return t;
#endif
}

// Position t's row and the bound rows are checked against. Without PLANES
// they are the position itself and the dispatch's bound n, so those builds
// hold no row index across the offset loop (a build that held them ran
// sparse-a's medium and fine levels 12-14 % slower on lavapipe, whose
// kernels spill every extra live value).
#ifdef PLANES
#define ROW_AT(t) row_at(t, n, pass)
#define ROWS_END nall
#else
#define ROW_AT(t) (t)
#define ROWS_END n
#endif

// The offsets a dispatch walks: all of them, or the pass's plane.
uint k_begin(uint pass) {
#ifdef PLANES
    return PLANE_OFFSETS * pass;
#else
    return 0u;
#endif
}
uint k_end(uint pass) {
#ifdef PLANES
    return PLANE_OFFSETS * pass + PLANE_OFFSETS;
#else
    return p.kvol;
#endif
}

// Whether this dispatch stores raw sums for the next pass instead of
// running the epilogue, and whether it starts from the previous pass's.
bool sums_out(uint pass) {
#ifdef PLANES
    return pass != LAST_PASS;
#else
    return false;
#endif
}
bool sums_in(uint pass) {
#ifdef PLANES
    return pass != 0u;
#else
    return false;
#endif
}
vec4 sums_ld(uint j, uint o4, uint cout4) {
#ifdef PLANES
    return accb[j * cout4 + o4];
#else
    return vec4(0.0);
#endif
}
void sums_st(uint j, uint o4, uint cout4, vec4 v) {
#ifdef PLANES
    accb[j * cout4 + o4] = v;
#endif
}

// The source of output row j at offset k (SP_NONE: none).
uint source(uint j, uint k, uint n, uint mode, uint mb) {
    if (j >= n) {
        return SP_NONE;
    }
    if (mode == 0u) {
        return map_ld(mb, seg_index(j, k, p.map_stride));
    }
    if (mode == 1u) {
        return k == 0u ? j : SP_NONE;
    }
    return map_ld(0u, 2u * j + 1u) == k ? map_ld(0u, 2u * j) : SP_NONE;
}

