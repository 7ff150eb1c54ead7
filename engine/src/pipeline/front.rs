//! Steps 2 and 3 of the pipeline (docs/design.md §7, "Sessions and the C
//! API"): the per-keyframe front end, shared by the offline run and the
//! streaming session.
//!
//! * A cache of matching features with a fixed number of slots: a frame is
//!   encoded the first time a keyframe needs it (as the keyframe or as a
//!   source) and stays while the cache has room; when it is full the slot
//!   used least recently (and not needed by the keyframe at hand) is reused.
//!   The offline run gives it one slot per distinct frame, so every frame is
//!   encoded exactly once.
//! * One recorded graph, feature pyramid → cost volume → RCCV, resubmitted
//!   per keyframe with its image, pose, cost-volume parameters and RCCV slot.
//!   The RCCV holds a fixed number of keyframe slots; the fusion reads the
//!   slots `0..n` it is told to.

use super::Progress;
use crate::cost_volume::{depth_planes, CostVolume, CostVolumeConfig, CvParams, CvWeights};
use crate::error::{Error, Result};
use crate::frontend::{FeaturePyramid, MatchingEncoder};
use crate::model::{HostModel, Level};
use crate::preview::DepthArgmax;
use crate::rccv::RccvStage;
use crate::scene::keyframes::NUM_SOURCES;
use crate::scene::{self, FrameSource, Scene};
use crate::vk::{Binding, CompiledGraph, Context, DType, Graph, Tensor};
use std::collections::HashMap;
use std::sync::Arc;

/// The matching-feature cache: `slots` feature maps, filled on demand.
struct MatchingCache {
    enc: MatchingEncoder,
    /// The frame each slot holds.
    slot_frame: Vec<Option<usize>>,
    /// Slot of each cached frame.
    frame_slot: HashMap<usize, u32>,
    /// When each slot was last needed (a counter of `ensure` calls).
    last_use: Vec<u64>,
    clock: u64,
    /// Encoder submissions so far.
    encoded: usize,
}

impl MatchingCache {
    fn new(enc: MatchingEncoder, slots: usize) -> MatchingCache {
        MatchingCache {
            enc,
            slot_frame: vec![None; slots],
            frame_slot: HashMap::new(),
            last_use: vec![0; slots],
            clock: 0,
            encoded: 0,
        }
    }

    /// The slots of `need` (in order), encoding the frames not cached yet.
    fn ensure(
        &mut self,
        images: &dyn FrameSource,
        need: &[usize],
        progress: Progress<'_>,
    ) -> Result<Vec<u32>> {
        if need.len() > self.slot_frame.len() {
            return Err(Error::invalid(
                "matching feature cache",
                format!(
                    "{} frames needed at once, {} slots",
                    need.len(),
                    self.slot_frame.len()
                ),
            ));
        }
        self.clock += 1;
        let mut missing: Vec<usize> = Vec::new();
        for &f in need {
            if !self.frame_slot.contains_key(&f) && !missing.contains(&f) {
                missing.push(f);
            }
        }
        for (i, &f) in missing.iter().enumerate() {
            progress("matching features", i, missing.len());
            let rgb = images.rgb(f)?;
            let slot = self.victim(need);
            // The slot holds no frame until the encode succeeds.
            if let Some(old) = self.slot_frame[slot].take() {
                self.frame_slot.remove(&old);
            }
            self.enc.encode(&rgb, slot as u32)?;
            self.encoded += 1;
            self.slot_frame[slot] = Some(f);
            self.frame_slot.insert(f, slot as u32);
        }
        let mut slots = Vec::with_capacity(need.len());
        for f in need {
            let s = self.frame_slot.get(f).copied().ok_or_else(|| {
                Error::invalid(
                    "matching feature cache",
                    format!("frame {f} was not cached"),
                )
            })?;
            self.last_use[s as usize] = self.clock;
            slots.push(s);
        }
        Ok(slots)
    }

    /// A free slot, else the least recently used one holding no frame of
    /// `need` (one exists: `need` has at most as many frames as slots).
    fn victim(&self, need: &[usize]) -> usize {
        if let Some(s) = self.slot_frame.iter().position(Option::is_none) {
            return s;
        }
        (0..self.slot_frame.len())
            .filter(|&s| self.slot_frame[s].is_none_or(|f| !need.contains(&f)))
            .min_by_key(|&s| self.last_use[s])
            .unwrap_or(0)
    }
}

/// The 2D parts of the front end, freed by [`FrontEnd::release_2d`].
struct Front2d {
    /// First, so it goes before the tensors it binds.
    graph: CompiledGraph,
    cache: MatchingCache,
    pyr: FeaturePyramid,
    cv: CostVolume,
    /// The cost volume, `[cv_channels, depth_planes, h/8, w/8]`.
    _cv_out: Tensor,
    /// The depth preview's argmax, when asked for.
    argmax: Option<Tensor>,
}

/// The 2D parts, unless [`FrontEnd::release_2d`] freed them.
fn live(front: &mut Option<Front2d>) -> Result<&mut Front2d> {
    front
        .as_mut()
        .ok_or_else(|| Error::invalid("front end", "its 2D stages were released"))
}

/// A matching-feature cache of `n` slots holds a keyframe and its sources
/// at once (at least 1 + [`NUM_SOURCES`]).
pub fn check_feature_slots(n: usize) -> Result<()> {
    if n < 1 + NUM_SOURCES {
        return Err(Error::invalid(
            "matching feature slots (SessionOptions::feature_slots)",
            format!("{n}; a keyframe needs {} at once", 1 + NUM_SOURCES),
        ));
    }
    Ok(())
}

/// The per-keyframe front end (see the module docs).
pub struct FrontEnd {
    front: Option<Front2d>,
    rccv: RccvStage,
    /// The cost volume's size (h/8, w/8).
    size: (usize, usize),
    depth_planes: usize,
    /// The depth of each plane.
    depths: Vec<f32>,
    /// Encoder submissions of released caches.
    encoded_before: usize,
    /// FLOPs (2·MACs, BASELINES.md's rule) of one encoded frame and of one
    /// keyframe's pyramid, cost volume and RCCV.
    flops: (u64, u64),
}

impl FrontEnd {
    /// A front end for `(h, w)` images with `feature_slots` cached matching
    /// features (at least 1 + [`NUM_SOURCES`]) and `keyframe_slots` RCCV
    /// slots; `depth_argmax` reads each keyframe's depth argmax back.
    pub fn new(
        ctx: &Arc<Context>,
        model: &HostModel,
        (h, w): (usize, usize),
        feature_slots: usize,
        keyframe_slots: usize,
        depth_argmax: bool,
    ) -> Result<FrontEnd> {
        check_feature_slots(feature_slots)?;
        if keyframe_slots == 0 {
            return Err(Error::invalid("keyframe slots", "must be at least 1"));
        }
        let cfg = model.config();
        let enc = MatchingEncoder::new(ctx, model, h, w, feature_slots)?;
        let ccfg = CostVolumeConfig::for_image(h, w, cfg.depth_planes, feature_slots);
        let (ch, cw) = ccfg.size();
        let pyr = FeaturePyramid::new(ctx, model, h, w)?;
        let cv = CostVolume::new(ctx, ccfg, &CvWeights::from_model(model)?)?;
        let cv_out = Tensor::activation(
            ctx,
            "pipeline.cost_volume",
            &[cfg.cv_channels, cfg.depth_planes, ch, cw],
        )?;
        let sizes = Level::feature_sizes(h, w);
        let rccv = RccvStage::new(ctx, model, keyframe_slots, (ch, cw), sizes)?;
        let mut g = Graph::new("keyframe");
        pyr.record(&mut g)?;
        cv.record(&mut g, enc.output(), Binding::from(&cv_out))?;
        // Depth preview: the argmax over the planes on the GPU (crate::preview).
        let argmax = match depth_argmax {
            true => {
                let t = Tensor::new(ctx, "pipeline.depth_argmax", &[ch, cw], DType::U32)?;
                crate::ops::cv_argmax::record(&mut g, ctx, "keyframe.depth_argmax", &cv_out, &t)?;
                Some(t)
            }
            false => None,
        };
        rccv.record(&mut g, &cv_out, pyr.all_features())?;
        let graph = g.compile(ctx)?;
        let flops = (enc.flops(), pyr.flops() + cv.flops() + rccv.flops());
        Ok(FrontEnd {
            front: Some(Front2d {
                cache: MatchingCache::new(enc, feature_slots),
                pyr,
                cv,
                _cv_out: cv_out,
                argmax,
                graph,
            }),
            rccv,
            size: (ch, cw),
            depth_planes: cfg.depth_planes,
            depths: depth_planes(cfg.depth_planes, cfg.depth_range[0], cfg.depth_range[1]),
            encoded_before: 0,
            flops,
        })
    }

    /// Encodes `frames` (those not cached yet) ahead of the keyframes.
    pub fn encode(
        &mut self,
        images: &dyn FrameSource,
        frames: &[usize],
        progress: Progress<'_>,
    ) -> Result<()> {
        live(&mut self.front)?
            .cache
            .ensure(images, frames, progress)?;
        Ok(())
    }

    /// Runs keyframe `frame` of `scene` with its `sources` (None: the
    /// reference's invalid-source case) into RCCV slot `slot`; returns its
    /// depth argmax when the front end reads it back.
    pub fn keyframe(
        &mut self,
        scene: &Scene,
        images: &dyn FrameSource,
        frame: usize,
        sources: Option<&[usize; NUM_SOURCES]>,
        slot: usize,
        progress: Progress<'_>,
    ) -> Result<Option<DepthArgmax>> {
        if slot >= self.rccv.views() {
            return Err(Error::invalid(
                "keyframe slot",
                format!("{slot} >= {} RCCV slots", self.rccv.views()),
            ));
        }
        let kp = scene::keyframe_params(scene, frame, sources)?;
        let need: Vec<usize> = std::iter::once(frame)
            .chain(sources.into_iter().flatten().copied())
            .collect();
        let (ch, cw) = self.size;
        let depths = &self.depths;
        let planes = self.depth_planes;
        let k = scene.intrinsics_f64();
        let rccv = &self.rccv;
        let f = live(&mut self.front)?;
        let got = f.cache.ensure(images, &need, progress)?;
        let mut slots = [got[0]; 1 + NUM_SOURCES];
        slots[1..got.len()].copy_from_slice(&got[1..]);
        f.cv.set_params(&CvParams::from_keyframe(&kp, slots, depths)?)?;
        f.pyr.set_image(&images.rgb(frame)?)?;
        f.pyr.set_pose(&scene.frames[frame].pose, &k)?;
        rccv.set_slot(slot as u32)?;
        f.graph.run()?;
        match &f.argmax {
            Some(t) => Ok(Some(DepthArgmax {
                frame,
                h: ch,
                w: cw,
                planes,
                index: t.read_pod()?,
            })),
            None => Ok(None),
        }
    }

    /// Frees the matching cache, the pyramid, the cost volume and their
    /// graph; only the RCCV stays (for an offline run's levels).
    pub fn release_2d(&mut self) {
        if let Some(f) = self.front.take() {
            self.encoded_before += f.cache.encoded;
        }
    }

    /// The RCCV of every keyframe slot, which the levels read.
    pub fn rccv(&self) -> &RccvStage {
        &self.rccv
    }

    /// RCCV keyframe slots.
    pub fn keyframe_slots(&self) -> usize {
        self.rccv.views()
    }

    /// Useful FLOPs so far: of the frames encoded, and of `keyframes`
    /// keyframes' pyramid, cost volume and RCCV.
    pub fn useful_flops(&self, keyframes: usize) -> [f64; 2] {
        [
            self.encoded_frames() as f64 * self.flops.0 as f64,
            keyframes as f64 * self.flops.1 as f64,
        ]
    }

    /// Matching-encoder submissions so far (one per frame encoded).
    pub fn encoded_frames(&self) -> usize {
        self.encoded_before + self.front.as_ref().map_or(0, |f| f.cache.encoded)
    }
}
