//! The segmentation network's input: the normalised image, its local-contrast planes
//! (`[net] rgb_contrast`), its decoded planes (`[net] rgb_decoded`) and the depth planes
//! (depth, its local relief) of an RGB-D network.

/// Image normalisation of the network input: `(v / 255 − MEAN) / STD` per channel.
pub const INPUT_MEAN: f32 = 0.5;
pub const INPUT_STD: f32 = 0.25;

/// An image already at network size as a normalised `[3, H, W]` input.
pub fn normalise_image(rgb: &image::RgbImage) -> Vec<f32> {
    let (w, h) = (rgb.width() as usize, rgb.height() as usize);
    let plane = w * h;
    let mut out = vec![0f32; 3 * plane];
    for (i, p) in rgb.pixels().enumerate() {
        for c in 0..3 {
            out[c * plane + i] = (p.0[c] as f32 / 255.0 - INPUT_MEAN) / INPUT_STD;
        }
    }
    out
}

/// Planes the local contrast of the colour adds (`[net] rgb_contrast`): one per channel.
pub const CONTRAST_PLANES: usize = 3;
/// Half the side of the local-contrast neighbourhood (network pixels): 9×9, as the relief.
pub const CONTRAST_RADIUS: usize = 4;
/// Added to the neighbourhood's standard deviation (normalised units: 1 = 64 grey levels),
/// so that a flat patch's noise is not blown up to full contrast.
pub const CONTRAST_EPS: f32 = 0.1;
/// The contrast planes are clamped to ± this.
pub const CONTRAST_CLAMP: f32 = 3.0;

/// Local contrast of a normalised colour input (`[3, h, w]` as [`normalise_image`] makes it):
/// per channel, at each pixel, its value minus the mean of its `(2·CONTRAST_RADIUS + 1)²`
/// neighbourhood (cut at the image border), over that neighbourhood's standard deviation plus
/// [`CONTRAST_EPS`], clamped to ±[`CONTRAST_CLAMP`]. A local gain and offset of the light
/// (another renderer's shading, another camera's exposure) cancel out; outlines, shading
/// ripples and texture stay, the colour's shape cue as the relief is the depth's.
/// Mirror-equivariant (the neighbourhood is symmetric), so test-time flipping may mirror the
/// input after it.
pub fn contrast_planes(rgb: &[f32], w: usize, h: usize) -> Vec<f32> {
    let plane = w * h;
    assert!(rgb.len() >= 3 * plane, "contrast_planes: needs [3, h, w]");
    let iw = w + 1;
    let r = CONTRAST_RADIUS;
    let mut out = vec![0f32; CONTRAST_PLANES * plane];
    let mut integral = vec![[0f64; 2]; iw * (h + 1)];
    for c in 0..CONTRAST_PLANES {
        let v = &rgb[c * plane..(c + 1) * plane];
        for y in 0..h {
            let mut row = [0f64; 2];
            for x in 0..w {
                let p = v[y * w + x] as f64;
                row[0] += p;
                row[1] += p * p;
                let above = integral[y * iw + x + 1];
                integral[(y + 1) * iw + x + 1] = [above[0] + row[0], above[1] + row[1]];
            }
        }
        let o = &mut out[c * plane..(c + 1) * plane];
        for y in 0..h {
            let (y0, y1) = (y.saturating_sub(r), (y + r + 1).min(h));
            for x in 0..w {
                let (x0, x1) = (x.saturating_sub(r), (x + r + 1).min(w));
                let n = ((y1 - y0) * (x1 - x0)) as f64;
                let [s, s2] = [0, 1].map(|k| {
                    integral[y1 * iw + x1][k]
                        - integral[y0 * iw + x1][k]
                        - integral[y1 * iw + x0][k]
                        + integral[y0 * iw + x0][k]
                });
                let mean = s / n;
                let sd = (s2 / n - mean * mean).max(0.0).sqrt();
                let z = (v[y * w + x] as f64 - mean) / (sd + CONTRAST_EPS as f64);
                o[y * w + x] = (z as f32).clamp(-CONTRAST_CLAMP, CONTRAST_CLAMP);
            }
        }
    }
    out
}

/// Planes the decoded colour adds (`[net] rgb_decoded`): one per channel.
pub const DECODED_PLANES: usize = 3;
/// Exponent of the decoded planes: every colour value `v` (0–1) becomes `v^DECODE_GAMMA`, sRGB's
/// 2.2 (a camera's display encoding undone: linear light, as ipose's renderer shades).
pub const DECODE_GAMMA: f32 = 2.2;

/// The decoded colour of a normalised colour input (`[3, h, w]` as [`normalise_image`] makes
/// it): per channel and pixel the value `v` (0–1) raised to [`DECODE_GAMMA`], normalised as the
/// colour is. Computed in floating point from the image as it is, so the darks keep every level
/// the 8-bit image has (an image decoded to 8 bits first would merge the 25 darkest levels into
/// two). Pointwise, so mirror-equivariant.
pub fn decoded_planes(rgb: &[f32], w: usize, h: usize) -> Vec<f32> {
    let n = DECODED_PLANES * w * h;
    assert!(rgb.len() >= n, "decoded_planes: needs [3, h, w]");
    rgb[..n]
        .iter()
        .map(|&x| {
            let v = (x * INPUT_STD + INPUT_MEAN).clamp(0.0, 1.0);
            (v.powf(DECODE_GAMMA) - INPUT_MEAN) / INPUT_STD
        })
        .collect()
}

/// The planes a network takes after the colour, in channel order: the local contrast
/// (`[net] rgb_contrast`), then the decoded colour (`[net] rgb_decoded`); both are computed
/// from the colour planes the input begins with.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct ColourPlanes {
    pub contrast: bool,
    pub decoded: bool,
}

impl ColourPlanes {
    /// Channels of the colour part of the input: RGB and the planes these add.
    pub fn channels(&self) -> usize {
        3 + if self.contrast { CONTRAST_PLANES } else { 0 }
            + if self.decoded { DECODED_PLANES } else { 0 }
    }

    /// Appends the planes to `x`, which begins with the normalised colour (`[3, h, w]`).
    pub fn push(&self, x: &mut Vec<f32>, w: usize, h: usize) {
        let mut more = Vec::new();
        if self.contrast {
            more.extend(contrast_planes(x, w, h));
        }
        if self.decoded {
            more.extend(decoded_planes(x, w, h));
        }
        x.extend(more);
    }
}

/// Input planes a depth image adds: the depth relative to the image's median, and whether a
/// pixel has a depth (and with `[net] depth_relief` one more, [`relief_plane`]).
pub const DEPTH_PLANES: usize = 2;
/// Depth differences are divided by this (mm) in the depth plane: a 100 mm object stands
/// 0.33 above its table.
pub const DEPTH_UNIT_MM: f32 = 300.0;
/// The depth plane is clamped to ± this (a far wall does not swamp the objects).
pub const DEPTH_CLAMP: f32 = 4.0;

/// The relief plane's unit (mm): a surface 25 mm in front of its neighbourhood's mean reads 1.
pub const RELIEF_UNIT_MM: f32 = 25.0;
/// The relief plane is clamped to ± this (an object's outline against a far background).
pub const RELIEF_CLAMP: f32 = 3.0;
/// Half the side of the relief plane's neighbourhood (network pixels): 9×9.
pub const RELIEF_RADIUS: usize = 4;

/// A relief plane's neighbourhood and unit.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Relief {
    /// Half the side of the neighbourhood (network pixels).
    pub radius: usize,
    /// Depth difference (mm) that reads 1.
    pub unit_mm: f32,
}

/// The relief of an object's own shape (`[net] depth_relief`): 9×9, 25 mm.
pub const RELIEF: Relief = Relief {
    radius: RELIEF_RADIUS,
    unit_mm: RELIEF_UNIT_MM,
};

/// The relief at an object's scale (`[net] depth_relief_wide`): 25×25 network pixels (an
/// object of LM-O at 0.8 m spans about 30 at 256×192), 50 mm.
pub const RELIEF_WIDE: Relief = Relief {
    radius: 12,
    unit_mm: 50.0,
};

/// The depth input of a network: [`depth_planes`], then the [`relief_plane`] of them at each
/// of `reliefs` ([`SegNetConfig::reliefs`]).
pub fn depth_input(
    depth: &[f32],
    dw: usize,
    dh: usize,
    w: usize,
    h: usize,
    reliefs: &[Relief],
) -> std::result::Result<Vec<f32>, DepthInputError> {
    let mut planes = depth_planes(depth, dw, dh, w, h)?;
    for &r in reliefs {
        // Each reads only the first two planes.
        let p = relief_plane(&planes, w, h, r);
        planes.extend(p);
    }
    Ok(planes)
}

/// Local relief of the depth planes `planes` (`[DEPTH_PLANES, h, w]` as [`depth_planes`]
/// makes them): at each valid pixel, the mean depth of the valid pixels of its
/// `(2·r.radius + 1)²` neighbourhood minus its own depth (positive where the surface is
/// nearer than its surroundings), in units of `r.unit_mm`, clamped to ±[`RELIEF_CLAMP`];
/// 0 where the depth is missing.
pub fn relief_plane(planes: &[f32], w: usize, h: usize, r: Relief) -> Vec<f32> {
    let plane = w * h;
    let (d, valid) = (&planes[..plane], &planes[plane..2 * plane]);
    // Integral image of (sum of the valid depths, their count).
    let iw = w + 1;
    let mut integral = vec![[0f64; 2]; iw * (h + 1)];
    for y in 0..h {
        let mut row = [0f64; 2];
        for x in 0..w {
            if valid[y * w + x] > 0.0 {
                row[0] += d[y * w + x] as f64;
                row[1] += 1.0;
            }
            let above = integral[y * iw + x + 1];
            integral[(y + 1) * iw + x + 1] = [above[0] + row[0], above[1] + row[1]];
        }
    }
    let (radius, scale) = (r.radius, DEPTH_UNIT_MM / r.unit_mm);
    let mut out = vec![0f32; plane];
    for y in 0..h {
        let (y0, y1) = (y.saturating_sub(radius), (y + radius + 1).min(h));
        for x in 0..w {
            let i = y * w + x;
            if valid[i] <= 0.0 {
                continue;
            }
            let (x0, x1) = (x.saturating_sub(radius), (x + radius + 1).min(w));
            let [s, n] = [0, 1].map(|k| {
                integral[y1 * iw + x1][k] - integral[y0 * iw + x1][k] - integral[y1 * iw + x0][k]
                    + integral[y0 * iw + x0][k]
            });
            // n ≥ 1: the pixel itself is valid.
            let mean = s / n;
            out[i] = (((mean - d[i] as f64) as f32) * scale).clamp(-RELIEF_CLAMP, RELIEF_CLAMP);
        }
    }
    out
}

/// Why a depth image cannot be a network input.
#[derive(Debug, thiserror::Error, PartialEq)]
pub enum DepthInputError {
    #[error("depth has {got} values, the image {w}×{h} needs {need}")]
    Size {
        got: usize,
        w: usize,
        h: usize,
        need: usize,
    },
    #[error("depth has no valid pixel (all zero, negative or not finite)")]
    Empty,
}

/// The depth planes of a network input `w × h` from a depth image `dw × dh` (mm, row-major,
/// 0 = missing), sampled at the nearest pixel (no mixing of missing and valid values):
/// `[(d − median) / DEPTH_UNIT_MM clamped to ±DEPTH_CLAMP, 0 where missing]` then
/// `[1 where valid, −1 where missing]`. Relative to the image's median valid depth, so the
/// planes say how a surface stands out from its surroundings, not how far the camera is.
pub fn depth_planes(
    depth: &[f32],
    dw: usize,
    dh: usize,
    w: usize,
    h: usize,
) -> std::result::Result<Vec<f32>, DepthInputError> {
    if depth.len() != dw * dh || dw == 0 || dh == 0 {
        return Err(DepthInputError::Size {
            got: depth.len(),
            w: dw,
            h: dh,
            need: dw * dh,
        });
    }
    let valid = |v: f32| v.is_finite() && v > 0.0;
    let plane = w * h;
    let mut sampled = vec![0f32; plane];
    for y in 0..h {
        let sy = (((y as f64 + 0.5) * dh as f64 / h as f64) as usize).min(dh - 1);
        for x in 0..w {
            let sx = (((x as f64 + 0.5) * dw as f64 / w as f64) as usize).min(dw - 1);
            sampled[y * w + x] = depth[sy * dw + sx];
        }
    }
    let mut vals: Vec<f32> = sampled.iter().copied().filter(|&v| valid(v)).collect();
    if vals.is_empty() {
        return Err(DepthInputError::Empty);
    }
    let mid = vals.len() / 2;
    let median = *vals.select_nth_unstable_by(mid, f32::total_cmp).1;
    let mut out = vec![0f32; DEPTH_PLANES * plane];
    for (i, &v) in sampled.iter().enumerate() {
        if valid(v) {
            out[i] = ((v - median) / DEPTH_UNIT_MM).clamp(-DEPTH_CLAMP, DEPTH_CLAMP);
            out[plane + i] = 1.0;
        } else {
            out[plane + i] = -1.0;
        }
    }
    Ok(out)
}
