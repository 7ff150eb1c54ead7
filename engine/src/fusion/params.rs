//! Per-submit parameters and geometry of the fusion stage: the level
//! scale, RCCV sizes, the log-depth normalisation, the view matrices and
//! their params buffer, and the push constants of the fusion kernels (host
//! mirrors of the shaders' push blocks).

use super::MAX_VIEWS;
use crate::error::{Error, Result};
use crate::model::{decimal_f64, Level, ModelConfig};
use crate::vk::{Context, ParamBuffer};
use std::sync::Arc;

/// Feature-map scale of a level (1/16, 1/8, 1/4).
pub fn level_scale(level: Level) -> f32 {
    match level {
        Level::Coarse => 1.0 / 16.0,
        Level::Medium => 1.0 / 8.0,
        Level::Fine => 1.0 / 4.0,
    }
}

/// Sizes of one level's RCCV.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct RccvDims {
    pub h: usize,
    pub w: usize,
    pub depth: usize,
    pub cv_channels: usize,
}

/// The log-depth normalisation of §5.4, `g_z = 2·(ln z − ln near) / ln(far / near) − 1`, for
/// the model's depth range (`ModelConfig::depth_range`). The shaders get both values as push
/// constants; the reference computes them in float64 from its decimal constants.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct LogDepth {
    /// ln near.
    pub ln_near: f32,
    /// ln far − ln near.
    pub ln_range: f32,
}

impl LogDepth {
    /// For a depth range `[near, far]` in metres.
    pub fn new(depth_range: [f32; 2]) -> LogDepth {
        let [near, far] = depth_range.map(decimal_f64);
        LogDepth {
            ln_near: near.ln() as f32,
            ln_range: (far.ln() - near.ln()) as f32,
        }
    }

    /// The model's.
    pub fn of(cfg: &ModelConfig) -> LogDepth {
        LogDepth::new(cfg.depth_range)
    }
}

/// Words of the [`ViewParams`] header before the matrices.
const HEADER_WORDS: usize = 8;

/// Per-submit scene parameters of one level: origin, voxel size, one P
/// matrix per view and the RCCV slot each view reads.
///
/// Layout (u32 words, floats as bits): `[0..3)` origin, `[3]` voxel size,
/// `[4]` view count V, `[8 + 16v .. 8 + 16v + 16)` row-major P of view v,
/// then `[8 + 16V + v]` the RCCV store slot of view v (shaders/
/// fusion_common.glsl `fp_slot`). Views are fused in their order, so a
/// caller whose slots rotate (a streaming session) still fuses in keyframe
/// order, as an offline run does.
pub struct ViewParams {
    buf: ParamBuffer,
    max_views: usize,
}

impl ViewParams {
    pub fn new(ctx: &Arc<Context>, name: &str, max_views: usize) -> Result<ViewParams> {
        check_views(max_views)?;
        let words = HEADER_WORDS + 17 * max_views;
        Ok(ViewParams {
            buf: ParamBuffer::new(ctx, name, (words * 4) as u64)?,
            max_views,
        })
    }

    /// Writes the values the next submit reads: view v reads RCCV slot v.
    /// At most `max_views` matrices.
    pub fn write(&self, origin: [f32; 3], voxel_size: f32, mats: &[[f32; 16]]) -> Result<()> {
        let slots: Vec<u32> = (0..mats.len() as u32).collect();
        self.write_slots(origin, voxel_size, mats, &slots)
    }

    /// [`ViewParams::write`] with view v reading RCCV slot `slots[v]`
    /// (distinct, below `max_views`).
    pub fn write_slots(
        &self,
        origin: [f32; 3],
        voxel_size: f32,
        mats: &[[f32; 16]],
        slots: &[u32],
    ) -> Result<()> {
        let n = mats.len();
        if n > self.max_views {
            return Err(Error::invalid(
                "fusion views",
                format!(
                    "{n} keyframes exceed the {} this ViewParams was made for (at most {MAX_VIEWS})",
                    self.max_views
                ),
            ));
        }
        let mut seen = vec![false; self.max_views];
        for &s in slots {
            if (s as usize) >= self.max_views || std::mem::replace(&mut seen[s as usize], true) {
                return Err(Error::invalid(
                    "fusion view slots",
                    format!("{slots:?}: not distinct slots below {}", self.max_views),
                ));
            }
        }
        if slots.len() != n {
            return Err(Error::invalid(
                "fusion view slots",
                format!("{} slots for {n} views", slots.len()),
            ));
        }
        let mut words = vec![0u32; HEADER_WORDS + 17 * n];
        for a in 0..3 {
            words[a] = origin[a].to_bits();
        }
        words[3] = voxel_size.to_bits();
        words[4] = n as u32;
        for (v, m) in mats.iter().enumerate() {
            for (i, x) in m.iter().enumerate() {
                words[HEADER_WORDS + 16 * v + i] = x.to_bits();
            }
        }
        words[HEADER_WORDS + 16 * n..].copy_from_slice(slots);
        self.buf.write(0, &words)
    }

    pub fn max_views(&self) -> usize {
        self.max_views
    }
    pub fn buffer(&self) -> &ParamBuffer {
        &self.buf
    }
}

pub(super) fn check_views(n: usize) -> Result<()> {
    if n == 0 || n > MAX_VIEWS {
        return Err(Error::invalid(
            "fusion",
            format!("{n} keyframes per scene: the fusion supports 1..={MAX_VIEWS}"),
        ));
    }
    Ok(())
}

/// [`RccvDims`] as the sampling kernels' push constants take them.
#[repr(C)]
#[derive(Clone, Copy, Debug, bytemuck::Pod, bytemuck::Zeroable)]
pub struct GridPush {
    pub h: u32,
    pub w: u32,
    pub depth: u32,
    pub cvc: u32,
}

impl RccvDims {
    pub fn push(&self) -> GridPush {
        GridPush {
            h: self.h as u32,
            w: self.w as u32,
            depth: self.depth as u32,
            cvc: self.cv_channels as u32,
        }
    }
}

#[repr(C)]
#[derive(Clone, Copy, Debug, bytemuck::Pod, bytemuck::Zeroable)]
pub struct SamplePush {
    pub count_index: u32,
    pub coord_stride: u32,
    pub cap: u32,
    pub grid: GridPush,
    pub want_pairs: u32,
    pub view_stride: u32,
    pub ln_near: f32,
    pub ln_range: f32,
}
const _: () = assert!(std::mem::size_of::<SamplePush>() == 44);

#[repr(C)]
#[derive(Clone, Copy, Debug, bytemuck::Pod, bytemuck::Zeroable)]
pub struct CountPush {
    pub count_index: u32,
    pub coord_stride: u32,
    pub cap: u32,
    pub grid: GridPush,
    pub max_views: u32,
    pub cha: u32,
    pub beta: u32,
    pub dst_stride: u32,
    pub dst_col: u32,
    pub nb: u32,
    pub ln_near: f32,
    pub ln_range: f32,
}
const _: () = assert!(std::mem::size_of::<CountPush>() == 60);

#[repr(C)]
#[derive(Clone, Copy, Debug, bytemuck::Pod, bytemuck::Zeroable)]
pub struct ScanPush {
    pub count_index: u32,
    pub cap: u32,
    pub nb: u32,
    pub tile_rows: u32,
    /// Tiles per fusion_tile dispatch, and the number of dispatches.
    pub chunk_tiles: u32,
    pub chunks: u32,
}
const _: () = assert!(std::mem::size_of::<ScanPush>() == 24);

#[repr(C)]
#[derive(Clone, Copy, Debug, bytemuck::Pod, bytemuck::Zeroable)]
pub struct PlacePush {
    pub count_index: u32,
    pub cap: u32,
    pub nb: u32,
}
const _: () = assert!(std::mem::size_of::<PlacePush>() == 12);

#[repr(C)]
#[derive(Clone, Copy, Debug, bytemuck::Pod, bytemuck::Zeroable)]
pub struct TilePush {
    pub coord_stride: u32,
    pub grid: GridPush,
    pub cha: u32,
    pub heads: u32,
    pub n_steps: u32,
    pub dst_stride: u32,
    pub dst_col: u32,
    pub ln: u32,
    pub max_views: u32,
    pub tile_rows: u32,
    pub ln_near: f32,
    pub ln_range: f32,
    /// First tile of the dispatch (a chunk of the tiles).
    pub tile0: u32,
    /// Views per block of the RCCV stores (their slot count when unblocked).
    pub views_per_block: u32,
}
const _: () = assert!(std::mem::size_of::<TilePush>() == 68);

/// The level's projection matrix P = K4_s·T_w2c (§0.3, §5.2) as the
/// reference builds it: T_w2c = T_c2w⁻¹ inverted in f64 and stored f32,
/// K (3×3) scaled in rows 0 and 1 by the level's 1/16, 1/8 or 1/4, then the
/// product in f32. `pose_c2w` is row-major 4×4 (camera-to-world).
pub fn view_matrix(k: [[f32; 3]; 3], pose_c2w: [[f32; 4]; 4], level: Level) -> Result<[f32; 16]> {
    let inv = invert4(pose_c2w.map(|r| r.map(f64::from)))
        .ok_or_else(|| Error::invalid("fusion view matrix", "camera pose is singular"))?;
    let t = inv.map(|r| r.map(|v| v as f32));
    let s = level_scale(level);
    let mut k4 = [[0f32; 4]; 4];
    for (r, row) in k4.iter_mut().enumerate() {
        for (c, v) in row.iter_mut().enumerate() {
            *v = if r < 3 && c < 3 {
                k[r][c]
            } else if r == c {
                1.0
            } else {
                0.0
            };
            if r < 2 {
                *v *= s;
            }
        }
    }
    let mut m = [0f32; 16];
    for r in 0..4 {
        for c in 0..4 {
            let mut acc = 0f32;
            for (j, krow) in k4[r].iter().enumerate() {
                acc += krow * t[j][c];
            }
            m[4 * r + c] = acc;
        }
    }
    Ok(m)
}

/// 4×4 inverse by Gauss–Jordan elimination with partial pivoting.
fn invert4(a: [[f64; 4]; 4]) -> Option<[[f64; 4]; 4]> {
    let mut m = a;
    let mut inv = [[0f64; 4]; 4];
    for (i, row) in inv.iter_mut().enumerate() {
        row[i] = 1.0;
    }
    for col in 0..4 {
        let piv = (col..4).max_by(|&x, &y| m[x][col].abs().total_cmp(&m[y][col].abs()))?;
        if m[piv][col].abs() < 1e-300 {
            return None;
        }
        m.swap(col, piv);
        inv.swap(col, piv);
        let d = m[col][col];
        for c in 0..4 {
            m[col][c] /= d;
            inv[col][c] /= d;
        }
        for r in 0..4 {
            if r != col {
                let f = m[r][col];
                if f != 0.0 {
                    for c in 0..4 {
                        m[r][c] -= f * m[col][c];
                        inv[r][c] -= f * inv[col][c];
                    }
                }
            }
        }
    }
    Some(inv)
}
