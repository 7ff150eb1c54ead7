//! Bilinear ×2 upsampling, align_corners = False (shaders/upsample2x.comp).

use super::{registry, ChwMap};

/// Interpolation weights are exact; one FP16 output rounding.
pub const TOLERANCE_F16: (f64, f64) = (2e-3, 5e-4);

/// `x` `[C, H, W]` → `y` `[C, 2H, 2W]` ([`ChwMap::record`]).
pub const UP2: ChwMap = ChwMap {
    shader: &registry::UPSAMPLE2X,
    out: |c, h, w| Some([c, 2 * h, 2 * w]),
};

/// CPU twin (docs/design.md §3.3 formula).
pub fn reference_up2(x: &[f32], c: usize, h: usize, w: usize) -> Vec<f32> {
    let idx = |o: usize, n: usize| {
        let s = ((o as f32 + 0.5) * 0.5 - 0.5).max(0.0);
        let i0 = s as usize;
        (i0, (i0 + 1).min(n - 1), s - i0 as f32)
    };
    let mut out = Vec::with_capacity(c * 4 * h * w);
    for ch in 0..c {
        for oy in 0..2 * h {
            let (y0, y1, ly) = idx(oy, h);
            for ox in 0..2 * w {
                let (x0, x1, lx) = idx(ox, w);
                let v = |y: usize, xx: usize| x[(ch * h + y) * w + xx];
                out.push(
                    (1.0 - ly) * ((1.0 - lx) * v(y0, x0) + lx * v(y0, x1))
                        + ly * ((1.0 - lx) * v(y1, x0) + lx * v(y1, x1)),
                );
            }
        }
    }
    out
}
