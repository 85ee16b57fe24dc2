//! The GT-free inference API: load once, then poses for any image.
//!
//! ```no_run
//! # fn main() -> anyhow::Result<()> {
//! use ipose::pipeline::estimator::{Estimator, EstimatorOptions};
//! let models = ipose::data::models::load_models(Some("lmo".as_ref()))?;
//! let mut est = Estimator::load(
//!     &models,
//!     "checkpoints".as_ref(),
//!     ipose::base::modality::Modality::Rgb,
//!     EstimatorOptions::default(),
//! )?;
//! let rgb = image::open("photo.png")?.to_rgb8();
//! let k = ipose::base::camera::Intrinsics::linemod();
//! for p in est.estimate(&rgb, None, &k)?.objects {
//!     println!("{} score {:.2} t = {:?} mm", p.name, p.score, p.pose.translation.vector);
//! }
//! # Ok(()) }
//! ```
//!
//! Per image: stage 1 (the segmentation network of the modality, or a BOP detections file)
//! → for each detection of a requested object, stage 2 (its coordinate network) and stage 3
//! (PnP + RANSAC, or Kabsch + ICP + refinement with depth) → the verification that scores
//! the pose ([`crate::geometry::verify`]). Nothing on this path sees ground truth; `ipose
//! eval` adds the ground-truth sources and the scoring around the same calls
//! ([`Pipeline::pose_instance`]).

use std::path::Path;
use std::time::Instant;

use anyhow::{anyhow, bail, Result};
use image::RgbImage;

use super::verified::ClassVerification;
use super::{
    detection_seed, InstanceTimes, Pipeline, SegOverrides, SegSource, Stages, MIN_MASK_PIXELS,
};
use crate::base::camera::Intrinsics;
use crate::base::mask::Mask;
use crate::base::modality::Modality;
use crate::base::object::ObjectModel;
use crate::base::pose::Pose;
use crate::data::bop::Frame;
use crate::data::detections::DetectionSet;
use crate::geometry::verify::Verification;

/// Poses whose verified score is below this are not returned by default: measured on our
/// own out-of-domain split (README, *Poses for your own images*).
pub const DEFAULT_MIN_SCORE: f64 = 0.6;

/// Two poses of one object whose translations are closer than this fraction of its diameter
/// are one instance found twice (two detections of it): the lower-scored one is dropped.
pub const DUPLICATE_FRACTION: f64 = 0.2;

/// Which of `poses` (object id, score, pose) duplicate a higher-scored pose of the same object
/// (translations within [`DUPLICATE_FRACTION`] of its diameter, `diameter(obj_id)` in mm);
/// ties in score keep the earlier one.
pub fn duplicates(poses: &[(u32, f64, Pose)], diameter: impl Fn(u32) -> f64) -> Vec<bool> {
    let mut order: Vec<usize> = (0..poses.len()).collect();
    order.sort_by(|&a, &b| poses[b].1.total_cmp(&poses[a].1).then(a.cmp(&b)));
    let mut dup = vec![false; poses.len()];
    let mut kept: Vec<usize> = Vec::new();
    for i in order {
        let (id, _, p) = &poses[i];
        let d = DUPLICATE_FRACTION * diameter(*id);
        if kept.iter().any(|&k| {
            poses[k].0 == *id && (poses[k].2.translation.vector - p.translation.vector).norm() < d
        }) {
            dup[i] = true;
        } else {
            kept.push(i);
        }
    }
    dup
}

/// Inference settings; `Default` is what `ipose predict` uses.
#[derive(Debug, Clone)]
pub struct EstimatorOptions {
    /// Objects to pose (ids); `None`: every object the segmentation network knows (or, with
    /// a detections file, every model).
    pub objects: Option<Vec<u32>>,
    /// Poses below this verified score are left out ([`ImagePoses::rejected`] counts them).
    pub min_score: f64,
    /// RGB-D pose stages.
    pub stages: Stages,
    /// Seed of the RANSAC hypotheses (per image: [`Estimator::estimate_seeded`]).
    pub seed: u64,
    /// Candidate classes per detection of the verified stage 1 ([`super::verified`]) with
    /// the segmentation network; `None`: the modality's default, 0: off.
    pub verify_classes: Option<usize>,
    /// The segmentation network's inference settings instead of its checkpoint's (the input
    /// decoding, the mask refinement, ...), and further networks merged with it
    /// ([`Pipeline::seg`]); the default: the checkpoint's, one network.
    pub seg: SegOverrides,
    /// Stage 3's turn of a symmetric object's pose by its colours ([`Pipeline::colour_turns`]).
    pub symmetry_colours: bool,
    /// The second look on the segmentation network's detections ([`Pipeline::second_look`]):
    /// `None` on for a colour pipeline whose folder holds one
    /// ([`crate::nets::cls::predict::second_look_wanted`]).
    pub second_look: Option<bool>,
}

impl Default for EstimatorOptions {
    fn default() -> Self {
        Self {
            objects: None,
            min_score: DEFAULT_MIN_SCORE,
            stages: Stages::Refine,
            seed: 0,
            verify_classes: None,
            seg: SegOverrides::default(),
            symmetry_colours: true,
            second_look: None,
        }
    }
}

/// One posed object.
#[derive(Debug, Clone)]
pub struct ObjectPose {
    pub obj_id: u32,
    pub name: String,
    /// The verified confidence in [0, 1] ([`Verification::score`]).
    pub score: f64,
    /// The detector's own score.
    pub detection_score: f64,
    /// Model to camera, translation in mm.
    pub pose: Pose,
    /// The detection's mask (full image) and box `[x0, y0, x1, y1]` (px).
    pub mask: Mask,
    pub bbox: [f32; 4],
    pub verification: Verification,
    pub times: InstanceTimes,
}

/// The poses of one image.
#[derive(Debug, Clone, Default)]
pub struct ImagePoses {
    /// Best score first.
    pub objects: Vec<ObjectPose>,
    /// Detections of requested objects whose pose scored below `min_score`.
    pub rejected: usize,
    /// Detections whose pose repeats a better-scored pose of the same object
    /// ([`duplicates`]).
    pub duplicates: usize,
    /// Detections whose pose could not be estimated, with why (object id, reason).
    pub failed: Vec<(u32, String)>,
    /// Stage 1 (seconds).
    pub segmentation_seconds: f64,
    /// The whole image (seconds).
    pub seconds: f64,
}

/// Where stage 1's masks come from.
pub enum Stage1 {
    /// The segmentation network of the modality (in the checkpoints folder).
    Network,
    /// A BOP detections file (e.g. the BOP default detections); images are looked up by
    /// scene and image id ([`Estimator::estimate_seeded`]).
    Detections(DetectionSet),
}

/// Loaded models and networks: poses for any image of a calibrated camera.
pub struct Estimator<'a> {
    pipe: Pipeline<'a>,
    pub modality: Modality,
    pub opts: EstimatorOptions,
    objects: Vec<u32>,
    seg: SegSource,
}

impl<'a> Estimator<'a> {
    /// Loads the segmentation network of `modality` and the coordinate networks of the
    /// objects from `checkpoints`. A missing network, or a requested object without a model,
    /// is an error naming it.
    pub fn load(
        models: &'a [ObjectModel],
        checkpoints: &Path,
        modality: Modality,
        opts: EstimatorOptions,
    ) -> Result<Self> {
        Self::with_stage1(models, checkpoints, modality, opts, Stage1::Network)
    }

    /// As [`Self::load`], with masks from `stage1`.
    pub fn with_stage1(
        models: &'a [ObjectModel],
        checkpoints: &Path,
        modality: Modality,
        opts: EstimatorOptions,
        stage1: Stage1,
    ) -> Result<Self> {
        let mut pipe = Pipeline::new(models, checkpoints);
        pipe.seg = opts.seg.clone();
        pipe.colour_turns = opts.symmetry_colours;
        let seg = match stage1 {
            Stage1::Network => SegSource::Net,
            Stage1::Detections(set) => {
                pipe.use_detections(set);
                SegSource::Detections
            }
        };
        let known: Vec<u32> = match seg {
            SegSource::Net => pipe.segnet(modality)?.meta.obj_ids.clone(),
            _ => models.iter().map(|m| m.id).collect(),
        };
        let objects: Vec<u32> = match &opts.objects {
            Some(req) => {
                for id in req {
                    if !models.iter().any(|m| m.id == *id) {
                        bail!("object {id} has no model");
                    }
                    if !known.contains(id) {
                        bail!(
                            "object '{}' is not among the objects the segmentation network in {} detects",
                            models.iter().find(|m| m.id == *id).map(|m| m.name.as_str()).unwrap_or("?"),
                            checkpoints.display()
                        );
                    }
                }
                req.clone()
            }
            None => known
                .into_iter()
                .filter(|id| models.iter().any(|m| m.id == *id))
                .collect(),
        };
        if objects.is_empty() {
            bail!("no object to pose (no model matches the segmentation network's objects)");
        }
        for &id in &objects {
            let m = pipe.model(id)?;
            pipe.predictor(m, modality)?;
        }
        pipe.second_look = crate::nets::cls::predict::second_look_wanted(
            opts.second_look,
            seg == SegSource::Net,
            modality,
            checkpoints,
            &opts.seg.ensemble,
            true,
        )?
        .map(std::sync::Arc::new);
        if seg == SegSource::Net {
            pipe.class_verification =
                ClassVerification::from_flag(opts.verify_classes, Some(objects.clone()));
        }
        Ok(Self {
            pipe,
            modality,
            opts,
            objects,
            seg,
        })
    }

    /// The objects posed (ids).
    pub fn objects(&self) -> &[u32] {
        &self.objects
    }

    /// The pipeline underneath (pose parameters, segmentation overrides).
    pub fn pipeline(&mut self) -> &mut Pipeline<'a> {
        &mut self.pipe
    }

    /// The poses of the requested objects in one image (`depth` in mm, row-major at the
    /// image's size, 0 = missing; needed for RGB-D), seeded by the options' seed.
    pub fn estimate(
        &mut self,
        rgb: &RgbImage,
        depth: Option<&[f32]>,
        k: &Intrinsics,
    ) -> Result<ImagePoses> {
        self.estimate_seeded(rgb, depth, k, (0, 0), self.opts.seed)
    }

    /// As [`Self::estimate`] for image `ids = (scene_id, image_id)` (the keys of a detections
    /// file) with the RANSAC seed `image_seed` (detection `i` draws with
    /// [`detection_seed`]`(image_seed, i)`, as the evaluation does).
    pub fn estimate_seeded(
        &mut self,
        rgb: &RgbImage,
        depth: Option<&[f32]>,
        k: &Intrinsics,
        ids: (u32, u32),
        image_seed: u64,
    ) -> Result<ImagePoses> {
        let t0 = Instant::now();
        let (w, h) = rgb.dimensions();
        if (w, h) != (k.width, k.height) {
            bail!("the image is {w}×{h}, the camera {}×{}", k.width, k.height);
        }
        if let Some(d) = depth {
            if d.len() != (w * h) as usize {
                bail!("the depth has {} values for a {w}×{h} image", d.len());
            }
        }
        if self.modality == Modality::Rgbd && depth.is_none() {
            bail!("RGB-D pose needs a depth image");
        }
        let frame = Frame {
            k: *k,
            rgb: rgb.clone(),
            depth: depth.map(|d| d.to_vec()),
        };
        let dets = self
            .pipe
            .detections(ids.0, ids.1, &frame, self.seg, self.modality)?
            .ok_or_else(|| anyhow!("no detector source"))?;
        let segmentation_seconds = t0.elapsed().as_secs_f64();
        let mut out = ImagePoses {
            segmentation_seconds,
            ..Default::default()
        };
        // Stage 2 per detection (the networks use every core already), then stage 3 and the
        // verification of all detections at once, in parallel: each is seeded by its own
        // detection, so the poses are the evaluation's whatever the number of threads.
        let mut items = Vec::new();
        let mut meta = Vec::new();
        for (i, (obj_id, d)) in dets.iter().enumerate() {
            if !self.objects.contains(obj_id) {
                continue;
            }
            let mask = Mask {
                width: w,
                height: h,
                data: d.mask.clone(),
            };
            if d.mask_pixels < MIN_MASK_PIXELS {
                out.failed
                    .push((*obj_id, format!("the mask has {} pixels", d.mask_pixels)));
                continue;
            }
            let t = Instant::now();
            match self
                .pipe
                .correspondences(&frame, *obj_id, &mask, self.modality, true)
            {
                Ok(corr) => {
                    items.push((*obj_id, mask.pixels(), corr, detection_seed(image_seed, i)));
                    meta.push((d, mask, t.elapsed().as_secs_f64()));
                }
                Err(e) => out.failed.push((*obj_id, format!("{e:#}"))),
            }
        }
        let solved = self
            .pipe
            .pose_many(&frame, &items, self.modality, self.opts.stages);
        let mut posed: Vec<ObjectPose> = Vec::new();
        for ((r, (d, mask, coords_s)), (obj_id, ..)) in solved.into_iter().zip(meta).zip(&items) {
            match r {
                Ok((pose, v, times)) => posed.push(ObjectPose {
                    obj_id: *obj_id,
                    name: self.pipe.model(*obj_id)?.name.clone(),
                    score: v.score,
                    detection_score: d.score as f64,
                    pose,
                    mask,
                    bbox: d.bbox,
                    verification: v,
                    times: InstanceTimes {
                        coordinates: coords_s,
                        ..times
                    },
                }),
                Err(e) => out.failed.push((*obj_id, format!("{e:#}"))),
            }
        }
        let keys: Vec<(u32, f64, Pose)> =
            posed.iter().map(|o| (o.obj_id, o.score, o.pose)).collect();
        let models = self.pipe.models;
        let dup = duplicates(&keys, |id| {
            models
                .iter()
                .find(|m| m.id == id)
                .map(|m| m.diameter())
                .unwrap_or(0.0)
        });
        for (o, d) in posed.into_iter().zip(dup) {
            if d {
                out.duplicates += 1;
            } else if o.score >= self.opts.min_score {
                out.objects.push(o);
            } else {
                out.rejected += 1;
            }
        }
        out.objects
            .sort_by(|a, b| b.score.total_cmp(&a.score).then(a.obj_id.cmp(&b.obj_id)));
        out.seconds = t0.elapsed().as_secs_f64();
        Ok(out)
    }
}
