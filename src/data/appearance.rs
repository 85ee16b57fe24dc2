//! Appearance randomisation for training images: the gap between our renders and other
//! cameras (photometric changes, sensor noise, blur, JPEG compression) and, for RGB-D, a
//! structured-light depth-sensor model (disparity quantisation, noise growing with distance,
//! missing pixels at depth edges and on dark surfaces).
//!
//! Images are row-major `[f32; 3]` buffers in display values 0–1; depth is in mm (0 = missing).
//! Every function draws only from the `rng` it is given, so a sample is a function of its seed.

use image::{Rgb, RgbImage};
use rand::rngs::{SmallRng, StdRng};
use rand::{Rng, SeedableRng};
use serde::{Deserialize, Serialize};

/// Ranges of the photometric randomisation (each drawn uniformly per image).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct AppearanceConfig {
    /// Added to every channel: ±this.
    pub brightness: f32,
    /// Contrast factor about the image mean.
    pub contrast: [f32; 2],
    /// Saturation factor (0 = grey).
    pub saturation: [f32; 2],
    /// Hue rotation: ±this many degrees.
    pub hue_deg: f32,
    /// Exponent of the tone curve `v^γ`.
    pub gamma: [f32; 2],
    /// Per-channel gain (colour cast / white balance): 1 ± this.
    pub color_cast: f32,
    /// Standard deviation of additive sensor noise (0–1 scale).
    pub noise: [f32; 2],
    /// Probability and Gaussian sigma (pixels of the image) of defocus blur.
    pub blur_prob: f64,
    pub blur_sigma: [f32; 2],
    /// Probability and length (pixels) of linear motion blur.
    pub motion_prob: f64,
    pub motion_len: [f32; 2],
    /// Probability and quality range of a JPEG round trip.
    pub jpeg_prob: f64,
    pub jpeg_quality: [u8; 2],
    /// Share of the images turned to grey, as a monochrome camera gives them (every pixel's
    /// Rec. 601 luma in all three channels, after everything else), so that a network must
    /// also find the objects by their outlines and shading, which no light or camera moves
    /// the way it moves colours. 0 draws nothing: the images are what they were without the
    /// key.
    pub grey_prob: f64,
}

impl Default for AppearanceConfig {
    fn default() -> Self {
        Self {
            brightness: 0.12,
            contrast: [0.7, 1.3],
            saturation: [0.6, 1.4],
            hue_deg: 10.0,
            gamma: [0.7, 1.4],
            color_cast: 0.12,
            noise: [0.0, 0.04],
            blur_prob: 0.35,
            blur_sigma: [0.4, 1.3],
            motion_prob: 0.15,
            motion_len: [2.0, 5.0],
            jpeg_prob: 0.35,
            jpeg_quality: [35, 95],
            grey_prob: 0.0,
        }
    }
}

impl AppearanceConfig {
    /// Checks that every range is ordered and within its meaning.
    pub fn validate(&self) -> Result<(), String> {
        let ordered = |name: &str, r: [f32; 2], lo: f32| {
            if !(r[0] <= r[1] && r[0] >= lo && r[1].is_finite()) {
                Err(format!("appearance.{name} = {r:?}: needs {lo} ≤ min ≤ max"))
            } else {
                Ok(())
            }
        };
        ordered("contrast", self.contrast, 0.0)?;
        ordered("saturation", self.saturation, 0.0)?;
        ordered("gamma", self.gamma, 0.05)?;
        ordered("noise", self.noise, 0.0)?;
        ordered("blur_sigma", self.blur_sigma, 0.0)?;
        ordered("motion_len", self.motion_len, 0.0)?;
        for (name, p) in [
            ("blur_prob", self.blur_prob),
            ("motion_prob", self.motion_prob),
            ("jpeg_prob", self.jpeg_prob),
            ("grey_prob", self.grey_prob),
        ] {
            if !(0.0..=1.0).contains(&p) {
                return Err(format!("appearance.{name} = {p}: needs 0 ≤ p ≤ 1"));
            }
        }
        let [q0, q1] = self.jpeg_quality;
        if !(1..=100).contains(&q0) || q1 < q0 || q1 > 100 {
            return Err(format!(
                "appearance.jpeg_quality = {:?}: needs 1 ≤ min ≤ max ≤ 100",
                self.jpeg_quality
            ));
        }
        Ok(())
    }

    /// No randomisation at all (for checks and the clean validation set).
    pub fn none() -> Self {
        Self {
            brightness: 0.0,
            contrast: [1.0, 1.0],
            saturation: [1.0, 1.0],
            hue_deg: 0.0,
            gamma: [1.0, 1.0],
            color_cast: 0.0,
            noise: [0.0, 0.0],
            blur_prob: 0.0,
            blur_sigma: [0.0, 0.0],
            motion_prob: 0.0,
            motion_len: [0.0, 0.0],
            jpeg_prob: 0.0,
            jpeg_quality: [90, 90],
            grey_prob: 0.0,
        }
    }
}

fn draw(rng: &mut SmallRng, r: [f32; 2]) -> f32 {
    r[0] + (r[1] - r[0]) * rng.random::<f32>()
}

/// Applies the photometric randomisation to `img` (`w × h`, values 0–1) and returns it as an
/// 8-bit image. `scale` is the number of image pixels per buffer pixel (blur radii are given
/// in image pixels, so a crop rendered at a lower resolution is blurred less).
pub fn augment(
    img: &mut [[f32; 3]],
    w: usize,
    h: usize,
    scale: f32,
    cfg: &AppearanceConfig,
    rng: &mut StdRng,
) -> RgbImage {
    assert_eq!(img.len(), w * h, "image buffer is not w × h");
    // Everything below draws from one sub-generator, so the caller's generator advances by
    // the same amount whatever the settings (masks and targets drawn after stay the same).
    let mut sub = SmallRng::seed_from_u64(rng.random());
    let rng = &mut sub;
    let cast = [0; 3].map(|_| 1.0 + rng.random_range(-1.0..=1.0f32) * cfg.color_cast);
    let bright = rng.random_range(-1.0..=1.0f32) * cfg.brightness;
    let contrast = draw(rng, cfg.contrast);
    let sat = draw(rng, cfg.saturation);
    let hue = rng.random_range(-1.0..=1.0f32) * cfg.hue_deg.to_radians();
    let gamma = draw(rng, cfg.gamma);
    let mean = {
        let s: f32 = img.iter().map(|p| (p[0] + p[1] + p[2]) / 3.0).sum();
        s / img.len().max(1) as f32
    };
    let (hs, hc) = hue.sin_cos();
    const LUT: usize = 1024;
    let tone: Vec<f32> = (0..=LUT)
        .map(|i| (i as f32 / LUT as f32).powf(gamma))
        .collect();
    for p in img.iter_mut() {
        let mut c = [0, 1, 2].map(|k| p[k] * cast[k]);
        // Saturation and hue in YIQ (hue = rotation of the chroma plane).
        let y = luma_601(c);
        let i = 0.596 * c[0] - 0.274 * c[1] - 0.322 * c[2];
        let q = 0.211 * c[0] - 0.523 * c[1] + 0.312 * c[2];
        let (i, q) = ((i * hc - q * hs) * sat, (i * hs + q * hc) * sat);
        c = [
            y + 0.956 * i + 0.621 * q,
            y - 0.272 * i - 0.647 * q,
            y - 1.106 * i + 1.703 * q,
        ];
        for v in c.iter_mut() {
            let u = ((*v - mean) * contrast + mean + bright).clamp(0.0, 1.0);
            *v = tone[(u * LUT as f32) as usize];
        }
        *p = c;
    }
    if rng.random::<f64>() < cfg.blur_prob {
        let sigma = draw(rng, cfg.blur_sigma) / scale.max(1e-3);
        gaussian_blur(img, w, h, sigma);
    }
    if rng.random::<f64>() < cfg.motion_prob {
        let len = draw(rng, cfg.motion_len) / scale.max(1e-3);
        let ang = rng.random_range(0.0..std::f32::consts::PI);
        motion_blur(img, w, h, len, ang);
    }
    let sigma = draw(rng, cfg.noise);
    let mut out = RgbImage::new(w as u32, h as u32);
    for (o, p) in out.pixels_mut().zip(img.iter()) {
        *o = Rgb(p.map(|v| ((v + sigma * fast_noise(rng)).clamp(0.0, 1.0) * 255.0).round() as u8));
    }
    if rng.random::<f64>() < cfg.jpeg_prob {
        let q = rng.random_range(cfg.jpeg_quality[0]..=cfg.jpeg_quality[1]);
        if let Some(j) = jpeg_round_trip(&out, q) {
            out = j;
        }
    }
    // Drawn last and only when asked for, so the draws above stay those of a config without it.
    if cfg.grey_prob > 0.0 && rng.random::<f64>() < cfg.grey_prob {
        to_grey(&mut out);
    }
    out
}

/// The Rec. 601 luma of an RGB colour (any scale; weights 0.299, 0.587, 0.114).
#[inline]
pub fn luma_601(c: [f32; 3]) -> f32 {
    0.299 * c[0] + 0.587 * c[1] + 0.114 * c[2]
}

/// [`luma_601`]'s weights in thousandths (they sum to 1000), for exact 8-bit arithmetic.
const LUMA_601_PERMILLE: [u32; 3] = [299, 587, 114];

/// Every pixel of `img` replaced by its Rec. 601 luma ([`luma_601`]) in all three channels,
/// rounded.
pub fn to_grey(img: &mut RgbImage) {
    for p in img.pixels_mut() {
        let y: u32 = (0..3).map(|c| LUMA_601_PERMILLE[c] * p[c] as u32).sum();
        let y = ((y + 500) / 1000) as u8;
        *p = Rgb([y; 3]);
    }
}

/// Approximately standard-normal noise (Irwin–Hall of four uniforms, unit variance).
#[inline]
fn fast_noise(rng: &mut SmallRng) -> f32 {
    let s: f32 =
        rng.random::<f32>() + rng.random::<f32>() + rng.random::<f32>() + rng.random::<f32>();
    (s - 2.0) * 1.732_050_8
}

/// Encodes and decodes an image as JPEG of quality `q` (1–100); `None` if the codec fails.
pub fn jpeg_round_trip(img: &RgbImage, q: u8) -> Option<RgbImage> {
    let mut buf = Vec::new();
    image::codecs::jpeg::JpegEncoder::new_with_quality(&mut buf, q)
        .encode_image(img)
        .ok()?;
    let d = image::load_from_memory_with_format(&buf, image::ImageFormat::Jpeg).ok()?;
    Some(d.to_rgb8())
}

/// Separable Gaussian blur (edges clamped). A sigma under 0.2 pixels does nothing.
pub fn gaussian_blur(img: &mut [[f32; 3]], w: usize, h: usize, sigma: f32) {
    if sigma < 0.2 {
        return;
    }
    let r = (2.5 * sigma).ceil() as i64;
    let k: Vec<f32> = (-r..=r)
        .map(|i| (-(i * i) as f32 / (2.0 * sigma * sigma)).exp())
        .collect();
    let s: f32 = k.iter().sum();
    let k: Vec<f32> = k.iter().map(|v| v / s).collect();
    let mut tmp = vec![[0f32; 3]; img.len()];
    for y in 0..h {
        for x in 0..w {
            let mut a = [0f32; 3];
            for (t, kv) in k.iter().enumerate() {
                let xx = (x as i64 + t as i64 - r).clamp(0, w as i64 - 1) as usize;
                let p = img[y * w + xx];
                for c in 0..3 {
                    a[c] += kv * p[c];
                }
            }
            tmp[y * w + x] = a;
        }
    }
    for y in 0..h {
        for x in 0..w {
            let mut a = [0f32; 3];
            for (t, kv) in k.iter().enumerate() {
                let yy = (y as i64 + t as i64 - r).clamp(0, h as i64 - 1) as usize;
                let p = tmp[yy * w + x];
                for c in 0..3 {
                    a[c] += kv * p[c];
                }
            }
            img[y * w + x] = a;
        }
    }
}

/// Linear motion blur of length `len` pixels at angle `ang` (radians), bilinear taps.
pub fn motion_blur(img: &mut [[f32; 3]], w: usize, h: usize, len: f32, ang: f32) {
    if len < 1.0 {
        return;
    }
    let taps = len.ceil() as usize + 1;
    let (dx, dy) = (ang.cos() * len, ang.sin() * len);
    let src = img.to_vec();
    for y in 0..h {
        for x in 0..w {
            let mut a = [0f32; 3];
            for t in 0..taps {
                let f = t as f32 / (taps - 1) as f32 - 0.5;
                let sx = (x as f32 + f * dx).round().clamp(0.0, w as f32 - 1.0) as usize;
                let sy = (y as f32 + f * dy).round().clamp(0.0, h as f32 - 1.0) as usize;
                let p = src[sy * w + sx];
                for c in 0..3 {
                    a[c] += p[c];
                }
            }
            img[y * w + x] = a.map(|v| v / taps as f32);
        }
    }
}

/// A structured-light depth sensor (Kinect-like), the RGB-D counterpart of [`augment`].
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct DepthSensorConfig {
    /// Focal length × baseline (px·mm) of the disparity quantisation; 0 turns it off.
    pub focal_baseline: f64,
    /// Disparity step (px): depth is quantised to `z² · step / focal_baseline`.
    pub disparity_step: f64,
    /// Noise sigma `a + b · (z / 1000 mm)²` (mm): `[a, b]`.
    pub noise_mm: [f64; 2],
    /// A pixel whose depth differs from a 4-neighbour by more than this (mm) is at an edge...
    pub edge_jump_mm: f64,
    /// ...and is missing with this probability.
    pub edge_drop_prob: f64,
    /// Pixels darker than this (albedo luminance 0–1) are missing with `dark_drop_prob`.
    pub dark_level: f32,
    pub dark_drop_prob: f64,
    /// Missing pixels anywhere.
    pub dropout: f64,
}

impl Default for DepthSensorConfig {
    fn default() -> Self {
        Self {
            focal_baseline: 575.0 * 75.0,
            disparity_step: 0.125,
            noise_mm: [1.0, 1.5],
            edge_jump_mm: 25.0,
            edge_drop_prob: 0.5,
            dark_level: 0.08,
            dark_drop_prob: 0.5,
            dropout: 0.01,
        }
    }
}

impl DepthSensorConfig {
    pub fn validate(&self) -> Result<(), String> {
        for (name, p) in [
            ("edge_drop_prob", self.edge_drop_prob),
            ("dark_drop_prob", self.dark_drop_prob),
            ("dropout", self.dropout),
        ] {
            if !(0.0..=1.0).contains(&p) {
                return Err(format!("depth_sensor.{name} = {p}: needs 0 ≤ p ≤ 1"));
            }
        }
        if !(self.focal_baseline >= 0.0 && self.disparity_step >= 0.0)
            || self.noise_mm.iter().any(|v| !(*v >= 0.0))
        {
            return Err(
                "depth_sensor: focal_baseline, disparity_step and noise_mm must be ≥ 0".into(),
            );
        }
        Ok(())
    }
}

/// Applies the sensor model to `depth` (`w × h`, mm, 0 = missing). `luminance` is the
/// surface albedo's luminance per pixel (for dropouts on dark surfaces), `scale` the image
/// pixels per buffer pixel (edges are wider in image pixels when the buffer is coarser).
pub fn depth_sensor(
    depth: &mut [f32],
    luminance: &[f32],
    w: usize,
    h: usize,
    cfg: &DepthSensorConfig,
    rng: &mut StdRng,
) {
    assert_eq!(depth.len(), w * h, "depth buffer is not w × h");
    let mut rng = SmallRng::seed_from_u64(rng.random());
    let rng = &mut rng;
    let src = depth.to_vec();
    for y in 0..h {
        for x in 0..w {
            let i = y * w + x;
            let z = src[i] as f64;
            if z <= 0.0 {
                continue;
            }
            let edge = [(0i64, 1i64), (0, -1), (1, 0), (-1, 0)]
                .iter()
                .any(|&(dx, dy)| {
                    let (xx, yy) = (x as i64 + dx, y as i64 + dy);
                    if xx < 0 || yy < 0 || xx >= w as i64 || yy >= h as i64 {
                        return false;
                    }
                    let n = src[yy as usize * w + xx as usize] as f64;
                    n <= 0.0 || (n - z).abs() > cfg.edge_jump_mm
                });
            let drop = (edge && rng.random::<f64>() < cfg.edge_drop_prob)
                || (luminance.get(i).is_some_and(|&l| l < cfg.dark_level)
                    && rng.random::<f64>() < cfg.dark_drop_prob)
                || rng.random::<f64>() < cfg.dropout;
            if drop {
                depth[i] = 0.0;
                continue;
            }
            let zm = z / 1000.0;
            let sigma = cfg.noise_mm[0] + cfg.noise_mm[1] * zm * zm;
            let mut v = z + sigma * fast_noise(rng) as f64;
            if cfg.focal_baseline > 0.0 && cfg.disparity_step > 0.0 {
                let q = v * v * cfg.disparity_step / cfg.focal_baseline;
                if q > 1e-6 {
                    v = (v / q).round() * q;
                }
            }
            depth[i] = v.max(1.0) as f32;
        }
    }
}
