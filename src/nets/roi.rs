//! RoIAlign (bilinear, one sample at each bin centre), differentiable with respect to the
//! features: built from `index_select` of the four bilinear corners with fixed weights (candle
//! has no roi_align), and non-maximum suppression.

use candle_core::{Device, Result, Tensor};

/// A box in feature-map coordinates `[x0, y0, x1, y1]` (pixel centres at integers).
pub type RoiBox = [f32; 4];

/// Samples `out × out` bins of `feat [C, H, W]` for each box → `[R, C, out, out]`.
pub fn roi_align(feat: &Tensor, boxes: &[RoiBox], out: usize) -> Result<Tensor> {
    let (c, h, w) = feat.dims3()?;
    let r = boxes.len();
    let n = r * out * out;
    let mut idx = vec![[0u32; 4]; n];
    let mut wts = vec![[0f32; 4]; n];
    for (bi, b) in boxes.iter().enumerate() {
        let (bw, bh) = ((b[2] - b[0]).max(1e-3), (b[3] - b[1]).max(1e-3));
        for j in 0..out {
            for i in 0..out {
                let x = (b[0] + (i as f32 + 0.5) * bw / out as f32).clamp(0.0, (w - 1) as f32);
                let y = (b[1] + (j as f32 + 0.5) * bh / out as f32).clamp(0.0, (h - 1) as f32);
                let (x0, y0) = (x.floor() as usize, y.floor() as usize);
                let (x1, y1) = ((x0 + 1).min(w - 1), (y0 + 1).min(h - 1));
                let (fx, fy) = (x - x0 as f32, y - y0 as f32);
                let k = (bi * out + j) * out + i;
                idx[k] = [
                    (y0 * w + x0) as u32,
                    (y0 * w + x1) as u32,
                    (y1 * w + x0) as u32,
                    (y1 * w + x1) as u32,
                ];
                wts[k] = [
                    (1.0 - fx) * (1.0 - fy),
                    fx * (1.0 - fy),
                    (1.0 - fx) * fy,
                    fx * fy,
                ];
            }
        }
    }
    let flat = feat.reshape((c, h * w))?;
    let mut acc: Option<Tensor> = None;
    for corner in 0..4 {
        let ids = Tensor::from_vec(
            idx.iter().map(|v| v[corner]).collect::<Vec<u32>>(),
            n,
            &Device::Cpu,
        )?;
        let wt = Tensor::from_vec(
            wts.iter().map(|v| v[corner]).collect::<Vec<f32>>(),
            (1, n),
            &Device::Cpu,
        )?;
        let g = flat.index_select(&ids, 1)?.broadcast_mul(&wt)?; // [C, n]
        acc = Some(match acc {
            None => g,
            Some(a) => (a + g)?,
        });
    }
    acc.expect("four corners")
        .reshape((c, r, out, out))?
        .transpose(0, 1)?
        .contiguous()
}

/// Intersection over union of `[x0, y0, x1, y1]` boxes.
pub fn iou_xyxy(a: &RoiBox, b: &RoiBox) -> f32 {
    let ix = (a[2].min(b[2]) - a[0].max(b[0])).max(0.0);
    let iy = (a[3].min(b[3]) - a[1].max(b[1])).max(0.0);
    let i = ix * iy;
    let ua = (a[2] - a[0]).max(0.0) * (a[3] - a[1]).max(0.0)
        + (b[2] - b[0]).max(0.0) * (b[3] - b[1]).max(0.0)
        - i;
    if ua <= 0.0 {
        0.0
    } else {
        i / ua
    }
}

/// Greedy non-maximum suppression per class: indices of the kept detections, best first.
pub fn nms(boxes: &[RoiBox], scores: &[f32], classes: &[usize], iou: f32) -> Vec<usize> {
    let mut order: Vec<usize> = (0..boxes.len()).collect();
    order.sort_by(|&a, &b| {
        scores[b]
            .partial_cmp(&scores[a])
            .unwrap_or(std::cmp::Ordering::Equal)
            .then(a.cmp(&b))
    });
    let mut keep: Vec<usize> = Vec::new();
    for i in order {
        if keep
            .iter()
            .all(|&k| classes[k] != classes[i] || iou_xyxy(&boxes[k], &boxes[i]) <= iou)
        {
            keep.push(i);
        }
    }
    keep
}
