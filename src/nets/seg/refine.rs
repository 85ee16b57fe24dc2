//! A detector's mask re-drawn near its outline by the image's colours.
//!
//! The segmentation network's masks come from a 28×28 head per box, upsampled: their outline
//! follows the network's blur, not the image's edges, and a mask a few pixels too large makes
//! stage 2 predict the coordinates of a larger object (docs/stage2.md, *Where the detector's
//! masks hurt stage 2*). [`refine_by_colour`] keeps the mask's interior and the image beyond a
//! band around the outline as they are, and re-labels the band's pixels by a colour model of the
//! interior against one of the ring just outside the band (GrabCut's two colour models, without
//! its graph cut: a box filter of the log-likelihood ratio gives the smoothness), then keeps
//! what stays connected to the interior.

use image::RgbImage;

use crate::base::detection::Instance;
use crate::base::mask::Mask;

/// How [`refine_by_colour`] re-draws a mask.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct RefineParams {
    /// Half-width of the band around the outline whose pixels may change, as a fraction of
    /// the square root of the mask's area (its size in pixels), clamped to
    /// `[band_min_px, band_max_px]`.
    pub band_fraction: f64,
    /// Smallest band half-width, pixels.
    pub band_min_px: f64,
    /// Largest band half-width, pixels.
    pub band_max_px: f64,
    /// Colour histogram bins per channel (the models have `bins³` cells).
    pub bins: usize,
    /// Radius in pixels of the box filter over the per-pixel log-likelihood ratio (0: none).
    pub smooth_radius: usize,
    /// A colour model needs at least this many pixels; with fewer the mask is returned as it
    /// is.
    pub min_model_pixels: usize,
    /// Passes of [`refine_by_colour`] ([`refine_mask`]): each re-draws the previous one's
    /// outline with colour models taken afresh from it.
    pub iterations: usize,
}

impl Default for RefineParams {
    fn default() -> Self {
        Self {
            band_fraction: 0.1,
            band_min_px: 2.0,
            band_max_px: 10.0,
            bins: 8,
            smooth_radius: 1,
            min_model_pixels: 30,
            iterations: 2,
        }
    }
}

/// Additive smoothing of the colour histograms (counts per cell).
const HIST_PRIOR: f64 = 0.5;

/// Chamfer distance (1, √2) of every pixel of a `w × h` grid to the nearest pixel of `set`;
/// `f32::INFINITY` where `set` is empty.
fn chamfer(set: &[bool], w: usize, h: usize) -> Vec<f32> {
    const D: f32 = std::f32::consts::SQRT_2;
    let mut d: Vec<f32> = set
        .iter()
        .map(|&s| if s { 0.0 } else { f32::INFINITY })
        .collect();
    for y in 0..h {
        for x in 0..w {
            let i = y * w + x;
            let mut v = d[i];
            if x > 0 {
                v = v.min(d[i - 1] + 1.0);
            }
            if y > 0 {
                v = v.min(d[i - w] + 1.0);
                if x > 0 {
                    v = v.min(d[i - w - 1] + D);
                }
                if x + 1 < w {
                    v = v.min(d[i - w + 1] + D);
                }
            }
            d[i] = v;
        }
    }
    for y in (0..h).rev() {
        for x in (0..w).rev() {
            let i = y * w + x;
            let mut v = d[i];
            if x + 1 < w {
                v = v.min(d[i + 1] + 1.0);
            }
            if y + 1 < h {
                v = v.min(d[i + w] + 1.0);
                if x + 1 < w {
                    v = v.min(d[i + w + 1] + D);
                }
                if x > 0 {
                    v = v.min(d[i + w - 1] + D);
                }
            }
            d[i] = v;
        }
    }
    d
}

/// `mask` re-drawn within a band around its outline by the colours of `rgb` (see the module
/// doc). The interior farther than the band from the outline stays set, the image farther than
/// the band outside stays clear. Returns the mask unchanged when it is empty, of another size
/// than the image, or too small for a colour model of its interior or of its surroundings.
pub fn refine_by_colour(rgb: &RgbImage, mask: &Mask, p: &RefineParams) -> Mask {
    let (iw, ih) = (mask.width as usize, mask.height as usize);
    if rgb.width() != mask.width || rgb.height() != mask.height || p.bins == 0 {
        return mask.clone();
    }
    let area = mask.count();
    let [bx, by, bw, bh] = mask.bbox();
    if bx < 0 {
        return mask.clone();
    }
    let band = (p.band_fraction * (area as f64).sqrt()).clamp(p.band_min_px, p.band_max_px) as f32;
    let margin = (2.0 * band).ceil() as i64 + 2;
    let x0 = (bx - margin).max(0) as usize;
    let y0 = (by - margin).max(0) as usize;
    let x1 = ((bx + bw + margin) as usize).min(iw);
    let y1 = ((by + bh + margin) as usize).min(ih);
    let (w, h) = (x1 - x0, y1 - y0);
    let inside: Vec<bool> = (0..w * h)
        .map(|i| mask.data[(y0 + i / w) * iw + x0 + i % w])
        .collect();
    let outside: Vec<bool> = inside.iter().map(|&b| !b).collect();
    // Distance of an outside pixel to the mask, of an inside pixel to the outside.
    let d_out = chamfer(&inside, w, h);
    let d_in = chamfer(&outside, w, h);
    let bins = p.bins;
    let cell = |i: usize| {
        let px = rgb.get_pixel((x0 + i % w) as u32, (y0 + i / w) as u32).0;
        let q = |v: u8| v as usize * bins / 256;
        (q(px[0]) * bins + q(px[1])) * bins + q(px[2])
    };
    let sure_fg: Vec<bool> = (0..w * h).map(|i| inside[i] && d_in[i] > band).collect();
    let ring: Vec<bool> = (0..w * h)
        .map(|i| !inside[i] && d_out[i] > band && d_out[i] <= 2.0 * band + 1.0)
        .collect();
    let cells = bins * bins * bins;
    let (mut hf, mut hb) = (vec![0.0f64; cells], vec![0.0f64; cells]);
    let (mut nf, mut nb) = (0usize, 0usize);
    for i in 0..w * h {
        if sure_fg[i] {
            hf[cell(i)] += 1.0;
            nf += 1;
        } else if ring[i] {
            hb[cell(i)] += 1.0;
            nb += 1;
        }
    }
    if nf < p.min_model_pixels || nb < p.min_model_pixels {
        return mask.clone();
    }
    let (zf, zb) = (
        nf as f64 + HIST_PRIOR * cells as f64,
        nb as f64 + HIST_PRIOR * cells as f64,
    );
    let llr: Vec<f64> = hf
        .iter()
        .zip(&hb)
        .map(|(f, b)| ((f + HIST_PRIOR) / zf).ln() - ((b + HIST_PRIOR) / zb).ln())
        .collect();
    let ratio: Vec<f64> = (0..w * h).map(|i| llr[cell(i)]).collect();
    // Box filter of the ratio (an integral image).
    let r = p.smooth_radius;
    let mut sum = vec![0.0f64; (w + 1) * (h + 1)];
    for y in 0..h {
        let mut row = 0.0;
        for x in 0..w {
            row += ratio[y * w + x];
            sum[(y + 1) * (w + 1) + x + 1] = sum[y * (w + 1) + x + 1] + row;
        }
    }
    let smoothed = |x: usize, y: usize| {
        let (xa, ya) = (x.saturating_sub(r), y.saturating_sub(r));
        let (xb, yb) = ((x + r + 1).min(w), (y + r + 1).min(h));
        let s = sum[yb * (w + 1) + xb] - sum[ya * (w + 1) + xb] - sum[yb * (w + 1) + xa]
            + sum[ya * (w + 1) + xa];
        s / ((xb - xa) * (yb - ya)) as f64
    };
    let in_band = |i: usize| {
        if inside[i] {
            d_in[i] <= band
        } else {
            d_out[i] <= band
        }
    };
    let label: Vec<bool> = (0..w * h)
        .map(|i| sure_fg[i] || (in_band(i) && smoothed(i % w, i / w) > 0.0))
        .collect();
    // What stays connected (4-neighbours) to the interior.
    let mut keep = sure_fg.clone();
    let mut stack: Vec<usize> = (0..w * h).filter(|&i| sure_fg[i]).collect();
    while let Some(i) = stack.pop() {
        let (x, y) = (i % w, i / w);
        let mut visit = |j: usize| {
            if label[j] && !keep[j] {
                keep[j] = true;
                stack.push(j);
            }
        };
        if x > 0 {
            visit(i - 1);
        }
        if x + 1 < w {
            visit(i + 1);
        }
        if y > 0 {
            visit(i - w);
        }
        if y + 1 < h {
            visit(i + w);
        }
    }
    let mut out = Mask::new(mask.width, mask.height);
    for (i, &k) in keep.iter().enumerate() {
        if k {
            out.data[(y0 + i / w) * iw + x0 + i % w] = true;
        }
    }
    out
}

/// `params.iterations` passes of [`refine_by_colour`].
pub fn refine_mask(rgb: &RgbImage, mask: &Mask, params: &RefineParams) -> Mask {
    let mut m = mask.clone();
    for _ in 0..params.iterations {
        m = refine_by_colour(rgb, &m, params);
    }
    m
}

/// Every instance's mask (at the image's size) re-drawn by [`refine_mask`], its pixel count
/// updated; the boxes, classes and scores stay the detector's. A pass that would leave a mask
/// empty keeps it as it was. Returns each instance's [`mask_agreement`] (1 for a mask it could
/// not refine: a mask not at the image's size, or one the passes would have emptied).
pub fn refine_instances(
    rgb: &RgbImage,
    instances: &mut [Instance],
    params: &RefineParams,
) -> Vec<f32> {
    let (w, h) = rgb.dimensions();
    instances
        .iter_mut()
        .map(|d| {
            if d.mask.len() != (w * h) as usize {
                return 1.0;
            }
            let m = Mask {
                width: w,
                height: h,
                data: std::mem::take(&mut d.mask),
            };
            let r = refine_mask(rgb, &m, params);
            let n = r.count();
            if n > 0 {
                let a = mask_agreement(&m.data, &r.data);
                d.mask = r.data;
                d.mask_pixels = n;
                a
            } else {
                d.mask = m.data;
                1.0
            }
        })
        .collect()
}

/// How well a mask agrees with the image's colours: the IoU of the mask as the network gave
/// it (`before`) and as [`refine_mask`] re-drew it (`after`), in 0–1 (1: the outline already
/// lay on the image's colour edges and nothing moved; two empty masks: 1). A detection on
/// textured background, whose outline no colour edge supports, moves far and scores low
/// (`[train] infer_refine_score`, docs/stage1.md, *The mask's agreement with the image*).
pub fn mask_agreement(before: &[bool], after: &[bool]) -> f32 {
    if before.iter().chain(after).any(|&p| p) {
        crate::base::mask::iou(before, after) as f32
    } else {
        1.0
    }
}
