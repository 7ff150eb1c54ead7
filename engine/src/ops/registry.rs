//! The one place that registers shaders. Every shader is compiled at build
//! time (vk-shader-macros, shaderc built from source; SPIR-V 1.3 for Vulkan
//! 1.1 devices) twice: FP16 storage and
//! FP32 storage (`-DSTORAGE_F32`). With debug info: the block names
//! (`OpName`) name the bindings ([`crate::vk::ShaderSource::code`] drops the
//! rest of it).
//!
//! The 1-D kernels that include `shaders/wg.glsl` take their workgroup size
//! from the device ([`crate::vk::KernelPolicy::workgroup`]): the pipeline
//! layer specializes it, so one build serves every device.

use crate::vk::{ShaderSource, StorageMode};

/// A shader in both storage variants.
#[derive(Clone, Copy, Debug)]
pub struct OpShader {
    pub name: &'static str,
    f16: &'static [u32],
    f32: &'static [u32],
}

impl OpShader {
    pub fn source(&self, mode: StorageMode) -> ShaderSource {
        ShaderSource {
            name: self.name,
            spirv: match mode {
                StorageMode::F16 => self.f16,
                StorageMode::F32 => self.f32,
            },
        }
    }
}

/// One shader in both storage variants.
macro_rules! shader {
    ($id:ident, $path:tt $(, $def:tt)*) => {
        pub const $id: OpShader = OpShader {
            name: stringify!($id),
            f16: vk_shader_macros::include_glsl!($path, debug, target: vulkan1_1 $(, define: $def "1")*),
            f32: vk_shader_macros::include_glsl!($path, debug, target: vulkan1_1, define: STORAGE_F32 "1" $(, define: $def "1")*),
        };
    };
}

/// The registry: `ID => path, define X, ...;` builds one shader;
/// `..., segmented(ID_SEG, ID_SEG8) as ID_BUILDS;` also builds its column-
/// blocked builds (shaders/seg.glsl: `SEGMENTED`, and `SEG8` on top) and
/// names the three as one [`super::Builds`]; `..., wino(ID6, ID_NO64,
/// ID6_NO64) as ID_BUILDS;` also builds a Winograd kernel's F(6×6)
/// (`WINO6`), 32-bit-pair (`NO_INT64`) and both builds and names the four
/// as one [`WinoBuilds`].
macro_rules! register {
    (@one $id:ident, $path:tt, [$($def:tt)*], []) => {
        shader!($id, $path $(, $def)*);
    };
    (@one $id:ident, $path:tt, [$($def:tt)*], [$seg:ident, $seg8:ident, $builds:ident]) => {
        shader!($id, $path $(, $def)*);
        shader!($seg, $path $(, $def)*, SEGMENTED);
        shader!($seg8, $path $(, $def)*, SEGMENTED, SEG8);
        /// `[plain, SEGMENTED, SEGMENTED + SEG8]` ([`super::Builds`]).
        pub const $builds: super::Builds = [&$id, &$seg, &$seg8];
    };
    (@wino $id:ident, $path:tt, [$($def:tt)*], []) => {};
    (@wino $id:ident, $path:tt, [$($def:tt)*], [$w6:ident, $wn:ident, $w6n:ident, $builds:ident]) => {
        shader!($w6, $path $(, $def)*, WINO6);
        shader!($wn, $path $(, $def)*, NO_INT64);
        shader!($w6n, $path $(, $def)*, WINO6, NO_INT64);
        /// `[plain, WINO6, NO_INT64, WINO6 + NO_INT64]` ([`WinoBuilds`]).
        pub const $builds: WinoBuilds = [&$id, &$w6, &$wn, &$w6n];
    };
    ($( $id:ident => $path:tt $(, define $def:tt)*
        $(, segmented($seg:ident, $seg8:ident) as $builds:ident)?
        $(, wino($w6:ident, $wn:ident, $w6n:ident) as $wbuilds:ident)? ;)*) => {
        $(
            register!(@one $id, $path, [$($def)*], [$($seg, $seg8, $builds)?]);
            register!(@wino $id, $path, [$($def)*], [$($w6, $wn, $w6n, $wbuilds)?]);
        )*
        /// Every registered shader (used by tests that reflect them all).
        pub const ALL: &[OpShader] = &[$($id, $($seg, $seg8,)? $($w6, $wn, $w6n,)?)*];
    };
}

register! {
    AXPY => "../shaders/axpy.comp";
    REDUCE_SUM => "../shaders/reduce_sum.comp";
    REDUCE_SUM_F32 => "../shaders/reduce_sum.comp", define INPUT_F32;
    SCALE_BY_SUM => "../shaders/scale_by_sum.comp";
    COMPACT_POSITIVE => "../shaders/compact_positive.comp";
    // The one indirect-argument builder (ops::indirect).
    DISPATCH_ARGS => "../shaders/dispatch_args.comp";
    GATHER_SCALE => "../shaders/gather_scale.comp";
    COPY_VEC4 => "../shaders/copy_vec4.comp";
    VIEW_STORE => "../shaders/view_store.comp", define SEGMENTED;
    VIEW_STORE8 => "../shaders/view_store.comp", define SEGMENTED, define SEG8;
    FUSION_SAMPLE => "../shaders/fusion_sample.comp";
    // `segmented`: column-blocked variants (shaders/seg.glsl) for tensors larger than one
    // descriptor, 4 and (SEG8) 8 bindings per tensor (vk::SEG_BUILDS); chosen
    // per dispatch only when a bound tensor has blocks, SEG8 past 4 blocks.
    FUSION_COUNT => "../shaders/fusion_count.comp", segmented(FUSION_COUNT_SEG, FUSION_COUNT_SEG8) as FUSION_COUNT_BUILDS;
    FUSION_SCAN => "../shaders/fusion_scan.comp";
    FUSION_PLACE => "../shaders/fusion_place.comp";
    FUSION_TILE => "../shaders/fusion_tile.comp", segmented(FUSION_TILE_SEG, FUSION_TILE_SEG8) as FUSION_TILE_BUILDS;
    // Lanes exchange through shared memory (KernelPolicy::fusion_subgroups off).
    FUSION_TILE_NS => "../shaders/fusion_tile.comp", define NO_SUBGROUPS, segmented(FUSION_TILE_SEG_NS, FUSION_TILE_SEG8_NS) as FUSION_TILE_NS_BUILDS;
    // Linear weights from uniform-buffer windows (KernelPolicy::uniform_windows).
    FUSION_TILE_U => "../shaders/fusion_tile.comp", define WEIGHTS_UBO, segmented(FUSION_TILE_SEG_U, FUSION_TILE_SEG8_U) as FUSION_TILE_U_BUILDS;
    FUSION_TILE_NS_U => "../shaders/fusion_tile.comp", define NO_SUBGROUPS, define WEIGHTS_UBO, segmented(FUSION_TILE_SEG_NS_U, FUSION_TILE_SEG8_NS_U) as FUSION_TILE_NS_U_BUILDS;
    SPARSE_CLAMP => "../shaders/sparse_clamp.comp";
    GLOBAL_TSDF_ALLOC => "../shaders/global_tsdf_alloc.comp";
    GLOBAL_TSDF_INTEGRATE => "../shaders/global_tsdf_integrate.comp";
    GLOBAL_TSDF_REHASH => "../shaders/global_tsdf_rehash.comp";
    GLOBAL_TSDF_GATHER => "../shaders/global_tsdf_gather.comp";
    SPARSE_HASH_INSERT => "../shaders/sparse_hash_insert.comp";
    SPARSE_DOWN_MARK => "../shaders/sparse_down_mark.comp";
    SPARSE_DOWN_COORDS => "../shaders/sparse_down_coords.comp";
    SPARSE_DOWN_MAP => "../shaders/sparse_down_map.comp";
    SPARSE_KMAP3 => "../shaders/sparse_kmap3.comp", segmented(SPARSE_KMAP3_SEG, SPARSE_KMAP3_SEG8) as SPARSE_KMAP3_BUILDS;
    SPARSE_SCAN_REDUCE => "../shaders/sparse_scan_reduce.comp";
    SPARSE_SCAN_APPLY => "../shaders/sparse_scan_apply.comp";
    SPARSE_CONV => "../shaders/sparse_conv.comp", segmented(SPARSE_CONV_SEG, SPARSE_CONV_SEG8) as SPARSE_CONV_BUILDS;
    SPARSE_CONV_FAST => "../shaders/sparse_conv_fast.comp", segmented(SPARSE_CONV_FAST_SEG, SPARSE_CONV_FAST_SEG8) as SPARSE_CONV_FAST_BUILDS;
    SPARSE_CONV_ROWS => "../shaders/sparse_conv_rows.comp", segmented(SPARSE_CONV_ROWS_SEG, SPARSE_CONV_ROWS_SEG8) as SPARSE_CONV_ROWS_BUILDS;
    SPARSE_CONV_FAST_NO64 => "../shaders/sparse_conv_fast.comp", define NO_INT64, segmented(SPARSE_CONV_FAST_NO64_SEG, SPARSE_CONV_FAST_NO64_SEG8) as SPARSE_CONV_FAST_NO64_BUILDS;
    // Kernel map, input rows and weights from storage texel buffers (`TEXEL_X`; KernelPolicy::sparse_texel).
    SPARSE_CONV_ROWS_TEXEL => "../shaders/sparse_conv_rows.comp", define TEXEL_X, segmented(SPARSE_CONV_ROWS_TEXEL_SEG, SPARSE_CONV_ROWS_TEXEL_SEG8) as SPARSE_CONV_ROWS_TEXEL_BUILDS;
    SPARSE_CONV_FAST_TEXEL => "../shaders/sparse_conv_fast.comp", define TEXEL_X, segmented(SPARSE_CONV_FAST_TEXEL_SEG, SPARSE_CONV_FAST_TEXEL_SEG8) as SPARSE_CONV_FAST_TEXEL_BUILDS;
    SPARSE_CONV_ROWS_NO64 => "../shaders/sparse_conv_rows.comp", define NO_INT64, segmented(SPARSE_CONV_ROWS_NO64_SEG, SPARSE_CONV_ROWS_NO64_SEG8) as SPARSE_CONV_ROWS_NO64_BUILDS;
    // Z-plane passes over permuted rows (sparse::planes; plain tensors only).
    SPARSE_PLANE_PERM => "../shaders/sparse_plane_perm.comp";
    SPARSE_CONV_FAST_PLANES => "../shaders/sparse_conv_fast.comp", define PLANES;
    SPARSE_CONV_ROWS_PLANES => "../shaders/sparse_conv_rows.comp", define PLANES;
    SPARSE_CONV_FAST_PLANES_NO64 => "../shaders/sparse_conv_fast.comp", define PLANES, define NO_INT64;
    SPARSE_CONV_ROWS_PLANES_NO64 => "../shaders/sparse_conv_rows.comp", define PLANES, define NO_INT64;
    SPARSE_CONV_XS => "../shaders/sparse_conv.comp", define X_SCALAR, segmented(SPARSE_CONV_XS_SEG, SPARSE_CONV_XS_SEG8) as SPARSE_CONV_XS_BUILDS;
    SPARSE_LOGIT => "../shaders/sparse_logit.comp", segmented(SPARSE_LOGIT_SEG, SPARSE_LOGIT_SEG8) as SPARSE_LOGIT_BUILDS;
    SPARSE_PRUNE_FLAGS => "../shaders/sparse_prune_flags.comp";
    SPARSE_UPSAMPLE => "../shaders/sparse_upsample.comp", segmented(SPARSE_UPSAMPLE_SEG, SPARSE_UPSAMPLE_SEG8) as SPARSE_UPSAMPLE_BUILDS;
    CONV2D => "../shaders/conv2d.comp";
    CONV2D_FAST => "../shaders/conv2d_fast.comp";
    CONV2D_FAST_N32 => "../shaders/conv2d_fast.comp", define CO4;
    CONV2D_FAST_N96 => "../shaders/conv2d_fast.comp", define CO12;
    CONV2D_FAST_U => "../shaders/conv2d_fast.comp", define WEIGHTS_UBO;
    CONV2D_FAST_N32_U => "../shaders/conv2d_fast.comp", define CO4, define WEIGHTS_UBO;
    CONV2D_FAST_N96_U => "../shaders/conv2d_fast.comp", define CO12, define WEIGHTS_UBO;
    // 32-bit pairs instead of 64-bit words (KernelPolicy::conv_words64 off).
    CONV2D_FAST_NO64 => "../shaders/conv2d_fast.comp", define NO_INT64;
    CONV2D_FAST_N32_NO64 => "../shaders/conv2d_fast.comp", define CO4, define NO_INT64;
    CONV2D_FAST_N96_NO64 => "../shaders/conv2d_fast.comp", define CO12, define NO_INT64;
    CONV2D_FAST_U_NO64 => "../shaders/conv2d_fast.comp", define WEIGHTS_UBO, define NO_INT64;
    CONV2D_FAST_N32_U_NO64 => "../shaders/conv2d_fast.comp", define CO4, define WEIGHTS_UBO, define NO_INT64;
    CONV2D_FAST_N96_U_NO64 => "../shaders/conv2d_fast.comp", define CO12, define WEIGHTS_UBO, define NO_INT64;
    CONV_WINO_IN => "../shaders/conv_wino_in.comp", wino(CONV_WINO_IN6, CONV_WINO_IN_NO64, CONV_WINO_IN6_NO64) as CONV_WINO_IN_BUILDS;
    CONV_WINO_OUT => "../shaders/conv_wino_out.comp", wino(CONV_WINO_OUT6, CONV_WINO_OUT_NO64, CONV_WINO_OUT6_NO64) as CONV_WINO_OUT_BUILDS;
    DWCONV2D => "../shaders/dwconv2d.comp";
    MAXPOOL2 => "../shaders/maxpool2.comp";
    CHANNEL_STATS => "../shaders/channel_stats.comp";
    CHANNEL_AFFINE => "../shaders/channel_affine.comp";
    UPSAMPLE2X => "../shaders/upsample2x.comp";
    NORMALIZE_IMAGE => "../shaders/normalize_image.comp";
    VIEW_ENCODING => "../shaders/view_encoding.comp";
    FMA_PEAK => "../shaders/fma_peak.comp";
    RCCV_CAT => "../shaders/rccv_cat.comp";
    RCCV_CAT_NO64 => "../shaders/rccv_cat.comp", define NO_INT64;
    RCCV_PACK => "../shaders/rccv_pack.comp";
    RCCV_WINO_RAY => "../shaders/rccv_wino_ray.comp", wino(RCCV_WINO_RAY6, RCCV_WINO_RAY_NO64, RCCV_WINO_RAY6_NO64) as RCCV_WINO_RAY_BUILDS;
    RCCV_WINO_CTX => "../shaders/rccv_wino_ctx.comp", wino(RCCV_WINO_CTX6, RCCV_WINO_CTX_NO64, RCCV_WINO_CTX6_NO64) as RCCV_WINO_CTX_BUILDS;
    TSDF => "../shaders/tsdf.comp";
    CV_ARGMAX => "../shaders/cv_argmax.comp";
    CV_PACK => "../shaders/cv_pack.comp";
    CV_BASE => "../shaders/cv_base.comp";
    CV_MLP => "../shaders/cv_mlp.comp";
    CV_MLP_NO64 => "../shaders/cv_mlp.comp", define NO_INT64;
    MC_SCATTER => "../shaders/mc_scatter.comp";
    MC_CLASSIFY => "../shaders/mc_classify.comp";
    MC_SCAN_REDUCE => "../shaders/mc_scan_reduce.comp";
    MC_SCAN_BLOCKS => "../shaders/mc_scan_blocks.comp";
    MC_COMPACT => "../shaders/mc_compact.comp";
    MC_EMIT_VERTS => "../shaders/mc_emit_verts.comp";
    MC_EMIT_FACES => "../shaders/mc_emit_faces.comp";
    DEPTH_RENDER => "../shaders/depth_render.comp";
    TSDF_FUSE => "../shaders/tsdf_fuse.comp";
}

/// A Winograd kernel's builds: `[F(4×4), F(6×6), F(4×4) NO_INT64, F(6×6)
/// NO_INT64]` (`conv2d_winograd::WinoTile::pick`).
pub type WinoBuilds = [&'static OpShader; 4];
