// Column-blocked tensors (engine/src/vk/buffer.rs, `Tensor::rows`).
//
// A [rows, cols] tensor larger than one descriptor may cover is stored as up
// to SEG_N column blocks of `width` columns; block b is its own binding
// (bindings B .. B + SEG_N - 1) and element (r, c) lives in block c / width at
// index r * width + c % width. The host pushes `width` as the row stride, so
// for an ordinary tensor (one block, c < stride) the same formulas give the
// plain row-major index. Shaders built with -DSEGMENTED take SEG_N = 4
// bindings per such tensor, with -DSEGMENTED -DSEG8 SEG_N = 8 (unused ones
// repeat the last block; the host picks the narrowest build whose bindings,
// as reflected, hold every bound tensor's blocks, ops::expand_bindings); the plain build has one binding and the
// accessors below compile to a plain access.
// Accessors work in the widened type R (float / vec4 / uint): 16-bit types
// may only live in buffers without the arithmetic-types extension.
//
// Block indices are uniform wherever the column loop is (the sparse conv
// walks channels in uniform steps), so the selection chain is a uniform
// branch, not divergence.
#ifdef SEGMENTED
#define SEG_BUFFER_4(QUAL, T, NAME, B)                                         \
    layout(std430, binding = B) QUAL buffer NAME##_b0 { T NAME##0[]; };        \
    layout(std430, binding = B + 1) QUAL buffer NAME##_b1 { T NAME##1[]; };    \
    layout(std430, binding = B + 2) QUAL buffer NAME##_b2 { T NAME##2[]; };    \
    layout(std430, binding = B + 3) QUAL buffer NAME##_b3 { T NAME##3[]; };
#define SEG_LOADER_4(R, NAME)                                                  \
    R NAME##_ld(uint b, uint i) {                                              \
        if (b == 0u) return R(NAME##0[i]);                                     \
        if (b == 1u) return R(NAME##1[i]);                                     \
        if (b == 2u) return R(NAME##2[i]);                                     \
        return R(NAME##3[i]);                                                  \
    }
#define SEG_STORER_4(T, R, NAME)                                               \
    void NAME##_st(uint b, uint i, R v) {                                      \
        if (b == 0u) NAME##0[i] = T(v);                                        \
        else if (b == 1u) NAME##1[i] = T(v);                                   \
        else if (b == 2u) NAME##2[i] = T(v);                                   \
        else NAME##3[i] = T(v);                                                \
    }
#define SEG_BUFFER_8(QUAL, T, NAME, B)                                         \
    layout(std430, binding = B) QUAL buffer NAME##_b0 { T NAME##0[]; };        \
    layout(std430, binding = B + 1) QUAL buffer NAME##_b1 { T NAME##1[]; };    \
    layout(std430, binding = B + 2) QUAL buffer NAME##_b2 { T NAME##2[]; };    \
    layout(std430, binding = B + 3) QUAL buffer NAME##_b3 { T NAME##3[]; };    \
    layout(std430, binding = B + 4) QUAL buffer NAME##_b4 { T NAME##4[]; };    \
    layout(std430, binding = B + 5) QUAL buffer NAME##_b5 { T NAME##5[]; };    \
    layout(std430, binding = B + 6) QUAL buffer NAME##_b6 { T NAME##6[]; };    \
    layout(std430, binding = B + 7) QUAL buffer NAME##_b7 { T NAME##7[]; };
#define SEG_LOADER_8(R, NAME)                                                  \
    R NAME##_ld(uint b, uint i) {                                              \
        if (b == 0u) return R(NAME##0[i]);                                     \
        if (b == 1u) return R(NAME##1[i]);                                     \
        if (b == 2u) return R(NAME##2[i]);                                     \
        if (b == 3u) return R(NAME##3[i]);                                     \
        if (b == 4u) return R(NAME##4[i]);                                     \
        if (b == 5u) return R(NAME##5[i]);                                     \
        if (b == 6u) return R(NAME##6[i]);                                     \
        return R(NAME##7[i]);                                                  \
    }
#define SEG_STORER_8(T, R, NAME)                                               \
    void NAME##_st(uint b, uint i, R v) {                                      \
        if (b == 0u) NAME##0[i] = T(v);                                        \
        else if (b == 1u) NAME##1[i] = T(v);                                   \
        else if (b == 2u) NAME##2[i] = T(v);                                   \
        else if (b == 3u) NAME##3[i] = T(v);                                   \
        else if (b == 4u) NAME##4[i] = T(v);                                   \
        else if (b == 5u) NAME##5[i] = T(v);                                   \
        else if (b == 6u) NAME##6[i] = T(v);                                   \
        else NAME##7[i] = T(v);                                                \
    }
#ifdef SEG8
#define SEG_N 8
#define SEG_BUFFER SEG_BUFFER_8
#define SEG_LOADER SEG_LOADER_8
#define SEG_STORER SEG_STORER_8
#else
#define SEG_N 4
#define SEG_BUFFER SEG_BUFFER_4
#define SEG_LOADER SEG_LOADER_4
#define SEG_STORER SEG_STORER_4
#endif
// A tensor that never needs more than 4 blocks keeps 4 bindings in the SEG8
// build too (the sparse conv's kernel map: 27 u32 columns, so 4 blocks hold
// 4.1 M rows at 128 MiB, more than 8 blocks of the UNet input), which keeps
// that build within 31 storage descriptors per stage.
#define SEG_N_NARROW 4
#define SEG_BUFFER_NARROW SEG_BUFFER_4
#define SEG_LOADER_NARROW SEG_LOADER_4
#else
#define SEG_N 1
#define SEG_BUFFER(QUAL, T, NAME, B)                                           \
    layout(std430, binding = B) QUAL buffer NAME##_b0 { T NAME##0[]; };
#define SEG_LOADER(R, NAME)                                                    \
    R NAME##_ld(uint b, uint i) { return R(NAME##0[i]); }
#define SEG_STORER(T, R, NAME)                                                 \
    void NAME##_st(uint b, uint i, R v) { NAME##0[i] = T(v); }
#define SEG_N_NARROW 1
#define SEG_BUFFER_NARROW SEG_BUFFER
#define SEG_LOADER_NARROW SEG_LOADER
#endif

// Block of logical column c for row stride (block width) w, and the index of
// (row r, column c) inside it.
uint seg_block(uint c, uint w) {
    return c / w;
}
uint seg_index(uint r, uint c, uint w) {
    return r * w + (c - (c / w) * w);
}
