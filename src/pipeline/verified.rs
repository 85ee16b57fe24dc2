//! Stage 1 decided by stages 2 and 3: the detector proposes, the geometry disposes.
//!
//! A colour detector trained on renders learns the objects' colours, and real light moves
//! them: out of domain it fires on the right place with the wrong class, or on clutter. The
//! coordinate networks, trained on the same renders, transfer far better (README, *Expected
//! accuracy*), and a pose either explains a mask or it does not. So each detection is posed
//! as each of its candidate classes — its own and the classes the detector's heatmap rates
//! next at its centre — and the pose's verification ([`crate::geometry::verify`]) decides:
//!
//! * the class is the candidate whose pose verifies best, with the mask the mask head gives
//!   that class;
//! * the detection's score is that verification score, so detections rank by what the
//!   geometry confirms, not by the detector's belief;
//! * a detection none of whose candidates could be posed is dropped, and of two detections
//!   whose masks overlap by [`VERIFIED_NMS_IOU`] or more — one object's visible pixels — the
//!   lower-scored is dropped, whatever their classes (visible masks of two objects do not
//!   overlap) — with one candidate (rescoring only, the classes the detector's) only within a
//!   class, as the detector's own NMS: measured, merging across classes there drops right
//!   detections (`docs/stage1.md`).
//!
//! Cost: one coordinate network and one stage 3 per candidate (`candidates` per detection).

use anyhow::Result;

use super::{detection_seed, Pipeline, PoseItem, Stages, MIN_MASK_PIXELS};
use crate::base::mask::Mask;
use crate::base::modality::Modality;
use crate::data::bop::Frame;
use crate::nets::seg::decode::Instance;
use crate::nets::seg::refine::{refine_mask, RefineParams};

/// Candidate classes per detection of [`ClassVerification::default`]: its own and the next
/// two of the heatmap.
pub const DEFAULT_CANDIDATES: usize = 3;
/// Two detections whose masks overlap by at least this IoU are one object.
pub const VERIFIED_NMS_IOU: f64 = 0.5;
/// Highest candidate count (the seeds of a detection's candidates are spaced by it).
pub const MAX_CANDIDATES: usize = 16;

/// Settings of the verified stage 1.
#[derive(Debug, Clone)]
pub struct ClassVerification {
    /// Candidate classes per detection (1: rescoring only, the class kept).
    pub candidates: usize,
    /// Objects a detection may become (ids; `None`: every object with a coordinate network
    /// the segmentation network knows).
    pub objects: Option<Vec<u32>>,
    /// RGB-D pose stages of the candidates' poses.
    pub stages: Stages,
    /// Weight `a` of the detector in a candidate's score, `v^(1-a) · d^a` (`v` the pose's
    /// verification score, `d` the detector's score for that class: its own score, or the
    /// heatmap's at its centre for the other candidates); 0 = the verification alone.
    pub detector_weight: f64,
}

impl ClassVerification {
    /// The verified stage 1 with `candidates` per detection, as `--verify-classes` gives it
    /// (`None` or `Some(0)`: off, the default in both modalities: measured out of domain it
    /// lowers the detection AP instead of raising it, `docs/stage1.md`, *The verified stage 1*).
    /// `objects`: those a detection may become (`None`: all with a network).
    pub fn from_flag(candidates: Option<usize>, objects: Option<Vec<u32>>) -> Option<Self> {
        let k = candidates.unwrap_or(0);
        (k > 0).then(|| Self {
            candidates: k.min(MAX_CANDIDATES),
            objects,
            ..Default::default()
        })
    }

    /// A candidate's score from its pose's verification score `v` and the detector's score
    /// `det` for its class: `v^(1-a) · det^a` (just `v` at `a` = 0).
    pub fn candidate_score(&self, v: f64, det: f32) -> f64 {
        let a = self.detector_weight.clamp(0.0, 1.0);
        v.max(0.0).powf(1.0 - a) * (det.max(0.0) as f64).powf(a)
    }
}

impl Default for ClassVerification {
    fn default() -> Self {
        Self {
            candidates: DEFAULT_CANDIDATES,
            objects: None,
            stages: Stages::Ransac,
            detector_weight: 0.0,
        }
    }
}

/// What the verified stage 1 did with one image's detections.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, serde::Serialize)]
pub struct VerifiedCounts {
    /// Detections in.
    pub proposals: usize,
    /// Candidate poses estimated.
    pub candidates: usize,
    /// Detections whose class changed.
    pub relabelled: usize,
    /// Dropped: no candidate posed, or the same object as a better detection.
    pub dropped: usize,
}

/// The candidate classes of a detection (indices into `class_ids`): its own first, then the
/// others by the heatmap's probability at its centre, `candidates` in all, of which those
/// whose object is allowed (a detection is never turned into an object the detector did not
/// rank among its first `candidates`).
pub fn candidate_classes(
    d: &Instance,
    class_ids: &[u32],
    allowed: &dyn Fn(u32) -> bool,
    candidates: usize,
) -> Vec<usize> {
    let mut order: Vec<usize> = (0..d.class_scores.len())
        .filter(|&k| k != d.class)
        .collect();
    order.sort_by(|&a, &b| {
        d.class_scores[b]
            .total_cmp(&d.class_scores[a])
            .then(a.cmp(&b))
    });
    std::iter::once(d.class)
        .chain(order)
        .take(candidates.clamp(1, MAX_CANDIDATES))
        .filter(|&k| class_ids.get(k).is_some_and(|&id| allowed(id)))
        .collect()
}

/// Mask IoU of two detections of one image (compared within their boxes' union).
fn detection_iou(a: &Instance, b: &Instance, width: u32) -> f64 {
    crate::base::detection::mask_iou_within(&a.mask, &a.bbox, &b.mask, &b.bbox, width as usize)
}

impl Pipeline<'_> {
    /// The verified stage 1 on one frame's detections (object id, instance; `class_ids` maps
    /// an instance's class index to its object id): each detection relabelled, rescored and
    /// re-masked by the best-verified of its candidate classes, then the overlapping ones
    /// merged (module docs). Candidate `j` of detection `i` draws its hypotheses from
    /// [`detection_seed`]`(seed, i · MAX_CANDIDATES + j)`.
    pub fn verify_detections(
        &mut self,
        frame: &Frame,
        dets: Vec<(u32, Instance)>,
        class_ids: &[u32],
        modality: Modality,
        params: &ClassVerification,
        seed: u64,
    ) -> Result<(Vec<(u32, Instance)>, VerifiedCounts)> {
        let (w, h) = (frame.k.width, frame.k.height);
        let mut counts = VerifiedCounts {
            proposals: dets.len(),
            ..Default::default()
        };
        let allowed = |id: u32| {
            params.objects.as_ref().is_none_or(|o| o.contains(&id))
                && self.models.iter().any(|m| m.id == id)
        };
        if self.coordinate_override.is_none() {
            // Every class a detection may become needs its coordinate network: a missing one
            // is an error here, not a candidate silently skipped.
            for &id in class_ids.iter().filter(|&&id| allowed(id)) {
                let m = self.model(id)?;
                self.predictor(m, modality).map_err(|e| {
                    anyhow::anyhow!(
                        "the verified stage 1 poses each detection as its candidate classes: {e:#} (or turn it off with --verify-classes 0)"
                    )
                })?;
            }
        }
        // Stage 2 for every candidate (the networks use every core), then stage 3 and the
        // verification of all of them at once.
        // (detection, candidate rank, class index, mask, mask pixels).
        type Candidate = (usize, usize, usize, Mask, usize);
        // (detection, class index, mask data, mask pixels) of each posed candidate.
        type Owner = (usize, usize, Vec<bool>, usize);
        // The candidates, grouped by object so that each object's crops go through its
        // network in one pass.
        let mut cands: Vec<Candidate> = Vec::new();
        // The network's own masks are refined already where its `infer_refine` says so; the
        // masks of the other candidate classes are pasted here from the mask head's
        // probabilities, and refined alike (a detection without them offers its own mask).
        let refine = self
            .segnets
            .get(&modality)
            .is_some_and(|p| p.meta.config.train.infer_refine);
        for (i, (_, d)) in dets.iter().enumerate() {
            for (j, k) in candidate_classes(d, class_ids, &allowed, params.candidates)
                .into_iter()
                .enumerate()
            {
                let Some((mask, n)) = d.mask_of(k, w, h) else {
                    continue;
                };
                if n < MIN_MASK_PIXELS {
                    continue;
                }
                let mut m = Mask {
                    width: w,
                    height: h,
                    data: mask,
                };
                let mut n = n;
                if refine && k != d.class && !d.mask_probs.is_empty() {
                    m = refine_mask(&frame.rgb, &m, &RefineParams::default());
                    n = m.count();
                    if n < MIN_MASK_PIXELS {
                        continue;
                    }
                }
                cands.push((i, j, k, m, n));
            }
        }
        let mut items: Vec<PoseItem> = Vec::new();
        let mut owners: Vec<Owner> = Vec::new();
        let mut objects: Vec<u32> = cands.iter().map(|c| class_ids[c.2]).collect();
        objects.sort();
        objects.dedup();
        let mut cands: Vec<Option<Candidate>> = cands.into_iter().map(Some).collect();
        for obj_id in objects {
            let idx: Vec<usize> = (0..cands.len())
                .filter(|&c| cands[c].as_ref().is_some_and(|c| class_ids[c.2] == obj_id))
                .collect();
            let masks: Vec<&Mask> = idx
                .iter()
                .map(|&c| &cands[c].as_ref().expect("a candidate").3)
                .collect();
            let corrs = self.correspondences_batch(frame, obj_id, &masks, modality, true)?;
            for (c, corr) in idx.into_iter().zip(corrs) {
                let (i, j, k, m, n) = cands[c].take().expect("a candidate");
                if let Ok(corr) = corr {
                    items.push((
                        obj_id,
                        m.pixels(),
                        corr,
                        detection_seed(seed, i * MAX_CANDIDATES + j),
                    ));
                    owners.push((i, k, m.data, n));
                }
            }
        }
        counts.candidates = items.len();
        let solved = self.pose_many(frame, &items, modality, params.stages);
        // The best candidate of each detection.
        let mut best: Vec<Option<(f64, usize)>> = vec![None; dets.len()];
        for (c, r) in solved.iter().enumerate() {
            if let Ok((_, v, _)) = r {
                let (i, k) = (owners[c].0, owners[c].1);
                let d = &dets[i].1;
                let det = if k == d.class {
                    d.score
                } else {
                    d.class_scores.get(k).copied().unwrap_or(0.0)
                };
                let score = params.candidate_score(v.score, det);
                if best[i].is_none_or(|(s, _)| score > s) {
                    best[i] = Some((score, c));
                }
            }
        }
        let mut out: Vec<(u32, Instance)> = Vec::new();
        let mut owners: Vec<Option<Owner>> = owners.into_iter().map(Some).collect();
        for (i, (_, mut d)) in dets.into_iter().enumerate() {
            let Some((score, c)) = best[i] else {
                counts.dropped += 1;
                continue;
            };
            let (_, k, mask, n) = owners[c].take().expect("one owner per candidate");
            if k != d.class {
                counts.relabelled += 1;
            }
            d.class = k;
            d.score = score as f32;
            d.mask = mask;
            d.mask_pixels = n;
            out.push((class_ids[k], d));
        }
        out.sort_by(|a, b| b.1.score.total_cmp(&a.1.score));
        let mut kept: Vec<(u32, Instance)> = Vec::new();
        for (id, d) in out {
            if kept.iter().any(|(kid, k)| {
                (params.candidates > 1 || *kid == id) && detection_iou(k, &d, w) >= VERIFIED_NMS_IOU
            }) {
                counts.dropped += 1;
            } else {
                kept.push((id, d));
            }
        }
        Ok((kept, counts))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn inst(class: usize, scores: &[f32]) -> Instance {
        let mut d = Instance::from_mask(class, 0.5, [0.0, 0.0, 2.0, 2.0], vec![true; 4]);
        d.class_scores = scores.to_vec();
        d
    }

    #[test]
    fn candidates_are_the_own_class_then_the_heatmaps_next_ones() {
        let ids = [1, 5, 6, 8];
        let all = |_: u32| true;
        let d = inst(2, &[0.3, 0.05, 0.2, 0.4]);
        assert_eq!(candidate_classes(&d, &ids, &all, 3), vec![2, 3, 0]);
        assert_eq!(candidate_classes(&d, &ids, &all, 1), vec![2]);
        assert_eq!(candidate_classes(&d, &ids, &all, 9), vec![2, 3, 0, 1]);
        // Objects not allowed are left out, the own class included: no class beyond the
        // first `candidates` takes their place.
        let no_cat = |id: u32| id != 6;
        assert_eq!(candidate_classes(&d, &ids, &no_cat, 2), vec![3]);
        assert_eq!(candidate_classes(&d, &ids, &no_cat, 1), Vec::<usize>::new());
        // Without the heatmap's scores (a detections file), only the own class.
        let f = Instance::from_mask(1, 0.5, [0.0, 0.0, 2.0, 2.0], vec![true; 4]);
        assert_eq!(candidate_classes(&f, &ids, &all, 3), vec![1]);
    }

    #[test]
    fn overlap_is_measured_on_the_masks() {
        let w = 10;
        let mk = |x0: u32, x1: u32| {
            let mask: Vec<bool> = (0..100).map(|i| (x0..x1).contains(&(i % w))).collect();
            Instance::from_mask(0, 1.0, [x0 as f32, 0.0, x1 as f32, 10.0], mask)
        };
        assert!((detection_iou(&mk(0, 4), &mk(0, 4), w) - 1.0).abs() < 1e-12);
        assert!((detection_iou(&mk(0, 4), &mk(2, 6), w) - 2.0 / 6.0).abs() < 1e-12);
        assert_eq!(detection_iou(&mk(0, 4), &mk(5, 9), w), 0.0);
    }
}
