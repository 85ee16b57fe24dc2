//! The randomised look both training streams share: lights drawn from ranges, and the
//! materials' random albedo changes.

use nalgebra::Vector3;
use rand::rngs::StdRng;
use rand::Rng;

use crate::base::pose::Pose;
use crate::render::{Light, Lighting};

/// Material albedo jitter of both streams by default (gain and saturation `1 ± this`).
pub const DEFAULT_ALBEDO_JITTER: f32 = 0.15;

/// Ranges of the random lighting (`[stream]` keys of both networks' configs).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct LightRanges {
    /// Directional lights (inclusive range).
    pub lights: [usize; 2],
    pub ambient: [f32; 2],
    pub light_intensity: [f32; 2],
    /// Light colour: each channel `1 ± this`.
    pub light_tint: f32,
    pub specular: [f32; 2],
}

impl LightRanges {
    /// Checks every range; the error names the key.
    pub fn validate(&self) -> Result<(), String> {
        let f = |a: [f32; 2]| [a[0] as f64, a[1] as f64];
        check_range("ambient", f(self.ambient), 0.0, 2.0)?;
        check_range("light_intensity", f(self.light_intensity), 0.0, 5.0)?;
        check_range("specular", f(self.specular), 0.0, 2.0)?;
        if self.lights[0] > self.lights[1] || self.lights[1] > MAX_LIGHTS {
            return Err(format!(
                "stream.lights = {:?}: needs min ≤ max ≤ {MAX_LIGHTS}",
                self.lights
            ));
        }
        if self.lights[1] == 0 {
            return Err("stream.lights: at least one light".into());
        }
        Ok(())
    }
}

/// The camera distance (mm), elevation (degrees) and albedo power ranges and the roll
/// (degrees) both streams draw their views and materials from; the error names the key.
pub fn check_view(
    distance_mm: [f64; 2],
    elevation_deg: [f64; 2],
    roll_deg: f64,
    albedo_gamma: [f32; 2],
) -> Result<(), String> {
    check_range("distance_mm", distance_mm, 50.0, 1e5)?;
    check_range("elevation_deg", elevation_deg, 0.0, 89.0)?;
    check_range(
        "albedo_gamma",
        [albedo_gamma[0] as f64, albedo_gamma[1] as f64],
        MIN_ALBEDO_GAMMA,
        MAX_ALBEDO_GAMMA,
    )?;
    if !(roll_deg >= 0.0) {
        return Err(format!("stream.roll_deg = {roll_deg}: needs ≥ 0"));
    }
    Ok(())
}

/// Most directional lights a config may ask for.
pub const MAX_LIGHTS: usize = 8;

/// Bounds of the albedo power range a config may ask for.
pub const MIN_ALBEDO_GAMMA: f64 = 0.2;
pub const MAX_ALBEDO_GAMMA: f64 = 5.0;

impl Default for LightRanges {
    fn default() -> Self {
        Self {
            lights: [1, 3],
            ambient: [0.1, 0.55],
            light_intensity: [0.5, 1.2],
            light_tint: 0.25,
            specular: [0.0, 0.5],
        }
    }
}

/// A random change of a surface's material: the albedo raised to a power drawn
/// log-uniformly from `gamma` (no draw when the range is a single value), then per-channel
/// gains and a saturation factor, each `1 ± jitter`.
#[derive(Debug, Clone, Copy)]
pub struct Material {
    /// The power applied to the vertex colours.
    pub(crate) gamma: f32,
    gain: [f32; 3],
    saturation: f32,
}

impl Material {
    pub fn random(jitter: f32, gamma: [f32; 2], rng: &mut StdRng) -> Self {
        let gamma = log_uniform_power(gamma, rng);
        let gain = [0; 3].map(|_| 1.0 + rng.random_range(-1.0..=1.0f32) * jitter);
        let saturation = 1.0 + rng.random_range(-1.0..=1.0f32) * jitter;
        Self {
            gamma,
            gain,
            saturation,
        }
    }

    /// The albedo `a` (RGB in [0, 1]) under this material, clamped to [0, 1].
    pub fn albedo(&self, a: [f32; 3]) -> [f32; 3] {
        let a = if self.gamma == 1.0 {
            a
        } else {
            a.map(|v| v.max(0.0).powf(self.gamma))
        };
        let g = (a[0] + a[1] + a[2]) / 3.0;
        [0, 1, 2].map(|c| ((g + (a[c] - g) * self.saturation) * self.gain[c]).clamp(0.0, 1.0))
    }
}

/// A power drawn log-uniformly from `range` (the albedo's and the shading's), or its lower
/// end, without a draw, when the range is a single value.
fn log_uniform_power(range: [f32; 2], rng: &mut StdRng) -> f32 {
    if range[0] < range[1] {
        rng.random_range(range[0].ln()..=range[1].ln()).exp()
    } else {
        range[0]
    }
}

/// Bounds of the display-encoding power range (`shade_gamma`) a config may ask for.
pub const MIN_SHADE_GAMMA: f64 = 0.2;
pub const MAX_SHADE_GAMMA: f64 = 5.0;

/// The tone curve between the shaded radiance and the image: every rendered pixel's shaded
/// colour `v` (RGB in [0, 1], after lighting) becomes `v^γ`. A camera encodes the light it
/// measures for display (γ ≈ 1/2.2, sRGB's curve), and so does a renderer that writes
/// sRGB, while the shading of ipose's renderer is written as it is (γ = 1); an encoding
/// lifts the dark, shaded sides of an object towards its lit ones and makes a light object
/// paler. Unlike the albedo power of [`Material`], it acts on the light as well as on the
/// colour; unlike the appearance gamma (`data::appearance`), it leaves the background
/// photo, which a camera already encoded, as it is. One curve per image, as one camera.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct ShadeTone {
    pub gamma: f32,
}

impl ShadeTone {
    /// γ drawn log-uniformly from `range`; `None` (and nothing drawn) for `[1, 1]`, the
    /// renderer's own output, and no draw for any other single value.
    pub fn random(range: [f32; 2], rng: &mut StdRng) -> Option<Self> {
        if range == [1.0, 1.0] {
            return None;
        }
        Some(Self {
            gamma: log_uniform_power(range, rng),
        })
    }

    /// The shaded colour `c` (each channel clamped to [0, 1]) through the curve.
    #[inline]
    pub fn apply(&self, c: [f32; 3]) -> [f32; 3] {
        c.map(|v| v.clamp(0.0, 1.0).powf(self.gamma))
    }
}

/// The shaded colour `c` clamped to [0, 1] and, when there is one, through `tone`.
#[inline]
pub fn toned(c: [f32; 3], tone: Option<&ShadeTone>) -> [f32; 3] {
    match tone {
        Some(t) => t.apply(c),
        None => c.map(|v| v.clamp(0.0, 1.0)),
    }
}

/// `stream.shade_gamma` must lie within [`MIN_SHADE_GAMMA`, `MAX_SHADE_GAMMA`]; the error
/// names the key.
pub fn check_shade_gamma(range: [f32; 2]) -> Result<(), String> {
    check_power("shade_gamma", range)
}

/// A power range of the stream (`shade_gamma`, `photo_gamma`) must lie within
/// [`MIN_SHADE_GAMMA`, `MAX_SHADE_GAMMA`]; the error names the key.
pub fn check_power(key: &str, range: [f32; 2]) -> Result<(), String> {
    check_range(
        key,
        [range[0] as f64, range[1] as f64],
        MIN_SHADE_GAMMA,
        MAX_SHADE_GAMMA,
    )
}

/// The decoding of a photo's display values: each value `v` (0–1) of a background photo
/// becomes `v^γ`, one γ per image drawn log-uniformly from a range. A camera encodes the
/// light it measures for display (≈ `v^(1/2.2)`); ipose's renderer writes linear light, and
/// a colour network run on images decoded at inference (`[train] infer_gamma`) sees every
/// photo decoded with the objects. Training with the photos decoded in some images (the
/// background, a photo-textured table, photo-textured distractors) shows it the photos
/// both ways, so that the decoding at inference no longer meets backgrounds darker and
/// harsher than any it trained on. The rendered shading is left as it is.
#[derive(Debug, Clone, PartialEq)]
pub struct PhotoTone {
    pub gamma: f32,
    /// `v^γ` of each 8-bit value `v / 255`.
    table: [f32; 256],
}

impl PhotoTone {
    /// γ drawn log-uniformly from `range`; `None` (and nothing drawn) for `[1, 1]`, the
    /// photos as they are, and no draw for any other single value.
    pub fn random(range: [f32; 2], rng: &mut StdRng) -> Option<Self> {
        if range == [1.0, 1.0] {
            return None;
        }
        Some(Self::new(log_uniform_power(range, rng)))
    }

    /// The decoding by the power `gamma` (> 0).
    pub fn new(gamma: f32) -> Self {
        Self {
            gamma,
            table: std::array::from_fn(|v| (v as f32 / 255.0).powf(gamma)),
        }
    }

    /// An 8-bit photo value, decoded (0–1).
    #[inline]
    pub fn byte(&self, v: u8) -> f32 {
        self.table[v as usize]
    }

    /// A photo value in [0, 1], decoded.
    #[inline]
    pub fn value(&self, v: f32) -> f32 {
        v.clamp(0.0, 1.0).powf(self.gamma)
    }
}

/// An 8-bit photo value as 0–1, through `tone` where there is one.
#[inline]
pub fn photo_value(v: u8, tone: Option<&PhotoTone>) -> f32 {
    match tone {
        Some(t) => t.byte(v),
        None => v as f32 / 255.0,
    }
}

/// Random lighting of a sample seen through world-to-camera `w2c` (world +z up): ambient
/// plus `cfg.lights` coloured directional lights, mostly from above and from the camera's
/// side, with a specular term.
pub fn random_lighting(cfg: &LightRanges, w2c: &Pose, rng: &mut StdRng) -> Lighting {
    {
        let up = w2c.rotation * Vector3::z();
        let n = rng.random_range(cfg.lights[0].max(1)..=cfg.lights[1].max(1));
        let tint = |rng: &mut StdRng| {
            [0; 3].map(|_| 1.0 + rng.random_range(-1.0..=1.0f32) * cfg.light_tint)
        };
        let lights = (0..n)
            .map(|_| {
                // Mostly from above and from the camera's side of the object.
                let dir = (up * rng.random_range(0.0..1.5)
                    + Vector3::new(
                        rng.random_range(-1.0..1.0),
                        rng.random_range(-1.0..1.0),
                        -rng.random_range(0.2..1.5),
                    ))
                .try_normalize(1e-9)
                .unwrap_or(-Vector3::z());
                let s =
                    rng.random_range(cfg.light_intensity[0]..=cfg.light_intensity[1]) / n as f32;
                let t = tint(rng);
                Light {
                    dir,
                    color: t.map(|c| c * s * 1.4),
                }
            })
            .collect();
        let a = rng.random_range(cfg.ambient[0]..=cfg.ambient[1]);
        let t = tint(rng);
        Lighting {
            ambient: t.map(|c| c * a),
            lights,
            specular: rng.random_range(cfg.specular[0]..=cfg.specular[1]),
            shininess: rng.random_range(5.0..60.0),
        }
    }
}

/// `stream.NAME = [min, max]` must satisfy `lo ≤ min ≤ max ≤ hi`; the error names the key.
pub fn check_range(name: &str, r: [f64; 2], lo: f64, hi: f64) -> Result<(), String> {
    if !(r[0] <= r[1] && r[0] >= lo && r[1] <= hi) {
        Err(format!(
            "stream.{name} = {r:?}: needs {lo} ≤ min ≤ max ≤ {hi}"
        ))
    } else {
        Ok(())
    }
}
