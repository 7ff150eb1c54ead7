//! Procedural, seeded textures in surface coordinates (std only).
//!
//! Every albedo is a pure function of (surface, surface coordinates in metres,
//! seed), so it is the same from every view; the patterns (stripes, bricks,
//! tiles, checkers, planks, books, value noise) have detail from ~1 cm to
//! ~0.5 m, enough for multi-view matching at 1–4 m.

use super::geometry::{Material, Surface, FURNITURE, ROOM_MAX};

pub type Rgb = [f64; 3];

/// SplitMix64 finaliser.
#[inline]
pub(crate) fn mix64(mut z: u64) -> u64 {
    z = z.wrapping_add(0x9E37_79B9_7F4A_7C15);
    z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
    z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
    z ^ (z >> 31)
}

/// Hash of an integer lattice point and a seed (lowbias32 finaliser; only the low 32 bits of
/// the coordinates matter, far beyond the room's extent).
#[inline]
fn hash(i: i64, j: i64, seed: u64) -> u32 {
    let mut h = (i as u32).wrapping_mul(0x8DA6_B343)
        ^ (j as u32).wrapping_mul(0xD816_3841)
        ^ (seed as u32)
        ^ ((seed >> 32) as u32).wrapping_mul(0xCB1A_B31F);
    h ^= h >> 16;
    h = h.wrapping_mul(0x7FEB_352D);
    h ^= h >> 15;
    h = h.wrapping_mul(0x846C_A68B);
    h ^ (h >> 16)
}

/// Uniform in [0, 1) from a lattice point.
#[inline]
fn h01(i: i64, j: i64, seed: u64) -> f64 {
    f64::from(hash(i, j, seed) >> 8) * (1.0 / (1u32 << 24) as f64)
}

#[inline]
fn fade(t: f64) -> f64 {
    t * t * t * (t * (t * 6.0 - 15.0) + 10.0)
}

#[inline]
fn lerp(a: f64, b: f64, t: f64) -> f64 {
    a + (b - a) * t
}

#[inline]
fn mixc(a: Rgb, b: Rgb, t: f64) -> Rgb {
    [
        lerp(a[0], b[0], t),
        lerp(a[1], b[1], t),
        lerp(a[2], b[2], t),
    ]
}

#[inline]
fn mulc(a: Rgb, s: f64) -> Rgb {
    [a[0] * s, a[1] * s, a[2] * s]
}

/// ⌊x⌋ for |x| < 2⁶³ without the libm call that `f64::floor` is on baseline x86-64.
#[inline]
fn ifloor(x: f64) -> i64 {
    let i = x as i64;
    if (i as f64) > x {
        i - 1
    } else {
        i
    }
}

/// Value noise in [0, 1) with quintic interpolation, lattice spacing 1.
fn noise(x: f64, y: f64, seed: u64) -> f64 {
    let (i, j) = (ifloor(x), ifloor(y));
    let (u, v) = (fade(x - i as f64), fade(y - j as f64));
    let a = lerp(h01(i, j, seed), h01(i + 1, j, seed), u);
    let b = lerp(h01(i, j + 1, seed), h01(i + 1, j + 1, seed), u);
    lerp(a, b, v)
}

/// Three octaves of value noise at base frequency `freq` (cycles per metre), in [0, 1).
fn fbm(x: f64, y: f64, freq: f64, seed: u64) -> f64 {
    let mut sum = 0.0;
    let mut amp = 0.5;
    let mut f = freq;
    let mut norm = 0.0;
    for o in 0..3u64 {
        sum += amp * noise(x * f, y * f, seed.wrapping_add(o * 0x51));
        norm += amp;
        amp *= 0.5;
        f *= 2.03;
    }
    sum / norm
}

/// A palette colour picked by a hash in [0, 1).
fn pick(palette: &[Rgb], h: f64) -> Rgb {
    let n = palette.len();
    palette[((h * n as f64) as usize).min(n - 1)]
}

/// Distance to the nearest grid line of spacing `p` (in the same units).
#[inline]
fn line_dist(x: f64, p: f64) -> f64 {
    let r = x.rem_euclid(p);
    r.min(p - r)
}

/// Whether (s, t) lies in the rectangle [s0, s1] × [t0, t1].
#[inline]
fn inside(s: f64, t: f64, s0: f64, s1: f64, t0: f64, t1: f64) -> bool {
    (s0..=s1).contains(&s) && (t0..=t1).contains(&t)
}

/// The albedo of `surface` at surface coordinates (s, t) (metres).
pub fn albedo(surface: Surface, s: f64, t: f64, seed: u64) -> Rgb {
    let seed = mix64(seed ^ 0xC0DE_D3E0);
    match surface {
        Surface::Room(face) => {
            let seed = seed.wrapping_add(u64::from(face) * 0x1000);
            let wall = match face {
                0 => striped_wallpaper(s, t, seed),
                1 => brick(s, t, seed),
                2 => tiles_and_door(s, t, seed),
                3 => painted_wall(s, t, seed),
                4 => return floor(s, t, seed),
                _ => return ceiling(s, t, seed),
            };
            if t < 0.09 {
                skirting(s, t, seed)
            } else {
                wall
            }
        }
        Surface::Furniture { index, face } => {
            let i = usize::from(index).min(FURNITURE.len() - 1);
            let b = &FURNITURE[i];
            let seed = seed.wrapping_add(0x10_0000 + u64::from(index) * 0x100 + u64::from(face));
            let size = [2.0 * b.half[0], 2.0 * b.half[1], 2.0 * b.half[2]];
            match b.material {
                Material::TableTop => table_top(s, t, face, size, seed),
                Material::Metal => metal(s, t, seed),
                Material::Cabinet => cabinet(s, t, face, size, seed),
                Material::Bookshelf => bookshelf(s, t, face, size, seed),
                Material::Cardboard => cardboard(s, t, face, size, seed),
            }
        }
    }
}

/// West wall: blue/cream vertical stripes, coloured diamonds, a framed picture.
fn striped_wallpaper(s: f64, t: f64, seed: u64) -> Rgb {
    let n = 0.9 + 0.2 * fbm(s, t, 9.0, seed);
    // Framed landscape picture.
    if inside(s, t, 0.55, 1.45, 1.25, 1.85) {
        if !inside(s, t, 0.60, 1.40, 1.30, 1.80) {
            return mulc([0.35, 0.22, 0.10], n);
        }
        let horizon = 1.52 + 0.06 * (fbm(s, 0.0, 3.0, seed ^ 7) - 0.5);
        return if t > horizon {
            mixc(
                [0.45, 0.62, 0.85],
                [0.95, 0.95, 0.98],
                fbm(s, t, 6.0, seed ^ 8),
            )
        } else {
            mixc(
                [0.18, 0.42, 0.15],
                [0.50, 0.55, 0.20],
                fbm(s, t, 14.0, seed ^ 9),
            )
        };
    }
    let cell = 0.36;
    let (ci, cj) = ((s / cell).floor(), (t / cell).floor());
    let (ds, dt) = (s - (ci + 0.5) * cell, t - (cj + 0.5) * cell);
    if ds.abs() + dt.abs() < 0.075 {
        let palette = [
            [0.85, 0.25, 0.20],
            [0.95, 0.75, 0.15],
            [0.20, 0.60, 0.35],
            [0.55, 0.25, 0.60],
        ];
        return mulc(pick(&palette, h01(ci as i64, cj as i64, seed)), n);
    }
    let stripe = (s / 0.11).floor() as i64;
    let base = if stripe % 2 == 0 {
        [0.25, 0.38, 0.68]
    } else {
        [0.92, 0.88, 0.74]
    };
    let edge = line_dist(s, 0.11) < 0.006;
    mulc(if edge { mulc(base, 0.7) } else { base }, n)
}

/// East wall: red brick with mortar, per-brick colour jitter.
fn brick(s: f64, t: f64, seed: u64) -> Rgb {
    let (bw, bh, m) = (0.24, 0.075, 0.011);
    let row = (t / bh).floor();
    let off = if row as i64 % 2 == 0 { 0.0 } else { bw * 0.5 };
    let col = ((s + off) / bw).floor();
    let (ls, lt) = (s + off - col * bw, t - row * bh);
    let n = fbm(s, t, 25.0, seed);
    if ls < m || lt < m {
        return mulc([0.72, 0.70, 0.66], 0.85 + 0.3 * n);
    }
    let h = h01(col as i64, row as i64, seed);
    let base = mixc([0.62, 0.20, 0.14], [0.78, 0.38, 0.22], h);
    let dark = if h01(col as i64, row as i64, seed ^ 3) < 0.12 {
        0.7
    } else {
        1.0
    };
    mulc(base, dark * (0.8 + 0.4 * n))
}

/// South wall: pastel tiles and a wooden door.
fn tiles_and_door(s: f64, t: f64, seed: u64) -> Rgb {
    if inside(s, t, 2.4, 3.3, 0.0, 2.05) {
        let panel = inside(s, t, 2.5, 3.2, 1.1, 1.95) || inside(s, t, 2.5, 3.2, 0.15, 0.95);
        let grain = fbm(s * 0.2, t * 4.0, 6.0, seed ^ 11);
        let base = mulc([0.60, 0.42, 0.25], 0.8 + 0.35 * grain);
        if inside(s, t, 2.47, 2.53, 1.0, 1.06) {
            return [0.85, 0.80, 0.40];
        }
        return if panel { mulc(base, 0.85) } else { base };
    }
    let p = 0.2;
    if line_dist(s, p) < 0.005 || line_dist(t, p) < 0.005 {
        return [0.85, 0.85, 0.82];
    }
    let palette = [
        [0.70, 0.85, 0.90],
        [0.92, 0.80, 0.85],
        [0.85, 0.92, 0.75],
        [0.95, 0.90, 0.70],
    ];
    let (i, j) = ((s / p).floor() as i64, (t / p).floor() as i64);
    mulc(
        pick(&palette, h01(i, j, seed)),
        0.9 + 0.15 * fbm(s, t, 20.0, seed),
    )
}

/// North wall: mottled paint, a band of dots, a mosaic poster and a ring poster.
fn painted_wall(s: f64, t: f64, seed: u64) -> Rgb {
    let n = fbm(s, t, 4.0, seed);
    let fine = fbm(s, t, 30.0, seed ^ 5);
    let paint = mulc([0.80, 0.74, 0.60], 0.72 + 0.35 * n + 0.18 * fine);
    // Mosaic poster.
    if inside(s, t, 0.9, 1.7, 1.15, 1.95) {
        let c = 0.08;
        let (i, j) = ((s / c).floor() as i64, (t / c).floor() as i64);
        let palette = [
            [0.90, 0.20, 0.20],
            [0.15, 0.35, 0.80],
            [0.95, 0.85, 0.20],
            [0.10, 0.10, 0.12],
            [0.95, 0.95, 0.95],
            [0.20, 0.70, 0.40],
        ];
        return pick(&palette, h01(i, j, seed ^ 17));
    }
    // Ring poster with a "text" block.
    if inside(s, t, 2.0, 2.6, 1.2, 2.0) {
        let (cs, ct) = (2.3, 1.68);
        let r = ((s - cs).powi(2) + (t - ct).powi(2)).sqrt();
        if t < 1.40 {
            let line = ((t - 1.22) / 0.03).floor() as i64;
            let word = ((s - 2.05) / 0.045).floor() as i64;
            let ink = (t - 1.22).rem_euclid(0.03) < 0.018
                && (2.05..2.55).contains(&s)
                && h01(word, line, seed ^ 23) < 0.75;
            return if ink {
                [0.10, 0.10, 0.10]
            } else {
                [0.95, 0.94, 0.90]
            };
        }
        let ring = (r / 0.04).floor() as i64;
        return if ring % 2 == 0 {
            [0.95, 0.55, 0.15]
        } else {
            [0.15, 0.20, 0.45]
        };
    }
    // Band of blue dots.
    if (0.95..1.10).contains(&t) {
        let p = 0.1;
        let (ds, dt) = (s.rem_euclid(p) - p * 0.5, t - 1.025);
        if ds * ds + dt * dt < 0.03 * 0.03 {
            return [0.15, 0.30, 0.75];
        }
    }
    paint
}

/// Skirting board along every wall.
fn skirting(s: f64, t: f64, seed: u64) -> Rgb {
    let top = t > 0.075;
    let base = if top {
        [0.70, 0.70, 0.68]
    } else {
        [0.93, 0.92, 0.88]
    };
    mulc(base, 0.92 + 0.12 * fbm(s, t, 15.0, seed ^ 31))
}

/// Floor: wooden planks along x, a rug under the table.
fn floor(x: f64, y: f64, seed: u64) -> Rgb {
    // Rug in front of and under the table.
    if inside(x, y, 1.0, 2.6, 1.55, 2.95) {
        let (rx, ry) = (x - 1.0, y - 1.55);
        if rx < 0.08 || ry < 0.08 || rx > 1.52 || ry > 1.32 {
            return mulc([0.55, 0.12, 0.12], 0.85 + 0.25 * fbm(x, y, 40.0, seed ^ 41));
        }
        let c = 0.14;
        let odd = ((rx / c).floor() as i64 + (ry / c).floor() as i64) % 2 == 0;
        let base = if odd {
            [0.85, 0.78, 0.55]
        } else {
            [0.25, 0.35, 0.55]
        };
        return mulc(base, 0.85 + 0.25 * fbm(x, y, 35.0, seed ^ 43));
    }
    let w = 0.16;
    let row = (y / w).floor();
    let len = 1.1;
    let off = h01(row as i64, 0, seed ^ 47) * len;
    let col = ((x + off) / len).floor();
    let lx = x + off - col * len;
    let ly = y - row * w;
    if ly < 0.006 || lx < 0.006 {
        return [0.18, 0.12, 0.08];
    }
    let tone = h01(col as i64, row as i64, seed ^ 53);
    let base = mixc([0.55, 0.36, 0.20], [0.75, 0.55, 0.33], tone);
    let grain =
        0.5 + 0.5 * (60.0 * ly + 8.0 * fbm(x * 0.3, y * 3.0, 4.0, seed ^ 59) + 10.0 * tone).sin();
    mulc(base, 0.82 + 0.18 * grain + 0.1 * fbm(x, y, 30.0, seed ^ 61))
}

/// Ceiling: square tiles and a lamp panel.
fn ceiling(x: f64, y: f64, seed: u64) -> Rgb {
    if inside(x, y, 1.5, 2.3, 1.3, 2.1) {
        return [0.98, 0.97, 0.92];
    }
    if line_dist(x, 0.6) < 0.012 || line_dist(y, 0.6) < 0.012 {
        return [0.55, 0.55, 0.55];
    }
    mulc([0.88, 0.88, 0.86], 0.85 + 0.2 * fbm(x, y, 25.0, seed))
}

/// Wood grain along s.
fn wood(s: f64, t: f64, seed: u64) -> Rgb {
    let g = 0.5 + 0.5 * (45.0 * t + 6.0 * fbm(s * 0.5, t * 4.0, 3.0, seed)).sin();
    mulc(
        [0.62, 0.42, 0.24],
        0.75 + 0.25 * g + 0.1 * fbm(s, t, 30.0, seed ^ 1),
    )
}

/// Table top: wood, with a sheet of paper (ruled lines) and a green mat on the top face.
fn table_top(s: f64, t: f64, face: u8, size: [f64; 3], seed: u64) -> Rgb {
    if face == 5 {
        if inside(s, t, 0.15, 0.36, 0.12, 0.42) {
            let line = (t - 0.12).rem_euclid(0.02) < 0.002 && t > 0.16;
            return if line {
                [0.45, 0.55, 0.80]
            } else {
                [0.96, 0.96, 0.94]
            };
        }
        if inside(s, t, size[0] - 0.55, size[0] - 0.12, 0.15, 0.52) {
            let grid = line_dist(s, 0.05) < 0.002 || line_dist(t, 0.05) < 0.002;
            return if grid {
                [0.75, 0.90, 0.75]
            } else {
                [0.15, 0.45, 0.25]
            };
        }
    }
    wood(s, t, seed)
}

fn metal(s: f64, t: f64, seed: u64) -> Rgb {
    mulc([0.20, 0.21, 0.23], 0.8 + 0.4 * fbm(s * 5.0, t, 12.0, seed))
}

/// Cabinet: brushed paint (vertical strokes); on the −y face two doors with frames, handles and
/// sticky notes.
fn cabinet(s: f64, t: f64, face: u8, size: [f64; 3], seed: u64) -> Rgb {
    let strokes = fbm(s * 6.0, t * 0.4, 5.0, seed);
    let n = 0.72 + 0.36 * strokes + 0.12 * fbm(s, t, 35.0, seed ^ 2);
    let paint = [0.72, 0.80, 0.78];
    if face != 2 {
        return mulc(paint, n);
    }
    let w = size[0];
    let mid = w * 0.5;
    if line_dist(s - mid, w) < 0.006 || t < 0.08 {
        return mulc([0.30, 0.34, 0.33], n);
    }
    // Sticky notes on a 0.22 m lattice.
    let c = 0.22;
    let (i, j) = ((s / c).floor() as i64, (t / c).floor() as i64);
    if h01(i, j, seed ^ 5) < 0.3 {
        let (os, ot) = (
            i as f64 * c + 0.02 + 0.1 * h01(i, j, seed ^ 6),
            j as f64 * c + 0.02 + 0.1 * h01(i, j, seed ^ 7),
        );
        if inside(s, t, os, os + 0.075, ot, ot + 0.075) {
            let palette = [
                [0.98, 0.90, 0.30],
                [0.95, 0.55, 0.70],
                [0.55, 0.85, 0.95],
                [0.70, 0.95, 0.55],
            ];
            let line = (t - ot).rem_euclid(0.015) < 0.004 && t - ot > 0.012 && t - ot < 0.06;
            let note = pick(&palette, h01(i, j, seed ^ 8));
            return if line { mulc(note, 0.45) } else { note };
        }
    }
    for (a, b) in [(0.05, mid - 0.03), (mid + 0.03, w - 0.05)] {
        for (c, d) in [(0.15, 0.85), (0.95, size[2] - 0.1)] {
            let frame =
                inside(s, t, a, b, c, d) && !inside(s, t, a + 0.03, b - 0.03, c + 0.03, d - 0.03);
            if frame {
                return mulc(paint, 0.7 * n);
            }
        }
    }
    if inside(s, t, mid - 0.09, mid - 0.06, 0.8, 1.0)
        || inside(s, t, mid + 0.06, mid + 0.09, 0.8, 1.0)
    {
        return [0.85, 0.75, 0.35];
    }
    mulc(paint, n)
}

/// Bookshelf: wood; on the +x face shelves full of books of random widths and colours.
fn bookshelf(s: f64, t: f64, face: u8, size: [f64; 3], seed: u64) -> Rgb {
    if face != 1 {
        return wood(s, t, seed);
    }
    let shelf = 0.33;
    let board = 0.025;
    let lt = t.rem_euclid(shelf);
    let row = (t / shelf).floor() as i64;
    if lt < board || s < 0.025 || s > size[1] - 0.025 || t > size[2] - 0.03 {
        return wood(s, t, seed);
    }
    // Books: walk along s in steps of random width (deterministic per row).
    let mut x = 0.025;
    let mut k = 0i64;
    while x < s {
        let wdt = 0.018 + 0.035 * h01(row, k, seed ^ 71);
        if s < x + wdt {
            break;
        }
        x += wdt;
        k += 1;
    }
    let height = board + (0.18 + 0.11 * h01(row, k, seed ^ 73));
    if lt > height {
        return [0.12, 0.10, 0.09];
    }
    let palette = [
        [0.70, 0.15, 0.15],
        [0.15, 0.25, 0.60],
        [0.15, 0.50, 0.30],
        [0.85, 0.70, 0.20],
        [0.40, 0.20, 0.45],
        [0.90, 0.88, 0.80],
        [0.20, 0.20, 0.22],
    ];
    let base = pick(&palette, h01(row, k, seed ^ 79));
    let band = (lt - board - 0.04).abs() < 0.008 || (lt - board - 0.13).abs() < 0.005;
    if band {
        mulc(base, 1.5).map(|v| v.min(1.0))
    } else {
        mulc(base, 0.9 + 0.15 * fbm(s, t, 40.0, seed ^ 83))
    }
}

/// Cardboard box: brown, tape across the top, a label on the sides.
fn cardboard(s: f64, t: f64, face: u8, size: [f64; 3], seed: u64) -> Rgb {
    let n = 0.85 + 0.25 * fbm(s, t, 20.0, seed);
    let brown = [0.70, 0.52, 0.32];
    let tape = [0.80, 0.70, 0.45];
    if face == 5 && (t - size[1] * 0.5).abs() < 0.03 {
        return mulc(tape, n);
    }
    if face < 4 && inside(s, t, 0.08, 0.26, 0.12, 0.30) {
        let line = (t - 0.12).rem_euclid(0.025) < 0.008 && t > 0.15 && t < 0.27;
        return if line {
            [0.15, 0.15, 0.15]
        } else {
            [0.95, 0.95, 0.95]
        };
    }
    if face < 4 && t > size[2] - 0.04 {
        return mulc(tape, n);
    }
    mulc(brown, n)
}

/// Room-face surface coordinates (s, t) of world point `p`.
pub fn room_coords(face: u8, p: [f64; 3]) -> (f64, f64) {
    match face {
        0 => (p[1], p[2]),
        1 => (ROOM_MAX[1] - p[1], p[2]),
        2 | 3 => (p[0], p[2]),
        _ => (p[0], p[1]),
    }
}

/// Box-face surface coordinates of a box-local point shifted to the min corner.
pub fn box_coords(face: u8, q: [f64; 3]) -> (f64, f64) {
    match face / 2 {
        0 => (q[1], q[2]),
        1 => (q[0], q[2]),
        _ => (q[0], q[1]),
    }
}
