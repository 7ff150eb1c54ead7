//! The dense 2D front end (docs/design.md §1 and §3): the matching encoder and the
//! MnasNet feature pyramid with the view-direction encoding.
//!
//! Each stage owns its weights and intermediate tensors and can append its
//! nodes to a caller's [`Graph`](crate::vk::Graph) (`record`), so the
//! per-keyframe work is one recorded graph; `run`-style helpers compile a
//! graph of their own for standalone use and benchmarks.

mod matching;
mod pyramid;

pub use matching::MatchingEncoder;
pub use pyramid::FeaturePyramid;

use crate::error::{Error, Result};

/// Input sizes must be multiples of 32 (five stride-2 stages).
pub fn check_size(height: usize, width: usize) -> Result<()> {
    if height == 0 || width == 0 || height % 32 != 0 || width % 32 != 0 {
        return Err(Error::invalid(
            format!("image size {width}x{height}"),
            "width and height must be non-zero multiples of 32 (resize the input)",
        ));
    }
    Ok(())
}

/// Uploads an RGB8 image (H·W·3 bytes) as packed RGBA words into `rgba`.
pub(crate) fn upload_rgb(
    rgba: &crate::vk::Tensor,
    height: usize,
    width: usize,
    rgb: &[u8],
    what: &str,
) -> Result<()> {
    if rgb.len() != height * width * 3 {
        return Err(Error::invalid(
            what,
            format!(
                "{} bytes, expected {} ({width}x{height} RGB8)",
                rgb.len(),
                height * width * 3
            ),
        ));
    }
    rgba.write_pod(&crate::ops::image::pack_rgb(rgb))
}
