//! The second look's mined crops: a detector's own detections of training images.
//!
//! Out of domain, a part of what costs the colour detector its precision is detections on the
//! background (a patch of a photo or of the table the centre heatmap takes for an object), and
//! a second look trained on rendered crops and random photo patches alone takes most of them
//! for objects (`docs/stage1.md`, *The second look on the detector's own detections*). Given a
//! BOP dataset of training images (never a validation set) and that detector's detections of
//! them (`train-cls --dataset`, which runs the network, or `--dataset-detections`), the second
//! look also learns from what the detector really gives it:
//!
//! * **negatives**: every detection whose mask lies almost entirely off every annotated object
//!   is a crop of the background class;
//! * **positives**: every detection that matches an instance of one of its objects (mask IoU ≥
//!   [`MATCH_IOU`], the evaluation's rule) is a crop of that object, whatever class the
//!   detector gave it, cut by the detector's mask.
//!
//! Both are cut exactly as inference cuts a detection ([`super::predict::look_input`]).

use anyhow::{Context, Result};

use super::predict::look_input;
use crate::base::detection::MATCH_IOU;
use crate::base::mask::Mask;
use crate::data::bop::BopDataset;
use crate::data::detections::DetectionSet;

/// A detection is a false positive on the background when at most this share of its mask's
/// pixels lies on an annotated object's visible mask (any object, modelled or not): a
/// detection of a part of an object is not background.
pub const MAX_ON_OBJECT: f64 = 0.2;
/// At most this many negatives are kept, the best-scored first (the hardest ones; about
/// 295 MB of crops at the default 64 × 64 input).
pub const MAX_NEGATIVES: usize = 6_000;

/// At most this many positives are kept, the worst-scored first.
pub const MAX_POSITIVES: usize = 6_000;

/// The mined crops and how many detections they came from.
#[derive(Debug, Clone, Default)]
pub struct MinedCrops {
    /// The detections on the background: inputs `[3, S, S]`, as [`look_input`] gives them.
    pub negatives: Vec<Vec<f32>>,
    /// The detections that match an instance of one of the classifier's objects (mask IoU ≥
    /// [`MATCH_IOU`]), cut by the detector's mask, with that object's class index (whatever
    /// class the detector gave them): the masks the second look is given at test time.
    pub positives: Vec<(Vec<f32>, u32)>,
    /// Detections looked at, and how many were on the background before the cap.
    pub detections: usize,
    pub on_background: usize,
}

/// The share of `det`'s pixels on any of `objects` (visible masks of the same size).
pub fn on_object_share(det: &Mask, objects: &[Mask]) -> f64 {
    let n = det.count();
    if n == 0 {
        return 0.0;
    }
    let on = det
        .data
        .iter()
        .enumerate()
        .filter(|&(i, &d)| d && objects.iter().any(|o| o.data[i]))
        .count();
    on as f64 / n as f64
}

/// The detections `dets` of `ds`'s images cut as the second look's input of side `size` with
/// `padding`: those on the background (at most [`MAX_NEGATIVES`], best-scored first) and those
/// that match an instance of an object of `obj_ids` (class `c` is `obj_ids[c]`; none for an
/// empty list; at most [`MAX_POSITIVES`], worst-scored first). An error names the image, or
/// the file whose detections fit no image of the dataset.
pub fn mine_detections(
    ds: &BopDataset,
    dets: &DetectionSet,
    obj_ids: &[u32],
    size: usize,
    padding: f64,
) -> Result<MinedCrops> {
    let mut negatives: Vec<(f64, Vec<f32>)> = Vec::new();
    let mut positives: Vec<(f64, Vec<f32>, u32)> = Vec::new();
    let (mut looked, mut matched_images) = (0usize, 0usize);
    for s in &ds.scenes {
        for (&im_id, gts) in &s.gt {
            if !dets.by_image.contains_key(&(s.scene_id, im_id)) {
                continue;
            }
            matched_images += 1;
            let what = || {
                format!(
                    "scene {} image {im_id} of {}",
                    s.scene_id,
                    ds.root.display()
                )
            };
            let frame = s.load_frame(im_id).with_context(what)?;
            let (w, h) = frame.rgb.dimensions();
            let objects = (0..gts.len())
                .map(|g| s.load_mask(im_id, g, true))
                .collect::<Result<Vec<_>, _>>()
                .with_context(what)?;
            for d in dets.image(s.scene_id, im_id, w, h)? {
                looked += 1;
                if on_object_share(&d.mask, &objects) <= MAX_ON_OBJECT {
                    if let Some(x) = look_input(&frame.rgb, &d.mask, size, padding) {
                        negatives.push((d.score, x));
                    }
                    continue;
                }
                let best = objects
                    .iter()
                    .enumerate()
                    .map(|(g, o)| (o.iou(&d.mask), g))
                    .max_by(|a, b| a.0.total_cmp(&b.0));
                let Some((iou, g)) = best else { continue };
                let Some(class) = obj_ids.iter().position(|&id| id == gts[g].obj_id) else {
                    continue;
                };
                if iou >= MATCH_IOU {
                    if let Some(x) = look_input(&frame.rgb, &d.mask, size, padding) {
                        positives.push((d.score, x, class as u32));
                    }
                }
            }
        }
    }
    if matched_images == 0 {
        anyhow::bail!(
            "{}: none of its detections is of an image of {} ({} split): are these detections of this dataset?",
            dets.path.display(),
            ds.root.display(),
            ds.split
        );
    }
    let on_background = negatives.len();
    // The hardest first; ties keep the file's order (a stable sort), so the pool is the same
    // on every run.
    negatives.sort_by(|a, b| b.0.total_cmp(&a.0));
    negatives.truncate(MAX_NEGATIVES);
    positives.sort_by(|a, b| a.0.total_cmp(&b.0));
    positives.truncate(MAX_POSITIVES);
    Ok(MinedCrops {
        negatives: negatives.into_iter().map(|(_, x)| x).collect(),
        positives: positives.into_iter().map(|(_, x, c)| (x, c)).collect(),
        detections: looked,
        on_background,
    })
}
