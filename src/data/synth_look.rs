//! `ipose synth`'s second image formation (`lighting = "lamps"`), for a split that shares
//! neither the training stream's nor the default `synth` look, so that choices between the
//! stream and the fixed pool of `synth` images are not judged by one of the two generators.
//!
//! What changes against the default (one directional light shading the display-encoded vertex
//! colours, pasted over a flat photo):
//! * **light**: 1–3 point lamps above the table with inverse-square falloff
//!   ([`crate::render::lamps`]), warm to cool white, a hemisphere ambient, Blinn–Phong
//!   highlights, and cast shadows from a perspective shadow map per lamp;
//! * **linear light**: albedos decoded by the display gamma, shaded, exposed so that the table
//!   centre gets a drawn irradiance, and encoded again;
//! * **the table in colour**: a photo laid flat on the table plane, seen in perspective, lit
//!   and shadowed like the objects, with the background photo beyond it;
//! * **a camera**: noise on every pixel, then an optional defocus blur and JPEG round trip
//!   (`blur_sigma`, `jpeg_quality` in [`super::synth::SynthConfig`], for both formations).

use image::{Rgb, RgbImage};
use nalgebra::{Point3, Vector3};
use rand::rngs::StdRng;
use rand::Rng;
use serde::{Deserialize, Serialize};

use std::borrow::Cow;

use super::synth::{noise, procedural_texture, Backgrounds, TablePlane};
use crate::base::camera::Intrinsics;
use crate::base::pose::Pose;
use crate::render::lamps::{Lamp, LampLighting};
use crate::render::{RenderItem, Renderer, ShadowMap};

/// Texels per side of a lamp's shadow map.
pub const LAMP_SHADOW_SIZE: u32 = 768;
/// A lamp's shadow map covers the objects' bounding sphere × this (shadows reach beyond the
/// objects on the table).
pub const LAMP_SHADOW_REACH: f64 = 1.6;
/// Largest half width (texels) of a lamp shadow's percentage-closer filter, drawn per lamp:
/// 0 = hard shadows.
pub const LAMP_SHADOW_FILTER_MAX: u32 = 2;
/// Warm (tungsten-like) and cool (daylight-like) lamp colours, linear RGB of unit mean.
pub const WARM_WHITE: [f32; 3] = [1.25, 0.98, 0.77];
pub const COOL_WHITE: [f32; 3] = [0.92, 1.0, 1.08];
/// The sky's and the floor's tint of the hemisphere ambient.
pub const SKY_TINT: [f32; 3] = [0.92, 0.98, 1.1];
pub const GROUND_TINT: [f32; 3] = [1.1, 1.0, 0.9];
/// The ground term's strength against the sky's.
pub const GROUND_SHARE: f32 = 0.35;

/// Which image formation `ipose synth` uses.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum SynthLighting {
    /// One directional light on the display-encoded vertex colours, objects over a photo.
    #[default]
    Lambert,
    /// Point lamps in linear light over a photo-textured table ([`SynthLamps`]).
    Lamps,
}

/// Settings of `lighting = "lamps"` (`[lamps]` in the config). Lengths in mm.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct SynthLamps {
    /// Lamps per image, inclusive range.
    pub count: [usize; 2],
    /// A lamp's height above the table.
    pub height_mm: [f64; 2],
    /// A lamp's horizontal distance from the table centre.
    pub offset_mm: [f64; 2],
    /// Share of the hemisphere ambient in the irradiance at the table centre.
    pub ambient_share: [f32; 2],
    /// Linear irradiance on the table centre after exposure (1 = a white surface there is
    /// white).
    pub exposure: [f32; 2],
    /// Specular reflectance and Blinn–Phong exponent.
    pub specular: [f32; 2],
    pub shininess: [f32; 2],
    /// Whether the lamps cast shadows.
    pub shadows: bool,
    /// One table photo spans this many mm of the table.
    pub table_photo_mm: [f64; 2],
    /// Display gamma: albedos and photos are decoded by it, the image encoded.
    pub gamma: f32,
}

impl Default for SynthLamps {
    fn default() -> Self {
        Self {
            count: [1, 3],
            height_mm: [600.0, 1500.0],
            offset_mm: [0.0, 900.0],
            ambient_share: [0.15, 0.4],
            exposure: [0.7, 1.1],
            specular: [0.0, 0.35],
            shininess: [8.0, 60.0],
            shadows: true,
            table_photo_mm: [400.0, 1200.0],
            gamma: 2.2,
        }
    }
}

impl SynthLamps {
    /// Checks every range; the error names the key.
    pub fn validate(&self) -> Result<(), String> {
        let ordered = |k: &str, a: f64, b: f64, lo: f64| {
            if !(a <= b && a >= lo && b.is_finite()) {
                Err(format!("lamps.{k} = [{a}, {b}]: needs {lo} ≤ min ≤ max"))
            } else {
                Ok(())
            }
        };
        ordered("count", self.count[0] as f64, self.count[1] as f64, 1.0)?;
        ordered("height_mm", self.height_mm[0], self.height_mm[1], 1.0)?;
        ordered("offset_mm", self.offset_mm[0], self.offset_mm[1], 0.0)?;
        let ordered_f32 = |k: &str, r: [f32; 2], lo: f64| ordered(k, r[0] as f64, r[1] as f64, lo);
        ordered_f32("ambient_share", self.ambient_share, 0.0)?;
        if self.ambient_share[1] >= 1.0 {
            return Err(format!(
                "lamps.ambient_share = {:?}: needs max < 1",
                self.ambient_share
            ));
        }
        ordered_f32("exposure", self.exposure, 1e-3)?;
        ordered_f32("specular", self.specular, 0.0)?;
        ordered_f32("shininess", self.shininess, 1.0)?;
        ordered(
            "table_photo_mm",
            self.table_photo_mm[0],
            self.table_photo_mm[1],
            1.0,
        )?;
        if !(self.gamma >= 0.1 && self.gamma <= 10.0) {
            return Err(format!(
                "lamps.gamma = {}: needs 0.1 ≤ gamma ≤ 10",
                self.gamma
            ));
        }
        Ok(())
    }
}

/// A photo laid flat on the table: world (x, y) in mm → texture, bilinear, linear light.
struct TablePhoto<'a> {
    img: Cow<'a, RgbImage>,
    /// Texels per mm, rotation (cos, sin) and offset (texels) of the world → texel map.
    scale: f64,
    rot: (f64, f64),
    offset: (f64, f64),
    /// Byte → linear value.
    decode: [f32; 256],
}

impl<'a> TablePhoto<'a> {
    fn new(
        backgrounds: &'a Backgrounds,
        span_mm: [f64; 2],
        decode: [f32; 256],
        rng: &mut StdRng,
    ) -> Self {
        let img = match backgrounds.random_photo(rng) {
            Some(p) => Cow::Borrowed(p),
            None => Cow::Owned(procedural_texture(256, 256, rng)),
        };
        let span = rng.random_range(span_mm[0]..=span_mm[1]);
        let ang = rng.random_range(0.0..std::f64::consts::TAU);
        Self {
            scale: img.width() as f64 / span,
            rot: (ang.cos(), ang.sin()),
            offset: (
                rng.random::<f64>() * img.width() as f64,
                rng.random::<f64>() * img.height() as f64,
            ),
            img,
            decode,
        }
    }

    /// Linear albedo at world point (x, y); the photo repeats, mirrored, beyond its edges.
    fn albedo(&self, x: f64, y: f64) -> [f32; 3] {
        let (c, s) = self.rot;
        let u = (c * x - s * y) * self.scale + self.offset.0;
        let v = (s * x + c * y) * self.scale + self.offset.1;
        let (w, h) = (self.img.width() as i64, self.img.height() as i64);
        let mirror = |i: i64, n: i64| {
            let m = i.rem_euclid(2 * n);
            if m < n {
                m
            } else {
                2 * n - 1 - m
            }
        };
        let (u0, v0) = (u.floor(), v.floor());
        let (fu, fv) = ((u - u0) as f32, (v - v0) as f32);
        let mut out = [0.0f32; 3];
        for (dy, wy) in [(0, 1.0 - fv), (1, fv)] {
            for (dx, wx) in [(0, 1.0 - fu), (1, fu)] {
                let px = self.img.get_pixel(
                    mirror(u0 as i64 + dx, w) as u32,
                    mirror(v0 as i64 + dy, h) as u32,
                );
                for (o, &b) in out.iter_mut().zip(&px.0) {
                    *o += wx * wy * self.decode[b as usize];
                }
            }
        }
        out
    }
}

/// The scene's lamps in the camera frame, exposed: the irradiance on the table centre (facing
/// up) is the drawn exposure.
fn random_lamps(cfg: &SynthLamps, w2c: &Pose, rng: &mut StdRng) -> LampLighting {
    let n = rng.random_range(cfg.count[0]..=cfg.count[1]);
    let lamps: Vec<Lamp> = (0..n)
        .map(|_| {
            let h = rng.random_range(cfg.height_mm[0]..=cfg.height_mm[1]);
            let r = rng.random_range(cfg.offset_mm[0]..=cfg.offset_mm[1]);
            let a = rng.random_range(0.0..std::f64::consts::TAU);
            let t = rng.random::<f32>();
            let power = rng.random_range(0.4..=1.0f32);
            Lamp {
                position: w2c * Point3::new(r * a.cos(), r * a.sin(), h),
                color: std::array::from_fn(|c| {
                    power * (t * WARM_WHITE[c] + (1.0 - t) * COOL_WHITE[c])
                }),
            }
        })
        .collect();
    let up = w2c.rotation * Vector3::z();
    let mut l = LampLighting {
        lamps,
        up,
        sky: [0.0; 3],
        ground: [0.0; 3],
        specular: rng.random_range(cfg.specular[0]..=cfg.specular[1]),
        shininess: rng.random_range(cfg.shininess[0]..=cfg.shininess[1]),
    };
    let centre = w2c * Point3::origin();
    let direct = l.irradiance(&centre, &up).max(1e-6);
    let share = rng.random_range(cfg.ambient_share[0]..=cfg.ambient_share[1]);
    // The sky term on a surface facing up is `sky`; make it `share` of the total there.
    let sky = direct * share / (1.0 - share);
    l.sky = SKY_TINT.map(|c| c * sky);
    l.ground = GROUND_TINT.map(|c| c * sky * GROUND_SHARE);
    let exposure = rng.random_range(cfg.exposure[0]..=cfg.exposure[1]);
    let gain = exposure / l.irradiance(&centre, &up).max(1e-6);
    for lamp in &mut l.lamps {
        lamp.color = lamp.color.map(|c| c * gain);
    }
    l.sky = l.sky.map(|c| c * gain);
    l.ground = l.ground.map(|c| c * gain);
    l
}

/// What [`lamp_image`] needs of the scene.
pub struct LampScene<'a> {
    pub items: &'a [RenderItem<'a>],
    /// The renderer holding the last render of `items`.
    pub renderer: &'a Renderer,
    pub k: &'a Intrinsics,
    pub w2c: &'a Pose,
    /// The table the objects stand on.
    pub table: &'a TablePlane,
    /// Centre and radius (mm, world frame) of the objects' bounding sphere.
    pub centre: Point3<f64>,
    pub radius: f64,
    /// Standard deviation of the sensor noise (0–255 scale).
    pub rgb_noise: f32,
}

/// The colour image of a scene under random lamps: objects and the photo-textured table lit
/// in linear light, the background photo beyond the table, sensor noise on every pixel.
pub fn lamp_image(
    scene: &LampScene,
    backgrounds: &Backgrounds,
    cfg: &SynthLamps,
    rng: &mut StdRng,
) -> RgbImage {
    let (k, w2c) = (scene.k, scene.w2c);
    let (w, h) = (k.width, k.height);
    let mut decode = [0.0f32; 256];
    for (i, d) in decode.iter_mut().enumerate() {
        *d = (i as f32 / 255.0).powf(cfg.gamma);
    }
    let lighting = random_lamps(cfg, w2c, rng);
    let background = backgrounds.sample(w, h, rng);
    let table = TablePhoto::new(backgrounds, cfg.table_photo_mm, decode, rng);
    let centre = w2c * scene.centre;
    // Drawn with or without shadows, so that turning them off changes nothing else.
    let filters: Vec<u32> = lighting
        .lamps
        .iter()
        .map(|_| rng.random_range(0..=LAMP_SHADOW_FILTER_MAX))
        .collect();
    let shadows: Vec<Option<ShadowMap>> = if cfg.shadows {
        lighting
            .lamps
            .iter()
            .zip(&filters)
            .map(|(l, &filter)| {
                ShadowMap::from_point(
                    scene.items,
                    &l.position,
                    &centre,
                    scene.radius * LAMP_SHADOW_REACH,
                    LAMP_SHADOW_SIZE,
                    filter,
                )
            })
            .collect()
    } else {
        Vec::new()
    };
    // Each lamp's share at a point past the shadow casters (one buffer for every pixel).
    let mut vis = vec![1.0f32; shadows.len()];
    let visible = |vis: &mut Vec<f32>, p: &Point3<f64>| {
        for (v, s) in vis.iter_mut().zip(&shadows) {
            *v = s.as_ref().map_or(1.0, |s| s.visibility(p));
        }
    };
    let encode = 1.0 / cfg.gamma;
    let up = lighting.up;
    let mut img = RgbImage::new(w, h);
    for y in 0..h {
        for x in 0..w {
            let lin = if let Some(sp) = scene.renderer.surface_point(scene.items, k, x, y) {
                let albedo = sp.albedo.map(|a| a.clamp(0.0, 1.0).powf(cfg.gamma));
                visible(&mut vis, &sp.position);
                Some(lighting.shade(&sp.position, &sp.normal, albedo, &vis))
            } else {
                scene.table.hit(k, x, y).map(|(s, hit)| {
                    let p = Point3::from(k.ray(x as f64, y as f64) * s);
                    let albedo = table.albedo(hit.x, hit.y);
                    visible(&mut vis, &p);
                    lighting.shade(&p, &up, albedo, &vis)
                })
            };
            let px = match lin {
                Some(c) => c.map(|v| v.clamp(0.0, 1.0).powf(encode) * 255.0),
                None => background.get_pixel(x, y).0.map(|v| v as f32),
            };
            let px = px.map(|v| (v + scene.rgb_noise * noise(rng)).round().clamp(0.0, 255.0) as u8);
            img.put_pixel(x, y, Rgb(px));
        }
    }
    img
}

#[cfg(test)]
mod tests {
    use rand::SeedableRng;

    use super::*;
    use crate::base::pose::Pose;
    use crate::data::builtin::builtin_models;
    use crate::data::synth::{place_objects, random_camera, render_image, SynthConfig, SynthImage};

    /// A small image (160×120) of the built-in objects on the table under lamps.
    fn scene(cfg: &SynthConfig, seed: u64) -> SynthImage {
        let models = builtin_models();
        let k = Intrinsics::linemod().scaled(0.25);
        let bg = Backgrounds::load(None).unwrap();
        let mut rng = StdRng::seed_from_u64(seed);
        let placements = place_objects(&models, 3, cfg, &mut rng);
        let w2c: Pose = random_camera(cfg, &mut rng);
        render_image(&models, &placements, &w2c, &k, &bg, cfg, &mut rng)
    }

    fn lamps_cfg() -> SynthConfig {
        SynthConfig {
            lighting: SynthLighting::Lamps,
            elevation_deg: [40.0, 60.0],
            distance_mm: [700.0, 800.0],
            lamps: SynthLamps {
                count: [2, 2],
                height_mm: [500.0, 700.0],
                offset_mm: [200.0, 400.0],
                ..Default::default()
            },
            ..Default::default()
        }
    }

    fn grey(p: &Rgb<u8>) -> i32 {
        p.0.iter().map(|&v| v as i32).sum()
    }

    #[test]
    fn lamp_shadows_only_darken_and_masks_do_not_depend_on_the_light() {
        let on = scene(&lamps_cfg(), 5);
        let mut cfg = lamps_cfg();
        cfg.lamps.shadows = false;
        let off = scene(&cfg, 5);
        let (mut darker, mut lighter) = (0, 0);
        for (a, b) in on.rgb.pixels().zip(off.rgb.pixels()) {
            let d = grey(a) - grey(b);
            if d < -30 {
                darker += 1;
            }
            if d > 3 {
                lighter += 1;
            }
        }
        let n = (on.rgb.width() * on.rgb.height()) as usize;
        assert_eq!(lighter, 0, "a shadow brightened a pixel");
        assert!(darker > n / 200, "only {darker} of {n} pixels in shadow");
        // The same scene under the default Lambert light: the same masks and poses.
        let lambert = scene(
            &SynthConfig {
                lighting: SynthLighting::Lambert,
                ..lamps_cfg()
            },
            5,
        );
        assert_eq!(lambert.masks_visib.len(), on.masks_visib.len());
        for (a, b) in lambert.masks_visib.iter().zip(&on.masks_visib) {
            assert_eq!(a.data, b.data);
        }
        assert!(on.masks_visib.iter().any(|m| m.count() > 50));
        // And a different image.
        let diff = lambert
            .rgb
            .pixels()
            .zip(on.rgb.pixels())
            .filter(|(a, b)| (grey(a) - grey(b)).abs() > 30)
            .count();
        assert!(
            diff > n / 4,
            "lamps and Lambert differ in only {diff} of {n} pixels"
        );
    }

    #[test]
    fn the_same_seed_gives_the_same_image_and_defocus_smooths_it() {
        let a = scene(&lamps_cfg(), 9);
        let b = scene(&lamps_cfg(), 9);
        assert_eq!(a.rgb.as_raw(), b.rgb.as_raw());
        let variation = |img: &RgbImage| -> i64 {
            img.rows()
                .flat_map(|row| {
                    let row: Vec<i32> = row.map(grey).collect();
                    (1..row.len())
                        .map(move |i| (row[i] - row[i - 1]).abs() as i64)
                        .collect::<Vec<_>>()
                })
                .sum()
        };
        let blurred = scene(
            &SynthConfig {
                blur_sigma: [1.5, 1.5],
                jpeg_quality: Some([80, 80]),
                ..lamps_cfg()
            },
            9,
        );
        let (va, vb) = (variation(&a.rgb), variation(&blurred.rgb));
        assert!(
            vb * 2 < va,
            "blurred variation {vb} not under half of sharp {va}"
        );
    }

    #[test]
    fn bad_lamp_and_camera_settings_are_errors_naming_the_key() {
        let mut cfg = lamps_cfg();
        cfg.lamps.count = [0, 2];
        let e = cfg.validate().unwrap_err().to_string();
        assert!(e.contains("lamps.count"), "{e}");
        let mut cfg = lamps_cfg();
        cfg.lamps.ambient_share = [0.2, 1.0];
        let e = cfg.validate().unwrap_err().to_string();
        assert!(e.contains("lamps.ambient_share"), "{e}");
        let cfg = SynthConfig {
            jpeg_quality: Some([0, 50]),
            ..Default::default()
        };
        assert!(cfg
            .validate()
            .unwrap_err()
            .to_string()
            .contains("jpeg_quality"));
        let cfg = SynthConfig {
            blur_sigma: [1.0, 0.5],
            ..Default::default()
        };
        assert!(cfg
            .validate()
            .unwrap_err()
            .to_string()
            .contains("blur_sigma"));
        // Lamp settings are checked only when the lamps are used.
        let mut cfg = SynthConfig::default();
        cfg.lamps.count = [0, 2];
        assert!(cfg.validate().is_ok());
    }
}
