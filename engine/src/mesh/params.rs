//! Push constants of the marching-cubes kernels (host mirrors of the
//! shaders' push blocks in shaders/mc_*.comp).

#[repr(C)]
#[derive(Clone, Copy, Debug, bytemuck::Pod, bytemuck::Zeroable)]
pub struct ScatterPush {
    pub nx: u32,
    pub ny: u32,
    pub nz: u32,
    pub cap: u32,
    pub stride: u32,
}
const _: () = assert!(std::mem::size_of::<ScatterPush>() == 20);

#[repr(C)]
#[derive(Clone, Copy, Debug, bytemuck::Pod, bytemuck::Zeroable)]
pub struct ClassifyPush {
    pub nx: u32,
    pub ny: u32,
    pub nz: u32,
    pub n: u32,
    /// Capacity of the Lewiner cell list.
    pub cap: u32,
}
const _: () = assert!(std::mem::size_of::<ClassifyPush>() == 20);

#[repr(C)]
#[derive(Clone, Copy, Debug, bytemuck::Pod, bytemuck::Zeroable)]
pub struct ReducePush {
    pub n: u32,
    pub n_blocks: u32,
}
const _: () = assert!(std::mem::size_of::<ReducePush>() == 8);

#[repr(C)]
#[derive(Clone, Copy, Debug, bytemuck::Pod, bytemuck::Zeroable)]
pub struct BlocksPush {
    pub n_blocks: u32,
    pub max_verts: u32,
    pub max_faces: u32,
    pub max_active: u32,
}
const _: () = assert!(std::mem::size_of::<BlocksPush>() == 16);

#[repr(C)]
#[derive(Clone, Copy, Debug, bytemuck::Pod, bytemuck::Zeroable)]
pub struct CompactPush {
    pub n: u32,
    pub n_blocks: u32,
    pub max_active: u32,
}
const _: () = assert!(std::mem::size_of::<CompactPush>() == 12);

#[repr(C)]
#[derive(Clone, Copy, Debug, bytemuck::Pod, bytemuck::Zeroable)]
pub struct VertsPush {
    pub nx: u32,
    pub ny: u32,
    pub nz: u32,
    pub max_active: u32,
    pub max_verts: u32,
    pub origin: [f32; 3],
    pub voxel_size: f32,
    /// Index base: world vertex = origin + voxel_size · (base + index).
    pub base: [i32; 3],
}
const _: () = assert!(std::mem::size_of::<VertsPush>() == 48);

#[repr(C)]
#[derive(Clone, Copy, Debug, bytemuck::Pod, bytemuck::Zeroable)]
pub struct FacesPush {
    pub nx: u32,
    pub ny: u32,
    pub nz: u32,
    pub max_active: u32,
    pub max_faces: u32,
}
const _: () = assert!(std::mem::size_of::<FacesPush>() == 20);
