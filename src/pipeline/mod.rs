//! The iPose pipeline: instance masks (stage 1) → object coordinates (stage 2) → pose
//! (stage 3), each stage with pluggable sources for the ablation.
//!
//! * Segmentation: `gt` (the visible mask), `box` (the GT box as a mask: no clutter removal),
//!   `net` (the instance segmentation network), `detections` (a BOP detections file made by
//!   another tool, see [`crate::data::detections`]).
//! * Coordinates: `gt` (rendered from the GT pose), `net` (the coordinate network).
//! * Pose: RGB (PnP + pre-emptive RANSAC) or RGB-D (Kabsch + scoring, `+icp`, `+refine`).
//!
//! [`estimator`] is the GT-free inference API on top (`ipose predict`).

mod coords;
pub mod estimator;
pub mod sources;
pub mod symmetry;
pub mod verified;

pub use sources::{
    detection_seed, instance_mask, match_detection, source_mask, CoordSource, SegSource, Stages,
    Variant, MATCH_IOU,
};
pub use symmetry::colour_agreement;

use std::collections::HashMap;
use std::path::{Path, PathBuf};
use std::sync::Arc;

use anyhow::{anyhow, bail, Result};
use nalgebra::{Point2, Point3};
use serde::{Deserialize, Serialize};

use crate::base::mask::Mask;
use crate::base::modality::Modality;
use crate::base::object::ObjectModel;
use crate::base::pose::Pose;
use crate::data::bop::Frame;
use crate::data::detections::{DetectionRecord, DetectionSet};
use crate::geometry::rgb_pose::{estimate_rgb_pose, RgbPoseParams};
use crate::geometry::rgbd_pose::{estimate_rgbd_pose, RgbdModel, RgbdObservation, RgbdPoseParams};
use crate::geometry::verify::{verify_pose, Verification, VerifyInput, VerifyParams};
use crate::nets::cls::predict::{relabel, ClsPredictor};
use crate::nets::coord::config::INLIER_MM;
use crate::nets::coord::data::loss_symmetries;
use crate::nets::coord::predict::CoordPredictor;
use crate::nets::seg::decode::Instance;
pub use crate::nets::seg::predict::SegOverrides;
use crate::nets::seg::predict::SegPredictor;
use crate::render::Renderer;

/// The result for one instance.
#[derive(Debug, Clone)]
pub struct Estimate {
    pub pose: Option<Pose>,
    /// The verified confidence of the pose ([`Verification::score`]), 0 without a pose.
    pub score: f64,
    pub seconds: f64,
    /// (inliers within 20 mm, pixels with a true coordinate), for the coordinate metric.
    pub coord_inliers: Option<(usize, usize)>,
    pub failure: Option<String>,
}

/// 2D–3D correspondences of one instance: pixels and their object coordinates (mm).
#[derive(Debug, Clone, Default)]
pub struct Correspondences {
    pub pixels: Vec<(u32, u32)>,
    pub coords: Vec<Point3<f64>>,
}

/// Seconds spent on one instance, per stage.
#[derive(Debug, Clone, Copy, Default, PartialEq, Serialize, Deserialize)]
pub struct InstanceTimes {
    /// Stage 2: the crop and the coordinate network.
    pub coordinates: f64,
    /// Stage 3: the pose from the correspondences.
    pub pose: f64,
    /// The verification that scores the pose.
    pub verify: f64,
}

/// The pose of one detected instance, found without ground truth.
#[derive(Debug, Clone)]
pub struct PosedInstance {
    pub pose: Pose,
    pub verification: Verification,
    pub correspondences: Correspondences,
    pub times: InstanceTimes,
}

/// Shared state: models, loaded networks, renderer.
pub struct Pipeline<'a> {
    pub models: &'a [ObjectModel],
    rgbd_models: HashMap<u32, RgbdModel<'a>>,
    predictors: HashMap<(u32, Modality), CoordPredictor>,
    segnets: HashMap<Modality, SegPredictor>,
    external: Option<DetectionSet>,
    /// When set, every frame's detections (net or file) are recorded here in the BOP format.
    pub detection_log: Option<Vec<DetectionRecord>>,
    pub checkpoints: PathBuf,
    /// The segmentation network's inference settings instead of its checkpoint's, and
    /// further networks merged with it (an ensemble).
    pub seg: SegOverrides,
    /// Stage 3's last step for an object with discrete symmetries: the pose turned to the
    /// symmetric variant whose rendered colours agree best with the image
    /// ([`symmetry::turn_by_colour`]). On by default.
    pub colour_turns: bool,
    /// The verified stage 1 ([`verified`]): the network's detections relabelled and
    /// rescored by stages 2 and 3; `None`: the detector's own classes and scores.
    pub class_verification: Option<verified::ClassVerification>,
    /// The second look ([`crate::nets::cls`]): the network's detections decided again by
    /// this crop classifier at full resolution, before the verified stage 1
    /// ([`crate::nets::cls::predict::second_look_wanted`] loads the one a command asks for).
    /// `None` (the default): the detector's own classes.
    pub second_look: Option<Arc<ClsPredictor>>,
    /// What the verified stage 1 did, summed over the frames since this was last taken.
    pub verified_counts: verified::VerifiedCounts,
    /// When set, each image's detections are kept here (by scene, image, source and
    /// modality) and a second request returns them without running stage 1 again (the
    /// evaluation's pose and detection passes share one stage 1).
    pub detection_cache: Option<DetectionCache>,
    renderer: Renderer,
    pub rgb_params: RgbPoseParams,
    pub rgbd_params: RgbdPoseParams,
    pub verify_params: VerifyParams,
    /// Replaces the coordinate network in [`Self::pose_instance`] (for tests of the exact
    /// geometric path, e.g. with coordinates rendered from a known pose): the object
    /// coordinates of the mask pixels of `model` in `frame`, `None` where it has none.
    pub coordinate_override: Option<CoordinateOverride<'a>>,
}

/// See [`Pipeline::detection_cache`].
pub type DetectionCache = HashMap<(u32, u32, SegSource, Modality), Vec<(u32, Instance)>>;

/// One instance for [`Pipeline::pose_many`]: object id, mask pixels, correspondences, seed.
pub type PoseItem = (u32, Vec<(u32, u32)>, Correspondences, u64);

/// See [`Pipeline::coordinate_override`].
pub type CoordinateOverride<'a> =
    Box<dyn Fn(&ObjectModel, &Frame, &[(u32, u32)]) -> Vec<Option<Point3<f64>>> + 'a>;

impl<'a> Pipeline<'a> {
    pub fn new(models: &'a [ObjectModel], checkpoints: &Path) -> Self {
        Self {
            models,
            rgbd_models: HashMap::new(),
            predictors: HashMap::new(),
            segnets: HashMap::new(),
            external: None,
            detection_log: None,
            checkpoints: checkpoints.to_path_buf(),
            seg: SegOverrides::default(),
            colour_turns: true,
            class_verification: None,
            second_look: None,
            verified_counts: Default::default(),
            detection_cache: None,
            renderer: Renderer::new(),
            rgb_params: RgbPoseParams::default(),
            rgbd_params: RgbdPoseParams::default(),
            verify_params: VerifyParams::default(),
            coordinate_override: None,
        }
    }

    pub fn model(&self, obj_id: u32) -> Result<&'a ObjectModel> {
        self.models
            .iter()
            .find(|m| m.id == obj_id)
            .ok_or_else(|| anyhow!("object {obj_id} has no model"))
    }

    /// The coordinate network of `model` for `modality`, loaded on first use; an error names
    /// the object, the modality and the command that trains it.
    pub fn predictor(
        &mut self,
        model: &ObjectModel,
        modality: Modality,
    ) -> Result<&CoordPredictor> {
        let key = (model.id, modality);
        if !self.predictors.contains_key(&key) {
            let p = CoordPredictor::load(&self.checkpoints, &model.name, modality).map_err(|e| {
                anyhow!("coordinate network for '{}' ({}) not available: {e:#}; train it with `ipose train --object {} --modality {}`", model.name, modality.name(), model.name, modality.name())
            })?;
            self.predictors.insert(key, p);
        }
        Ok(&self.predictors[&key])
    }

    /// The detections file the `detections` segmentation source reads.
    pub fn use_detections(&mut self, set: DetectionSet) {
        self.external = Some(set);
    }

    /// The segmentation network of `modality`'s pipeline ([`seg_for`]), loaded on first use
    /// with the pipeline's inference overrides.
    pub fn segnet(&mut self, modality: Modality) -> Result<&SegPredictor> {
        if !self.segnets.contains_key(&modality) {
            let p = SegPredictor::load_with(&self.checkpoints, modality, &self.seg)?;
            self.segnets.insert(modality, p);
        }
        Ok(&self.segnets[&modality])
    }

    /// Runs the segmentation network of `modality`'s pipeline on a frame: instances with
    /// their object ids.
    pub fn segment(&mut self, frame: &Frame, modality: Modality) -> Result<Vec<(u32, Instance)>> {
        let p = self.segnet(modality)?;
        let depth = if p.takes_depth() {
            frame.depth.as_deref()
        } else {
            None
        };
        let dets = p.predict(&frame.rgb, depth)?;
        Ok(dets
            .into_iter()
            .map(|d| (p.meta.obj_ids[d.class], d))
            .collect())
    }

    /// Stage 3: the pose of `model` from 2D–3D correspondences — PnP with pre-emptive RANSAC
    /// (RGB), or Kabsch hypotheses, render scoring and the RGB-D `stages` (needs depth).
    pub fn pose_from(
        &mut self,
        frame: &Frame,
        model: &'a ObjectModel,
        corr: &Correspondences,
        modality: Modality,
        stages: Stages,
        seed: u64,
    ) -> Result<Pose> {
        self.rgbd_models
            .entry(model.id)
            .or_insert_with(|| RgbdModel::new(model));
        let solver = Solver {
            rgb: self.rgb_params,
            rgbd: self.rgbd_params,
            verify: self.verify_params,
            colour_turns: self.colour_turns,
        };
        solver.pose(
            frame,
            &self.rgbd_models[&model.id],
            corr,
            modality,
            stages,
            seed,
            &mut self.renderer,
        )
    }

    /// Stage 3 and the verification of many instances of one frame, in parallel over the
    /// cores (one renderer per worker): `items` are (object id, mask pixels, correspondences,
    /// seed). Each result is the one [`Self::pose_from`] and [`Self::verify`] give, whatever the
    /// number of threads: an instance's hypotheses are drawn from its own seed.
    pub fn pose_many(
        &mut self,
        frame: &Frame,
        items: &[PoseItem],
        modality: Modality,
        stages: Stages,
    ) -> Vec<Result<(Pose, Verification, InstanceTimes)>> {
        use rayon::prelude::*;
        for (id, ..) in items {
            if let Ok(m) = self.model(*id) {
                self.rgbd_models
                    .entry(*id)
                    .or_insert_with(|| RgbdModel::new(m));
            }
        }
        let solver = Solver {
            rgb: self.rgb_params,
            rgbd: self.rgbd_params,
            verify: self.verify_params,
            colour_turns: self.colour_turns,
        };
        let rgbd = &self.rgbd_models;
        items
            .par_iter()
            .map_init(Renderer::new, |r, (id, mask, corr, seed)| {
                let rm = rgbd
                    .get(id)
                    .ok_or_else(|| anyhow!("object {id} has no model"))?;
                let t = std::time::Instant::now();
                let pose = solver.pose(frame, rm, corr, modality, stages, *seed, r)?;
                let pose_s = t.elapsed().as_secs_f64();
                let t = std::time::Instant::now();
                let v = solver.verify(frame, rm.model, &pose, mask, corr, modality, r);
                Ok((
                    pose,
                    v,
                    InstanceTimes {
                        coordinates: 0.0,
                        pose: pose_s,
                        verify: t.elapsed().as_secs_f64(),
                    },
                ))
            })
            .collect()
    }

    /// The confidence of `pose` for the instance with `mask` ([`verify_pose`]): against the
    /// correspondences' reprojection (RGB), or the depth and the coordinates (RGB-D).
    pub fn verify(
        &mut self,
        frame: &Frame,
        model: &ObjectModel,
        pose: &Pose,
        mask: &[(u32, u32)],
        corr: &Correspondences,
        modality: Modality,
    ) -> Verification {
        let solver = Solver {
            rgb: self.rgb_params,
            rgbd: self.rgbd_params,
            verify: self.verify_params,
            colour_turns: self.colour_turns,
        };
        solver.verify(frame, model, pose, mask, corr, modality, &mut self.renderer)
    }

    /// Stages 2 and 3 for one detected instance, without ground truth: the coordinate
    /// network on the crop of `mask` (the mask applied to the crop when `use_mask`), the pose
    /// from its correspondences, and the verification that scores it.
    #[allow(clippy::too_many_arguments)]
    pub fn pose_instance(
        &mut self,
        frame: &Frame,
        obj_id: u32,
        mask: &Mask,
        modality: Modality,
        stages: Stages,
        use_mask: bool,
        seed: u64,
    ) -> Result<PosedInstance> {
        let model = self.model(obj_id)?;
        let pixels = mask.pixels();
        let t = std::time::Instant::now();
        let corr = self.correspondences(frame, obj_id, mask, modality, use_mask)?;
        let coordinates = t.elapsed().as_secs_f64();
        let t = std::time::Instant::now();
        let pose = self.pose_from(frame, model, &corr, modality, stages, seed)?;
        let pose_s = t.elapsed().as_secs_f64();
        let t = std::time::Instant::now();
        let verification = self.verify(frame, model, &pose, &pixels, &corr, modality);
        Ok(PosedInstance {
            pose,
            verification,
            correspondences: corr,
            times: InstanceTimes {
                coordinates,
                pose: pose_s,
                verify: t.elapsed().as_secs_f64(),
            },
        })
    }

    /// Estimates the pose of one GT instance for the evaluation. `mask` is the segmentation
    /// source's mask (for `box`, the filled box); `gt` is used only by the `gt` coordinate
    /// source and the coordinate metric: with `coords = net` the pose is exactly
    /// [`Self::pose_instance`]'s, the one `ipose predict` gives.
    #[allow(clippy::too_many_arguments)]
    pub fn estimate(
        &mut self,
        frame: &Frame,
        obj_id: u32,
        mask: &Mask,
        gt: &Pose,
        visib: Option<&Mask>,
        v: &Variant,
        seed: u64,
    ) -> Estimate {
        let t = std::time::Instant::now();
        let r = self.estimate_inner(frame, obj_id, mask, gt, visib, v, seed);
        let seconds = t.elapsed().as_secs_f64();
        match r {
            Ok((pose, score, ci)) => Estimate {
                pose: Some(pose),
                score,
                seconds,
                coord_inliers: ci,
                failure: None,
            },
            Err(e) => Estimate {
                pose: None,
                score: 0.0,
                seconds,
                coord_inliers: None,
                failure: Some(format!("{e:#}")),
            },
        }
    }

    #[allow(clippy::type_complexity, clippy::too_many_arguments)]
    fn estimate_inner(
        &mut self,
        frame: &Frame,
        obj_id: u32,
        mask: &Mask,
        gt: &Pose,
        visib: Option<&Mask>,
        v: &Variant,
        seed: u64,
    ) -> Result<(Pose, f64, Option<(usize, usize)>)> {
        let model = self.model(obj_id)?;
        match v.coords {
            CoordSource::Gt => {
                let pixels = mask.pixels();
                if pixels.len() < MIN_MASK_PIXELS {
                    bail!("mask has {} pixels", pixels.len());
                }
                let c = self.gt_coords(model, gt, frame, &pixels);
                let (p, c): (Vec<_>, Vec<_>) = pixels
                    .iter()
                    .zip(c)
                    .filter_map(|(p, c)| c.map(|c| (*p, c)))
                    .unzip();
                let corr = Correspondences {
                    pixels: p,
                    coords: c,
                };
                let pose = self.pose_from(frame, model, &corr, v.modality, v.stages, seed)?;
                let ver = self.verify(frame, model, &pose, &pixels, &corr, v.modality);
                Ok((pose, ver.score, None))
            }
            CoordSource::Net => {
                let posed = self.pose_instance(
                    frame,
                    obj_id,
                    mask,
                    v.modality,
                    v.stages,
                    v.seg != SegSource::Box,
                    seed,
                )?;
                // Coordinate metric against the truth on the visible pixels; for a
                // symmetric object, against the symmetric variant of the truth that fits
                // best (as the training loss and its validation do).
                let corr = &posed.correspondences;
                let truth = self.gt_coords(model, gt, frame, &corr.pixels);
                let syms = loss_symmetries(model)?;
                let mut tot = 0;
                let mut per_sym = vec![0usize; syms.len()];
                for (((x, y), p), t) in corr.pixels.iter().zip(&corr.coords).zip(&truth) {
                    if let (Some(t), true) = (t, visib.map(|m| m.get(*x, *y)).unwrap_or(true)) {
                        tot += 1;
                        for (n, s) in per_sym.iter_mut().zip(&syms) {
                            let ts = s.inverse() * t;
                            *n += ((p - ts).norm() < INLIER_MM as f64) as usize;
                        }
                    }
                }
                let inl = per_sym.into_iter().max().unwrap_or(0);
                Ok((posed.pose, posed.verification.score, Some((inl, tot))))
            }
        }
    }
}

/// The parameters of stage 3 and the verification, shared by the sequential and the parallel
/// paths (one code for both, so their poses are the same).
#[derive(Debug, Clone, Copy)]
struct Solver {
    rgb: RgbPoseParams,
    rgbd: RgbdPoseParams,
    verify: VerifyParams,
    /// [`Pipeline::colour_turns`].
    colour_turns: bool,
}

impl Solver {
    #[allow(clippy::too_many_arguments)]
    fn pose(
        &self,
        frame: &Frame,
        rm: &RgbdModel,
        corr: &Correspondences,
        modality: Modality,
        stages: Stages,
        seed: u64,
        renderer: &mut Renderer,
    ) -> Result<Pose> {
        let pose = match modality {
            Modality::Rgb => {
                let img: Vec<Point2<f64>> = corr
                    .pixels
                    .iter()
                    .map(|&(x, y)| Point2::new(x as f64, y as f64))
                    .collect();
                let params = RgbPoseParams { seed, ..self.rgb };
                estimate_rgb_pose(&frame.k, &corr.coords, &img, &params)?.pose
            }
            Modality::Rgbd => {
                let depth = frame
                    .depth
                    .as_deref()
                    .ok_or_else(|| anyhow!("RGB-D pose needs a depth image"))?;
                let obs = RgbdObservation {
                    k: &frame.k,
                    depth,
                    pixels: &corr.pixels,
                    coords: &corr.coords,
                };
                let params = RgbdPoseParams {
                    seed,
                    stages: stages.rgbd(),
                    ..self.rgbd
                };
                estimate_rgbd_pose(&obs, rm, &params, renderer)?.pose
            }
        };
        if !self.colour_turns {
            return Ok(pose);
        }
        let (pose, _) = symmetry::turn_by_colour(
            renderer,
            rm.model,
            &pose,
            frame,
            &corr.pixels,
            symmetry::TURN_MARGIN,
        );
        Ok(pose)
    }

    #[allow(clippy::too_many_arguments)]
    fn verify(
        &self,
        frame: &Frame,
        model: &ObjectModel,
        pose: &Pose,
        mask: &[(u32, u32)],
        corr: &Correspondences,
        modality: Modality,
        renderer: &mut Renderer,
    ) -> Verification {
        let obs = VerifyInput {
            k: &frame.k,
            mask,
            correspondences: Some((corr.pixels.as_slice(), corr.coords.as_slice())),
            depth: match modality {
                Modality::Rgbd => frame.depth.as_deref(),
                Modality::Rgb => None,
            },
        };
        verify_pose(renderer, model, pose, &obs, &self.verify)
    }
}

/// Seeds the verified stage 1's hypotheses (with the scene and image ids).
const VERIFIED_SEED: u64 = 0x5747_4531_5645_5246;

/// Fewest mask pixels a pose is estimated from.
pub const MIN_MASK_PIXELS: usize = 4;

impl Pipeline<'_> {
    /// Stage 1 for image `im_id` of scene `scene_id`: the detections of the network (`net`)
    /// or of the detections file (`detections`; an image it does not list has none), with
    /// their object ids; the other sources need none. Recorded in [`Self::detection_log`]
    /// when that is set.
    pub fn detections(
        &mut self,
        scene_id: u32,
        im_id: u32,
        frame: &Frame,
        seg: SegSource,
        modality: Modality,
    ) -> Result<Option<Vec<(u32, Instance)>>> {
        let key = (scene_id, im_id, seg, modality);
        if let Some(d) = self.detection_cache.as_ref().and_then(|c| c.get(&key)) {
            return Ok(Some(d.clone()));
        }
        let t0 = std::time::Instant::now();
        let dets = match seg {
            SegSource::Net => {
                let mut dets = self.segment(frame, modality)?;
                if let Some(look) = self.second_look.clone() {
                    let ids = self.segnet(modality)?.meta.obj_ids.clone();
                    dets = relabel(&look, &frame.rgb, dets, &ids)?;
                }
                match self.class_verification.clone() {
                    Some(cv) => {
                        let ids = self.segnet(modality)?.meta.obj_ids.clone();
                        let seed = detection_seed(
                            VERIFIED_SEED ^ ((scene_id as u64) << 32 | im_id as u64),
                            0,
                        );
                        let (dets, c) =
                            self.verify_detections(frame, dets, &ids, modality, &cv, seed)?;
                        let t = &mut self.verified_counts;
                        t.proposals += c.proposals;
                        t.candidates += c.candidates;
                        t.relabelled += c.relabelled;
                        t.dropped += c.dropped;
                        dets
                    }
                    None => dets,
                }
            }
            SegSource::Detections => {
                let set = self.external.as_ref().ok_or_else(|| {
                    anyhow!("segmentation source 'detections' needs a detections file (--detections FILE)")
                })?;
                set.image(scene_id, im_id, frame.k.width, frame.k.height)?
                    .into_iter()
                    .map(|d| {
                        (
                            d.obj_id,
                            Instance::from_mask(0, d.score as f32, d.bbox, d.mask.data),
                        )
                    })
                    .collect()
            }
            SegSource::Gt | SegSource::Box => return Ok(None),
        };
        let secs = t0.elapsed().as_secs_f64();
        if let Some(log) = &mut self.detection_log {
            for (id, d) in &dets {
                let m = Mask {
                    width: frame.k.width,
                    height: frame.k.height,
                    data: d.mask.clone(),
                };
                log.push(DetectionRecord::new(
                    scene_id,
                    im_id,
                    *id,
                    d.score as f64,
                    &m,
                    secs,
                ));
            }
        }
        if let Some(c) = &mut self.detection_cache {
            c.insert(key, dets.clone());
        }
        Ok(Some(dets))
    }
}
