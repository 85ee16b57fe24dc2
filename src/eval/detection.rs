//! Stage 1's detection figures, shared by the segmentation trainer's validation and `ipose
//! eval`: box and mask AP@0.5 per class, the recall of well-visible instances and the
//! diagnostics of where it is lost (a box of any class, of the right class, recall by visible
//! size), every detection sorted into a kind, and which objects are taken for which. It uses
//! only `base`, so the trainer's validation and the evaluation runner
//! ([`crate::eval::runner::detection_ap`]) compute the same figures.

use image::RgbImage;
use serde::Serialize;

use crate::base::detection::{average_precision_by, Instance};
use crate::base::mask::Mask;

/// Class confusions listed in `metrics.md` (all are in `metrics.json`).
pub const MAX_CONFUSION_ROWS: usize = 10;

/// A held-out image at full resolution with its GT instances (class, mask).
#[derive(Debug, Clone)]
pub struct SegVal {
    pub rgb: RgbImage,
    /// Depth in mm (row-major, 0 = missing) for networks with depth input.
    pub depth: Option<Vec<f32>>,
    pub gts: Vec<(usize, Mask)>,
    /// Visible fraction of each GT instance (`scene_gt_info.json`; 1 when unknown).
    pub visib: Vec<f64>,
}

/// Instances at least this visible count for the recall figure.
pub const RECALL_MIN_VISIB: f64 = 0.5;

/// Box and mask AP@0.5 per class, and their means over classes present.
#[derive(Debug, Clone, Serialize)]
pub struct SegMetrics {
    pub box_ap50: Vec<Option<f64>>,
    pub mask_ap50: Vec<Option<f64>>,
    pub mean_box_ap50: f64,
    pub mean_mask_ap50: f64,
    /// GT instances at least [`RECALL_MIN_VISIB`] visible...
    pub instances_visible: usize,
    /// ...found: a detection of the right class with mask IoU ≥ 0.5,
    pub recall50_visible: f64,
    /// a detection of any class with box IoU ≥ 0.5 (where the rest is lost: localisation
    /// versus classification),
    pub box_recall_any_class: f64,
    /// and a detection of the right class with box IoU ≥ 0.5 (mask quality is the gap to
    /// `recall50_visible`).
    pub box_recall: f64,
    /// That box recall by the instance's visible size: `(lo, hi, instances, recall)` per bin
    /// of `√(area of the visible box)` in image pixels (bins [`SIZE_BINS`]).
    pub box_recall_by_size: Vec<(f64, f64, usize, f64)>,
    /// What the detections are (each counted once), which says where precision is lost.
    pub detections: DetectionKinds,
}

/// Bin edges (image pixels, `√` of the visible box area) of [`SegMetrics::box_recall_by_size`].
pub const SIZE_BINS: [f64; 5] = [0.0, 32.0, 64.0, 128.0, f64::INFINITY];
/// A false detection whose box overlaps a GT box at least this much (IoU) is mislocalised,
/// one with less overlap with every GT box is on the background.
pub const MISLOCALISED_IOU: f64 = 0.1;

/// Every detection sorted into one kind, by its box against the GT boxes of its image.
#[derive(Debug, Clone, Default, PartialEq, Serialize)]
pub struct DetectionKinds {
    /// Box IoU ≥ 0.5 with a GT instance of its class (second detections of one instance too).
    pub right: usize,
    /// Otherwise box IoU ≥ 0.5 with an instance of another class: class confusion.
    pub wrong_class: usize,
    /// Otherwise box IoU in [`MISLOCALISED_IOU`], 0.5) with some instance: a bad box.
    pub mislocalised: usize,
    /// Box IoU below [`MISLOCALISED_IOU`] with every instance: background or a distractor.
    pub background: usize,
    /// The wrong-class detections by (true class, detected class), most frequent first: which
    /// objects the detector takes for which. The true class is that of the instance the box
    /// overlaps most.
    pub confusions: Vec<Confusion>,
}

/// Wrong-class detections of one kind: `count` boxes of class `detected` on instances of class
/// `truth` (class indices of the detector).
#[derive(Debug, Clone, PartialEq, Eq, Serialize)]
pub struct Confusion {
    pub truth: usize,
    pub detected: usize,
    pub count: usize,
}

/// Scores detections against the validation images.
pub fn ap50(preds: &[Vec<Instance>], val: &[SegVal], classes: usize) -> SegMetrics {
    let (mut box_ap, mut mask_ap) = (Vec::new(), Vec::new());
    for c in 0..classes {
        let mut dets = Vec::new();
        let mut refs = Vec::new();
        for (im, p) in preds.iter().enumerate() {
            for d in p.iter().filter(|d| d.class == c) {
                dets.push((im, d.score as f64));
                refs.push(d);
            }
        }
        let gts: Vec<Vec<&Mask>> = val
            .iter()
            .map(|v| {
                v.gts
                    .iter()
                    .filter(|(k, _)| *k == c)
                    .map(|(_, m)| m)
                    .collect()
            })
            .collect();
        let counts: Vec<usize> = gts.iter().map(|g| g.len()).collect();
        if counts.iter().sum::<usize>() == 0 {
            box_ap.push(None);
            mask_ap.push(None);
            continue;
        }
        let b = average_precision_by(
            &dets,
            &counts,
            |di, gj| {
                let [x, y, w, h] = gts[dets[di].0][gj].bbox();
                crate::base::detection::box_iou(
                    &xywh(refs[di]),
                    &[x as f64, y as f64, w as f64, h as f64],
                )
            },
            0.5,
        );
        let m = average_precision_by(
            &dets,
            &counts,
            |di, gj| crate::base::mask::iou(&refs[di].mask, &gts[dets[di].0][gj].data),
            0.5,
        );
        box_ap.push(Some(b));
        mask_ap.push(Some(m));
    }
    let mean = |v: &[Option<f64>]| {
        let x: Vec<f64> = v.iter().flatten().cloned().collect();
        x.iter().sum::<f64>() / x.len().max(1) as f64
    };
    // Recall of the well-visible instances, and where it is lost; (instances, boxed) by size.
    let (mut n, mut found, mut loc, mut loc_cls) = (0usize, 0usize, 0usize, 0usize);
    let mut bins = vec![(0usize, 0usize); SIZE_BINS.len() - 1];
    for (p, v) in preds.iter().zip(val) {
        for (gi, (c, m)) in v.gts.iter().enumerate() {
            if v.visib.get(gi).copied().unwrap_or(1.0) < RECALL_MIN_VISIB {
                continue;
            }
            n += 1;
            let [x, y, w, h] = m.bbox();
            let gb = [x as f64, y as f64, w as f64, h as f64];
            let biou = |d: &Instance| crate::base::detection::box_iou(&xywh(d), &gb);
            loc += p.iter().any(|d| biou(d) >= 0.5) as usize;
            let boxed = p.iter().any(|d| d.class == *c && biou(d) >= 0.5) as usize;
            loc_cls += boxed;
            let side = (gb[2].max(0.0) * gb[3].max(0.0)).sqrt();
            let b = SIZE_BINS[1..].iter().position(|&hi| side < hi).unwrap_or(0);
            bins[b].0 += 1;
            bins[b].1 += boxed;
            found += p.iter().any(|d| {
                d.class == *c
                    && d.mask.len() == m.data.len()
                    && crate::base::mask::iou(&d.mask, &m.data) >= 0.5
            }) as usize;
        }
    }
    let frac = |a: usize| a as f64 / n.max(1) as f64;
    let by_size = bins
        .iter()
        .enumerate()
        .map(|(i, &(k, f))| {
            (
                SIZE_BINS[i],
                SIZE_BINS[i + 1],
                k,
                f as f64 / k.max(1) as f64,
            )
        })
        .collect();
    SegMetrics {
        mean_box_ap50: mean(&box_ap),
        mean_mask_ap50: mean(&mask_ap),
        box_ap50: box_ap,
        mask_ap50: mask_ap,
        instances_visible: n,
        recall50_visible: frac(found),
        box_recall_any_class: frac(loc),
        box_recall: frac(loc_cls),
        box_recall_by_size: by_size,
        detections: detection_kinds(preds, val),
    }
}

/// `[x, y, w, h]` of a detection's `[x0, y0, x1, y1]` box.
fn xywh(d: &Instance) -> [f64; 4] {
    [
        d.bbox[0] as f64,
        d.bbox[1] as f64,
        (d.bbox[2] - d.bbox[0]) as f64,
        (d.bbox[3] - d.bbox[1]) as f64,
    ]
}

/// Every detection sorted into one kind by its box against the GT boxes of its image.
fn detection_kinds(preds: &[Vec<Instance>], val: &[SegVal]) -> DetectionKinds {
    let mut kinds = DetectionKinds::default();
    let mut pairs: std::collections::BTreeMap<(usize, usize), usize> = Default::default();
    for (p, v) in preds.iter().zip(val) {
        let gt_boxes: Vec<(usize, [f64; 4])> = v
            .gts
            .iter()
            .map(|(c, m)| {
                let [x, y, w, h] = m.bbox();
                (*c, [x as f64, y as f64, w as f64, h as f64])
            })
            .collect();
        for d in p {
            let db = xywh(d);
            let (mut same, mut other, mut other_class) = (0f64, 0f64, 0usize);
            for (c, gb) in &gt_boxes {
                let iou = crate::base::detection::box_iou(&db, gb);
                if *c == d.class {
                    same = same.max(iou);
                } else if iou > other {
                    other = iou;
                    other_class = *c;
                }
            }
            if same >= 0.5 {
                kinds.right += 1;
            } else if other >= 0.5 {
                kinds.wrong_class += 1;
                *pairs.entry((other_class, d.class)).or_default() += 1;
            } else if same.max(other) >= MISLOCALISED_IOU {
                kinds.mislocalised += 1;
            } else {
                kinds.background += 1;
            }
        }
    }
    kinds.confusions = pairs
        .into_iter()
        .map(|((truth, detected), count)| Confusion {
            truth,
            detected,
            count,
        })
        .collect();
    // Most frequent first; ties in class order (the sort is stable).
    kinds.confusions.sort_by_key(|c| std::cmp::Reverse(c.count));
    kinds
}

/// Stage 1's detection figures as markdown: AP, recall and where it is lost, recall by size,
/// what the detections are, and which objects are taken for which (`names`: the detector's
/// class names, in class order).
pub fn detection_markdown(m: &SegMetrics, names: &[String]) -> String {
    let pc = |v: f64| 100.0 * v;
    let mut md = format!(
        "\n## detection (stage 1)\n\nbox mAP@0.5 {:.1}%, mask mAP@0.5 {:.1}%; of {} instances ≥ {:.0}% visible: {:.1}% found (mask IoU ≥ 0.5), {:.1}% with a box of the right class, {:.1}% of any class\n\n| visible box side (px) | instances | box recall |\n|---|---|---|\n",
        pc(m.mean_box_ap50),
        pc(m.mean_mask_ap50),
        m.instances_visible,
        pc(RECALL_MIN_VISIB),
        pc(m.recall50_visible),
        pc(m.box_recall),
        pc(m.box_recall_any_class),
    );
    for (lo, hi, n, r) in &m.box_recall_by_size {
        let hi = if hi.is_finite() {
            format!("{hi:.0}")
        } else {
            "∞".into()
        };
        md.push_str(&format!("| {lo:.0}–{hi} | {n} | {:.1}% |\n", pc(*r)));
    }
    let k = &m.detections;
    md.push_str(&format!(
        "\n| detections | right | wrong class | mislocalised | background |\n|---|---|---|---|---|\n| {} | {} | {} | {} | {} |\n",
        k.right + k.wrong_class + k.mislocalised + k.background,
        k.right,
        k.wrong_class,
        k.mislocalised,
        k.background
    ));
    if !k.confusions.is_empty() {
        let name = |c: usize| {
            names
                .get(c)
                .cloned()
                .unwrap_or_else(|| format!("class {c}"))
        };
        md.push_str(
            "\n| wrong-class detections: instance of | detected as | detections |\n|---|---|---|\n",
        );
        for c in k.confusions.iter().take(MAX_CONFUSION_ROWS) {
            md.push_str(&format!(
                "| {} | {} | {} |\n",
                name(c.truth),
                name(c.detected),
                c.count
            ));
        }
        if k.confusions.len() > MAX_CONFUSION_ROWS {
            md.push_str(&format!(
                "\n({} rarer pairs in `metrics.json`)\n",
                k.confusions.len() - MAX_CONFUSION_ROWS
            ));
        }
    }
    md
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::base::mask::Mask;

    /// A 200×100 mask with the box `[x0, x1) × [y0, y1)` set.
    fn rect(x0: u32, y0: u32, x1: u32, y1: u32) -> Mask {
        Mask {
            width: 200,
            height: 100,
            data: (0..200 * 100)
                .map(|i| (x0..x1).contains(&(i % 200)) && (y0..y1).contains(&(i / 200)))
                .collect(),
        }
    }

    fn det(class: usize, score: f32, m: &Mask) -> Instance {
        let [x, y, w, h] = m.bbox();
        Instance::from_mask(
            class,
            score,
            [x as f32, y as f32, (x + w) as f32, (y + h) as f32],
            m.data.clone(),
        )
    }

    #[test]
    fn detections_are_sorted_into_kinds_and_recall_into_sizes() {
        // Class 0: a 20×20 instance (bin 0–32) and a 80×80 one (bin 64–128); class 1: a
        // 40×40 instance (bin 32–64) and a 30% visible one that is not a recall target.
        let small = rect(10, 10, 30, 30);
        let large = rect(100, 10, 180, 90);
        let mid = rect(40, 50, 80, 90);
        let hidden = rect(185, 0, 200, 15);
        let val = vec![SegVal {
            rgb: RgbImage::new(0, 0),
            depth: None,
            gts: vec![
                (0, small.clone()),
                (0, large.clone()),
                (1, mid.clone()),
                (1, hidden),
            ],
            visib: vec![1.0, 0.9, 0.6, 0.3],
        }];
        let preds = vec![vec![
            det(0, 0.9, &small),                // right
            det(0, 0.8, &small),                // right (a second detection of it)
            det(0, 0.7, &mid),                  // wrong class on the class-1 instance
            det(1, 0.6, &rect(40, 50, 60, 70)), // mislocalised: IoU 0.25 with `mid`
            det(1, 0.5, &rect(0, 60, 30, 95)),  // background
        ]];
        let m = ap50(&preds, &val, 2);
        assert_eq!(
            m.detections,
            DetectionKinds {
                right: 2,
                wrong_class: 1,
                mislocalised: 1,
                background: 1,
                confusions: vec![Confusion {
                    truth: 1,
                    detected: 0,
                    count: 1
                }],
            }
        );
        assert_eq!(m.instances_visible, 3);
        let by: Vec<(usize, f64)> = m.box_recall_by_size.iter().map(|b| (b.2, b.3)).collect();
        assert_eq!(by, vec![(1, 1.0), (1, 0.0), (1, 0.0), (0, 0.0)]);
        assert_eq!(m.box_recall_by_size[1].0, 32.0);
        assert!((m.box_recall - 1.0 / 3.0).abs() < 1e-9);
        assert!((m.box_recall_any_class - 2.0 / 3.0).abs() < 1e-9);
    }
}
