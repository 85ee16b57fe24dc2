//! Detections from the network's outputs: heatmap peaks, per-class NMS, the RoI
//! classifier's re-labelling, masks pasted at full resolution.

use candle_core::Result;

pub use crate::base::detection::{paste_mask, Instance};

use super::net::{SegNet, SegOutputs, STRIDE};
use crate::nets::common::roi::{nms, RoiBox};

/// The probability of every class of `heat` (`[c, hf, wf]`, probabilities) at the centre
/// of `bbox` (feature cells): the largest in the 3×3 cells around the centre's cell.
pub fn class_scores_at(heat: &[f32], c: usize, hf: usize, wf: usize, bbox: RoiBox) -> Vec<f32> {
    let cx = ((bbox[0] + bbox[2]) / 2.0)
        .floor()
        .clamp(0.0, (wf - 1) as f32) as usize;
    let cy = ((bbox[1] + bbox[3]) / 2.0)
        .floor()
        .clamp(0.0, (hf - 1) as f32) as usize;
    (0..c)
        .map(|cl| {
            let mut best = 0f32;
            for y in cy.saturating_sub(1)..=(cy + 1).min(hf - 1) {
                for x in cx.saturating_sub(1)..=(cx + 1).min(wf - 1) {
                    best = best.max(heat[cl * hf * wf + y * wf + x]);
                }
            }
            best
        })
        .collect()
}

/// How heatmap peaks become detections.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct DetectParams {
    /// Smallest centre-heatmap probability of a peak.
    pub score_threshold: f32,
    /// Per-class NMS overlap.
    pub nms_iou: f32,
    pub max_detections: usize,
    /// Re-label and re-score with the RoI classifier (when the network has one).
    pub roi_rescore: bool,
}

impl DetectParams {
    /// Per-class NMS, then at most `max_detections`: indices of the kept detections, best
    /// first.
    pub fn select(&self, boxes: &[RoiBox], scores: &[f32], classes: &[usize]) -> Vec<usize> {
        let mut keep = nms(boxes, scores, classes, self.nms_iou);
        keep.truncate(self.max_detections);
        keep
    }
}

/// A class the RoI classifier gives a box at least this probability becomes a detection of
/// that box (so a box keeps a second guess when the classifier is unsure).
pub const ROI_MIN_CLASS_PROB: f32 = 0.1;

/// A centre-heatmap peak, decoded to a box in feature cells.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Peak {
    pub class: usize,
    pub score: f32,
    /// `[x0, y0, x1, y1]` in feature cells.
    pub bbox: RoiBox,
}

/// Local maxima (3×3) of each class plane of `heat` (probabilities, `[c, hf, wf]`) at or
/// above `threshold`, with their boxes from `size` (log w, h) and `off` (sub-cell offset).
pub fn peaks(
    heat: &[f32],
    size: &[f32],
    off: &[f32],
    c: usize,
    hf: usize,
    wf: usize,
    threshold: f32,
) -> Vec<Peak> {
    let cells = hf * wf;
    let mut res = Vec::new();
    for cl in 0..c {
        let plane = &heat[cl * cells..(cl + 1) * cells];
        for y in 0..hf {
            for x in 0..wf {
                let v = plane[y * wf + x];
                if v < threshold {
                    continue;
                }
                let mut peak = true;
                for dy in -1i64..=1 {
                    for dx in -1i64..=1 {
                        let (xx, yy) = (x as i64 + dx, y as i64 + dy);
                        if (dx != 0 || dy != 0)
                            && xx >= 0
                            && yy >= 0
                            && (xx as usize) < wf
                            && (yy as usize) < hf
                            && plane[yy as usize * wf + xx as usize] > v
                        {
                            peak = false;
                        }
                    }
                }
                if !peak {
                    continue;
                }
                let i = y * wf + x;
                let (cx, cy) = (x as f32 + off[i], y as f32 + off[cells + i]);
                let (w, h) = (
                    size[i].clamp(-3.0, 5.0).exp(),
                    size[cells + i].clamp(-3.0, 5.0).exp(),
                );
                res.push(Peak {
                    class: cl,
                    score: v,
                    bbox: [cx - w / 2.0, cy - h / 2.0, cx + w / 2.0, cy + h / 2.0],
                });
            }
        }
    }
    res
}

/// The heatmap peaks of image `n` of a batch at or above `threshold` (no gradient).
pub fn image_peaks(out: &SegOutputs, n: usize, threshold: f32) -> Result<Vec<Peak>> {
    Ok(image_peaks_heat(out, n, threshold)?.0)
}

/// [`image_peaks`] with the heatmap probabilities (`[c, hf, wf]`) they were found in.
fn image_peaks_heat(out: &SegOutputs, n: usize, threshold: f32) -> Result<(Vec<Peak>, Vec<f32>)> {
    let (_, c, hf, wf) = out.heat.dims4()?;
    let heat = candle_nn::ops::sigmoid(&out.heat.get(n)?.detach())?
        .flatten_all()?
        .to_vec1::<f32>()?;
    let size = out.size.get(n)?.flatten_all()?.to_vec1::<f32>()?;
    let off = out.offset.get(n)?.flatten_all()?.to_vec1::<f32>()?;
    let p = peaks(&heat, &size, &off, c, hf, wf, threshold);
    Ok((p, heat))
}

/// Decodes detections for image `n` of a batch; masks pasted at `full_w × full_h`.
pub fn detect(
    net: &SegNet,
    out: &SegOutputs,
    n: usize,
    full_w: u32,
    full_h: u32,
    p: &DetectParams,
) -> Result<Vec<Instance>> {
    detect_flipped(net, out, None, n, full_w, full_h, p)
}

/// [`detect`] with test-time flipping when `mirrored` (the dense outputs of the same image
/// mirrored left-right) is given: peaks of the mean heatmap, box sizes and centre offsets
/// ([`SegOutputs::with_mirror`]), masks from the mean of both views' mask logits
/// ([`SegNet::masks_mirrored`]).
pub fn detect_flipped(
    net: &SegNet,
    out: &SegOutputs,
    mirrored: Option<&SegOutputs>,
    n: usize,
    full_w: u32,
    full_h: u32,
    p: &DetectParams,
) -> Result<Vec<Instance>> {
    let merged = mirrored.map(|m| out.with_mirror(m)).transpose()?;
    let out = merged.as_ref().unwrap_or(out);
    let (_, c, hf, wf) = out.heat.dims4()?;
    let (found, heat) = image_peaks_heat(out, n, p.score_threshold)?;
    let mut boxes: Vec<RoiBox> = found.iter().map(|q| q.bbox).collect();
    let mut scores: Vec<f32> = found.iter().map(|q| q.score).collect();
    let mut classes: Vec<usize> = found.iter().map(|q| q.class).collect();
    let mut keep = p.select(&boxes, &scores, &classes);
    if keep.is_empty() {
        return Ok(Vec::new());
    }
    if p.roi_rescore && net.cfg.roi_classifier {
        // Every class the RoI classifier finds likely becomes a detection of the box, scored
        // by the geometric mean of the peak's and the classifier's probabilities; then NMS
        // again, since peaks of several class planes on one object now share a class.
        let kb: Vec<(usize, RoiBox)> = keep.iter().map(|&i| (n, boxes[i])).collect();
        let probs = candle_nn::ops::softmax(&net.roi_class_logits(&out.features, &kb)?, 1)?
            .to_vec2::<f32>()?;
        let (mut nb, mut ns, mut nc) = (Vec::new(), Vec::new(), Vec::new());
        for (r, &i) in keep.iter().enumerate() {
            for (cl, &pc) in probs[r][..c].iter().enumerate() {
                if pc >= ROI_MIN_CLASS_PROB {
                    nb.push(boxes[i]);
                    ns.push((scores[i] * pc).sqrt());
                    nc.push(cl);
                }
            }
        }
        (boxes, scores, classes) = (nb, ns, nc);
        keep = p.select(&boxes, &scores, &classes);
        if keep.is_empty() {
            return Ok(Vec::new());
        }
    }
    let kb: Vec<RoiBox> = keep.iter().map(|&i| boxes[i]).collect();
    let mut logits = net.masks(out, n, &kb)?;
    if let Some(m) = mirrored {
        logits = ((logits + net.masks_mirrored(m, n, &kb)?)? * 0.5)?;
    }
    let ms = net.cfg.mask_size;
    let probs = candle_nn::ops::sigmoid(&logits)?
        .flatten_all()?
        .to_vec1::<f32>()?;
    // The input size is the feature size times the stride (any multiple of the deep stride
    // works: the network is fully convolutional).
    let sx = full_w as f32 / (wf * STRIDE) as f32;
    let sy = full_h as f32 / (hf * STRIDE) as f32;
    let mut res = Vec::new();
    for (r, &i) in keep.iter().enumerate() {
        let fb = boxes[i];
        // Feature cells → input pixels → image pixels.
        let bb = [
            fb[0] * STRIDE as f32 * sx,
            fb[1] * STRIDE as f32 * sy,
            fb[2] * STRIDE as f32 * sx,
            fb[3] * STRIDE as f32 * sy,
        ];
        let m = &probs[(r * c + classes[i]) * ms * ms..(r * c + classes[i] + 1) * ms * ms];
        let (mask, count) = paste_mask(m, ms, bb, full_w, full_h);
        res.push(Instance {
            class: classes[i],
            score: scores[i],
            bbox: bb,
            mask,
            mask_pixels: count,
            class_scores: class_scores_at(&heat, c, hf, wf, fb),
            mask_probs: probs[r * c * ms * ms..(r + 1) * c * ms * ms].to_vec(),
        });
    }
    Ok(res)
}
