//! Detections and their average precision (box or mask IoU): shared by stage 1's training
//! validation and the evaluation.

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
