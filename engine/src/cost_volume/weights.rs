//! Host-side weights of the cost-volume MLP and their per-lane packs.

use crate::error::{Error, Result};
use crate::model::HostModel;

/// MLP input width for K = 7 sources, F = 16 (docs/design.md §2).
pub const MLP_IN: usize = 202;
/// Hidden width.
pub const HIDDEN: usize = 128;
/// Most MLP output channels the fused kernel supports.
pub const MAX_CHANNELS: usize = 8;
/// Matching-feature channels.
pub const FEATURES: usize = 16;

/// Row inputs of the fused kernel (shaders/cv_mlp.comp; 155 used, 5 zero).
pub(crate) const ROW_IN: usize = 160;
/// Per-pixel inputs of shaders/cv_base.comp.
pub(crate) const PIX_IN: usize = 48;
/// Values per lane of the MLP pack (shaders/cv_mlp.comp `LANE_BLOCK`).
pub(crate) const MLP_LANE_BLOCK: usize = ROW_IN * 16 + HIDDEN * 16 + 16 * 8 + 16 + 8;
/// Values per lane of the base pack.
pub(crate) const BASE_LANE_BLOCK: usize = PIX_IN * 16;
/// Lanes (invocations) of the MLP and base kernels: 8 × 16 outputs = 128.
pub(crate) const LANES: usize = 8;

/// The MLP `Linear(202→128) → LeakyReLU(0.01) → Linear(128→128) →
/// LeakyReLU(0.01) → Linear(128→C)`, weights stored `[in, out]`.
#[derive(Clone, Debug, PartialEq)]
pub struct CvWeights {
    pub channels: usize,
    /// `[202, 128]`
    pub w1: Vec<f32>,
    pub b1: Vec<f32>,
    /// `[128, 128]`
    pub w2: Vec<f32>,
    pub b2: Vec<f32>,
    /// `[128, C]`
    pub w3: Vec<f32>,
    pub b3: Vec<f32>,
}

impl CvWeights {
    /// `cost_volume.mlp.net.{0,2,4}` of a converted model.
    pub fn from_model(model: &HostModel) -> Result<CvWeights> {
        let c = model.config().cv_channels;
        let get = |name: &str, shape: &[usize]| -> Result<Vec<f32>> {
            Ok(model
                .get(&format!("cost_volume.mlp.net.{name}"), shape)?
                .data
                .clone())
        };
        let w = CvWeights {
            channels: c,
            w1: get("0.weight", &[MLP_IN, HIDDEN])?,
            b1: get("0.bias", &[HIDDEN])?,
            w2: get("2.weight", &[HIDDEN, HIDDEN])?,
            b2: get("2.bias", &[HIDDEN])?,
            w3: get("4.weight", &[HIDDEN, c])?,
            b3: get("4.bias", &[c])?,
        };
        w.check()?;
        Ok(w)
    }

    /// Checks the shapes (the constructor of hand-made weight sets).
    pub fn check(&self) -> Result<()> {
        let c = self.channels;
        if !(1..=MAX_CHANNELS).contains(&c) {
            return Err(Error::invalid(
                "cost volume MLP",
                format!("{c} output channels; the fused kernel supports 1..={MAX_CHANNELS}"),
            ));
        }
        let want = [
            ("w1", self.w1.len(), MLP_IN * HIDDEN),
            ("b1", self.b1.len(), HIDDEN),
            ("w2", self.w2.len(), HIDDEN * HIDDEN),
            ("b2", self.b2.len(), HIDDEN),
            ("w3", self.w3.len(), HIDDEN * c),
            ("b3", self.b3.len(), c),
        ];
        for (name, got, n) in want {
            if got != n {
                return Err(Error::invalid(
                    format!("cost volume MLP `{name}`"),
                    format!("{got} values, expected {n}"),
                ));
            }
        }
        Ok(())
    }
}

/// Model row (of the 202 MLP inputs) of fused-kernel row input `j`, or None
/// for the zero padding. Row inputs: 0..111 warped features, 112..118 z_k,
/// 119 plane depth, 120..126 dot products, 127..133 ray cosines, 134..154
/// source rays.
pub(crate) fn row_input_source(j: usize) -> Option<usize> {
    match j {
        0..=111 => Some(j),
        112..=118 => Some(135 + (j - 112)),
        119 => Some(142),
        120..=126 => Some(143 + (j - 120)),
        127..=133 => Some(150 + (j - 127)),
        134..=154 => Some(160 + (j - 134)),
        _ => None,
    }
}

/// Model rows of the per-pixel inputs of cv_base.comp: f0 (16), a0 (3),
/// the constant 1 (b1 + mask rows, handled apart), ρ (7), ρR (7), ρt (7), zero.
pub(crate) fn pixel_input_source(j: usize) -> Option<usize> {
    match j {
        0..=15 => Some(112 + j),
        16..=18 => Some(157 + (j - 16)),
        20..=40 => Some(181 + (j - 20)),
        _ => None,
    }
}
/// Index of the constant-1 input in the per-pixel inputs.
pub(crate) const PIX_ONE: usize = 19;

/// Per-lane f32 image of the MLP weights for cv_mlp.comp: lane l holds the
/// columns 16l..16l+15 of W1 (rows in row-input order) and W2, rows
/// 16l..16l+15 of W3 (8 columns, zero beyond C), b2[16l..], b3.
pub(crate) fn mlp_pack(w: &CvWeights) -> Vec<f32> {
    let c = w.channels;
    let mut out = vec![0f32; LANES * MLP_LANE_BLOCK];
    for l in 0..LANES {
        let base = l * MLP_LANE_BLOCK;
        for j in 0..ROW_IN {
            if let Some(src) = row_input_source(j) {
                for m in 0..16 {
                    out[base + j * 16 + m] = w.w1[src * HIDDEN + 16 * l + m];
                }
            }
        }
        let o2 = base + ROW_IN * 16;
        for j in 0..HIDDEN {
            for m in 0..16 {
                out[o2 + j * 16 + m] = w.w2[j * HIDDEN + 16 * l + m];
            }
        }
        let o3 = o2 + HIDDEN * 16;
        for m in 0..16 {
            for ch in 0..c {
                out[o3 + m * 8 + ch] = w.w3[(16 * l + m) * c + ch];
            }
        }
        let ob2 = o3 + 16 * 8;
        out[ob2..ob2 + 16].copy_from_slice(&w.b2[16 * l..16 * l + 16]);
        let ob3 = ob2 + 16;
        out[ob3..ob3 + c].copy_from_slice(&w.b3);
    }
    out
}

/// Per-lane f32 image of the per-pixel first-layer weights for cv_base.comp.
pub(crate) fn base_pack(w: &CvWeights) -> Vec<f32> {
    let mut out = vec![0f32; LANES * BASE_LANE_BLOCK];
    for l in 0..LANES {
        let base = l * BASE_LANE_BLOCK;
        for j in 0..PIX_IN {
            for m in 0..16 {
                let o = 16 * l + m;
                out[base + j * 16 + m] = if j == PIX_ONE {
                    // b1 + the 7 mask rows (mask ≡ 1).
                    w.b1[o] + (128..135).map(|r| w.w1[r * HIDDEN + o]).sum::<f32>()
                } else {
                    pixel_input_source(j).map_or(0.0, |r| w.w1[r * HIDDEN + o])
                };
            }
        }
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn every_model_row_is_used_once() {
        let mut seen = [0u32; MLP_IN];
        for j in 0..ROW_IN {
            if let Some(r) = row_input_source(j) {
                seen[r] += 1;
            }
        }
        for j in 0..PIX_IN {
            if let Some(r) = pixel_input_source(j) {
                seen[r] += 1;
            }
        }
        for r in 128..135 {
            seen[r] += 1; // mask rows, folded into the constant-1 input
        }
        assert!(seen.iter().all(|&n| n == 1), "{seen:?}");
    }
}
