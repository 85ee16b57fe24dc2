//! Detections and their average precision (box or mask IoU): shared by stage 1's training
//! validation and the evaluation; [`Instance`], a detected instance at full resolution (what
//! stage 1 gives the later stages).

use serde::Serialize;

/// A detection is assigned to a GT instance of its object when their masks overlap at least
/// this much (mask IoU): how the evaluation scores stage 1's masks, and which detection's mask
/// a training crop of a dataset instance takes.
pub const MATCH_IOU: f64 = 0.5;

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

/// `[x0, y0, x1, y1]` (pixel edges) of the pixels set in a row-major mask `w` wide: its
/// tight box, as BOP's files give a mask's `bbox`; `None` for an empty mask.
pub fn mask_box(mask: &[bool], w: usize) -> Option<[f32; 4]> {
    let (mut x0, mut y0, mut x1, mut y1) = (usize::MAX, usize::MAX, 0, 0);
    for (i, _) in mask.iter().enumerate().filter(|(_, &b)| b) {
        let (x, y) = (i % w.max(1), i / w.max(1));
        x0 = x0.min(x);
        y0 = y0.min(y);
        x1 = x1.max(x);
        y1 = y1.max(y);
    }
    (x0 != usize::MAX).then_some([x0 as f32, y0 as f32, x1 as f32 + 1.0, y1 as f32 + 1.0])
}

/// The IoU of two row-major masks of one image (`width` pixels wide), counted within the union
/// of their boxes `[x0, y0, x1, y1]` (image pixels, clamped to the image): the masks' IoU when
/// every set pixel lies in its box, as a mask's tight box ([`mask_box`]) holds it.
pub fn mask_iou_within(a: &[bool], ba: &[f32; 4], b: &[bool], bb: &[f32; 4], width: usize) -> f64 {
    let height = a.len().min(b.len()) / width.max(1);
    let clamp = |v: f32, hi: usize| (v.max(0.0) as usize).min(hi);
    let (x0, x1) = (
        clamp(ba[0].min(bb[0]).floor(), width),
        clamp(ba[2].max(bb[2]).ceil(), width),
    );
    let (y0, y1) = (
        clamp(ba[1].min(bb[1]).floor(), height),
        clamp(ba[3].max(bb[3]).ceil(), height),
    );
    let (mut inter, mut union) = (0usize, 0usize);
    for y in y0..y1 {
        let row = y * width;
        for x in x0..x1 {
            let (p, q) = (a[row + x], b[row + x]);
            inter += (p && q) as usize;
            union += (p || q) as usize;
        }
    }
    if union == 0 {
        0.0
    } else {
        inter as f64 / union as f64
    }
}

/// One detected instance at full image resolution.
#[derive(Debug, Clone, Serialize)]
pub struct Instance {
    pub class: usize,
    pub score: f32,
    /// `[x0, y0, x1, y1]` in image pixels.
    pub bbox: [f32; 4],
    #[serde(skip)]
    pub mask: Vec<bool>,
    pub mask_pixels: usize,
    /// The centre-heatmap probability of every class at the detection's centre (the largest
    /// in the 3×3 cells around it): the detector's second guesses. Empty when unknown (e.g.
    /// a detections file).
    #[serde(skip_serializing_if = "Vec::is_empty")]
    pub class_scores: Vec<f32>,
    /// The mask head's `M × M` probabilities of every class in the box (class-major), to
    /// paste the mask of another class ([`Instance::mask_of`]); empty when unknown.
    #[serde(skip)]
    pub mask_probs: Vec<f32>,
}

impl Instance {
    /// A detection known only by its class, score, box and mask (e.g. from a file).
    pub fn from_mask(class: usize, score: f32, bbox: [f32; 4], mask: Vec<bool>) -> Self {
        let mask_pixels = mask.iter().filter(|&&b| b).count();
        Self {
            class,
            score,
            bbox,
            mask,
            mask_pixels,
            class_scores: Vec::new(),
            mask_probs: Vec::new(),
        }
    }

    /// The full-image mask (`w × h`) and its pixel count the mask head gives this box for
    /// `class`: its own mask for its class, and for another class the head's mask of that
    /// class when its probabilities are kept, else its own; `None` for a class the
    /// probabilities do not have.
    pub fn mask_of(&self, class: usize, w: u32, h: u32) -> Option<(Vec<bool>, usize)> {
        if class == self.class || self.mask_probs.is_empty() {
            return Some((self.mask.clone(), self.mask_pixels));
        }
        let n = self.class_scores.len();
        if n == 0 || class >= n || !self.mask_probs.len().is_multiple_of(n) {
            return None;
        }
        let mm = self.mask_probs.len() / n;
        let ms = (mm as f64).sqrt().round() as usize;
        if ms * ms != mm {
            return None;
        }
        Some(paste_mask(
            &self.mask_probs[class * mm..(class + 1) * mm],
            ms,
            self.bbox,
            w,
            h,
        ))
    }
}

/// The full-image (`full_w × full_h`) mask of the `ms × ms` probabilities `m` over the box
/// `bb` (image pixels): bilinear, bin centres at `(i + 0.5)·side/ms`, probability above 0.5;
/// with its pixel count.
pub fn paste_mask(
    m: &[f32],
    ms: usize,
    bb: [f32; 4],
    full_w: u32,
    full_h: u32,
) -> (Vec<bool>, usize) {
    let mut mask = vec![false; (full_w * full_h) as usize];
    let (bw, bh) = ((bb[2] - bb[0]).max(1e-3), (bb[3] - bb[1]).max(1e-3));
    let (x0, y0) = (bb[0].floor().max(0.0) as u32, bb[1].floor().max(0.0) as u32);
    let (x1, y1) = (
        (bb[2].ceil().max(0.0) as u32).min(full_w),
        (bb[3].ceil().max(0.0) as u32).min(full_h),
    );
    let mut count = 0;
    for y in y0..y1 {
        for x in x0..x1 {
            let u = ((x as f32 - bb[0]) / bw * ms as f32 - 0.5).clamp(0.0, (ms - 1) as f32);
            let v = ((y as f32 - bb[1]) / bh * ms as f32 - 0.5).clamp(0.0, (ms - 1) as f32);
            let (u0, v0) = (u.floor() as usize, v.floor() as usize);
            let (u1, v1) = ((u0 + 1).min(ms - 1), (v0 + 1).min(ms - 1));
            let (fu, fv) = (u - u0 as f32, v - v0 as f32);
            let p = (m[v0 * ms + u0] * (1.0 - fu) + m[v0 * ms + u1] * fu) * (1.0 - fv)
                + (m[v1 * ms + u0] * (1.0 - fu) + m[v1 * ms + u1] * fu) * fv;
            if p > 0.5 {
                mask[(y * full_w + x) as usize] = true;
                count += 1;
            }
        }
    }
    (mask, count)
}
