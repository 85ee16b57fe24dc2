//! Runs a pipeline variant over a BOP split and scores every GT instance.

use std::collections::BTreeMap;

use anyhow::Result;
use nalgebra::Point3;
use serde::Serialize;

use super::metrics::{
    correctness, visib_bin, Accuracy, Correct, ObjectScorer, PoseErrors, VISIB_BINS,
};
use super::metrics::{score_curve, ScoreCurve, ADD_FRACTION};
use crate::base::object::ObjectModel;
use crate::base::pose::Pose;
use crate::data::bop::{BopDataset, Frame};
use crate::pipeline::{detection_seed, instance_mask, Pipeline, Variant};

pub use crate::pipeline::MATCH_IOU;

/// Model points used for the pose errors (strided vertices).
pub const SCORE_POINTS: usize = 1000;

#[derive(Debug, Clone)]
pub struct EvalOptions {
    /// Instances less visible than this are not targets (BOP uses 0.1).
    pub min_visib: f64,
    pub max_images: Option<usize>,
    pub seed: u64,
    /// Only these objects are scored (`None`: all).
    pub objects: Option<std::collections::BTreeSet<u32>>,
    /// With a detector source and `coords = net`: also pose the detections no GT instance
    /// is matched to, and judge every pose of the image as `ipose predict` returns them, for
    /// the score's precision–recall ([`evaluate_variant_all`]).
    pub pose_unmatched: bool,
}

impl Default for EvalOptions {
    fn default() -> Self {
        Self {
            min_visib: 0.1,
            max_images: None,
            seed: 0,
            objects: None,
            pose_unmatched: false,
        }
    }
}

/// One pose `ipose predict` would return for an image (every detection posed, duplicates
/// of a better pose of the same object dropped), judged BOP-style: in score order, a pose is
/// correct when it is within ADD(-S) 10% of a GT instance of its object that no better pose
/// took.
#[derive(Debug, Clone, Serialize)]
pub struct ReturnedPose {
    pub scene_id: u32,
    pub im_id: u32,
    pub obj_id: u32,
    pub score: f64,
    pub correct: bool,
}

/// The seed of image `im_id` of the split's scene `scene_index` under the run's `seed`.
pub fn image_seed(seed: u64, scene_index: usize, im_id: u32) -> u64 {
    seed ^ ((scene_index as u64) << 40) ^ ((im_id as u64) << 16)
}

/// One scored instance.
#[derive(Debug, Clone, Serialize)]
pub struct Record {
    pub scene_id: u32,
    pub im_id: u32,
    pub obj_id: u32,
    pub gt_id: usize,
    pub visib_fract: f64,
    #[serde(skip)]
    pub est: Option<Pose>,
    #[serde(skip)]
    pub gt: Pose,
    pub score: f64,
    pub seconds: f64,
    pub errors: Option<PoseErrors>,
    pub correct: Option<Correct>,
    pub coord_inliers: Option<(usize, usize)>,
    pub failure: Option<String>,
}

struct Scoring {
    points: Vec<Point3<f64>>,
    syms: Vec<Pose>,
}

/// Evaluates `variant` on every target instance of the split. `on_image(done, total)` is
/// called after each image; `on_frame` receives each frame with its records (overlays).
pub fn evaluate_variant(
    ds: &BopDataset,
    pipe: &mut Pipeline,
    variant: &Variant,
    opts: &EvalOptions,
    on_image: &mut dyn FnMut(usize, usize),
    on_frame: &mut dyn FnMut(&Frame, &[Record]),
) -> Result<Vec<Record>> {
    Ok(evaluate_variant_all(ds, pipe, variant, opts, on_image, on_frame)?.0)
}

/// As [`evaluate_variant`], with every pose `ipose predict` would return, judged against the
/// GT ([`ReturnedPose`]; when `opts.pose_unmatched`, a detector source and `coords = net`;
/// empty otherwise).
pub fn evaluate_variant_all(
    ds: &BopDataset,
    pipe: &mut Pipeline,
    variant: &Variant,
    opts: &EvalOptions,
    on_image: &mut dyn FnMut(usize, usize),
    on_frame: &mut dyn FnMut(&Frame, &[Record]),
) -> Result<(Vec<Record>, Vec<ReturnedPose>)> {
    let mut images = ds.images();
    if let Some(m) = opts.max_images {
        images.truncate(m);
    }
    let mut scoring: BTreeMap<u32, Scoring> = BTreeMap::new();
    for m in pipe.models {
        if opts.objects.as_ref().is_some_and(|o| !o.contains(&m.id)) {
            continue;
        }
        let stride = m.mesh.vertices.len().div_ceil(SCORE_POINTS).max(1);
        let syms = m
            .info
            .symmetry_transforms()
            .map_err(|e| anyhow::anyhow!("object {}: {e}", m.name))?;
        scoring.insert(
            m.id,
            Scoring {
                points: m.mesh.vertices.iter().step_by(stride).cloned().collect(),
                syms,
            },
        );
    }
    if let Some(why) = seg_net_refusal(variant, &pipe.checkpoints) {
        anyhow::bail!(why);
    }
    let mut out = Vec::new();
    let mut returned = Vec::new();
    let total = images.len();
    for (done, &(si, im_id)) in images.iter().enumerate() {
        let scene = &ds.scenes[si];
        let frame = scene.load_frame(im_id)?;
        let dets = pipe.detections(scene.scene_id, im_id, &frame, variant.seg, variant.modality)?;
        let mut matched = Vec::new();
        let mut recs = Vec::new();
        for (gi, g) in scene
            .gt
            .get(&im_id)
            .map(|v| v.as_slice())
            .unwrap_or(&[])
            .iter()
            .enumerate()
        {
            let Some(info) = scene.info(im_id, gi) else {
                continue;
            };
            if info.visib_fract < opts.min_visib || !scoring.contains_key(&g.obj_id) {
                continue;
            }
            let visib = scene.load_mask(im_id, gi, true)?;
            let gt = g.pose();
            let e = match instance_mask(
                variant.seg,
                dets.as_deref(),
                g.obj_id,
                &visib,
                info.bbox_visib,
            )? {
                Some((mask, det)) => {
                    matched.extend(det);
                    // A detection's pose is seeded by the detection, as `ipose predict`
                    // seeds it; a GT-derived mask by the GT instance.
                    let seed = match det {
                        Some(i) => detection_seed(image_seed(opts.seed, si, im_id), i),
                        None => image_seed(opts.seed, si, im_id) ^ gi as u64,
                    };
                    pipe.estimate(&frame, g.obj_id, &mask, &gt, Some(&visib), variant, seed)
                }
                None => crate::pipeline::Estimate {
                    pose: None,
                    score: 0.0,
                    seconds: 0.0,
                    coord_inliers: None,
                    failure: Some("not detected by the segmentation network".into()),
                },
            };
            let model: &ObjectModel = pipe.model(g.obj_id)?;
            let sc = &scoring[&g.obj_id];
            let scorer = ObjectScorer {
                points: &sc.points,
                diameter: model.diameter(),
                symmetric: model.info.is_symmetric(),
                syms: &sc.syms,
            };
            let (errors, correct) = match &e.pose {
                Some(p) => {
                    let er = scorer.errors(p, &gt, &frame.k);
                    let c = correctness(&er, model.diameter(), frame.k.width);
                    (Some(er), Some(c))
                }
                None => (None, None),
            };
            recs.push(Record {
                scene_id: scene.scene_id,
                im_id,
                obj_id: g.obj_id,
                gt_id: gi,
                visib_fract: info.visib_fract,
                est: e.pose,
                gt,
                score: e.score,
                seconds: e.seconds,
                errors,
                correct,
                coord_inliers: e.coord_inliers,
                failure: e.failure,
            });
        }
        if opts.pose_unmatched && variant.coords == crate::pipeline::CoordSource::Net {
            // Every pose of the image: the matched detections' and the others'.
            let mut poses: Vec<(u32, f64, Pose)> = recs
                .iter()
                .filter_map(|r| r.est.map(|p| (r.obj_id, r.score, p)))
                .collect();
            for (j, (obj_id, d)) in dets.iter().flatten().enumerate() {
                if matched.contains(&j) || !scoring.contains_key(obj_id) {
                    continue;
                }
                let mask = crate::base::mask::Mask {
                    width: frame.k.width,
                    height: frame.k.height,
                    data: d.mask.clone(),
                };
                let seed = detection_seed(image_seed(opts.seed, si, im_id), j);
                if let Ok(p) = pipe.pose_instance(
                    &frame,
                    *obj_id,
                    &mask,
                    variant.modality,
                    variant.stages,
                    true,
                    seed,
                ) {
                    poses.push((*obj_id, p.verification.score, p.pose));
                }
            }
            let models = pipe.models;
            let diameter = |id: u32| {
                models
                    .iter()
                    .find(|m| m.id == id)
                    .map(|m| m.diameter())
                    .unwrap_or(0.0)
            };
            let dup = crate::pipeline::estimator::duplicates(&poses, diameter);
            let mut order: Vec<usize> = (0..poses.len()).filter(|&i| !dup[i]).collect();
            order.sort_by(|&a, &b| poses[b].1.total_cmp(&poses[a].1).then(a.cmp(&b)));
            let mut taken = vec![false; recs.len()];
            for i in order {
                let (obj_id, score, p) = poses[i];
                let model = pipe.model(obj_id)?;
                let sc = &scoring[&obj_id];
                let scorer = ObjectScorer {
                    points: &sc.points,
                    diameter: model.diameter(),
                    symmetric: model.info.is_symmetric(),
                    syms: &sc.syms,
                };
                let hit = recs.iter().enumerate().find(|(g, r)| {
                    !taken[*g]
                        && r.obj_id == obj_id
                        && scorer.errors(&p, &r.gt, &frame.k).add < ADD_FRACTION * model.diameter()
                });
                if let Some((g, _)) = hit {
                    taken[g] = true;
                }
                returned.push(ReturnedPose {
                    scene_id: scene.scene_id,
                    im_id,
                    obj_id,
                    score,
                    correct: hit.is_some(),
                });
            }
        }
        on_frame(&frame, &recs);
        out.extend(recs);
        on_image(done + 1, total);
    }
    Ok((out, returned))
}

/// The pose score's precision–recall ([`ScoreCurve`]): the returned poses ranked by their
/// score against the GT instances of the records; with the figures at `threshold`.
pub fn score_curve_of(records: &[Record], returned: &[ReturnedPose], threshold: f64) -> ScoreCurve {
    let poses: Vec<(f64, bool)> = returned.iter().map(|r| (r.score, r.correct)).collect();
    score_curve(&poses, records.len(), threshold)
}

/// Accuracies per object, averaged over objects, and by visibility.
#[derive(Debug, Clone, Serialize)]
pub struct Summary {
    pub variant: String,
    pub per_object: BTreeMap<String, Accuracy>,
    /// Mean over objects of the per-object accuracies.
    pub average: Accuracy,
    /// Accuracy over all instances per visib_fract bin (`[lo, hi)`).
    pub by_visibility: Vec<(f64, f64, Accuracy)>,
    pub failures: usize,
    pub mean_seconds: f64,
}

pub fn summarize(variant: &Variant, records: &[Record], models: &[ObjectModel]) -> Summary {
    let mut per_object = BTreeMap::new();
    for m in models {
        let rs: Vec<&Record> = records.iter().filter(|r| r.obj_id == m.id).collect();
        if rs.is_empty() {
            continue;
        }
        let mut a = Accuracy::of(&rs.iter().map(|r| r.correct).collect::<Vec<_>>());
        let (i, t) = rs
            .iter()
            .filter_map(|r| r.coord_inliers)
            .fold((0, 0), |(a, b), (c, d)| (a + c, b + d));
        a.coord_inlier_rate = (t > 0).then(|| i as f64 / t as f64);
        per_object.insert(m.name.clone(), a);
    }
    let n = per_object.len().max(1) as f64;
    let avg = |f: &dyn Fn(&Accuracy) -> f64| per_object.values().map(f).sum::<f64>() / n;
    let coord: Vec<f64> = per_object
        .values()
        .filter_map(|a| a.coord_inlier_rate)
        .collect();
    let average = Accuracy {
        instances: records.len(),
        add: avg(&|a| a.add),
        proj5: avg(&|a| a.proj5),
        proj10: avg(&|a| a.proj10),
        ar_mssd: avg(&|a| a.ar_mssd),
        ar_mspd: avg(&|a| a.ar_mspd),
        coord_inlier_rate: (!coord.is_empty())
            .then(|| coord.iter().sum::<f64>() / coord.len() as f64),
    };
    let mut by_visibility = Vec::new();
    for b in 0..VISIB_BINS.len() - 1 {
        let rs: Vec<Option<Correct>> = records
            .iter()
            .filter(|r| visib_bin(r.visib_fract) == b)
            .map(|r| r.correct)
            .collect();
        by_visibility.push((VISIB_BINS[b], VISIB_BINS[b + 1].min(1.0), Accuracy::of(&rs)));
    }
    Summary {
        variant: variant.label(),
        per_object,
        average,
        by_visibility,
        failures: records.iter().filter(|r| r.est.is_none()).count(),
        mean_seconds: records.iter().map(|r| r.seconds).sum::<f64>() / records.len().max(1) as f64,
    }
}

/// Box and mask AP@0.5 of a detector source (`net` or `detections`) on a split, over the
/// pipeline's objects (GT instances below `min_visib` are not targets); `net` is the
/// segmentation network of `modality`'s pipeline.
pub fn detection_ap(
    ds: &crate::data::bop::BopDataset,
    pipe: &mut crate::pipeline::Pipeline,
    seg: crate::pipeline::SegSource,
    modality: crate::base::modality::Modality,
    opts: &crate::eval::runner::EvalOptions,
) -> anyhow::Result<crate::eval::detection::SegMetrics> {
    let mut images = ds.images();
    if let Some(m) = opts.max_images {
        images.truncate(m);
    }
    let ids: Vec<u32> = pipe.models.iter().map(|m| m.id).collect();
    let mut preds = Vec::new();
    let mut vals = Vec::new();
    for &(si, im) in &images {
        let scene = &ds.scenes[si];
        let frame = scene.load_frame(im)?;
        let dets = pipe
            .detections(scene.scene_id, im, &frame, seg, modality)?
            .ok_or_else(|| anyhow::anyhow!("'{}' is not a detector source", seg.name()))?;
        let mut gts = Vec::new();
        let mut visib = Vec::new();
        for (gi, g) in scene
            .gt
            .get(&im)
            .map(|v| v.as_slice())
            .unwrap_or(&[])
            .iter()
            .enumerate()
        {
            let vis = scene.info(im, gi).map(|i| i.visib_fract).unwrap_or(1.0);
            let Some(c) = ids.iter().position(|&o| o == g.obj_id) else {
                continue;
            };
            if vis >= opts.min_visib {
                gts.push((c, scene.load_mask(im, gi, true)?));
                visib.push(vis);
            }
        }
        preds.push(
            dets.into_iter()
                .filter_map(|(oid, mut d)| {
                    ids.iter().position(|&o| o == oid).map(|c| {
                        d.class = c;
                        d
                    })
                })
                .collect::<Vec<_>>(),
        );
        vals.push(crate::eval::detection::SegVal {
            rgb: image::RgbImage::new(0, 0),
            depth: None,
            gts,
            visib,
        });
    }
    Ok(crate::eval::detection::ap50(&preds, &vals, ids.len()))
}

/// Why `v` cannot run with the segmentation networks in `checkpoints`: `seg = net` and no
/// network for its modality there (none, or for RGB only one that takes depth). `None`
/// otherwise.
pub fn seg_net_refusal(v: &Variant, checkpoints: &std::path::Path) -> Option<String> {
    if v.seg != crate::pipeline::SegSource::Net {
        return None;
    }
    crate::nets::seg::config::seg_refusal(checkpoints, v.modality)
}
