// Workgroup size of the 1-D kernels: chosen per device by the host
// (KernelPolicy::workgroup, 256 or 128 invocations) and set at pipeline
// creation through two specialization constants holding the same value:
// 100 sizes the workgroup (local_size_x_id), 101 is the value for code
// (WG_SPEC). naga's SPIR-V front end (reflection) cannot read
// OpSpecConstantOp, so code never computes on a specialization constant
// directly: it reads the size through wg_size(), a plain value that the
// driver folds once the pipeline is specialized. Shared arrays are sized
// for the largest workgroup; kernels whose blocks are a fixed 256 items
// (the host sizes their grids) give each invocation up to WG_SPAN of them.
#define WG_MAX 256
#define WG_MIN 128
#define WG_SPAN (WG_MAX / WG_MIN)
layout(local_size_x_id = 100) in;
layout(local_size_x = WG_MAX) in;
layout(constant_id = 101) const uint WG_SPEC = WG_MAX;

uint wg_size() {
    return WG_SPEC;
}
