//! Input-mask jitter: the mask a segmentation would give instead of the true one.

use rand::rngs::StdRng;
use rand::Rng;

use super::StreamConfig;
use crate::base::mask::Mask;

/// The input mask a segmentation would give: the true mask eroded or dilated (radius in image
/// pixels, converted to view pixels) and sometimes with a blob added or cut.
pub(super) fn jitter_mask(truth: &Mask, scale: f64, cfg: &StreamConfig, rng: &mut StdRng) -> Mask {
    let mut m = truth.clone();
    let n = truth.width as usize;
    if rng.random::<f64>() < cfg.mask_jitter_prob {
        let r = (rng.random_range(0.0..=cfg.mask_jitter_px) / scale).round() as usize;
        if r > 0 {
            m = morph(&m, r, rng.random::<bool>());
        }
    }
    if rng.random::<f64>() < cfg.mask_blob_prob {
        let pts = truth.pixels();
        if !pts.is_empty() {
            let (px, py) = pts[rng.random_range(0..pts.len())];
            let rad = rng.random_range(0.1..0.25) * n as f64;
            let add = rng.random::<bool>();
            for y in 0..n {
                for x in 0..n {
                    let d2 = (x as f64 - px as f64).powi(2) + (y as f64 - py as f64).powi(2);
                    if d2 < rad * rad {
                        m.data[y * n + x] = add;
                    }
                }
            }
        }
    }
    m
}

/// Square erosion (`dilate = false`) or dilation by `r` pixels, separably.
fn morph(m: &Mask, r: usize, dilate: bool) -> Mask {
    let (w, h) = (m.width as usize, m.height as usize);
    let pass = |src: &[bool], horizontal: bool| -> Vec<bool> {
        let mut out = vec![false; src.len()];
        for y in 0..h {
            for x in 0..w {
                let (c, len) = if horizontal { (x, w) } else { (y, h) };
                let (lo, hi) = (c.saturating_sub(r), (c + r).min(len - 1));
                let at = |t: usize| {
                    if horizontal {
                        src[y * w + t]
                    } else {
                        src[t * w + x]
                    }
                };
                out[y * w + x] = if dilate {
                    (lo..=hi).any(at)
                } else {
                    (lo..=hi).all(at)
                };
            }
        }
        out
    };
    let a = pass(&m.data, true);
    Mask {
        width: m.width,
        height: m.height,
        data: pass(&a, false),
    }
}
