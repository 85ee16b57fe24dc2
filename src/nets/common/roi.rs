//! RoIAlign (bilinear, one sample at each bin centre), differentiable with respect to the
//! features: a custom op that gathers the four bilinear corners with fixed weights and
//! scatter-adds them back in its backward pass (candle has no roi_align), and non-maximum
//! suppression.

use candle_core::{Result, Tensor};
use rayon::prelude::*;

/// A box in feature-map coordinates `[x0, y0, x1, y1]` (pixel centres at integers).
pub type RoiBox = [f32; 4];

/// Samples `out × out` bins of `feat [C, H, W]` for each box → `[R, C, out, out]`.
pub fn roi_align(feat: &Tensor, boxes: &[RoiBox], out: usize) -> Result<Tensor> {
    let rois: Vec<(usize, RoiBox)> = boxes.iter().map(|b| (0, *b)).collect();
    roi_align_batch(&feat.unsqueeze(0)?, &rois, out)
}

/// Samples `out × out` bins of `feat [N, C, H, W]` for each `(image, box)` →
/// `[R, C, out, out]`: one op for the RoIs of a whole batch.
pub fn roi_align_batch(feat: &Tensor, rois: &[(usize, RoiBox)], out: usize) -> Result<Tensor> {
    let (nimg, c, h, w) = feat.dims4()?;
    if let Some((i, _)) = rois.iter().find(|(i, _)| *i >= nimg) {
        candle_core::bail!("roi_align: RoI of image {i} in a batch of {nimg}");
    }
    let r = rois.len();
    let n = r * out * out;
    let mut idx = vec![[0u32; 4]; n];
    let mut wts = vec![[0f32; 4]; n];
    for (bi, (_, b)) in rois.iter().enumerate() {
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
    feat.contiguous()?.apply_op1(RoiAlignOp {
        c,
        hw: h * w,
        r,
        out,
        img: rois.iter().map(|(i, _)| *i).collect(),
        idx,
        wts,
    })
}

/// The gather of [`roi_align_batch`] as one op with its own backward (a scatter-add per
/// channel plane). Built from candle's `index_select` instead, its backward took ~10× longer
/// for 14 RoIs per image than for 4, and more than the layers after it.
struct RoiAlignOp {
    c: usize,
    hw: usize,
    r: usize,
    /// Bins per RoI side.
    out: usize,
    /// Image of each RoI.
    img: Vec<usize>,
    /// Flat pixel index and bilinear weight of the four corners of every bin
    /// (`[R · out · out]`, RoI-major).
    idx: Vec<[u32; 4]>,
    wts: Vec<[f32; 4]>,
}

impl candle_core::CustomOp1 for RoiAlignOp {
    fn name(&self) -> &'static str {
        "ipose-roi-align"
    }

    fn cpu_fwd(
        &self,
        s: &candle_core::CpuStorage,
        l: &candle_core::Layout,
    ) -> Result<(candle_core::CpuStorage, candle_core::Shape)> {
        let x = crate::nets::common::ops::f32_slice(s, l, "roi_align features")?;
        let (c, hw, bins) = (self.c, self.hw, self.out * self.out);
        let mut y = vec![0f32; self.r * c * bins];
        y.par_chunks_mut(c * bins)
            .enumerate()
            .for_each(|(ri, roi)| {
                let (idx, wts) = (
                    &self.idx[ri * bins..(ri + 1) * bins],
                    &self.wts[ri * bins..(ri + 1) * bins],
                );
                let base = self.img[ri] * c * hw;
                for (ch, plane) in roi.chunks_mut(bins).enumerate() {
                    let src = &x[base + ch * hw..base + (ch + 1) * hw];
                    for ((o, id), wt) in plane.iter_mut().zip(idx).zip(wts) {
                        *o = src[id[0] as usize] * wt[0]
                            + src[id[1] as usize] * wt[1]
                            + src[id[2] as usize] * wt[2]
                            + src[id[3] as usize] * wt[3];
                    }
                }
            });
        Ok((
            candle_core::CpuStorage::F32(y),
            candle_core::Shape::from((self.r, c, self.out, self.out)),
        ))
    }

    fn bwd(&self, arg: &Tensor, _res: &Tensor, grad: &Tensor) -> Result<Option<Tensor>> {
        let (c, hw, bins) = (self.c, self.hw, self.out * self.out);
        let gx = crate::nets::common::ops::with_f32(grad, "roi_align gradient", |g| {
            let mut gx = vec![0f32; arg.elem_count()];
            gx.par_chunks_mut(hw).enumerate().for_each(|(p, plane)| {
                let (im, ch) = (p / c, p % c);
                for ri in (0..self.r).filter(|&ri| self.img[ri] == im) {
                    let gy = &g[(ri * c + ch) * bins..(ri * c + ch + 1) * bins];
                    let (idx, wts) = (
                        &self.idx[ri * bins..(ri + 1) * bins],
                        &self.wts[ri * bins..(ri + 1) * bins],
                    );
                    for ((&gv, id), wt) in gy.iter().zip(idx).zip(wts) {
                        for k in 0..4 {
                            plane[id[k] as usize] += gv * wt[k];
                        }
                    }
                }
            });
            Ok(gx)
        })?;
        Ok(Some(Tensor::from_vec(gx, arg.shape(), arg.device())?))
    }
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
