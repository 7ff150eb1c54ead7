//! Push constants of the RCCV kernels (host mirrors of the shaders' push
//! blocks) and the Winograd path's limits.

#[repr(C)]
#[derive(Clone, Copy, Debug, bytemuck::Pod, bytemuck::Zeroable)]
pub struct RccvPush {
    pub d: u32,
    pub c: u32,
    pub h: u32,
    pub w: u32,
    pub cv_h: u32,
    pub cv_w: u32,
    /// rccv_cat: the planes `[plane0, plane0 + planes)` of the C·D it resizes.
    pub plane0: u32,
    pub planes: u32,
}
const _: () = assert!(std::mem::size_of::<RccvPush>() == 32);

/// Most cost-volume channels the Winograd path's contextual epilogue
/// (shaders/rccv_wino_ctx.comp) takes; more run the direct convs.
pub(super) const WINO_MAX_C: usize = 8;
