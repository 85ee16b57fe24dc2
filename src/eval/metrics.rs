//! Scoring of pose estimates (bop_toolkit's definitions) and detections.

use serde::Serialize;

pub use crate::base::detection::{average_precision, average_precision_by, box_iou, Detection};

use super::pose_error::{add, adi, mspd, mssd, proj};
use crate::base::camera::Intrinsics;
use crate::base::pose::Pose;
use nalgebra::Point3;

/// ADD(-S) is correct below this fraction of the diameter.
pub const ADD_FRACTION: f64 = 0.1;
/// 2D projection thresholds (px).
pub const PROJ_THRESHOLDS_PX: [f64; 2] = [5.0, 10.0];
/// BOP19 thresholds: MSSD at 0.05..0.5 of the diameter, MSPD at 5..50 px (scaled by width/640).
pub const BOP_STEPS: usize = 10;
/// visib_fract bins for accuracy versus occlusion.
pub const VISIB_BINS: [f64; 6] = [0.0, 0.2, 0.4, 0.6, 0.8, 1.0001];

/// Errors of one estimate against its ground truth.
#[derive(Debug, Clone, Serialize)]
pub struct PoseErrors {
    /// ADD, or ADD-S (ADI) for symmetric objects (mm).
    pub add: f64,
    pub proj_px: f64,
    pub mssd: f64,
    pub mspd: f64,
    pub re_deg: f64,
    pub te_mm: f64,
}

/// Model points and symmetries needed to score one object.
pub struct ObjectScorer<'a> {
    pub points: &'a [Point3<f64>],
    pub diameter: f64,
    pub symmetric: bool,
    pub syms: &'a [Pose],
}

impl ObjectScorer<'_> {
    pub fn errors(&self, est: &Pose, gt: &Pose, k: &Intrinsics) -> PoseErrors {
        let (re, te) = super::pose_error::re_te(est, gt);
        PoseErrors {
            add: if self.symmetric {
                adi(est, gt, self.points)
            } else {
                add(est, gt, self.points)
            },
            proj_px: proj(est, gt, self.points, k),
            mssd: mssd(est, gt, self.points, self.syms),
            mspd: mspd(est, gt, self.points, self.syms, k),
            re_deg: re,
            te_mm: te,
        }
    }
}

/// Correctness flags of one estimate.
#[derive(Debug, Clone, Copy, Serialize, Default)]
pub struct Correct {
    pub add: bool,
    pub proj5: bool,
    pub proj10: bool,
    /// Average recall over the BOP thresholds (0–1).
    pub ar_mssd: f64,
    pub ar_mspd: f64,
}

pub fn correctness(e: &PoseErrors, diameter: f64, image_width: u32) -> Correct {
    let r = |v: f64, base: f64| {
        (1..=BOP_STEPS)
            .filter(|&i| v < base * i as f64 / BOP_STEPS as f64)
            .count() as f64
            / BOP_STEPS as f64
    };
    Correct {
        add: e.add < ADD_FRACTION * diameter,
        proj5: e.proj_px < PROJ_THRESHOLDS_PX[0],
        proj10: e.proj_px < PROJ_THRESHOLDS_PX[1],
        ar_mssd: r(e.mssd, 0.5 * diameter),
        ar_mspd: r(e.mspd, 50.0 * image_width as f64 / 640.0),
    }
}

/// Accumulated accuracies (shares of instances, 0–1).
#[derive(Debug, Clone, Serialize, Default)]
pub struct Accuracy {
    pub instances: usize,
    pub add: f64,
    pub proj5: f64,
    pub proj10: f64,
    pub ar_mssd: f64,
    pub ar_mspd: f64,
    pub coord_inlier_rate: Option<f64>,
}

impl Accuracy {
    /// Mean over instances; a failed estimate counts as incorrect.
    pub fn of(items: &[Option<Correct>]) -> Self {
        let n = items.len();
        if n == 0 {
            return Self::default();
        }
        let mean = |f: &dyn Fn(&Correct) -> f64| {
            items
                .iter()
                .map(|c| c.as_ref().map(f).unwrap_or(0.0))
                .sum::<f64>()
                / n as f64
        };
        Self {
            instances: n,
            add: mean(&|c| c.add as u8 as f64),
            proj5: mean(&|c| c.proj5 as u8 as f64),
            proj10: mean(&|c| c.proj10 as u8 as f64),
            ar_mssd: mean(&|c| c.ar_mssd),
            ar_mspd: mean(&|c| c.ar_mspd),
            coord_inlier_rate: None,
        }
    }
}

/// Index of the visib_fract bin.
pub fn visib_bin(v: f64) -> usize {
    (0..VISIB_BINS.len() - 1)
        .find(|&i| v >= VISIB_BINS[i] && v < VISIB_BINS[i + 1])
        .unwrap_or(VISIB_BINS.len() - 2)
}

/// How well a pose score separates correct poses from wrong ones (BOP-style: every returned
/// pose, ranked by its score, against the GT instances).
#[derive(Debug, Clone, Serialize)]
pub struct ScoreCurve {
    /// Average precision of correct poses (all-point interpolated) over the GT instances.
    pub ap: f64,
    pub gt_instances: usize,
    /// Poses returned (for detections of GT instances and for the other detections).
    pub poses: usize,
    pub correct: usize,
    /// At the threshold: poses kept, the share of them that are wrong, and the recall.
    pub threshold: f64,
    pub kept: usize,
    pub false_share_kept: f64,
    pub recall_kept: f64,
}

/// The [`ScoreCurve`] of poses `(score, correct)` against `gt_instances`, with the figures
/// at `threshold` (a pose is kept when its score ≥ the threshold). Ties in score are ranked
/// wrong-first, so that a constant score earns no precision.
pub fn score_curve(poses: &[(f64, bool)], gt_instances: usize, threshold: f64) -> ScoreCurve {
    let mut order: Vec<&(f64, bool)> = poses.iter().collect();
    order.sort_by(|a, b| b.0.total_cmp(&a.0).then(a.1.cmp(&b.1)));
    let n = gt_instances.max(1) as f64;
    let (mut tp, mut fp) = (0usize, 0usize);
    let mut pr: Vec<(f64, f64)> = Vec::with_capacity(order.len());
    for (_, c) in &order {
        if *c {
            tp += 1;
        } else {
            fp += 1;
        }
        pr.push((tp as f64 / n, tp as f64 / (tp + fp) as f64));
    }
    // All-point interpolation: precision made monotone from the right.
    let mut ap = 0.0;
    let mut best = 0.0f64;
    let mut interp = vec![0.0; pr.len()];
    for i in (0..pr.len()).rev() {
        best = best.max(pr[i].1);
        interp[i] = best;
    }
    let mut last_r = 0.0;
    for (i, &(r, _)) in pr.iter().enumerate() {
        ap += (r - last_r) * interp[i];
        last_r = r;
    }
    let kept: Vec<&(f64, bool)> = poses.iter().filter(|p| p.0 >= threshold).collect();
    let kept_ok = kept.iter().filter(|p| p.1).count();
    ScoreCurve {
        ap: if gt_instances == 0 { 0.0 } else { ap },
        gt_instances,
        poses: poses.len(),
        correct: poses.iter().filter(|p| p.1).count(),
        threshold,
        kept: kept.len(),
        false_share_kept: if kept.is_empty() {
            0.0
        } else {
            (kept.len() - kept_ok) as f64 / kept.len() as f64
        },
        recall_kept: kept_ok as f64 / n,
    }
}

#[cfg(test)]
mod score_tests {
    use super::*;

    #[test]
    fn a_score_that_ranks_correct_poses_first_earns_their_recall_as_ap() {
        // 4 GT instances, 3 correct poses scored above 2 wrong ones: AP = 3/4.
        let p = [
            (0.9, true),
            (0.8, true),
            (0.7, true),
            (0.2, false),
            (0.1, false),
        ];
        let c = score_curve(&p, 4, 0.5);
        assert!((c.ap - 0.75).abs() < 1e-12, "{c:?}");
        assert_eq!((c.kept, c.false_share_kept), (3, 0.0));
        assert!((c.recall_kept - 0.75).abs() < 1e-12);
        // The same poses with the wrong ones ranked first: precision 1/3, 2/4, 3/5 at the
        // correct ones, interpolated to 3/5 (the best at any higher recall).
        let q = [
            (0.1, true),
            (0.2, true),
            (0.3, true),
            (0.8, false),
            (0.9, false),
        ];
        let d = score_curve(&q, 4, 0.5);
        assert!((d.ap - 0.75 * 0.6).abs() < 1e-12, "{d:?}");
        assert_eq!((d.kept, d.false_share_kept), (2, 1.0));
        // A constant score is no better than the worst order.
        let flat = [(0.5, true), (0.5, false)];
        assert!((score_curve(&flat, 1, 0.5).ap - 0.5).abs() < 1e-12);
    }
}
