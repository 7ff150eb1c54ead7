//! [`ModelConfig`]: the hyper-parameters of one converted network.

use serde::{Deserialize, Serialize};

use super::ModelError;

/// Upper bound accepted for every channel / plane / view count of a config.
///
/// It keeps every shape product far inside `usize` and refuses absurd files before any allocation.
pub const MAX_DIM: usize = 4096;

/// One of the three reconstruction levels.
#[derive(Clone, Copy, Debug, PartialEq, Eq, PartialOrd, Ord, Hash, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Level {
    /// 1/16 image scale, 0.16 m voxels in the released model.
    Coarse,
    /// 1/8 image scale, 0.08 m voxels in the released model.
    Medium,
    /// 1/4 image scale, 0.04 m voxels in the released model.
    Fine,
}

impl Level {
    /// The levels in processing order.
    pub const ALL: [Level; 3] = [Level::Coarse, Level::Medium, Level::Fine];

    /// The state-dict spelling (`coarse`, `medium`, `fine`).
    pub fn name(self) -> &'static str {
        match self {
            Level::Coarse => "coarse",
            Level::Medium => "medium",
            Level::Fine => "fine",
        }
    }

    /// Position in [`Level::ALL`]; indexes the per-level arrays of [`ModelConfig`].
    pub fn index(self) -> usize {
        self as usize
    }

    /// The image downsampling of this level's 2D features (16 / 8 / 4).
    pub const fn image_stride(self) -> usize {
        match self {
            Level::Coarse => 16,
            Level::Medium => 8,
            Level::Fine => 4,
        }
    }

    /// This level's feature-map size `(h, w)` for an `h × w` image.
    pub const fn feature_size(self, h: usize, w: usize) -> (usize, usize) {
        (h / self.image_stride(), w / self.image_stride())
    }

    /// [`Level::feature_size`] of every level, in [`Level::ALL`] order.
    pub fn feature_sizes(h: usize, w: usize) -> [(usize, usize); 3] {
        Level::ALL.map(|l| l.feature_size(h, w))
    }

    /// The level before this one, whose UNet output and logit feed this level's UNet.
    pub fn previous(self) -> Option<Level> {
        match self {
            Level::Coarse => None,
            Level::Medium => Some(Level::Coarse),
            Level::Fine => Some(Level::Medium),
        }
    }
}

impl std::fmt::Display for Level {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(self.name())
    }
}

/// Element type of the float tensors in a model file.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Hash, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum StorageDtype {
    /// IEEE half precision (the default: half the size, the engine's FP16 mode).
    #[default]
    F16,
    /// IEEE single precision (for the engine's FP32 parity mode).
    F32,
}

impl StorageDtype {
    /// Bytes per stored element.
    pub fn size(self) -> usize {
        match self {
            StorageDtype::F16 => 2,
            StorageDtype::F32 => 4,
        }
    }

    /// Lower-case name, as written in the config (`f16`, `f32`).
    pub fn name(self) -> &'static str {
        match self {
            StorageDtype::F16 => "f16",
            StorageDtype::F32 => "f32",
        }
    }
}

impl std::fmt::Display for StorageDtype {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(self.name())
    }
}

impl std::str::FromStr for StorageDtype {
    type Err = String;

    fn from_str(s: &str) -> Result<Self, Self::Err> {
        match s.to_ascii_lowercase().as_str() {
            "f16" | "fp16" | "half" => Ok(StorageDtype::F16),
            "f32" | "fp32" | "float" => Ok(StorageDtype::F32),
            other => Err(format!("unknown dtype {other:?} (expected f16 or f32)")),
        }
    }
}

/// Where a model file came from.
#[derive(Clone, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Provenance {
    /// File name (no directory) of the checkpoint the model was converted from.
    pub source_file: String,
    /// Lower-case hex SHA-256 of that checkpoint file.
    pub source_sha256: String,
    /// Name and version of the converter, e.g. `cvrecon-convert 0.1.0`.
    pub converter: String,
}

/// `v` widened to the float64 of its shortest decimal spelling (0.04f32 → 0.04, not
/// 0.03999999910593033). The config stores lengths as f32, but the reference computes the scene
/// grid in float64 from decimal constants; widening the f32 bits instead moves coarse voxel
/// positions off the goldens by an ulp.
pub fn decimal_f64(v: f32) -> f64 {
    v.to_string().parse().unwrap_or(f64::from(v))
}

/// Lower-case hex SHA-256 of `bytes` (the form of [`Provenance::source_sha256`]).
pub fn sha256_hex(bytes: &[u8]) -> String {
    use sha2::{Digest, Sha256};
    Sha256::digest(bytes)
        .iter()
        .map(|b| format!("{b:02x}"))
        .collect()
}

/// The hyper-parameters of a CVRecon network, stored as JSON in a model file's metadata.
///
/// Symbols follow docs/design.md: D = [`depth_planes`](Self::depth_planes), C =
/// [`cv_channels`](Self::cv_channels), K = [`source_views`](Self::source_views),
/// F = [`matching_channels`](Self::matching_channels), cha_ℓ =
/// [`feature_channels`](Self::feature_channels), b_ℓ = [`unet_base`](Self::unet_base).
/// Per-level arrays are indexed by [`Level::index`] (coarse, medium, fine).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ModelConfig {
    /// D: cost-volume depth planes (32 reduced, 64 released).
    pub depth_planes: usize,
    /// C: cost-volume channels, the output width of the cost-volume MLP (1 reduced, 7 released).
    pub cv_channels: usize,
    /// K: source views per keyframe; the MLP input width is `F + 4 + (F + 10)·K` (202 for K = 7).
    pub source_views: usize,
    /// F: matching-feature channels (16).
    pub matching_channels: usize,
    /// Attention heads of the fusion transformers (2).
    pub attn_heads: usize,
    /// Encoder layers of each fusion transformer (2).
    pub attn_layers: usize,
    /// cha_ℓ: 2D feature channels per level (80 / 40 / 24).
    pub feature_channels: [usize; 3],
    /// b_ℓ: SPVCNN base width per level (32 / 16 / 8).
    pub unet_base: [usize; 3],
    /// Nearest and farthest cost-volume plane depth in metres (0.25, 5.0).
    pub depth_range: [f32; 2],
    /// Image normalisation mean, RGB, 0–255 units.
    pub pixel_mean: [f32; 3],
    /// Image normalisation standard deviation, RGB, 0–255 units.
    pub pixel_std: [f32; 3],
    /// Voxel size per level in metres (0.16 / 0.08 / 0.04).
    pub voxel_sizes: [f32; 3],
    /// Element type of the stored float tensors.
    pub dtype: StorageDtype,
    /// Source checkpoint and converter.
    pub provenance: Provenance,
}

impl ModelConfig {
    /// Depth range of the released model (metres).
    pub const DEPTH_RANGE: [f32; 2] = [0.25, 5.0];
    /// ScanNet image mean used by both 2D branches.
    pub const PIXEL_MEAN: [f32; 3] = [127.71, 114.66, 99.32];
    /// ScanNet image standard deviation used by both 2D branches.
    pub const PIXEL_STD: [f32; 3] = [75.31, 73.53, 71.66];
    /// Voxel sizes of the released model (metres).
    pub const VOXEL_SIZES: [f32; 3] = [0.16, 0.08, 0.04];
    /// Attention heads used when a checkpoint does not record them.
    pub const DEFAULT_ATTN_HEADS: usize = 2;

    /// The released architecture (K = 7, F = 16, 2 heads, 2 layers, cha 80/40/24, UNet bases
    /// 32/16/8, the released depth range, normalisation and voxel sizes) with `depth_planes` D
    /// and `cv_channels` C: 32 × 1 is the reduced model, 64 × 7 the released one.
    pub fn released(
        depth_planes: usize,
        cv_channels: usize,
        dtype: StorageDtype,
        provenance: Provenance,
    ) -> ModelConfig {
        ModelConfig {
            depth_planes,
            cv_channels,
            source_views: 7,
            matching_channels: 16,
            attn_heads: Self::DEFAULT_ATTN_HEADS,
            attn_layers: 2,
            feature_channels: [80, 40, 24],
            unet_base: [32, 16, 8],
            depth_range: Self::DEPTH_RANGE,
            pixel_mean: Self::PIXEL_MEAN,
            pixel_std: Self::PIXEL_STD,
            voxel_sizes: Self::VOXEL_SIZES,
            dtype,
            provenance,
        }
    }

    /// cha_ℓ, the 2D feature width of `level`.
    pub fn cha(&self, level: Level) -> usize {
        self.feature_channels[level.index()]
    }

    /// b_ℓ, the SPVCNN base width of `level`.
    pub fn base(&self, level: Level) -> usize {
        self.unet_base[level.index()]
    }

    /// Width of the cost-volume MLP input: `F·(1+K) + (1+K) + 3·(1+K) + 3·K + 3·K` = `F + 4 + (F+10)·K`.
    pub fn mlp_input_width(&self) -> usize {
        let (f, k) = (self.matching_channels, self.source_views);
        f + 4 + (f + 10) * k
    }

    /// The voxel size of `level` in float64, as the decimal the config spells (see
    /// [`decimal_f64`]): the scene geometry (bounds, tiles, coarse positions) is computed in
    /// float64 from it, as the reference does from its decimal constants.
    pub fn voxel_size_f64(&self, level: Level) -> f64 {
        decimal_f64(self.voxel_sizes[level.index()])
    }

    /// SPVCNN output width of `level` (3·b_ℓ).
    pub fn unet_out_channels(&self, level: Level) -> usize {
        3 * self.base(level)
    }

    /// SPVCNN input width of `level`: [previous UNet output, fused feature, previous logit].
    pub fn unet_in_channels(&self, level: Level) -> usize {
        match level.previous() {
            None => self.cha(level),
            Some(prev) => self.unet_out_channels(prev) + self.cha(level) + 1,
        }
    }

    /// Checks that the config describes a network this engine supports.
    pub fn validate(&self) -> Result<(), ModelError> {
        fn bad(field: &'static str, reason: impl Into<String>) -> ModelError {
            ModelError::InvalidConfig {
                field,
                reason: reason.into(),
            }
        }
        let counts: [(&'static str, usize, usize); 6] = [
            ("depth_planes", self.depth_planes, 2),
            ("cv_channels", self.cv_channels, 1),
            ("source_views", self.source_views, 1),
            ("matching_channels", self.matching_channels, 1),
            ("attn_heads", self.attn_heads, 1),
            ("attn_layers", self.attn_layers, 1),
        ];
        for (field, value, min) in counts {
            if !(min..=MAX_DIM).contains(&value) {
                return Err(bad(field, format!("{value} is outside {min}..={MAX_DIM}")));
            }
        }
        for (field, values) in [
            ("feature_channels", self.feature_channels),
            ("unet_base", self.unet_base),
        ] {
            if let Some(v) = values.iter().find(|v| !(1..=MAX_DIM).contains(*v)) {
                return Err(bad(field, format!("{v} is outside 1..={MAX_DIM}")));
            }
        }
        for level in Level::ALL {
            if self.cha(level) % self.attn_heads != 0 {
                return Err(bad(
                    "attn_heads",
                    format!(
                        "{} heads do not divide the {level} width {}",
                        self.attn_heads,
                        self.cha(level)
                    ),
                ));
            }
        }
        let [near, far] = self.depth_range;
        if !(near.is_finite() && far.is_finite() && 0.0 < near && near < far) {
            return Err(bad(
                "depth_range",
                format!("[{near}, {far}] is not 0 < near < far"),
            ));
        }
        let positive =
            |field, values: &[f32]| match values.iter().find(|v| !(v.is_finite() && **v > 0.0)) {
                Some(v) => Err(bad(field, format!("{v} is not a positive finite number"))),
                None => Ok(()),
            };
        positive("pixel_std", &self.pixel_std)?;
        positive("voxel_sizes", &self.voxel_sizes)?;
        // Each level upsamples the previous one by 2 per axis (8 children per voxel at
        // 2·index + offset), so the voxel size halves from level to level.
        for l in 1..3 {
            let (prev, size) = (self.voxel_sizes[l - 1], self.voxel_sizes[l]);
            if ((prev / size) - 2.0).abs() > 1e-5 {
                return Err(bad(
                    "voxel_sizes",
                    format!(
                        "{:?}: each level's voxel size must be half the previous one's \
                         ({prev} → {size})",
                        self.voxel_sizes
                    ),
                ));
            }
        }
        if let Some(v) = self.pixel_mean.iter().find(|v| !v.is_finite()) {
            return Err(bad("pixel_mean", format!("{v} is not finite")));
        }
        let sha = &self.provenance.source_sha256;
        if sha.len() != 64 || !sha.bytes().all(|b| b.is_ascii_hexdigit()) {
            return Err(bad(
                "provenance.source_sha256",
                format!("{sha:?} is not 64 hex digits"),
            ));
        }
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn config() -> ModelConfig {
        let provenance = Provenance {
            source_file: "test".into(),
            source_sha256: sha256_hex(b"test"),
            converter: "test".into(),
        };
        ModelConfig::released(32, 1, StorageDtype::F16, provenance)
    }

    #[test]
    fn voxel_sizes_halve_per_level() -> Result<(), ModelError> {
        let mut c = config();
        c.validate()?;
        c.voxel_sizes = [0.3, 0.15, 0.075];
        c.validate()?;
        c.voxel_sizes = [0.16, 0.08, 0.05];
        let e = c
            .validate()
            .err()
            .map(|e| e.to_string())
            .unwrap_or_default();
        assert!(e.contains("voxel_sizes") && e.contains("half"), "{e}");
        Ok(())
    }

    #[test]
    fn voxel_sizes_widen_to_their_decimal() {
        // Bit identities: the grid must reproduce the reference's float64 values exactly.
        let bits = |v: f64| v.to_bits();
        let c = config();
        assert_eq!(bits(c.voxel_size_f64(Level::Fine)), bits(0.04));
        assert_eq!(bits(c.voxel_size_f64(Level::Coarse)), bits(0.16));
        // The f32 bits widened are not the decimal: the reason for decimal_f64.
        assert_ne!(bits(f64::from(0.04f32)), bits(0.04));
        assert_eq!(bits(decimal_f64(0.075)), bits(0.075));
        // Narrowing back gives the config's f32 again.
        for v in [0.04f32, 0.3, 1e-7, 123.456, f32::MAX] {
            assert_eq!((decimal_f64(v) as f32).to_bits(), v.to_bits(), "{v}");
        }
    }
}
