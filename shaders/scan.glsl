// Workgroup-wide sums and prefix sums over the invocations of a 1-D
// workgroup (shaders/wg.glsl): the one implementation behind every
// reduction and scan pass (sparse_scan_*, mc_scan_*, mc_compact,
// fusion_count / fusion_scan / fusion_place, reduce_sum).
//
// WG_SCAN(T, ZERO, NAME) declares a shared array NAME of WG_MAX values of
// type T and two functions over it, to be called by every invocation in
// uniform control flow:
//   T NAME_sum(T x)        the sum of x over the workgroup, for every
//                          invocation (a tree: invocation l adds l + s for
//                          s = wg/2, wg/4, ..., 1, the order of the float
//                          sums kept as before);
//   T NAME_inclusive(T x)  the inclusive prefix sum of x in invocation
//                          order (Hillis-Steele, log2(wg) steps).
// Both leave the array free for the next call (a barrier after the last read).
#define WG_SCAN(T, ZERO, NAME)                                              \
shared T NAME[WG_MAX];                                                      \
T NAME##_sum(T x) {                                                         \
    uint lid_ = gl_LocalInvocationID.x;                                     \
    NAME[lid_] = x;                                                         \
    barrier();                                                              \
    for (uint s_ = wg_size() / 2u; s_ > 0u; s_ >>= 1) {                     \
        if (lid_ < s_) {                                                    \
            NAME[lid_] += NAME[lid_ + s_];                                  \
        }                                                                   \
        barrier();                                                          \
    }                                                                       \
    T r_ = NAME[0];                                                         \
    barrier();                                                              \
    return r_;                                                              \
}                                                                           \
T NAME##_inclusive(T x) {                                                   \
    uint lid_ = gl_LocalInvocationID.x;                                     \
    NAME[lid_] = x;                                                         \
    barrier();                                                              \
    for (uint o_ = 1u; o_ < wg_size(); o_ <<= 1) {                          \
        T t_ = lid_ >= o_ ? NAME[lid_ - o_] : ZERO;                         \
        barrier();                                                          \
        NAME[lid_] += t_;                                                   \
        barrier();                                                          \
    }                                                                       \
    T r_ = NAME[lid_];                                                      \
    barrier();                                                              \
    return r_;                                                              \
}
