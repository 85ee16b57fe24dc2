//! The segmentation network's training targets and losses: focal centre heatmap, box L1,
//! mask binary cross-entropy and the RoI classifier's.

use candle_core::{DType, Device, Result, Tensor};
use rand::rngs::StdRng;
use rand::Rng;

use super::decode::{image_peaks, Peak};
use super::net::{SegNet, SegOutputs, StyleMix, STRIDE};
use crate::nets::common::roi::RoiBox;

/// A training image at network resolution with its instances.
#[derive(Debug, Clone)]
pub struct SegSample {
    /// `[C, H, W]` normalised (`C` = [`SegNetConfig::in_channels`]: RGB, then the depth
    /// planes).
    pub input: Vec<f32>,
    pub targets: Vec<SegTarget>,
}

/// A ground-truth instance at network input resolution.
#[derive(Debug, Clone)]
pub struct SegTarget {
    pub class: usize,
    /// `[x0, y0, x1, y1]` in input pixels.
    pub bbox: [f32; 4],
    /// Mask at input resolution (row-major, `input_width × input_height`).
    pub mask: Vec<bool>,
}

/// Numerically stable binary cross-entropy with logits: relu(x) − x·t + log(1 + e^−|x|).
pub fn bce_with_logits(x: &Tensor, t: &Tensor) -> Result<Tensor> {
    let e = x.abs()?.neg()?.exp()?;
    (x.relu()? - (x * t)?)? + (e + 1.0)?.log()?
}

/// The loss terms of one batch (scalars).
pub struct LossTerms {
    /// Centre heatmap focal loss.
    pub heat: Tensor,
    /// Box size and offset L1.
    pub reg: Tensor,
    /// Mask binary cross-entropy.
    pub mask: Tensor,
    /// RoI classifier cross-entropy (0 without one).
    pub cls: Tensor,
}

/// RoIs per image the RoI classifier trains on, besides one jittered box per instance: the
/// strongest heatmap peaks (the detections it will re-label, hard negatives included)...
pub const CLS_PEAK_ROIS: usize = 8;
/// ... and boxes at random (background, mostly).
pub const CLS_RANDOM_ROIS: usize = 2;
/// A RoI is labelled with the class of the instance it overlaps at least this much (IoU)...
pub const CLS_POS_IOU: f32 = 0.5;
/// ... background below this, and left out between the two.
pub const CLS_NEG_IOU: f32 = 0.4;
/// Jitter of the instance boxes: centre shift as a share of the side, and log-scale.
const CLS_JITTER_SHIFT: f32 = 0.12;
const CLS_JITTER_LOG_SCALE: f32 = 0.2;

/// The RoIs the classifier trains on for one image (feature coordinates) and their labels
/// (`classes` = background): jittered instance boxes, the strongest peaks of the current
/// heatmap, random boxes.
fn classifier_rois(
    gts: &[(RoiBox, usize)],
    peaks_of_image: &[Peak],
    classes: usize,
    hf: usize,
    wf: usize,
    rng: &mut StdRng,
) -> (Vec<RoiBox>, Vec<usize>) {
    let mut cand: Vec<RoiBox> = Vec::new();
    for (b, _) in gts {
        let (w, h) = (b[2] - b[0], b[3] - b[1]);
        let (cx, cy) = (
            (b[0] + b[2]) / 2.0 + rng.random_range(-CLS_JITTER_SHIFT..CLS_JITTER_SHIFT) * w,
            (b[1] + b[3]) / 2.0 + rng.random_range(-CLS_JITTER_SHIFT..CLS_JITTER_SHIFT) * h,
        );
        let sw = rng
            .random_range(-CLS_JITTER_LOG_SCALE..CLS_JITTER_LOG_SCALE)
            .exp();
        let sh = rng
            .random_range(-CLS_JITTER_LOG_SCALE..CLS_JITTER_LOG_SCALE)
            .exp();
        cand.push([
            cx - w * sw / 2.0,
            cy - h * sh / 2.0,
            cx + w * sw / 2.0,
            cy + h * sh / 2.0,
        ]);
    }
    let mut order: Vec<&Peak> = peaks_of_image.iter().collect();
    order.sort_by(|a, b| {
        b.score
            .partial_cmp(&a.score)
            .unwrap_or(std::cmp::Ordering::Equal)
    });
    cand.extend(order.iter().take(CLS_PEAK_ROIS).map(|q| q.bbox));
    let side = (wf.min(hf) as f32).max(2.0);
    for _ in 0..CLS_RANDOM_ROIS {
        let w = rng.random_range(1.0f32.ln()..(side / 2.0).ln()).exp();
        let h = (w * rng.random_range(0.5f32..2.0)).min(hf as f32);
        let x0 = rng.random_range(0.0..(wf as f32 - w).max(0.01));
        let y0 = rng.random_range(0.0..(hf as f32 - h).max(0.01));
        cand.push([x0, y0, x0 + w, y0 + h]);
    }
    let mut boxes = Vec::new();
    let mut labels = Vec::new();
    for b in cand {
        let best = gts
            .iter()
            .map(|(g, cl)| (crate::nets::common::roi::iou_xyxy(&b, g), *cl))
            .fold((0.0f32, classes), |a, v| if v.0 > a.0 { v } else { a });
        let label = if best.0 >= CLS_POS_IOU {
            best.1
        } else if best.0 < CLS_NEG_IOU {
            classes
        } else {
            continue;
        };
        boxes.push(b);
        labels.push(label);
    }
    (boxes, labels)
}

/// Losses of one batch.
pub fn losses(
    net: &SegNet,
    x: &Tensor,
    targets: &[Vec<SegTarget>],
    mix: Option<&StyleMix>,
    rng: &mut StdRng,
) -> Result<LossTerms> {
    let out = net.dense_mixed(x, mix)?;
    let (n, c, hf, wf) = out.heat.dims4()?;
    let cells = hf * wf;
    // Heatmap targets: Gaussians at centres; positives at the centre cell.
    let mut heat_t = vec![0f32; n * c * cells];
    let mut centre_idx = Vec::new(); // (flat index into [N, cells], image)
    let mut size_t = Vec::new();
    let mut off_t = Vec::new();
    for (bi, ts) in targets.iter().enumerate() {
        for t in ts {
            let (x0, y0, x1, y1) = (
                t.bbox[0] / STRIDE as f32,
                t.bbox[1] / STRIDE as f32,
                t.bbox[2] / STRIDE as f32,
                t.bbox[3] / STRIDE as f32,
            );
            let (cx, cy) = ((x0 + x1) / 2.0, (y0 + y1) / 2.0);
            let (ix, iy) = (
                (cx.floor() as usize).min(wf - 1),
                (cy.floor() as usize).min(hf - 1),
            );
            let sigma = ((x1 - x0).min(y1 - y0) / 6.0).max(0.7);
            let plane = &mut heat_t[(bi * c + t.class) * cells..(bi * c + t.class + 1) * cells];
            for yy in 0..hf {
                for xx in 0..wf {
                    let d2 = ((xx as f32 - ix as f32).powi(2) + (yy as f32 - iy as f32).powi(2))
                        / (2.0 * sigma * sigma);
                    let v = (-d2).exp();
                    let cell = &mut plane[yy * wf + xx];
                    *cell = cell.max(v);
                }
            }
            plane[iy * wf + ix] = 1.0;
            centre_idx.push((bi * cells + iy * wf + ix) as u32);
            size_t.push([(x1 - x0).max(0.1).ln(), (y1 - y0).max(0.1).ln()]);
            off_t.push([cx - ix as f32, cy - iy as f32]);
        }
    }
    let dev = &Device::Cpu;
    let y = Tensor::from_vec(heat_t, (n, c, hf, wf), dev)?;
    let pos = y.ge(0.999)?.to_dtype(DType::F32)?;
    let neg = (1.0 - &pos)?;
    let p = candle_nn::ops::sigmoid(&out.heat)?.clamp(1e-4, 1.0 - 1e-4)?;
    let pos_l = ((1.0 - &p)?.sqr()? * p.log()? * &pos)?;
    let neg_w = (1.0 - &y)?.powf(4.0)?;
    let neg_l = (p.sqr()? * (1.0 - &p)?.log()? * neg_w * neg)?;
    let npos = centre_idx.len().max(1) as f64;
    let focal = ((pos_l + neg_l)?.sum_all()? * (-1.0 / npos))?;
    // Size and offset at the centre cells.
    let reg = if centre_idx.is_empty() {
        Tensor::zeros((), DType::F32, dev)?
    } else {
        let k = centre_idx.len();
        let ids = Tensor::from_vec(centre_idx.clone(), k, dev)?;
        let gather = |t: &Tensor| -> Result<Tensor> {
            t.permute((1, 0, 2, 3))?
                .reshape((2, n * cells))?
                .index_select(&ids, 1)
        };
        let st = Tensor::from_vec(
            size_t.iter().flat_map(|v| *v).collect::<Vec<f32>>(),
            (k, 2),
            dev,
        )?
        .t()?;
        let ot = Tensor::from_vec(
            off_t.iter().flat_map(|v| *v).collect::<Vec<f32>>(),
            (k, 2),
            dev,
        )?
        .t()?;
        let ls = (gather(&out.size)? - st)?.abs()?.mean_all()?;
        let lo = (gather(&out.offset)? - ot)?.abs()?.mean_all()?;
        (ls + lo)?
    };
    // Masks on jittered GT boxes.
    let ms = net.cfg.mask_size;
    let (iw, ih) = (net.cfg.input_width, net.cfg.input_height);
    // All images' RoIs go through the mask head at once; the loss is the mean over images of
    // per-image means.
    let mut rois: Vec<(usize, RoiBox)> = Vec::new();
    let mut mt = Vec::new();
    let mut sel = Vec::new();
    for (bi, ts) in targets.iter().enumerate() {
        for t in ts {
            let (w, h) = (t.bbox[2] - t.bbox[0], t.bbox[3] - t.bbox[1]);
            let j = |r: &mut StdRng, s: f32| r.random_range(-0.08f32..0.08) * s;
            let b = [
                t.bbox[0] + j(rng, w),
                t.bbox[1] + j(rng, h),
                t.bbox[2] + j(rng, w),
                t.bbox[3] + j(rng, h),
            ];
            sel.push((rois.len() * c + t.class) as u32);
            rois.push((bi, b.map(|v| v / STRIDE as f32)));
            for yy in 0..ms {
                for xx in 0..ms {
                    let px = (b[0] + (xx as f32 + 0.5) * (b[2] - b[0]) / ms as f32).round();
                    let py = (b[1] + (yy as f32 + 0.5) * (b[3] - b[1]) / ms as f32).round();
                    let inside = px >= 0.0 && py >= 0.0 && (px as usize) < iw && (py as usize) < ih;
                    mt.push(if inside && t.mask[py as usize * iw + px as usize] {
                        1f32
                    } else {
                        0.0
                    });
                }
            }
        }
    }
    let mask = if rois.is_empty() {
        Tensor::zeros((), DType::F32, dev)?
    } else {
        let r = rois.len();
        let logits = net.masks_of(&out, &rois)?.reshape((r * c, ms * ms))?;
        let picked = logits.index_select(&Tensor::from_vec(sel, r, dev)?, 0)?;
        let tgt = Tensor::from_vec(mt, (r, ms * ms), dev)?;
        let bce = bce_with_logits(&picked, &tgt)?;
        let mut per_image = Vec::new();
        let mut start = 0;
        for ts in targets.iter().filter(|ts| !ts.is_empty()) {
            per_image.push(bce.narrow(0, start, ts.len())?.mean_all()?);
            start += ts.len();
        }
        Tensor::stack(&per_image, 0)?.mean_all()?
    };
    let cls = if net.cfg.roi_classifier {
        classifier_loss(net, &out, targets, rng)?
    } else {
        Tensor::zeros((), DType::F32, dev)?
    };
    Ok(LossTerms {
        heat: focal,
        reg,
        mask,
        cls,
    })
}

/// Cross-entropy of the RoI classifier over [`classifier_rois`] of every image (the mean over
/// images of per-image means, as for the masks).
fn classifier_loss(
    net: &SegNet,
    out: &SegOutputs,
    targets: &[Vec<SegTarget>],
    rng: &mut StdRng,
) -> Result<Tensor> {
    let dev = &Device::Cpu;
    let (n, c, hf, wf) = out.heat.dims4()?;
    let mut per_image = Vec::new();
    for (bi, ts) in targets.iter().enumerate().take(n) {
        let found = image_peaks(out, bi, 0.0)?;
        let gts: Vec<(RoiBox, usize)> = ts
            .iter()
            .map(|t| (t.bbox.map(|v| v / STRIDE as f32), t.class))
            .collect();
        let (boxes, labels) = classifier_rois(&gts, &found, c, hf, wf, rng);
        if !boxes.is_empty() {
            per_image.push((bi, boxes, labels));
        }
    }
    if per_image.is_empty() {
        return Tensor::zeros((), DType::F32, dev);
    }
    let mut rois = Vec::new();
    let mut onehot = Vec::new();
    for (bi, boxes, labels) in &per_image {
        let w = 1.0 / (boxes.len() * per_image.len()) as f32;
        for (b, &l) in boxes.iter().zip(labels) {
            rois.push((*bi, *b));
            let mut row = vec![0f32; c + 1];
            row[l] = w;
            onehot.extend(row);
        }
    }
    let r = rois.len();
    let logits = net.roi_class_logits(&out.features, &rois)?;
    let weighted = Tensor::from_vec(onehot, (r, c + 1), dev)?;
    let lsm = candle_nn::ops::log_softmax(&logits, 1)?;
    (lsm * weighted)?.sum_all()?.neg()
}
