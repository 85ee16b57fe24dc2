//! Scoring of pose estimates (bop_toolkit's definitions) and detections.

use serde::Serialize;

use super::pose_error::{add, adi, mspd, mssd, proj};
use crate::geometry::camera::Intrinsics;
use crate::geometry::pose::Pose;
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

/// A detection of one class in one image, matched against ground-truth boxes by IoU.
#[derive(Debug, Clone)]
pub struct Detection {
    pub image: usize,
    pub score: f64,
    /// [x, y, w, h]
    pub bbox: [f64; 4],
}

pub fn box_iou(a: &[f64; 4], b: &[f64; 4]) -> f64 {
    let ix = (a[0] + a[2]).min(b[0] + b[2]) - a[0].max(b[0]);
    let iy = (a[1] + a[3]).min(b[1] + b[3]) - a[1].max(b[1]);
    if ix <= 0.0 || iy <= 0.0 {
        return 0.0;
    }
    let i = ix * iy;
    i / (a[2] * a[3] + b[2] * b[3] - i)
}

/// Average precision (all-point interpolated, PASCAL VOC 2010+) of one class at an IoU
/// threshold. `gts[image]` are that image's GT boxes of the class.
pub fn average_precision(dets: &[Detection], gts: &[Vec<[f64; 4]>], iou_thr: f64) -> f64 {
    let scored: Vec<(usize, f64)> = dets.iter().map(|d| (d.image, d.score)).collect();
    let counts: Vec<usize> = gts.iter().map(|g| g.len()).collect();
    average_precision_by(
        &scored,
        &counts,
        |di, gj| box_iou(&dets[di].bbox, &gts[dets[di].image][gj]),
        iou_thr,
    )
}

/// AP with any overlap measure (box or mask IoU): `dets[i] = (image, score)`, `gt_counts[image]`
/// GT instances per image, `iou(det index, gt index within the det's image)`.
pub fn average_precision_by(
    dets: &[(usize, f64)],
    gt_counts: &[usize],
    iou: impl Fn(usize, usize) -> f64,
    iou_thr: f64,
) -> f64 {
    let n_gt: usize = gt_counts.iter().sum();
    if n_gt == 0 {
        return if dets.is_empty() { 1.0 } else { 0.0 };
    }
    let mut order: Vec<usize> = (0..dets.len()).collect();
    order.sort_by(|&a, &b| {
        dets[b]
            .1
            .partial_cmp(&dets[a].1)
            .unwrap_or(std::cmp::Ordering::Equal)
            .then(a.cmp(&b))
    });
    let mut used: Vec<Vec<bool>> = gt_counts.iter().map(|&n| vec![false; n]).collect();
    let (mut tp, mut fp) = (0usize, 0usize);
    let mut prec = Vec::with_capacity(dets.len());
    let mut rec = Vec::with_capacity(dets.len());
    for &i in &order {
        let img = dets[i].0;
        let n = gt_counts.get(img).copied().unwrap_or(0);
        let best = (0..n)
            .map(|j| (j, iou(i, j)))
            .max_by(|a, b| a.1.partial_cmp(&b.1).unwrap_or(std::cmp::Ordering::Equal));
        match best {
            Some((j, v)) if v >= iou_thr && !used[img][j] => {
                used[img][j] = true;
                tp += 1;
            }
            _ => fp += 1,
        }
        prec.push(tp as f64 / (tp + fp) as f64);
        rec.push(tp as f64 / n_gt as f64);
    }
    for i in (0..prec.len().saturating_sub(1)).rev() {
        prec[i] = prec[i].max(prec[i + 1]);
    }
    let mut ap = 0.0;
    let mut prev_r = 0.0;
    for (p, r) in prec.iter().zip(&rec) {
        ap += (r - prev_r) * p;
        prev_r = *r;
    }
    ap
}
