//! The demo room: exact geometry and ray casting (std only).
//!
//! World frame: metres, z up, floor at z = 0. The room interior is the box
//! [`ROOM_MIN`]..[`ROOM_MAX`] (free space, everything outside is solid); the
//! furniture is [`FURNITURE`], solid boxes standing in it, one of them
//! rotated about +z.

/// Interior minimum corner of the room.
pub const ROOM_MIN: [f64; 3] = [0.0, 0.0, 0.0];
/// Interior maximum corner of the room (3.8 m × 3.4 m × 2.5 m).
pub const ROOM_MAX: [f64; 3] = [3.8, 3.4, 2.5];

/// What a surface is painted with (see [`super::texture`]).
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Material {
    /// Table top: wood with a sheet of paper and a mat on the top face.
    TableTop,
    /// Table legs: dark brushed metal.
    Metal,
    /// Cabinet: painted, door panels and handles on the −y face.
    Cabinet,
    /// Bookshelf: wood, books on the +x face.
    Bookshelf,
    /// The rotated cardboard box: brown, tape and a label.
    Cardboard,
}

/// One solid box: `X_world = center + Rz(yaw) · X_local`, X_local ∈ [−half, +half].
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct BoxSpec {
    pub name: &'static str,
    pub center: [f64; 3],
    pub half: [f64; 3],
    /// Rotation about +z in degrees (0 for the axis-aligned boxes).
    pub yaw_deg: f64,
    pub material: Material,
}

impl BoxSpec {
    const fn aabb(name: &'static str, min: [f64; 3], max: [f64; 3], material: Material) -> Self {
        BoxSpec {
            name,
            center: [
                (min[0] + max[0]) * 0.5,
                (min[1] + max[1]) * 0.5,
                (min[2] + max[2]) * 0.5,
            ],
            half: [
                (max[0] - min[0]) * 0.5,
                (max[1] - min[1]) * 0.5,
                (max[2] - min[2]) * 0.5,
            ],
            yaw_deg: 0.0,
            material,
        }
    }

    /// World point → box-local point.
    pub fn to_local(&self, p: [f64; 3]) -> [f64; 3] {
        let (s, c) = self.yaw_deg.to_radians().sin_cos();
        let d = sub(p, self.center);
        [c * d[0] + s * d[1], -s * d[0] + c * d[1], d[2]]
    }

    /// Box-local direction → world direction.
    pub fn dir_to_world(&self, d: [f64; 3]) -> [f64; 3] {
        let (s, c) = self.yaw_deg.to_radians().sin_cos();
        [c * d[0] - s * d[1], s * d[0] + c * d[1], d[2]]
    }

    /// Euclidean distance from `p` to the solid box (0 inside).
    pub fn distance(&self, p: [f64; 3]) -> f64 {
        let q = self.to_local(p);
        q.iter()
            .zip(&self.half)
            .map(|(q, h)| (q.abs() - h).max(0.0).powi(2))
            .sum::<f64>()
            .sqrt()
    }
}

/// The furniture: a table (top + 4 legs), a cabinet against the north wall,
/// a bookshelf against the west wall and a cardboard box rotated by 25°.
pub const FURNITURE: [BoxSpec; 8] = [
    BoxSpec::aabb(
        "table_top",
        [1.25, 2.05, 0.71],
        [2.35, 2.75, 0.75],
        Material::TableTop,
    ),
    BoxSpec::aabb(
        "table_leg_0",
        [1.29, 2.09, 0.0],
        [1.35, 2.15, 0.71],
        Material::Metal,
    ),
    BoxSpec::aabb(
        "table_leg_1",
        [2.25, 2.09, 0.0],
        [2.31, 2.15, 0.71],
        Material::Metal,
    ),
    BoxSpec::aabb(
        "table_leg_2",
        [1.29, 2.65, 0.0],
        [1.35, 2.71, 0.71],
        Material::Metal,
    ),
    BoxSpec::aabb(
        "table_leg_3",
        [2.25, 2.65, 0.0],
        [2.31, 2.71, 0.71],
        Material::Metal,
    ),
    BoxSpec::aabb(
        "cabinet",
        [2.85, 2.90, 0.0],
        [3.75, 3.40, 1.80],
        Material::Cabinet,
    ),
    BoxSpec::aabb(
        "bookshelf",
        [0.0, 1.90, 0.0],
        [0.32, 2.90, 1.35],
        Material::Bookshelf,
    ),
    BoxSpec {
        name: "low_box",
        center: [3.05, 1.90, 0.21],
        half: [0.31, 0.23, 0.21],
        yaw_deg: 25.0,
        material: Material::Cardboard,
    },
];

/// Which surface a ray hit.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Surface {
    /// An inner face of the room: 0 west (x = 0), 1 east (x = max), 2 south
    /// (y = 0), 3 north (y = max), 4 floor, 5 ceiling.
    Room(u8),
    /// Face `2·axis + (1 if +side)` (box-local axes) of [`FURNITURE`]`[index]`.
    Furniture { index: u8, face: u8 },
}

/// A ray hit.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Hit {
    /// Ray parameter: the hit is `origin + t · dir`.
    pub t: f64,
    pub point: [f64; 3],
    /// Unit normal pointing into free space.
    pub normal: [f64; 3],
    pub surface: Surface,
    /// The hit point in the box-local frame shifted to the box's min corner
    /// (furniture), or the world point (room faces).
    pub local: [f64; 3],
}

/// Precomputed per-box data for the slab tests.
#[derive(Clone, Copy, Debug)]
struct Slab {
    /// AABB of an axis-aligned box; for the rotated one, its local bounds.
    min: [f64; 3],
    max: [f64; 3],
    rotated: bool,
    /// cos, sin of the yaw (rotated box only).
    cs: (f64, f64),
    center: [f64; 3],
}

/// Ray caster over the room and [`FURNITURE`].
#[derive(Clone, Debug)]
pub struct Caster {
    slabs: Vec<Slab>,
    /// Culling groups: a world AABB around `slabs[range]` (the table's five
    /// boxes share one), tested before the members.
    groups: Vec<([f64; 3], [f64; 3], std::ops::Range<usize>)>,
}

/// Furniture index ranges culled together (the table: top and legs).
const GROUPS: [std::ops::Range<usize>; 4] = [0..5, 5..6, 6..7, 7..8];

impl Default for Caster {
    fn default() -> Self {
        Self::new()
    }
}

impl Caster {
    pub fn new() -> Self {
        let slabs = FURNITURE
            .iter()
            .map(|b| {
                let rotated = b.yaw_deg != 0.0;
                let (s, c) = b.yaw_deg.to_radians().sin_cos();
                let (min, max) = if rotated {
                    (neg(b.half), b.half)
                } else {
                    (sub(b.center, b.half), add(b.center, b.half))
                };
                Slab {
                    min,
                    max,
                    rotated,
                    cs: (c, s),
                    center: b.center,
                }
            })
            .collect::<Vec<_>>();
        let groups = GROUPS
            .iter()
            .map(|r| {
                let mut lo = [f64::INFINITY; 3];
                let mut hi = [f64::NEG_INFINITY; 3];
                for b in &FURNITURE[r.clone()] {
                    // World AABB of the (possibly rotated) box.
                    let (s, c) = b.yaw_deg.to_radians().sin_cos();
                    let ext = [
                        c.abs() * b.half[0] + s.abs() * b.half[1],
                        s.abs() * b.half[0] + c.abs() * b.half[1],
                        b.half[2],
                    ];
                    for a in 0..3 {
                        lo[a] = lo[a].min(b.center[a] - ext[a] - 1e-9);
                        hi[a] = hi[a].max(b.center[a] + ext[a] + 1e-9);
                    }
                }
                (lo, hi, r.clone())
            })
            .collect();
        Caster { slabs, groups }
    }

    /// Whether the ray may enter group `g`'s bounds before `t_max`.
    #[inline]
    fn group_hit(&self, g: usize, o: [f64; 3], inv: [f64; 3], t_max: f64) -> bool {
        let (lo, hi, r) = &self.groups[g];
        r.len() == 1 || slab_overlap(lo, hi, o, inv, t_max)
    }

    /// The first surface along `origin + t·dir`, t > 0. `origin` must lie in
    /// the room's free space; `dir` need not be unit length.
    pub fn cast(&self, origin: [f64; 3], dir: [f64; 3]) -> Option<Hit> {
        let inv = [1.0 / dir[0], 1.0 / dir[1], 1.0 / dir[2]];
        // Room exit: the nearest wall in the direction of travel.
        let mut best_t = f64::INFINITY;
        let mut best_face = 0u8;
        for a in 0..3 {
            if dir[a] == 0.0 {
                continue;
            }
            let (bound, face) = if dir[a] > 0.0 {
                (ROOM_MAX[a], 2 * a as u8 + 1)
            } else {
                (ROOM_MIN[a], 2 * a as u8)
            };
            let t = (bound - origin[a]) * inv[a];
            if t < best_t {
                best_t = t;
                best_face = face;
            }
        }
        if !best_t.is_finite() || best_t <= 0.0 {
            return None;
        }
        let mut best_box: Option<(usize, u8)> = None;
        for g in 0..self.groups.len() {
            if !self.group_hit(g, origin, inv, best_t) {
                continue;
            }
            for i in self.groups[g].2.clone() {
                let s = &self.slabs[i];
                let (o, iv) = if s.rotated {
                    let d = rot_inv(s.cs, dir);
                    (
                        rot_inv(s.cs, sub(origin, s.center)),
                        [1.0 / d[0], 1.0 / d[1], 1.0 / d[2]],
                    )
                } else {
                    (origin, inv)
                };
                if let Some((t, face)) = slab_enter(&s.min, &s.max, o, iv, best_t) {
                    best_t = t;
                    best_box = Some((i, face));
                }
            }
        }
        let point = add(origin, scale(dir, best_t));
        Some(match best_box {
            None => {
                let axis = (best_face / 2) as usize;
                let mut normal = [0.0; 3];
                // A wall on the + side faces −axis.
                normal[axis] = if best_face % 2 == 1 { -1.0 } else { 1.0 };
                Hit {
                    t: best_t,
                    point,
                    normal,
                    surface: Surface::Room(best_face),
                    local: point,
                }
            }
            Some((i, face)) => {
                let s = &self.slabs[i];
                let axis = (face / 2) as usize;
                let mut n = [0.0; 3];
                n[axis] = if face % 2 == 1 { 1.0 } else { -1.0 };
                let (normal, local) = if s.rotated {
                    let q = rot_inv(s.cs, sub(point, s.center));
                    (rot(s.cs, n), sub(q, s.min))
                } else {
                    (n, sub(point, s.min))
                };
                Hit {
                    t: best_t,
                    point,
                    normal,
                    surface: Surface::Furniture {
                        index: i as u8,
                        face,
                    },
                    local,
                }
            }
        })
    }

    /// Whether any furniture blocks the segment `from + t·dir`, t ∈ (0, 1).
    pub fn occluded(&self, from: [f64; 3], dir: [f64; 3]) -> bool {
        let inv = [1.0 / dir[0], 1.0 / dir[1], 1.0 / dir[2]];
        let candidates = (0..self.groups.len())
            .filter(|&g| self.group_hit(g, from, inv, 1.0))
            .flat_map(|g| self.groups[g].2.clone());
        candidates.map(|i| &self.slabs[i]).any(|s| {
            let (o, iv) = if s.rotated {
                let d = rot_inv(s.cs, dir);
                (
                    rot_inv(s.cs, sub(from, s.center)),
                    [1.0 / d[0], 1.0 / d[1], 1.0 / d[2]],
                )
            } else {
                (from, inv)
            };
            slab_enter(&s.min, &s.max, o, iv, 1.0).is_some()
        })
    }

    /// Euclidean distance from `p` (inside the room) to the nearest surface.
    pub fn clearance(p: [f64; 3]) -> f64 {
        let mut d = f64::INFINITY;
        for a in 0..3 {
            d = d.min(p[a] - ROOM_MIN[a]).min(ROOM_MAX[a] - p[a]);
        }
        FURNITURE.iter().fold(d, |d, b| d.min(b.distance(p)))
    }
}

/// Whether the ray overlaps the box [min, max] for some t in (0, `t_max`)
/// (origins inside count): a conservative culling test.
#[inline]
fn slab_overlap(min: &[f64; 3], max: &[f64; 3], o: [f64; 3], inv: [f64; 3], t_max: f64) -> bool {
    let mut t_near = 0.0f64;
    let mut t_far = t_max;
    for a in 0..3 {
        let t0 = (min[a] - o[a]) * inv[a];
        let t1 = (max[a] - o[a]) * inv[a];
        let (lo, hi) = if t0 <= t1 { (t0, t1) } else { (t1, t0) };
        t_near = t_near.max(lo);
        t_far = t_far.min(hi);
    }
    t_near <= t_far
}

/// Slab test: the entry parameter and entry face of the ray into the box,
/// if it enters at 0 < t < `t_max` (origins inside a box do not count).
#[inline]
fn slab_enter(
    min: &[f64; 3],
    max: &[f64; 3],
    o: [f64; 3],
    inv: [f64; 3],
    t_max: f64,
) -> Option<(f64, u8)> {
    let mut t_near = f64::NEG_INFINITY;
    let mut t_far = f64::INFINITY;
    let mut face = 0u8;
    for a in 0..3 {
        let t0 = (min[a] - o[a]) * inv[a];
        let t1 = (max[a] - o[a]) * inv[a];
        // NaN (0·∞, a ray in a slab's plane) is ignored by min/max.
        let (lo, hi, lo_face) = if t0 <= t1 {
            (t0, t1, 2 * a as u8)
        } else {
            (t1, t0, 2 * a as u8 + 1)
        };
        if lo > t_near {
            t_near = lo;
            face = lo_face;
        }
        t_far = t_far.min(hi);
        if t_near > t_far || t_near >= t_max {
            return None;
        }
    }
    (t_near > 1e-9 && t_near <= t_far && t_near < t_max).then_some((t_near, face))
}

#[inline]
fn rot_inv((c, s): (f64, f64), d: [f64; 3]) -> [f64; 3] {
    [c * d[0] + s * d[1], -s * d[0] + c * d[1], d[2]]
}

#[inline]
fn rot((c, s): (f64, f64), d: [f64; 3]) -> [f64; 3] {
    [c * d[0] - s * d[1], s * d[0] + c * d[1], d[2]]
}

#[inline]
pub(crate) fn add(a: [f64; 3], b: [f64; 3]) -> [f64; 3] {
    [a[0] + b[0], a[1] + b[1], a[2] + b[2]]
}

#[inline]
pub(crate) fn sub(a: [f64; 3], b: [f64; 3]) -> [f64; 3] {
    [a[0] - b[0], a[1] - b[1], a[2] - b[2]]
}

#[inline]
pub(crate) fn scale(a: [f64; 3], s: f64) -> [f64; 3] {
    [a[0] * s, a[1] * s, a[2] * s]
}

#[inline]
pub(crate) fn dot(a: [f64; 3], b: [f64; 3]) -> f64 {
    a[0] * b[0] + a[1] * b[1] + a[2] * b[2]
}

#[inline]
pub(crate) fn cross(a: [f64; 3], b: [f64; 3]) -> [f64; 3] {
    [
        a[1] * b[2] - a[2] * b[1],
        a[2] * b[0] - a[0] * b[2],
        a[0] * b[1] - a[1] * b[0],
    ]
}

#[inline]
pub(crate) fn normalize(a: [f64; 3]) -> [f64; 3] {
    scale(a, 1.0 / dot(a, a).sqrt())
}

#[inline]
fn neg(a: [f64; 3]) -> [f64; 3] {
    [-a[0], -a[1], -a[2]]
}
