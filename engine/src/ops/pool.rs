//! MaxPool2d(2, stride 1, no padding) (shaders/maxpool2.comp).

use super::{registry, ChwMap};

/// A max is exact in any storage.
pub const TOLERANCE: f64 = 0.0;

/// `x` `[C, H, W]` → `y` `[C, H-1, W-1]` ([`ChwMap::record`]).
pub const MAX2: ChwMap = ChwMap {
    shader: &registry::MAXPOOL2,
    out: |c, h, w| (h >= 2 && w >= 2).then(|| [c, h - 1, w - 1]),
};

/// CPU twin.
pub fn reference_max2(x: &[f32], c: usize, h: usize, w: usize) -> Vec<f32> {
    let (oh, ow) = (h - 1, w - 1);
    let mut out = Vec::with_capacity(c * oh * ow);
    for ch in 0..c {
        for y in 0..oh {
            for xx in 0..ow {
                let b = (ch * h + y) * w + xx;
                out.push(x[b].max(x[b + 1]).max(x[b + w]).max(x[b + w + 1]));
            }
        }
    }
    out
}
