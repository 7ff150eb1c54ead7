//! The fusion weights of one level: as stored in the model (read by
//! [`FusionWeights::from_model`]) and packed for the fused kernel (the
//! step program, folded LayerNorms).

use crate::error::{Error, Result};
use crate::model::{HostModel, Level};

/// One pre-norm encoder layer's weights, as stored (`[in, out]`).
#[derive(Clone, Debug)]
pub struct LayerWeights {
    pub norm1: (Vec<f32>, Vec<f32>),
    pub norm2: (Vec<f32>, Vec<f32>),
    pub in_proj: (Vec<f32>, Vec<f32>),
    pub out_proj: (Vec<f32>, Vec<f32>),
    pub fc1: (Vec<f32>, Vec<f32>),
    pub fc2: (Vec<f32>, Vec<f32>),
}

/// The fusion weights of one level (docs/design.md §8.3b), unmodified.
#[derive(Clone, Debug)]
pub struct FusionWeights {
    pub level: Level,
    pub cha: usize,
    pub heads: usize,
    /// D + C (the sampled vector); the depth MLP takes one more input.
    pub sample_width: usize,
    pub depth_mlp: (Vec<f32>, Vec<f32>),
    pub proj_tsdf: (Vec<f32>, Vec<f32>),
    pub layers: Vec<LayerWeights>,
    pub norm: (Vec<f32>, Vec<f32>),
}

impl FusionWeights {
    /// Reads `mv_fusion.{level}.*` and `layer_norms.{level}.*`.
    pub fn from_model(model: &HostModel, level: Level) -> Result<FusionWeights> {
        let cfg = model.config();
        let cha = cfg.cha(level);
        let heads = cfg.attn_heads;
        if heads == 0 {
            return Err(mean_mode_error());
        }
        let nin = cfg.depth_planes + cfg.cv_channels + 1;
        let get = |name: String, shape: &[usize]| -> Result<Vec<f32>> {
            Ok(model.get(&name, shape)?.data.clone())
        };
        let p = format!("mv_fusion.{level}");
        let pair = |prefix: &str,
                    wname: &str,
                    bname: &str,
                    inp: usize,
                    out: usize|
         -> Result<(Vec<f32>, Vec<f32>)> {
            Ok((
                get(format!("{prefix}.{wname}"), &[inp, out])?,
                get(format!("{prefix}.{bname}"), &[out])?,
            ))
        };
        let ln = |prefix: String| -> Result<(Vec<f32>, Vec<f32>)> {
            Ok((
                get(format!("{prefix}.weight"), &[cha])?,
                get(format!("{prefix}.bias"), &[cha])?,
            ))
        };
        let mut layers = Vec::new();
        for i in 0..cfg.attn_layers {
            let q = format!("{p}.transformer.encoder_layers.{i}");
            layers.push(LayerWeights {
                norm1: ln(format!("{q}.norm1"))?,
                norm2: ln(format!("{q}.norm2"))?,
                in_proj: pair(
                    &format!("{q}.attn"),
                    "in_proj_weight",
                    "in_proj_bias",
                    cha,
                    3 * cha,
                )?,
                out_proj: pair(&format!("{q}.attn.out_proj"), "weight", "bias", cha, cha)?,
                fc1: pair(&format!("{q}.mlp.fc1"), "weight", "bias", cha, 2 * cha)?,
                fc2: pair(&format!("{q}.mlp.fc2"), "weight", "bias", 2 * cha, cha)?,
            });
        }
        Ok(FusionWeights {
            level,
            cha,
            heads,
            sample_width: nin - 1,
            depth_mlp: pair(&format!("{p}.depth_mlp"), "weight", "bias", nin, cha)?,
            proj_tsdf: pair(&format!("{p}.proj_tsdf_mlp"), "weight", "bias", cha, 1)?,
            layers,
            norm: ln(format!("layer_norms.{level}"))?,
        })
    }
}

/// The error for attention-free models (docs/design.md §5.10), which this engine omits.
pub(crate) fn mean_mode_error() -> Error {
    Error::invalid(
        "fusion",
        "attn_heads = 0 selects the masked-mean fusion of docs/design.md §5.10, which is not \
         implemented: with the RCCV it yields D + C channels where the UNet input slot expects \
         cha, so the released code cannot run it either",
    )
}

/// Packed device form of one level's fusion weights.
pub(super) struct Packed {
    /// Linear weights `[out][width]` per step, storage dtype on upload.
    pub(super) weights: Vec<f32>,
    /// Biases `[out]` per step, then the level LayerNorm γ, β (f32).
    pub(super) biases: Vec<f32>,
    pub(super) program: Vec<u32>,
    pub(super) n_steps: u32,
    /// Float offset of the level LayerNorm γ (then β) in `biases`.
    pub(super) ln: u32,
    /// Depth-MLP input width D + C + 1, padded to a multiple of 8.
    pub(super) nin: usize,
    pub(super) cha: usize,
}

const STEP_WORDS: usize = 12;
const STEP_LINEAR: u32 = 0;
const STEP_STATS: u32 = 1;
const STEP_ATTN: u32 = 2;
const MODE_STORE: u32 = 0;
const MODE_ACC: u32 = 1;
const MODE_RELU: u32 = 2;
/// Register sections of fusion_tile.comp (floats within a row slot).
const OFF_X: u32 = 0;
const OFF_H: u32 = 96;
const OFF_T: u32 = 192;

impl Packed {
    /// A linear step (`w` is `[inp, out]`, as stored in the model). `class`
    /// selects the kernel's compile-time input width (0: [`Packed::nin`],
    /// 1: cha) that `inp` is padded to; the kernel reads W transposed,
    /// `[out][width]`, padded with zeros (their inputs are finite registers).
    #[allow(clippy::too_many_arguments)]
    fn linear(
        &mut self,
        w: &[f32],
        b: &[f32],
        inp: usize,
        out: usize,
        class: u32,
        src: u32,
        norm: bool,
        dst: u32,
        mode: u32,
    ) {
        let width = if class == 0 { self.nin } else { self.cha };
        let w_off = self.weights.len() as u32;
        for o in 0..out {
            for i in 0..width {
                self.weights
                    .push(if i < inp { w[i * out + o] } else { 0.0 });
            }
        }
        let b_off = self.biases.len() as u32;
        self.biases.extend_from_slice(&b[..out]);
        let step = [
            STEP_LINEAR,
            src,
            u32::from(norm),
            width as u32,
            w_off,
            0,
            out as u32,
            b_off,
            dst,
            mode,
            class,
            0,
        ];
        self.program.extend_from_slice(&step);
        self.n_steps += 1;
    }

    fn step(&mut self, kind: u32) {
        let mut s = [0u32; STEP_WORDS];
        s[0] = kind;
        self.program.extend_from_slice(&s);
        self.n_steps += 1;
    }
}

/// The linear weights as uniform-buffer windows for fusion_tile.comp's
/// `WEIGHTS_UBO` build, and the program that reads them.
pub(super) struct Windows {
    /// The step program with every linear step inside one window: a step
    /// wider than a window is split into runs of its outputs (each output is
    /// computed as before, so the results do not change). Word 5 of a
    /// linear step is its window, word 11 its first uvec4 in the window.
    pub(super) program: Vec<u32>,
    pub(super) n_steps: u32,
    /// The windows back to back, each from a multiple of the offset
    /// alignment (values in f32; uploaded in the storage dtype).
    pub(super) data: Vec<f32>,
    /// Byte offset and size of each window in `data`.
    pub(super) ranges: Vec<(u64, u64)>,
}

/// Bytes of one uvec4 of the uniform windows.
const UVEC4: usize = 16;

impl Packed {
    /// The weights as at most `max_windows` uniform windows of at most
    /// `range` bytes (and the shader's 64 KiB), starting at multiples of
    /// `align` bytes, for weights of `esize` bytes; why not where they do
    /// not fit.
    pub(super) fn windows(
        &self,
        esize: usize,
        range: u64,
        align: u64,
        max_windows: usize,
    ) -> std::result::Result<Windows, String> {
        let cap = (range.min(65_536) as usize) / esize;
        let align = (align.max(UVEC4 as u64) as usize).div_ceil(esize);
        let mut w = Windows {
            program: Vec::with_capacity(self.program.len()),
            n_steps: 0,
            data: Vec::new(),
            ranges: Vec::new(),
        };
        let mut start = 0usize;
        for step in self.program.chunks(STEP_WORDS) {
            if step[0] != STEP_LINEAR {
                w.program.extend_from_slice(step);
                w.n_steps += 1;
                continue;
            }
            let (width, out) = (step[3] as usize, step[6] as usize);
            let per = cap / width;
            if per == 0 {
                return Err(format!(
                    "one output's {width} weights exceed a uniform window of {cap}"
                ));
            }
            for o0 in (0..out).step_by(per) {
                let n = per.min(out - o0);
                let len = n * width;
                if w.data.len() - start + len > cap {
                    w.ranges.push(window_range(start, w.data.len(), esize));
                    w.data.resize(w.data.len().next_multiple_of(align), 0.0);
                    start = w.data.len();
                }
                let from = step[4] as usize + o0 * width;
                let mut s = [0u32; STEP_WORDS];
                s.copy_from_slice(step);
                s[5] = w.ranges.len() as u32;
                s[6] = n as u32;
                s[7] += o0 as u32;
                s[8] += o0 as u32;
                s[11] = ((w.data.len() - start) * esize / UVEC4) as u32;
                w.data.extend_from_slice(&self.weights[from..from + len]);
                w.program.extend_from_slice(&s);
                w.n_steps += 1;
            }
        }
        w.ranges.push(window_range(start, w.data.len(), esize));
        if w.ranges.len() > max_windows {
            return Err(format!(
                "the weights need {} uniform windows of {} bytes, the kernel binds {max_windows}",
                w.ranges.len(),
                cap * esize
            ));
        }
        Ok(w)
    }
}

/// The byte range of the window of elements `[start, end)`.
fn window_range(start: usize, end: usize, esize: usize) -> (u64, u64) {
    ((start * esize) as u64, ((end - start) * esize) as u64)
}

/// Folds a preceding LayerNorm's affine (γ, β) into a linear layer:
/// W' = diag(γ)·W, b' = b + β·W (both `[in, out]`).
fn fold_norm(w: &[f32], b: &[f32], gamma: &[f32], beta: &[f32]) -> (Vec<f32>, Vec<f32>) {
    let out = b.len();
    let mut w2 = w.to_vec();
    let mut b2: Vec<f64> = b.iter().map(|v| f64::from(*v)).collect();
    for (i, (gi, bi)) in gamma.iter().zip(beta).enumerate() {
        for o in 0..out {
            w2[i * out + o] = w[i * out + o] * gi;
            b2[o] += f64::from(*bi) * f64::from(w[i * out + o]);
        }
    }
    (w2, b2.into_iter().map(|v| v as f32).collect())
}

pub(super) fn pack(wts: &FusionWeights) -> Packed {
    let cha = wts.cha;
    let mut pk = Packed {
        weights: Vec::new(),
        biases: Vec::new(),
        program: Vec::new(),
        n_steps: 0,
        ln: 0,
        nin: (wts.sample_width + 1).div_ceil(8) * 8,
        cha,
    };
    let nin = wts.sample_width + 1;
    pk.linear(
        &wts.depth_mlp.0,
        &wts.depth_mlp.1,
        nin,
        cha,
        0,
        OFF_X,
        false,
        OFF_H,
        MODE_STORE,
    );
    let scale = 1.0 / ((cha / wts.heads) as f32).sqrt();
    for l in &wts.layers {
        pk.step(STEP_STATS);
        let (mut w, mut b) = fold_norm(&l.in_proj.0, &l.in_proj.1, &l.norm1.0, &l.norm1.1);
        // Q columns [0, cha) carry the attention scale.
        for i in 0..cha {
            for o in 0..cha {
                w[i * 3 * cha + o] *= scale;
            }
        }
        for v in b.iter_mut().take(cha) {
            *v *= scale;
        }
        pk.linear(&w, &b, cha, 3 * cha, 1, OFF_H, true, OFF_T, MODE_STORE);
        pk.step(STEP_ATTN);
        pk.linear(
            &l.out_proj.0,
            &l.out_proj.1,
            cha,
            cha,
            1,
            OFF_X,
            false,
            OFF_H,
            MODE_ACC,
        );
        pk.step(STEP_STATS);
        let (w, b) = fold_norm(&l.fc1.0, &l.fc1.1, &l.norm2.0, &l.norm2.1);
        pk.linear(&w, &b, cha, 2 * cha, 1, OFF_H, true, OFF_T, MODE_RELU);
        // fc2 (2·cha inputs) as two cha halves accumulating into H.
        let (lo, hi) = l.fc2.0.split_at(cha * cha);
        pk.linear(lo, &l.fc2.1, cha, cha, 1, OFF_T, false, OFF_H, MODE_ACC);
        pk.linear(
            hi,
            &vec![0.0; cha],
            cha,
            cha,
            1,
            OFF_T + cha as u32,
            false,
            OFF_H,
            MODE_ACC,
        );
    }
    pk.linear(
        &wts.proj_tsdf.0,
        &wts.proj_tsdf.1,
        cha,
        1,
        1,
        OFF_H,
        false,
        OFF_T,
        MODE_STORE,
    );
    pk.ln = pk.biases.len() as u32;
    pk.biases.extend_from_slice(&wts.norm.0);
    pk.biases.extend_from_slice(&wts.norm.1);
    pk
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Distinct values (their index), so a misplaced weight is seen.
    fn seq(n: usize, from: &mut f32) -> Vec<f32> {
        (0..n)
            .map(|_| {
                *from += 1.0;
                *from
            })
            .collect()
    }

    fn weights(cha: usize, sample_width: usize, layers: usize) -> FusionWeights {
        let mut k = 0.0;
        let mut pair = |i: usize, o: usize| (seq(i * o, &mut k), seq(o, &mut k));
        let nin = sample_width + 1;
        let depth_mlp = pair(nin, cha);
        let proj_tsdf = pair(cha, 1);
        let norm = pair(1, cha);
        let layers = (0..layers)
            .map(|_| LayerWeights {
                norm1: pair(1, cha),
                norm2: pair(1, cha),
                in_proj: pair(cha, 3 * cha),
                out_proj: pair(cha, cha),
                fc1: pair(cha, 2 * cha),
                fc2: pair(2 * cha, cha),
            })
            .collect();
        FusionWeights {
            level: Level::Coarse,
            cha,
            heads: 2,
            sample_width,
            depth_mlp,
            proj_tsdf,
            layers,
            norm,
        }
    }

    /// Every output of every linear step lands in exactly one window run,
    /// with its weights, bias and destination; windows stay within the
    /// range and start aligned.
    #[test]
    fn windows_hold_every_output_once() {
        let pk = pack(&weights(24, 9, 2));
        for (esize, range, align) in [(2usize, 1024u64, 64u64), (4, 1024, 256), (2, 65_536, 16)] {
            let w = pk.windows(esize, range, align, 99).unwrap();
            assert_eq!(w.program.len(), w.n_steps as usize * STEP_WORDS);
            for &(off, bytes) in &w.ranges {
                assert!(
                    bytes > 0 && bytes <= range && off % align == 0,
                    "{off} {bytes}"
                );
            }
            let mut lin = w.program.chunks(STEP_WORDS).filter(|s| s[0] == STEP_LINEAR);
            let mut runs = 0;
            for step in pk
                .program
                .chunks(STEP_WORDS)
                .filter(|s| s[0] == STEP_LINEAR)
            {
                let width = step[3] as usize;
                let mut next = 0u32;
                while next < step[6] {
                    let r = lin.next().expect("a run for every output");
                    runs += 1;
                    assert_eq!(
                        (r[1], r[2], r[3], r[9], r[10]),
                        (step[1], step[2], step[3], step[9], step[10])
                    );
                    assert_eq!((r[7], r[8]), (step[7] + next, step[8] + next));
                    let (off, bytes) = w.ranges[r[5] as usize];
                    let at = (off as usize + r[11] as usize * UVEC4) / esize;
                    let len = r[6] as usize * width;
                    assert!((r[11] as usize * UVEC4 + len * esize) as u64 <= bytes);
                    let from = step[4] as usize + next as usize * width;
                    assert_eq!(w.data[at..at + len], pk.weights[from..from + len]);
                    next += r[6];
                }
                assert_eq!(next, step[6]);
            }
            assert!(lin.next().is_none());
            let other = pk
                .program
                .chunks(STEP_WORDS)
                .filter(|s| s[0] != STEP_LINEAR)
                .count();
            assert_eq!(w.n_steps as usize, other + runs);
            if range == 1024 {
                assert!(w.ranges.len() > 1, "1 KiB windows split the weights");
            }
        }
    }

    #[test]
    fn windows_refuse_what_does_not_fit() {
        let pk = pack(&weights(24, 9, 2));
        let e = pk
            .windows(2, 1024, 64, 2)
            .err()
            .expect("two windows are too few");
        assert!(
            e.contains("uniform windows") && e.contains("binds 2"),
            "{e}"
        );
        let e = pk
            .windows(4, 64, 16, 99)
            .err()
            .expect("a row wider than a window");
        assert!(e.contains("exceed a uniform window"), "{e}");
    }
}
