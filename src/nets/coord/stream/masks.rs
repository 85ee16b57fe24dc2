//! Input-mask jitter: the mask a segmentation would give instead of the true one.

use rand::rngs::StdRng;
use rand::Rng;

use super::StreamConfig;
use crate::base::mask::Mask;

/// The input mask a segmentation would give: the true mask eroded or dilated (radius in image
/// pixels, converted to view pixels), sometimes with a blob added or cut, and sometimes with
/// a detector's structured errors ([`detector_errors`]). `others` marks the view pixels of
/// other objects (empty for views without them).
pub(super) fn jitter_mask(
    truth: &Mask,
    others: &[bool],
    scale: f64,
    cfg: &StreamConfig,
    rng: &mut StdRng,
) -> Mask {
    let mut m = detector_errors(truth, others, cfg, rng);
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

/// Shortest side, as a fraction of the view, of the band around the mask that a leaking mask
/// takes from a neighbour (the longest is [`NEIGHBOUR_BAND_MAX`]).
const NEIGHBOUR_BAND_MIN: f64 = 0.05;
const NEIGHBOUR_BAND_MAX: f64 = 0.25;
/// Share of the mask a cut removes: between these.
const CUT_SHARE: [f64; 2] = [0.1, 0.5];

/// The structured errors of a real detector's mask, each with its probability in `cfg`: the
/// pixels of a neighbouring object within a band around the mask added
/// (`mask_neighbour_prob`), the part beyond a random line removed (`mask_cut_prob`), or the
/// filled box instead of the mask (`mask_box_prob`).
pub(super) fn detector_errors(
    truth: &Mask,
    others: &[bool],
    cfg: &StreamConfig,
    rng: &mut StdRng,
) -> Mask {
    let mut m = truth.clone();
    let (w, h) = (truth.width as usize, truth.height as usize);
    if rng.random::<f64>() < cfg.mask_neighbour_prob && others.len() == w * h {
        let r = (rng.random_range(NEIGHBOUR_BAND_MIN..NEIGHBOUR_BAND_MAX) * w as f64).round();
        let band = morph(truth, (r as usize).max(1), true);
        for (i, o) in others.iter().enumerate() {
            if *o && band.data[i] {
                m.data[i] = true;
            }
        }
    }
    if rng.random::<f64>() < cfg.mask_cut_prob {
        let pts = truth.pixels();
        if pts.len() >= 8 {
            // A random direction; the line is placed at the quantile of the projections that
            // cuts the drawn share.
            let a = rng.random_range(0.0..std::f64::consts::TAU);
            let (dx, dy) = (a.cos(), a.sin());
            let mut proj: Vec<f64> = pts
                .iter()
                .map(|&(x, y)| x as f64 * dx + y as f64 * dy)
                .collect();
            proj.sort_by(f64::total_cmp);
            let share = rng.random_range(CUT_SHARE[0]..CUT_SHARE[1]);
            let at = proj[((1.0 - share) * (proj.len() - 1) as f64) as usize];
            for &(x, y) in &pts {
                if x as f64 * dx + y as f64 * dy > at {
                    m.data[y as usize * w + x as usize] = false;
                }
            }
        }
    }
    if rng.random::<f64>() < cfg.mask_box_prob {
        let pts = m.pixels();
        if let (Some(x0), Some(x1), Some(y0), Some(y1)) = (
            pts.iter().map(|p| p.0).min(),
            pts.iter().map(|p| p.0).max(),
            pts.iter().map(|p| p.1).min(),
            pts.iter().map(|p| p.1).max(),
        ) {
            for y in y0..=y1 {
                for x in x0..=x1 {
                    m.data[y as usize * w + x as usize] = true;
                }
            }
        }
    }
    debug_assert_eq!(m.data.len(), w * h);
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

#[cfg(test)]
mod tests {
    use super::*;
    use rand::SeedableRng;

    /// A 40×40 view: the target a 10×20 block, a neighbour block right beside it and one far
    /// away.
    fn scene() -> (Mask, Vec<bool>) {
        let n = 40;
        let mut truth = Mask::new(n, n);
        let mut others = vec![false; (n * n) as usize];
        for y in 10..30 {
            for x in 10..20 {
                truth.data[(y * n + x) as usize] = true;
            }
            for x in 20..26 {
                others[(y * n + x) as usize] = true;
            }
            for x in 36..40 {
                others[(y * n + x) as usize] = true;
            }
        }
        (truth, others)
    }

    fn only(neighbour: f64, cut: f64, boxed: f64) -> StreamConfig {
        StreamConfig {
            mask_neighbour_prob: neighbour,
            mask_cut_prob: cut,
            mask_box_prob: boxed,
            ..Default::default()
        }
    }

    #[test]
    fn detector_errors_take_a_neighbour_cut_a_part_or_fill_the_box() {
        let (truth, others) = scene();
        let mut rng = StdRng::seed_from_u64(3);
        let mut took = 0;
        for _ in 0..20 {
            let m = detector_errors(&truth, &others, &only(1.0, 0.0, 0.0), &mut rng);
            let added: Vec<usize> = (0..m.data.len())
                .filter(|&i| m.data[i] && !truth.data[i])
                .collect();
            // Only the near neighbour's pixels, never the far one's, and all of the mask kept.
            assert!(added.iter().all(|&i| others[i] && i % 40 < 30), "{added:?}");
            assert!((0..m.data.len()).all(|i| !truth.data[i] || m.data[i]));
            took += !added.is_empty() as usize;
        }
        assert_eq!(
            took, 20,
            "a band of at least one pixel touches the neighbour"
        );
        for _ in 0..20 {
            let m = detector_errors(&truth, &others, &only(0.0, 1.0, 0.0), &mut rng);
            let kept = m.count() as f64 / truth.count() as f64;
            assert!((0.45..=0.92).contains(&kept), "kept {kept}");
            assert!((0..m.data.len()).all(|i| !m.data[i] || truth.data[i]));
        }
        // The box of a cut mask is filled.
        let mut l = truth.clone();
        for y in 10..20u32 {
            for x in 10..15u32 {
                l.data[(y * 40 + x) as usize] = false;
            }
        }
        let m = detector_errors(&l, &others, &only(0.0, 0.0, 1.0), &mut rng);
        assert_eq!(m.count(), truth.count());
        // Nothing changes with every probability at 0, and the views without neighbours
        // ignore the neighbour error.
        assert_eq!(
            detector_errors(&truth, &others, &only(0.0, 0.0, 0.0), &mut rng),
            truth
        );
        assert_eq!(
            detector_errors(&truth, &[], &only(1.0, 0.0, 0.0), &mut rng),
            truth
        );
    }
}
