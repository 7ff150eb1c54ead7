//! Keyframe selection (docs/design.md §7.4) and source-frame tuples (§7.6).
//!
//! * [`remove_redundant`]: the reference's 15° / 0.1 m redundancy filter
//!   (CVRecon `utils.remove_redundant`, float32 like the reference).
//! * [`SourceTuples::generate`]: SimpleRecon's `generate_test_tuples.py
//!   --frame_tuple_type dense` (DeepVideoMVS online keyframe buffer), which
//!   made the (unreleased) tuple file the authors read. For every frame `i`,
//!   walking back from `i − 1`, a frame enters a 30-slot buffer (a deque that
//!   starts with `i` itself) if its pose distance to every buffered frame is
//!   ≥ 0.1; the walk stops after 30 accepted frames. The candidates are the
//!   buffer minus its first entry (normally `i`; once 30 frames were
//!   accepted the deque has pushed `i` out and the first *accepted* frame is
//!   dropped instead — reproduced). The 7 (at most #candidates − 1)
//!   candidates with the lowest penalty `d_R² + (d_t < 0.15 ? 5 : 1)·(d_t −
//!   0.15)²` are taken, with `d_R`, `d_t` measured against the first
//!   candidate rather than frame `i` (a quirk of that code, reproduced).
//!   SimpleRecon takes them with `np.argpartition`, whose order is
//!   unspecified; here they are in ascending penalty (ties by buffer
//!   position), which is what NumPy returned on case-a. Frame 0 gets no
//!   tuple. Short tuples are padded as `crawl_subprocess_long` does:
//!   `random.sample` from the last 30 earlier frames not yet in the tuple,
//!   then `random.choices` repeats of the tuple's sources; with
//!   [`SourcePadding::PythonRandom`] (default, seed 42 as in its `__main__`)
//!   CPython's generator is emulated exactly, so the padding matches a fresh
//!   single-scene run of the generator.
//! * [`select_keyframes`]: redundancy filter, then only frames that have a
//!   tuple; or the caller's list.
//!
//! Both can be overridden ([`KeyframeOptions::keyframes`],
//! [`SourceTuples::from_lists`], [`SourceTuples::read_tuple_file`]), e.g.
//! from golden `keyframes` / `sources`.

use super::pyrandom::PyRandom;
use super::{Scene, SceneError, SceneResult};
use glam::DMat4;
use std::path::Path;

/// Source frames per keyframe (S).
pub const NUM_SOURCES: usize = 7;

/// Options of [`select_keyframes`].
#[derive(Clone, Debug)]
pub struct KeyframeOptions {
    /// Minimum optical-axis angle to the last kept frame, degrees.
    pub rmin_deg: f64,
    /// Minimum camera-centre distance to the last kept frame, metres.
    pub tmin: f64,
    /// Fewer keyframes than this is an error.
    pub min_keyframes: usize,
    /// Use these keyframes (frame indices, strictly ascending) instead.
    pub keyframes: Option<Vec<usize>>,
}

impl Default for KeyframeOptions {
    fn default() -> Self {
        KeyframeOptions {
            rmin_deg: 15.0,
            tmin: 0.1,
            min_keyframes: 2,
            keyframes: None,
        }
    }
}

/// How short tuples are padded.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum SourcePadding {
    /// Emulate CPython's `random` seeded with `seed` (the generator uses 42),
    /// consumed frame by frame from frame 0.
    PythonRandom { seed: u64 },
    /// Deterministic: the most recent earlier frames not in the tuple, then
    /// the tuple's sources repeated in order.
    Recent,
}

/// Options of [`SourceTuples::generate`] (DeepVideoMVS test settings).
#[derive(Clone, Debug)]
pub struct SourceOptions {
    pub padding: SourcePadding,
    /// Keyframe buffer size (30).
    pub buffer_size: usize,
    /// Minimum combined pose distance between buffered frames (0.1).
    pub keyframe_pose_distance: f64,
    /// Optimal translation for the penalty (0.15 m).
    pub optimal_t: f64,
    /// Optimal rotation measure for the penalty (0).
    pub optimal_r: f64,
}

impl Default for SourceOptions {
    fn default() -> Self {
        SourceOptions {
            padding: SourcePadding::PythonRandom { seed: 42 },
            buffer_size: 30,
            keyframe_pose_distance: 0.1,
            optimal_t: 0.15,
            optimal_r: 0.0,
        }
    }
}

/// The sources of one frame.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct SourceTuple {
    /// Source frame indices, in cost-volume order.
    pub sources: [usize; NUM_SOURCES],
    /// How many of them came from the pose rule; the rest is padding.
    pub n_selected: usize,
}

/// Source tuples for the frames of a scene (`None`: the frame has no tuple).
#[derive(Clone, Debug)]
pub struct SourceTuples {
    tuples: Vec<Option<SourceTuple>>,
}

/// The redundancy filter of §7.4 step 1 (float32 as the reference): keep
/// frame 0; keep frame f iff [`is_new_view`] against the last kept frame.
pub fn remove_redundant(scene: &Scene, rmin_deg: f64, tmin: f64) -> Vec<usize> {
    let p32: Vec<[[f32; 4]; 4]> = scene
        .frames
        .iter()
        .map(|f| f.pose.map(|row| row.map(|v| v as f32)))
        .collect();
    let mut kept: Vec<usize> = Vec::new();
    for (i, p) in p32.iter().enumerate() {
        if kept
            .last()
            .is_none_or(|&last| is_new_view(&p32[last], p, rmin_deg, tmin))
        {
            kept.push(i);
        }
    }
    kept
}

/// One step of the §7.4 redundancy filter (float32 as the reference): does
/// `pose` keep a frame after the last kept frame's `last`, i.e. is
/// ‖t − t_last‖ > `tmin` or z·z_last < cos(`rmin_deg`)? Poses are
/// camera-to-world, row-major. A live session applies it frame by frame.
pub fn is_new_view(last: &[[f32; 4]; 4], pose: &[[f32; 4]; 4], rmin_deg: f64, tmin: f64) -> bool {
    let cos_max = (rmin_deg * std::f64::consts::PI / 180.0).cos();
    let (q, p) = (last, pose);
    let cos_t = q[0][2] * p[0][2] + q[1][2] * p[1][2] + q[2][2] * p[2][2];
    let d = [q[0][3] - p[0][3], q[1][3] - p[1][3], q[2][3] - p[2][3]];
    let tdist = (d[0] * d[0] + d[1] * d[1] + d[2] * d[2]).sqrt();
    f64::from(tdist) > tmin || f64::from(cos_t) < cos_max
}

/// §7.4: the redundancy-filtered frames that have a tuple, or the caller's
/// keyframes (validated). Fewer than `min_keyframes` is an error.
pub fn select_keyframes(
    scene: &Scene,
    tuples: &SourceTuples,
    opts: &KeyframeOptions,
) -> SceneResult<Vec<usize>> {
    let kfs = match &opts.keyframes {
        Some(list) => {
            for (i, &k) in list.iter().enumerate() {
                if k >= scene.len() {
                    return Err(SceneError::FrameIndex {
                        index: k,
                        count: scene.len(),
                    });
                }
                if i > 0 && list[i - 1] >= k {
                    return Err(SceneError::InvalidSelection {
                        what: "keyframes".into(),
                        reason: format!(
                            "must be strictly ascending, found {} before {k}",
                            list[i - 1]
                        ),
                    });
                }
            }
            list.clone()
        }
        None => remove_redundant(scene, opts.rmin_deg, opts.tmin)
            .into_iter()
            .filter(|&f| tuples.has(f))
            .collect(),
    };
    if kfs.len() < opts.min_keyframes {
        return Err(SceneError::TooFewKeyframes {
            found: kfs.len(),
            needed: opts.min_keyframes,
            keyframes: kfs,
        });
    }
    Ok(kfs)
}

/// Convenience: the sources of `keyframes` by [`SourceTuples::generate`]
/// (`None`: no tuple, the keyframe's cost volume is zeroed).
pub fn select_sources(
    scene: &Scene,
    keyframes: &[usize],
    opts: &SourceOptions,
) -> Vec<Option<[usize; NUM_SOURCES]>> {
    SourceTuples::generate(scene, opts).for_keyframes(keyframes)
}

/// DVMVS pose distance between camera-to-world poses a and b (Δ = a⁻¹·b):
/// (combined, d_R, d_t).
fn pose_distance(a_inv: &DMat4, b: &DMat4) -> (f64, f64, f64) {
    let rel = *a_inv * *b;
    let tr = rel.x_axis.x + rel.y_axis.y + rel.z_axis.z;
    let r = (2.0 * (1.0 - tr.min(3.0) / 3.0)).sqrt();
    let t = rel.w_axis.truncate().length();
    ((t * t + r * r).sqrt(), r, t)
}

fn to_dmat(p: &[[f64; 4]; 4]) -> DMat4 {
    DMat4::from_cols_array_2d(p).transpose()
}

impl SourceTuples {
    /// Tuples for every frame by the dense DVMVS rule (see the module docs):
    /// [`TupleBuilder`] fed the scene's frames in order.
    pub fn generate(scene: &Scene, opts: &SourceOptions) -> SourceTuples {
        let mut b = TupleBuilder::new(opts);
        let tuples = scene
            .frames
            .iter()
            .map(|f| b.push(&f.pose_f32()).tuple)
            .collect();
        SourceTuples { tuples }
    }

    /// Tuples given by the caller: `sources[i]` belongs to `keyframes[i]`
    /// (e.g. golden `keyframes` and `sources`); other frames get none.
    pub fn from_lists(
        scene: &Scene,
        keyframes: &[usize],
        sources: &[[usize; NUM_SOURCES]],
    ) -> SceneResult<SourceTuples> {
        if keyframes.len() != sources.len() {
            return Err(SceneError::InvalidSelection {
                what: "source tuples".into(),
                reason: format!(
                    "{} keyframes but {} source lists",
                    keyframes.len(),
                    sources.len()
                ),
            });
        }
        let mut tuples = vec![None; scene.len()];
        for (&k, s) in keyframes.iter().zip(sources) {
            for &f in std::iter::once(&k).chain(s.iter()) {
                if f >= scene.len() {
                    return Err(SceneError::FrameIndex {
                        index: f,
                        count: scene.len(),
                    });
                }
            }
            tuples[k] = Some(SourceTuple {
                sources: *s,
                n_selected: NUM_SOURCES,
            });
        }
        Ok(SourceTuples { tuples })
    }

    /// Reads a SimpleRecon/CVRecon tuple file (`scan_id kf_id src_id × 7` per
    /// line; ids are frame ids as in [`Frame::id`](super::Frame::id)). Lines
    /// of other scans (first field ≠ `scan`, when given) are skipped.
    pub fn read_tuple_file(
        scene: &Scene,
        path: &Path,
        scan: Option<&str>,
    ) -> SceneResult<SourceTuples> {
        let text = std::fs::read_to_string(path).map_err(|e| SceneError::io(path, e))?;
        let by_id: std::collections::HashMap<&str, usize> = scene
            .frames
            .iter()
            .map(|f| (f.id.as_str(), f.index))
            .collect();
        let mut tuples = vec![None; scene.len()];
        for (ln, line) in text.lines().enumerate() {
            let fields: Vec<&str> = line.split_whitespace().collect();
            if fields.is_empty() {
                continue;
            }
            if scan.is_some_and(|s| s != fields[0]) {
                continue;
            }
            if fields.len() != NUM_SOURCES + 2 {
                return Err(SceneError::parse(
                    path,
                    Some(ln + 1),
                    format!("expected a scan id and {} frame ids", NUM_SOURCES + 1),
                ));
            }
            let lookup = |id: &str| {
                by_id.get(id).copied().ok_or_else(|| {
                    SceneError::parse(path, Some(ln + 1), format!("unknown frame id `{id}`"))
                })
            };
            let k = lookup(fields[1])?;
            let mut sources = [0usize; NUM_SOURCES];
            for (s, id) in sources.iter_mut().zip(&fields[2..]) {
                *s = lookup(id)?;
            }
            tuples[k] = Some(SourceTuple {
                sources,
                n_selected: NUM_SOURCES,
            });
        }
        Ok(SourceTuples { tuples })
    }

    /// The tuple of `frame`, if it has one.
    pub fn get(&self, frame: usize) -> Option<&SourceTuple> {
        self.tuples.get(frame).and_then(Option::as_ref)
    }

    pub fn has(&self, frame: usize) -> bool {
        self.get(frame).is_some()
    }

    /// The sources of each keyframe (`None` where a keyframe has no tuple:
    /// its cost volume is zeroed, `cv_invalid_mask` = 1).
    pub fn for_keyframes(&self, keyframes: &[usize]) -> Vec<Option<[usize; NUM_SOURCES]>> {
        keyframes
            .iter()
            .map(|&k| self.get(k).map(|t| t.sources))
            .collect()
    }
}

/// Earlier frames the padding draws from (`random.sample` over the last 30
/// frames not yet in the tuple).
const PADDING_POOL: usize = 30;

/// The tuple of one frame pushed into a [`TupleBuilder`], with the reach of
/// its walk.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct PushedTuple {
    pub tuple: Option<SourceTuple>,
    /// The oldest frame the backward walk looked at.
    pub walk_start: usize,
    /// The walk stopped at the builder's horizon with free buffer slots:
    /// without the horizon it would have looked further back, so the tuple
    /// may differ from [`SourceTuples::generate`]'s.
    pub truncated: bool,
}

/// The §7.6 rule one frame at a time, as a live session needs it: frame i's
/// tuple depends only on frames 0..=i (the walk goes backwards), and the
/// padding's random stream is consumed frame by frame, so pushing a scene's
/// frames in order gives [`SourceTuples::generate`]'s tuples exactly.
///
/// To bound memory a caller may raise a *horizon*: frames below it are never
/// looked at again (neither by the walk nor by the padding). Pushed results
/// say when the horizon cut a walk short ([`PushedTuple::truncated`]).
#[derive(Clone)]
pub struct TupleBuilder {
    opts: SourceOptions,
    poses: Vec<DMat4>,
    inv: Vec<DMat4>,
    rng: Option<PyRandom>,
    horizon: usize,
}

impl TupleBuilder {
    pub fn new(opts: &SourceOptions) -> TupleBuilder {
        TupleBuilder {
            opts: opts.clone(),
            poses: Vec::new(),
            inv: Vec::new(),
            rng: match opts.padding {
                SourcePadding::PythonRandom { seed } => Some(PyRandom::new(seed)),
                SourcePadding::Recent => None,
            },
            horizon: 0,
        }
    }

    /// Frames pushed so far.
    pub fn len(&self) -> usize {
        self.poses.len()
    }

    pub fn is_empty(&self) -> bool {
        self.poses.is_empty()
    }

    /// Frames older than this are never looked at again.
    pub fn horizon(&self) -> usize {
        self.horizon
    }

    /// Raises the horizon (it never goes down, nor past the next frame).
    pub fn raise_horizon(&mut self, frame: usize) {
        self.horizon = self.horizon.max(frame.min(self.poses.len()));
    }

    /// How many of the most recent frames the padding of the next frame may
    /// draw from: a horizon at most `len() − padding_reach()` keeps the
    /// padding as without one.
    pub fn padding_reach() -> usize {
        PADDING_POOL + NUM_SOURCES
    }

    /// Appends the next frame (camera-to-world, f32-rounded as the reference
    /// holds it) and returns its tuple.
    pub fn push(&mut self, pose: &[[f64; 4]; 4]) -> PushedTuple {
        let i = self.poses.len();
        let p = to_dmat(pose);
        self.inv.push(p.inverse());
        self.poses.push(p);
        let (cands, walk_start, truncated) = self.walk(i);
        let selected = self.select(&cands);
        if i == 0 && selected.is_empty() {
            return PushedTuple {
                tuple: None,
                walk_start,
                truncated,
            };
        }
        let n_selected = selected.len();
        let mut sampled = vec![i];
        sampled.extend(selected);
        self.pad(i, &mut sampled);
        let mut sources = [0usize; NUM_SOURCES];
        sources.copy_from_slice(&sampled[1..]);
        PushedTuple {
            tuple: Some(SourceTuple {
                sources,
                n_selected,
            }),
            walk_start,
            truncated,
        }
    }

    /// The backward walk from frame i: the candidates (the buffer minus its
    /// first entry), the oldest frame looked at, and whether the horizon cut
    /// it short.
    fn walk(&self, i: usize) -> (Vec<usize>, usize, bool) {
        let cap = self.opts.buffer_size.max(1);
        let mut buffer = std::collections::VecDeque::with_capacity(cap);
        buffer.push_back(i);
        let mut added = 0;
        let mut start = i;
        for j in (self.horizon..i).rev() {
            start = j;
            let accept = buffer.iter().all(|&b| {
                pose_distance(&self.inv[j], &self.poses[b]).0 >= self.opts.keyframe_pose_distance
            });
            if accept {
                if buffer.len() == cap {
                    buffer.pop_front();
                }
                buffer.push_back(j);
                added += 1;
            }
            if added >= cap {
                break;
            }
        }
        let truncated = added < cap && self.horizon > 0 && start == self.horizon;
        (buffer.iter().skip(1).copied().collect(), start, truncated)
    }

    /// The lowest-penalty candidates, measured against the first one.
    fn select(&self, cands: &[usize]) -> Vec<usize> {
        let Some(&reference) = cands.first() else {
            return Vec::new();
        };
        let o = &self.opts;
        let penalty = |t: f64, r: f64| {
            let rp = (r - o.optimal_r).abs().powi(2);
            let d = t - o.optimal_t;
            rp + if d < 0.0 { 5.0 * d * d } else { d * d }
        };
        let n = NUM_SOURCES.min(cands.len() - 1);
        let mut scored: Vec<(f64, usize)> = cands
            .iter()
            .enumerate()
            .map(|(pos, &c)| {
                let (_, r, t) = pose_distance(&self.inv[reference], &self.poses[c]);
                (penalty(t, r), pos)
            })
            .collect();
        scored.sort_by(|a, b| a.0.total_cmp(&b.0).then(a.1.cmp(&b.1)));
        scored[..n].iter().map(|&(_, pos)| cands[pos]).collect()
    }

    /// Pads a short tuple (`sampled` = frame i and its selected sources).
    fn pad(&mut self, i: usize, sampled: &mut Vec<usize>) {
        if sampled.len() == NUM_SOURCES + 1 {
            return;
        }
        let available: Vec<usize> = (self.horizon..i).filter(|f| !sampled.contains(f)).collect();
        let diff = (NUM_SOURCES + 1 - sampled.len()).min(available.len());
        let back = available.len().min(PADDING_POOL);
        let recent = &available[available.len() - back..];
        match self.rng.as_mut() {
            Some(r) => sampled.extend(r.sample(recent, diff)),
            None => sampled.extend(recent.iter().rev().take(diff)),
        }
        if sampled.len() != NUM_SOURCES + 1 {
            let need = NUM_SOURCES + 1 - sampled.len();
            let pool: Vec<usize> = if sampled.len() > 1 {
                sampled[1..].to_vec()
            } else {
                vec![i]
            };
            match self.rng.as_mut() {
                Some(r) => sampled.extend(r.choices(&pool, need)),
                None => sampled.extend(pool.iter().cycle().take(need)),
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::scene::testutil::pose;
    use crate::scene::{Frame, SceneFormat};
    use std::path::PathBuf;

    fn synthetic(poses: Vec<[[f64; 4]; 4]>) -> Scene {
        Scene {
            name: "synthetic".into(),
            root: PathBuf::new(),
            format: SceneFormat::Json,
            width: 64,
            height: 64,
            source_size: (64, 64),
            intrinsics: [[50.0, 0.0, 32.0], [0.0, 50.0, 32.0], [0.0, 0.0, 1.0]],
            depth_scale: None,
            frames: poses
                .into_iter()
                .enumerate()
                .map(|(i, p)| Frame {
                    index: i,
                    id: i.to_string(),
                    color_path: PathBuf::from(format!("{i}.png")),
                    depth_path: None,
                    pose: p,
                })
                .collect(),
        }
    }

    #[test]
    fn redundancy_filter_uses_last_kept_frame() {
        // 4 cm steps: keep every third frame (0.12 m > 0.1 m after 3 steps).
        let s = synthetic(
            (0..10)
                .map(|i| pose([0.04 * i as f64, 0.0, 1.5], 0.0))
                .collect(),
        );
        assert_eq!(remove_redundant(&s, 15.0, 0.1), vec![0, 3, 6, 9]);
        // Pure rotation of 6° per frame: the optical axis turns 18° after 3 frames.
        let s = synthetic(
            (0..7)
                .map(|i| pose([0.0, 0.0, 1.5], 6.0 * i as f64))
                .collect(),
        );
        assert_eq!(remove_redundant(&s, 15.0, 0.1), vec![0, 3, 6]);
    }

    #[test]
    fn static_camera_has_too_few_keyframes() {
        let s = synthetic((0..5).map(|_| pose([0.0, 0.0, 1.5], 0.0)).collect());
        let t = SourceTuples::generate(&s, &SourceOptions::default());
        assert!(!t.has(0));
        let err = select_keyframes(&s, &t, &KeyframeOptions::default()).err();
        assert!(
            matches!(err, Some(SceneError::TooFewKeyframes { found: 0, .. })),
            "{err:?}"
        );
    }

    #[test]
    fn dense_tuples_on_a_line() {
        // 6 cm steps: only every other earlier frame is ≥ 0.1 from the buffered ones, like case-a.
        let s = synthetic(
            (0..12)
                .map(|i| pose([0.06 * i as f64, 0.0, 1.5], 0.0))
                .collect(),
        );
        let t = SourceTuples::generate(
            &s,
            &SourceOptions {
                padding: SourcePadding::Recent,
                ..Default::default()
            },
        );
        assert!(!t.has(0));
        // Frame 1: one candidate → none selected, padded with frame 0 repeats.
        assert_eq!(t.get(1).map(|x| x.sources), Some([0; 7]));
        for i in 1..12 {
            let tu = t
                .get(i)
                .copied()
                .unwrap_or_else(|| panic!("frame {i} has no tuple"));
            assert!(tu.sources.iter().all(|&f| f < i), "frame {i}: {tu:?}");
        }
        // Frame 11: walking back rejects 10 (0.06 from 11), accepts 9, rejects 8 (0.06 from 9), ...
        // → candidates [9, 7, 5, 3, 1], 4 selected by penalty measured from frame 9 (the quirk):
        // 7 (t 0.12), 5 (0.24), 3 (0.36), 1 (0.48); 9 itself (t 0) scores worst. Padding: the most
        // recent earlier frames not in the tuple, 10, 9, 8.
        let tu = t.get(11).copied().unwrap_or_else(|| panic!("no tuple"));
        assert_eq!(tu.n_selected, 4);
        assert_eq!(tu.sources, [7, 5, 3, 1, 10, 9, 8]);
    }

    #[test]
    fn builder_with_a_horizon_matches_generate() {
        // 2 cm steps: every 5th earlier frame is accepted, a full walk spans 150 frames.
        let s = synthetic(
            (0..220)
                .map(|i| pose([0.02 * i as f64, 0.0, 1.5], 0.0))
                .collect(),
        );
        let opts = SourceOptions::default();
        let full = SourceTuples::generate(&s, &opts);
        let mut b = TupleBuilder::new(&opts);
        let mut tight = TupleBuilder::new(&opts);
        let mut truncated = 0;
        for (i, f) in s.frames.iter().enumerate() {
            let p = b.push(&f.pose_f32());
            assert!(!p.truncated, "frame {i}");
            assert_eq!(p.tuple, full.get(i).copied(), "frame {i}");
            b.raise_horizon(p.walk_start.saturating_sub(TupleBuilder::padding_reach()));
            // A horizon 60 frames back cuts the long walks short, and says so.
            truncated += usize::from(tight.push(&f.pose_f32()).truncated);
            tight.raise_horizon((i + 1).saturating_sub(60));
        }
        assert!(b.horizon() > 0);
        assert!(truncated > 100, "{truncated}");
    }

    #[test]
    fn new_view_test_matches_the_filter() {
        let poses: Vec<_> = (0..10)
            .map(|i| pose([0.04 * i as f64, 0.0, 1.5], 2.0 * i as f64))
            .collect();
        let s = synthetic(poses.clone());
        let p32: Vec<[[f32; 4]; 4]> = poses
            .iter()
            .map(|p| p.map(|r| r.map(|v| v as f32)))
            .collect();
        let mut kept = vec![0];
        for i in 1..p32.len() {
            if is_new_view(&p32[kept[kept.len() - 1]], &p32[i], 15.0, 0.1) {
                kept.push(i);
            }
        }
        assert_eq!(kept, remove_redundant(&s, 15.0, 0.1));
    }

    #[test]
    fn overrides_are_validated() {
        let s = synthetic(
            (0..4)
                .map(|i| pose([0.2 * i as f64, 0.0, 1.5], 0.0))
                .collect(),
        );
        assert!(SourceTuples::from_lists(&s, &[1], &[[0, 0, 0, 0, 0, 0, 9]]).is_err());
        let t = SourceTuples::from_lists(&s, &[1, 3], &[[0; 7], [2, 1, 0, 0, 0, 0, 0]])
            .unwrap_or_else(|e| panic!("{e}"));
        let opts = KeyframeOptions {
            keyframes: Some(vec![3, 1]),
            ..Default::default()
        };
        assert!(matches!(
            select_keyframes(&s, &t, &opts),
            Err(SceneError::InvalidSelection { .. })
        ));
        let kf =
            select_keyframes(&s, &t, &KeyframeOptions::default()).unwrap_or_else(|e| panic!("{e}"));
        assert_eq!(kf, vec![1, 3]);
    }
}
