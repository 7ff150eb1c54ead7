//! CPU f32 twin of the RCCV of one level (docs/design.md §4), for tests.

use crate::error::Result;
use crate::model::{HostModel, Level};
use crate::ops::conv2d::{self, Act, Conv2dShape};

/// CPU twin of one level (f32): the resize, both convs and the layout, for
/// tests. `cv` `[C, D, cv_h, cv_w]`, `feat` `[cha, h, w]`; returns
/// (F_cr as `[h][w][D]`, ctx as `[D][h][w][C]`).
#[allow(clippy::too_many_arguments)]
pub fn reference(
    model: &HostModel,
    level: Level,
    cv: &[f32],
    cv_size: (usize, usize),
    feat: &[f32],
    h: usize,
    w: usize,
) -> Result<(Vec<f32>, Vec<f32>)> {
    let cfg = model.config();
    let (d, c, cha) = (cfg.depth_planes, cfg.cv_channels, cfg.cha(level));
    let name = level.name();
    let (ch, cw) = cv_size;
    let hw = h * w;
    let sy = |y: usize| ((y as f32 * (ch as f32 / h as f32)).floor() as usize).min(ch - 1);
    let sx = |x: usize| ((x as f32 * (cw as f32 / w as f32)).floor() as usize).min(cw - 1);
    // resized CV [C, D, h, w]
    let mut cvr = vec![0f32; c * d * hw];
    for q in 0..c * d {
        for y in 0..h {
            for x in 0..w {
                cvr[q * hw + y * w + x] = cv[q * ch * cw + sy(y) * cw + sx(x)];
            }
        }
    }
    let mut cat = cvr[(c - 1) * d * hw..c * d * hw].to_vec();
    cat.extend_from_slice(feat);
    let enc_shape = Conv2dShape::same(d + cha, d + cha, 3, 1).act(Act::Leaky(0.2));
    let ew = model.get(
        &format!("cv_global_encoder.{name}.0.weight"),
        &[(d + cha) * 9, d + cha],
    )?;
    let eb = model.get(&format!("cv_global_encoder.{name}.0.bias"), &[d + cha])?;
    let genc = conv2d::reference(
        &enc_shape,
        &conv2d::HostConv {
            weight: &ew.data,
            bias: Some(&eb.data),
            prologue: None,
        },
        &cat,
        h,
        w,
        None,
    );
    // grouped conv input per group g: [F' (cha), CV_l[:, g] (C)]
    let uw = model.get(
        &format!("unshared_conv.{name}.weight"),
        &[(cha + c) * 9, d * c],
    )?;
    let ub = model.get(&format!("unshared_conv.{name}.bias"), &[d * c])?;
    let mut xin = vec![0f32; d * (cha + c) * hw];
    for g in 0..d {
        let base = g * (cha + c) * hw;
        xin[base..base + cha * hw].copy_from_slice(&genc[d * hw..(d + cha) * hw]);
        for q in 0..c {
            let src = (q * d + g) * hw;
            xin[base + (cha + q) * hw..base + (cha + q + 1) * hw]
                .copy_from_slice(&cvr[src..src + hw]);
        }
    }
    let gshape = Conv2dShape::same(d * (cha + c), d * c, 3, 1).groups(d);
    let y = conv2d::reference(
        &gshape,
        &conv2d::HostConv {
            weight: &uw.data,
            bias: Some(&ub.data),
            prologue: None,
        },
        &xin,
        h,
        w,
        None,
    );
    let mut ray = vec![0f32; hw * d];
    let mut ctx = vec![0f32; d * hw * c];
    for p in 0..hw {
        for dd in 0..d {
            ray[p * d + dd] = genc[dd * hw + p];
        }
    }
    for g in 0..d {
        for p in 0..hw {
            for cc in 0..c {
                ctx[(g * hw + p) * c + cc] = y[(g * c + cc) * hw + p];
            }
        }
    }
    Ok((ray, ctx))
}
