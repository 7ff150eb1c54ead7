//! Device layouts shared between stages (producer and consumer agree here).
//!
//! # RCCV (per level, all keyframes of a scene in one buffer each)
//!
//! The RCCV of docs/design.md §4 is `[D+C, D, h, w]` per keyframe, but its first D
//! channels (the ray feature F_cr) are constant along the plane axis, so the
//! engine stores it compactly (§4.4, "compact form"):
//!
//! * **ray**: `[V][h][w][D]`, storage dtype — F_cr once per pixel, the D
//!   values of a pixel contiguous (one bilinear tap reads D contiguous values).
//! * **ctx**: `[V][D][h][w][C]`, storage dtype — the contextual part, the C
//!   values of a (plane, pixel) contiguous.
//!
//! `V` is the keyframe slot (the order of the scene's keyframe list). The
//! voxel sampler (§5.5) reads 4 pixels × D ray values and 8 corners × C ctx
//! values per (voxel, keyframe); both are contiguous runs in these layouts.
//!
//! Bytes per keyframe and level: `h·w·D·2` (ray) + `D·h·w·C·2` (ctx) in FP16.
//! Medium, 32×1: ctx = 32·60·80·1·2 = 307,200 B = 300 KiB (the paper's
//! figure), ray = 300 KiB.

/// Element index of F_cr(view, y, x, plane-independent channel d).
#[inline]
pub fn ray_index(
    v: usize,
    y: usize,
    x: usize,
    d: usize,
    h: usize,
    w: usize,
    depth: usize,
) -> usize {
    ((v * h + y) * w + x) * depth + d
}

/// Element index of ctx(view, plane g, y, x, channel c).
#[inline]
#[allow(clippy::too_many_arguments)]
pub fn ctx_index(
    v: usize,
    g: usize,
    y: usize,
    x: usize,
    c: usize,
    h: usize,
    w: usize,
    depth: usize,
    cv_channels: usize,
) -> usize {
    (((v * depth + g) * h + y) * w + x) * cv_channels + c
}

/// Bytes of one keyframe's RCCV at a level in a storage of `elem` bytes: (ray, ctx).
pub fn rccv_bytes(
    h: usize,
    w: usize,
    depth: usize,
    cv_channels: usize,
    elem: usize,
) -> (usize, usize) {
    (h * w * depth * elem, depth * h * w * cv_channels * elem)
}

#[cfg(test)]
mod tests {
    #[test]
    fn paper_memory_claim_medium_32x1() {
        let (_, ctx) = super::rccv_bytes(60, 80, 32, 1, 2);
        assert_eq!(ctx, 307_200);
        assert!(ctx <= 300 * 1024);
    }
}
