//! The segmentation network's endless stream: whole images at network resolution, each a
//! new random scene, with every instance's mask and box.
//!
//! Two kinds of scene, as in the paper's training data:
//! * **tabletop**: 1–8 target objects (and non-target distractors) standing upright on a table
//!   at random positions, seen from the upper hemisphere; in `occlusion_prob` of the images
//!   one object gets the object-centric occluders (other objects on the ground plane in the
//!   90° cone in front of it, towards the camera);
//! * **pasted**: objects at random 3D orientations and image positions over a photo (the
//!   paper's objects-on-photos composites).
//!
//! Both are rendered straight at network resolution through intrinsics scaled from the
//! dataset's camera with a random focal factor and principal-point shift (scale and crop
//! augmentation), lit with random ambient and coloured lights with a specular term, with
//! random material gains, over a random photo crop (or a procedural texture), then passed
//! through the camera-response randomisation of [`crate::data::appearance`]. Masks are the
//! rendered instance labels, so they match the image exactly.
//!
//! For a network with depth input the same scene is also rendered as depth (objects, table,
//! sometimes a floor or a wall beyond) through the coordinate stream's sensor model at a
//! per-image strength, and appended to the input as the network's depth planes; the colour
//! is blanked in `rgb_dropout` of those images. RGB networks get exactly the images they got
//! before (the depth's random draws come after the colour's).
//!
//! In `shadow_prob` of the images the lights cast shadows ([`crate::render::ShadowMap`]: each
//! directional light's map of the objects, soft-edged by a filter of random width) on the
//! table and on the objects; the ambient term fills them.
//!
//! With `photo_gamma` the photos an image takes (its background, a photo-textured table, the
//! distractors' photo patches) are decoded by a power drawn per image
//! ([`crate::nets::common::look::PhotoTone`]), as the decoding at inference decodes them.
//!
//! Sample `i` depends only on the seed and `i`.

use std::f64::consts::{FRAC_PI_4, TAU};

use anyhow::{anyhow, bail, Result};
use nalgebra::{Isometry3, Point3, Translation3, UnitQuaternion, Vector3};
use rand::rngs::StdRng;
use rand::{Rng, SeedableRng};

use crate::base::camera::Intrinsics;
use crate::base::mesh::Mesh;
use crate::base::object::ObjectModel;
use crate::base::pose::{look_at, random_rotation, Pose};
use crate::data::appearance::{augment, depth_sensor, luma_601, DepthSensorConfig};
use crate::data::synth::{footprint_radius, Backgrounds};
use crate::nets::common::look::{
    photo_value, random_lighting, toned, LightRanges, Material, PhotoTone, ShadeTone, MAX_LIGHTS,
};
use crate::nets::common::stream::{sub_rng, SampleSource};
use crate::nets::seg::loss::{SegSample, SegTarget};
use crate::render::{RenderItem, RenderOptions, Renderer, ShadowMap};

mod config;
pub use config::{SegStreamConfig, SEG_ALBEDO_GAMMA};

/// Faces of each object's mesh as the stream renders it (a 256×192 image gains nothing from
/// more).
pub const SEG_STREAM_FACES: usize = 3000;
/// Draws per sample before giving up.
const MAX_DRAWS: usize = 16;
/// Seed domain of the segmentation stream.
const SEG_SALT: u64 = 0x5E6_57EA;
/// Seed domain of held-out in-domain validation images.
const SEG_VAL_SALT: u64 = 0x5E6_7A11;
/// Side of the table texture (pixels).
const TABLE_TEXTURE: u32 = 128;
/// Side (texels) of a shadow map: a map 0.5 m across (the objects' sphere × [`SHADOW_REACH`])
/// has texels of about 2 mm.
const SHADOW_MAP_PX: u32 = 256;
/// A shadow map covers the objects' bounding sphere × this, so that the shadows of a low
/// light, cast beyond the objects onto the table, stay on the map.
const SHADOW_REACH: f64 = 2.0;
/// Half width (texels) of the shadows' percentage-closer filter, drawn per image: 0 = hard
/// edges (one small light), 3 = a 7×7-texel penumbra (a lamp shade, a window).
const SHADOW_FILTER_TEXELS: [u32; 2] = [0, 3];
/// Side (texels) of a photo-textured distractor's patch.
const DISTRACTOR_TEXTURE: usize = 64;
/// Photo pixels a distractor's patch is cut from (range of its side).
const DISTRACTOR_PATCH_PX: [f64; 2] = [40.0, 320.0];
/// The patch spans this range of multiples of the distractor's footprint diameter.
const DISTRACTOR_PATCH_SPAN: [f64; 2] = [0.3, 1.5];
/// Distractor shapes made from the built-in objects not among the targets.
const DISTRACTOR_VARIANTS: usize = 3;
/// Seed domain of the random distractor shapes (`distractor_shapes`).
const RANDOM_SHAPE_SALT: u64 = 0x5A9_E5ED;
/// Depth beyond this (mm) is out of the sensor's range: missing.
pub(super) const MAX_SENSOR_DEPTH_MM: f64 = 5000.0;

struct Shape {
    mesh: Mesh,
    /// Model-frame centre of the bounding box and base height (`min_z`).
    centre: Point3<f64>,
    min_z: f64,
    radius: f64,
    cullable: bool,
}

impl Shape {
    fn of(m: &ObjectModel, faces: usize) -> Self {
        let mesh = m.mesh.decimated(faces);
        Self {
            centre: Point3::from(m.info.min() + m.info.size() / 2.0),
            min_z: m.info.min_z,
            radius: footprint_radius(m),
            cullable: m.cullable,
            mesh,
        }
    }
}

/// Everything the generator is built from.
pub struct SegGeneratorSpec<'a> {
    pub cfg: SegStreamConfig,
    /// Network input size.
    pub width: usize,
    pub height: usize,
    /// The dataset's camera at full resolution.
    pub k: Intrinsics,
    /// Target objects, in class order.
    pub models: &'a [ObjectModel],
    /// Non-target shapes (any models; they get random colours).
    pub distractors: Vec<ObjectModel>,
    pub backgrounds: Backgrounds,
    pub seed: u64,
    /// Render depth too (the network's depth planes follow the RGB in each input).
    pub depth: bool,
    /// With `depth`: the relief planes to add ([`crate::nets::seg::net::SegNetConfig::reliefs`]).
    pub reliefs: Vec<crate::nets::seg::input::Relief>,
    /// The planes to add after the colour ([`crate::nets::seg::net::SegNetConfig::colour_planes`]).
    pub colour: crate::nets::seg::input::ColourPlanes,
}

/// The segmentation stream's generator.
pub struct SegGenerator {
    pub cfg: SegStreamConfig,
    lights: LightRanges,
    pub width: usize,
    pub height: usize,
    k: Intrinsics,
    /// Width of the dataset's images.
    full_width: u32,
    targets: Vec<Shape>,
    distractors: Vec<Shape>,
    backgrounds: Backgrounds,
    pub seed: u64,
    depth: bool,
    reliefs: Vec<crate::nets::seg::input::Relief>,
    colour: crate::nets::seg::input::ColourPlanes,
}

/// An object drawn in an image.
#[derive(Debug, Clone)]
pub struct DrawnObject {
    /// Class (index into the target models), `None` for a distractor.
    pub class: Option<usize>,
    pub pose: Pose,
    /// Rendered pixels of this object at network resolution (row-major).
    pub pixels: usize,
}

/// A sample with what made it: the image as drawn, its intrinsics and the objects.
pub struct SegInspection {
    pub sample: SegSample,
    pub rgb: image::RgbImage,
    pub k: Intrinsics,
    pub objects: Vec<DrawnObject>,
    /// Which object (index into `objects`) each pixel shows, if any.
    pub labels: Vec<Option<usize>>,
    /// The depth image as the sensor gave it (mm, 0 = missing), when the stream renders depth.
    pub depth: Option<Vec<f32>>,
}

/// A distractor shape of `mesh` in one flat `colour`.
fn flat_distractor(mut mesh: Mesh, colour: [f32; 3]) -> Shape {
    mesh.colors.iter_mut().for_each(|c| *c = colour);
    Shape::of(
        &ObjectModel::new(0, "distractor", mesh, None),
        SEG_STREAM_FACES,
    )
}

/// The texel of a photo-textured distractor at a surface point: the model-frame point
/// projected along its normal's dominant axis (tri-planar), wrapped on the
/// [`DISTRACTOR_TEXTURE`]² patch at `per_mm` texels per mm.
fn photo_texel(
    patch: &[[f32; 3]],
    per_mm: f64,
    pose: &Pose,
    sp: &crate::render::SurfacePoint,
) -> [f32; 3] {
    let p = pose.inverse_transform_point(&sp.position);
    let n = pose.rotation.inverse() * sp.normal;
    let (a, b) = if n.x.abs() >= n.y.abs() && n.x.abs() >= n.z.abs() {
        (p.y, p.z)
    } else if n.y.abs() >= n.z.abs() {
        (p.x, p.z)
    } else {
        (p.x, p.y)
    };
    let t = DISTRACTOR_TEXTURE as f64;
    let u = ((a * per_mm).rem_euclid(t) as usize).min(DISTRACTOR_TEXTURE - 1);
    let v = ((b * per_mm).rem_euclid(t) as usize).min(DISTRACTOR_TEXTURE - 1);
    patch[v * DISTRACTOR_TEXTURE + u]
}

impl SegGenerator {
    pub fn new(spec: SegGeneratorSpec) -> Result<Self> {
        spec.cfg.validate().map_err(|e| anyhow!("config: {e}"))?;
        if spec.models.is_empty() {
            bail!("the segmentation stream needs at least one target object");
        }
        let sx = spec.width as f64 / spec.k.width as f64;
        let sy = spec.height as f64 / spec.k.height as f64;
        let k = Intrinsics {
            fx: spec.k.fx * sx,
            fy: spec.k.fy * sy,
            cx: (spec.k.cx + 0.5) * sx - 0.5,
            cy: (spec.k.cy + 0.5) * sy - 0.5,
            width: spec.width as u32,
            height: spec.height as u32,
        };
        let targets = spec
            .models
            .iter()
            .map(|m| Shape::of(m, SEG_STREAM_FACES))
            .collect();
        // Distractors: each shape at a few non-uniform scales, in one random colour each.
        let mut rng = StdRng::seed_from_u64(spec.seed ^ 0xD15_7AC7);
        let mut distractors = Vec::new();
        for m in &spec.distractors {
            for _ in 0..DISTRACTOR_VARIANTS {
                let s = [0; 3].map(|_| rng.random_range(0.5..1.6));
                let c = [0; 3].map(|_| rng.random_range(0.05..0.95f32));
                let mut mesh = m.mesh.decimated(SEG_STREAM_FACES);
                for v in &mut mesh.vertices {
                    v.x *= s[0];
                    v.y *= s[1];
                    v.z *= s[2];
                }
                distractors.push(flat_distractor(mesh, c));
            }
        }
        // Random shapes (from their own seed domain, so the built-in variants above are the
        // same with or without them), one flat colour each as above.
        let mut rng = StdRng::seed_from_u64(spec.seed ^ RANDOM_SHAPE_SALT);
        for _ in 0..spec.cfg.distractor_shapes {
            let mesh = crate::data::builtin::random_shape(&mut rng);
            let c = [0; 3].map(|_| rng.random_range(0.05..0.95f32));
            distractors.push(flat_distractor(mesh, c));
        }
        Ok(Self {
            lights: spec.cfg.light_ranges(),
            cfg: spec.cfg,
            width: spec.width,
            height: spec.height,
            k,
            full_width: spec.k.width,
            targets,
            distractors,
            backgrounds: spec.backgrounds,
            seed: spec.seed,
            depth: spec.depth,
            reliefs: spec.reliefs,
            colour: spec.colour,
        })
    }

    /// Number of distractor shapes an image's distractors are picked from (the built-in
    /// shapes' variants and the random shapes).
    pub fn distractor_shapes(&self) -> usize {
        self.distractors.len()
    }

    /// Training image `i`.
    pub fn sample(&self, i: u64) -> Result<SegSample> {
        self.inspect(i, false).map(|x| x.sample)
    }

    /// Image `i` with what was drawn; `validation` draws from a seed domain training never
    /// uses.
    pub fn inspect(&self, i: u64, validation: bool) -> Result<SegInspection> {
        let salt = if validation { SEG_VAL_SALT } else { SEG_SALT };
        let mut rng = sub_rng(self.seed, i, salt);
        let mut r = Renderer::new();
        for _ in 0..MAX_DRAWS {
            if let Some(x) = self.draw(&mut r, &mut rng) {
                return Ok(x);
            }
        }
        bail!("could not draw a segmentation image with a visible object in {MAX_DRAWS} tries")
    }

    fn draw(&self, r: &mut Renderer, rng: &mut StdRng) -> Option<SegInspection> {
        let cfg = &self.cfg;
        let (w, h) = (self.width, self.height);
        let f = rng.random_range(cfg.focal_jitter[0]..=cfg.focal_jitter[1]);
        let k = Intrinsics {
            fx: self.k.fx * f,
            fy: self.k.fy * f,
            cx: self.k.cx + rng.random_range(-1.0..=1.0) * cfg.center_shift * w as f64,
            cy: self.k.cy + rng.random_range(-1.0..=1.0) * cfg.center_shift * h as f64,
            ..self.k
        };
        let n_t = rng.random_range(cfg.objects[0]..=cfg.objects[1]);
        let n_d = if self.distractors.is_empty() {
            0
        } else {
            rng.random_range(cfg.distractors[0]..=cfg.distractors[1])
        };
        // (shape, class) of each object to draw.
        let mut picks: Vec<(&Shape, Option<usize>)> = (0..n_t)
            .map(|_| {
                let c = rng.random_range(0..self.targets.len());
                (&self.targets[c], Some(c))
            })
            .collect();
        picks.extend((0..n_d).map(|_| {
            (
                &self.distractors[rng.random_range(0..self.distractors.len())],
                None,
            )
        }));
        let pasted = rng.random::<f64>() < cfg.paste_prob;
        // The decoding of this image's photos (none, and nothing drawn, when off; none to
        // apply without photos).
        let photo_tone =
            PhotoTone::random(cfg.photo_gamma, rng).filter(|_| self.backgrounds.has_photos());
        let photo_tone = photo_tone.as_ref();
        let (placed, w2c) = if pasted {
            self.pasted(&picks, &k, rng)
        } else {
            self.tabletop(&picks, rng)
        };
        // Tabletop scenes stand on a textured table of finite size (the photo shows beyond).
        let table = (!pasted).then(|| {
            let spread = placed
                .iter()
                .map(|(s, _, p)| (w2c.inverse() * p).translation.vector.xy().norm() + s.radius)
                .fold(0.0, f64::max);
            let half = [0; 2].map(|_| spread * rng.random_range(1.2..4.0) + 100.0);
            // (texture, whether it is a photo's)
            let tex = if rng.random::<bool>() {
                (
                    self.backgrounds.sample(TABLE_TEXTURE, TABLE_TEXTURE, rng),
                    self.backgrounds.has_photos(),
                )
            } else {
                (
                    crate::data::synth::procedural_texture(TABLE_TEXTURE, TABLE_TEXTURE, rng),
                    false,
                )
            };
            // Texture pixels per mm, and a brightness towards a white table.
            let per_mm = TABLE_TEXTURE as f64 / (rng.random_range(0.5..2.0) * half[0].max(half[1]));
            let lift = rng.random_range(0.0..0.6f32);
            (half, tex, per_mm, lift)
        });
        if placed.is_empty() {
            return None;
        }
        // Photo-textured distractors: each a patch and its texels per mm.
        let photo_textures: Vec<Option<(Vec<[f32; 3]>, f64)>> = placed
            .iter()
            .map(|(s, class, _)| {
                (class.is_none()
                    && cfg.distractor_photo_prob > 0.0
                    && rng.random::<f64>() < cfg.distractor_photo_prob)
                    .then(|| {
                        let side =
                            rng.random_range(DISTRACTOR_PATCH_PX[0]..=DISTRACTOR_PATCH_PX[1]);
                        let mut patch =
                            self.backgrounds.sample_patch(DISTRACTOR_TEXTURE, side, rng);
                        if let Some(t) = photo_tone {
                            patch.iter_mut().for_each(|c| *c = c.map(|v| t.value(v)));
                        }
                        let span = 2.0
                            * s.radius.max(1.0)
                            * rng.random_range(DISTRACTOR_PATCH_SPAN[0]..=DISTRACTOR_PATCH_SPAN[1]);
                        (patch, DISTRACTOR_TEXTURE as f64 / span)
                    })
            })
            .collect();
        let items: Vec<RenderItem> = placed
            .iter()
            .enumerate()
            .map(|(i, (s, _, p))| RenderItem {
                mesh: &s.mesh,
                pose: *p,
                label: i as u16 + 1,
            })
            .collect();
        let cull = placed.iter().all(|(s, _, _)| s.cullable);
        r.render(
            &items,
            &k,
            &RenderOptions {
                cull_back_faces: cull,
                ..Default::default()
            },
        );
        let np = w * h;
        let mut labels = vec![None; np];
        let mut counts = vec![0usize; placed.len()];
        for y in 0..h {
            for x in 0..w {
                let l = r.label(x as u32, y as u32) as usize;
                if l > 0 && l <= placed.len() {
                    labels[y * w + x] = Some(l - 1);
                    counts[l - 1] += 1;
                }
            }
        }
        let mut targets = Vec::new();
        for (i, (_, class, _)) in placed.iter().enumerate() {
            let Some(c) = class else { continue };
            if counts[i] < cfg.min_pixels {
                continue;
            }
            let mask: Vec<bool> = labels.iter().map(|l| *l == Some(i)).collect();
            targets.push(SegTarget {
                class: *c,
                bbox: mask_box(&mask, w),
                mask,
            });
        }
        if targets.is_empty() {
            return None;
        }
        // Shading over a background photo.
        let lighting = random_lighting(&self.lights, &w2c, rng);
        let materials: Vec<Material> = (0..items.len())
            .map(|_| Material::random(cfg.albedo_jitter, cfg.albedo_gamma, rng))
            .collect();
        let bg = self.backgrounds.sample(w as u32, h as u32, rng);
        // Cast shadows: one map per light of the objects as they stand. Drawn only when asked
        // for, so a stream without them draws what it drew before; both draws are made
        // whether or not the image gets shadows, so the rest of the image does not depend on
        // whether it did.
        let shadowed = (cfg.shadow_prob > 0.0).then(|| {
            let on = rng.random::<f64>() < cfg.shadow_prob;
            let filter = rng.random_range(SHADOW_FILTER_TEXELS[0]..=SHADOW_FILTER_TEXELS[1]);
            (on, filter)
        });
        let shadows: Vec<Option<ShadowMap>> = match shadowed {
            Some((true, filter)) => {
                let centre = Point3::from(
                    placed
                        .iter()
                        .map(|(_, _, p)| p.translation.vector)
                        .sum::<Vector3<f64>>()
                        / placed.len() as f64,
                );
                let radius = placed
                    .iter()
                    .map(|(s, _, p)| (p.translation.vector - centre.coords).norm() + s.radius)
                    .fold(0.0, f64::max);
                lighting
                    .lights
                    .iter()
                    .map(|l| {
                        ShadowMap::new(
                            &items,
                            &l.dir,
                            &centre,
                            radius * SHADOW_REACH,
                            SHADOW_MAP_PX,
                            filter,
                        )
                    })
                    .collect()
            }
            _ => Vec::new(),
        };
        let visible = |p: &Point3<f64>| {
            let mut v = [1.0f32; MAX_LIGHTS];
            for (vi, m) in v.iter_mut().zip(&shadows) {
                if let Some(m) = m {
                    *vi = m.visibility(p);
                }
            }
            v
        };
        // The camera's (or another renderer's) tone curve of what is rendered, one per image.
        let tone = ShadeTone::random(cfg.shade_gamma, rng);
        let mut buf: Vec<[f32; 3]> = bg
            .pixels()
            .map(|p| p.0.map(|v| photo_value(v, photo_tone)))
            .collect();
        let c2w = w2c.inverse();
        let up_cam = w2c.rotation * Vector3::z();
        // Clean depth (mm) and albedo luminance of what each pixel shows (depth only).
        let mut depth = vec![0f32; if self.depth { np } else { 0 }];
        let mut lum = vec![1f32; depth.len()];
        for y in 0..h as u32 {
            for x in 0..w as u32 {
                if let Some((half, (tex, tex_photo), per_mm, lift)) = &table {
                    if labels[y as usize * w + x as usize].is_none() {
                        let dir = c2w.rotation * k.ray(x as f64, y as f64);
                        let cam = c2w.translation.vector;
                        if dir.z < -1e-9 {
                            let t = -cam.z / dir.z;
                            let p = cam + dir * t;
                            if p.x.abs() < half[0] && p.y.abs() < half[1] {
                                let (tw, th) = (tex.width() as f64, tex.height() as f64);
                                let u = ((p.x + half[0]) * per_mm).rem_euclid(tw) as u32;
                                let v = ((p.y + half[1]) * per_mm).rem_euclid(th) as u32;
                                let c = tex
                                    .get_pixel(u.min(tex.width() - 1), v.min(tex.height() - 1))
                                    .0;
                                let decode = photo_tone.filter(|_| *tex_photo);
                                let alb = c.map(|v| photo_value(v, decode) * (1.0 - lift) + lift);
                                let sp = crate::render::SurfacePoint {
                                    item: 0,
                                    albedo: alb,
                                    normal: up_cam,
                                    position: Point3::from(w2c.rotation * (dir * t)),
                                };
                                buf[y as usize * w + x as usize] = toned(
                                    lighting.shade_visible(&sp, alb, &visible(&sp.position)),
                                    tone.as_ref(),
                                );
                                if self.depth {
                                    let i = y as usize * w + x as usize;
                                    depth[i] = sp.position.z as f32;
                                    lum[i] = luma_601(alb);
                                }
                            }
                        }
                    }
                }
                if let Some(mut sp) = r.surface_point(&items, &k, x, y) {
                    if let Some((patch, per_mm)) = &photo_textures[sp.item] {
                        sp.albedo = photo_texel(patch, *per_mm, &items[sp.item].pose, &sp);
                    }
                    let alb = materials[sp.item].albedo(sp.albedo);
                    buf[y as usize * w + x as usize] = toned(
                        lighting.shade_visible(&sp, alb, &visible(&sp.position)),
                        tone.as_ref(),
                    );
                    if self.depth {
                        let i = y as usize * w + x as usize;
                        depth[i] = sp.position.z as f32;
                        lum[i] = luma_601(alb);
                    }
                }
            }
        }
        // Blur radii are in image pixels; a network pixel spans several.
        let scale = (self.full_width as f32 / w as f32).max(1.0);
        let rgb = augment(&mut buf, w, h, scale, &cfg.appearance, rng);
        let mut input = crate::nets::seg::input::normalise_image(&rgb);
        self.colour.push(&mut input, w, h);
        let depth = if self.depth {
            if rng.random::<f64>() < cfg.far_depth_prob {
                self.far_depth(&mut depth, &k, &w2c, pasted, rng);
            }
            let [lo, hi] = cfg.sensor_strength;
            let s = if hi > lo {
                rng.random_range(lo..=hi)
            } else {
                lo
            };
            let sensor = DepthSensorConfig {
                noise_mm: cfg.depth_sensor.noise_mm.map(|v| v * s),
                edge_drop_prob: cfg.depth_sensor.edge_drop_prob * s,
                dark_drop_prob: cfg.depth_sensor.dark_drop_prob * s,
                dropout: cfg.depth_sensor.dropout * s,
                ..cfg.depth_sensor.clone()
            };
            depth_sensor(&mut depth, &lum, w, h, &sensor, rng);
            if rng.random::<f64>() < cfg.rgb_dropout {
                input.fill(0.0);
            }
            input.extend(
                crate::nets::seg::input::depth_input(&depth, w, h, w, h, &self.reliefs).ok()?,
            );
            Some(depth)
        } else {
            None
        };
        let objects = placed
            .iter()
            .zip(&counts)
            .map(|((_, c, p), &n)| DrawnObject {
                class: *c,
                pose: *p,
                pixels: n,
            })
            .collect();
        Some(SegInspection {
            sample: SegSample { input, targets },
            rgb,
            k,
            objects,
            labels,
            depth,
        })
    }

    /// Fills the pixels without depth with what lies beyond the scene: for a tabletop, a
    /// floor (world plane z = −drop) below the table; for pasted objects, a wall facing the
    /// camera (tilted by up to ±27° about each image axis) 0.1–1 m behind the farthest
    /// surface. Depth past the sensor's range stays missing.
    fn far_depth(
        &self,
        depth: &mut [f32],
        k: &Intrinsics,
        w2c: &Pose,
        pasted: bool,
        rng: &mut StdRng,
    ) {
        let w = self.width;
        if pasted {
            let far = depth.iter().copied().fold(0f32, f32::max) as f64;
            let z0 = far + rng.random_range(100.0..1000.0);
            // Plane n·X = z0 with n = (a, b, 1): depth along the ray (x', y', 1) is z0 / (a·x' + b·y' + 1).
            let (a, b) = (rng.random_range(-0.5..0.5), rng.random_range(-0.5..0.5));
            for (i, d) in depth.iter_mut().enumerate() {
                if *d > 0.0 {
                    continue;
                }
                let ray = k.ray((i % w) as f64, (i / w) as f64);
                let den = a * ray.x + b * ray.y + 1.0;
                let z = z0 / den;
                if den > 1e-3 && z < MAX_SENSOR_DEPTH_MM {
                    *d = z as f32;
                }
            }
        } else {
            let drop = rng.random_range(self.cfg.floor_drop_mm[0]..=self.cfg.floor_drop_mm[1]);
            let c2w = w2c.inverse();
            let cam = c2w.translation.vector;
            for (i, d) in depth.iter_mut().enumerate() {
                if *d > 0.0 {
                    continue;
                }
                let ray = k.ray((i % w) as f64, (i / w) as f64);
                let dir = c2w.rotation * ray;
                if dir.z < -1e-9 {
                    // ray.z = 1: the ray parameter is the camera depth.
                    let z = -(cam.z + drop) / dir.z;
                    if z < MAX_SENSOR_DEPTH_MM {
                        *d = z as f32;
                    }
                }
            }
        }
    }

    /// Objects at random orientations and image positions in front of the camera.
    #[allow(clippy::type_complexity)]
    fn pasted<'s>(
        &self,
        picks: &[(&'s Shape, Option<usize>)],
        k: &Intrinsics,
        rng: &mut StdRng,
    ) -> (Vec<(&'s Shape, Option<usize>, Pose)>, Pose) {
        let cfg = &self.cfg;
        let placed = picks
            .iter()
            .map(|&(s, c)| {
                let rot = random_rotation(rng);
                let z = log_uniform(rng, cfg.distance_mm);
                let u = rng.random_range(0.05..0.95) * k.width as f64;
                let v = rng.random_range(0.05..0.95) * k.height as f64;
                let p = k.backproject(u, v, z);
                let t = p.coords - rot * s.centre.coords;
                (s, c, Isometry3::from_parts(Translation3::from(t), rot))
            })
            .collect();
        // "Up" is the image's up direction (camera −y).
        let w2c = Isometry3::from_parts(
            Translation3::identity(),
            UnitQuaternion::from_axis_angle(&Vector3::x_axis(), std::f64::consts::FRAC_PI_2),
        );
        (placed, w2c)
    }

    /// Objects standing on a table (world z = 0) at random positions, seen from the upper
    /// hemisphere; with `occlusion_prob`, object-centric occluders in front of one of them.
    #[allow(clippy::type_complexity)]
    fn tabletop<'s>(
        &self,
        picks: &[(&'s Shape, Option<usize>)],
        rng: &mut StdRng,
    ) -> (Vec<(&'s Shape, Option<usize>, Pose)>, Pose) {
        let cfg = &self.cfg;
        let standing = |s: &Shape, yaw: f64, at: (f64, f64)| -> Pose {
            let base = Vector3::new(s.centre.x, s.centre.y, s.min_z);
            let rot = UnitQuaternion::from_axis_angle(&Vector3::z_axis(), yaw);
            Isometry3::from_parts(
                Translation3::from(Vector3::new(at.0, at.1, 0.0) - rot * base),
                rot,
            )
        };
        let mean_r = picks.iter().map(|(s, _)| s.radius).sum::<f64>() / picks.len() as f64;
        let spread = mean_r * (1.0 + 1.3 * (picks.len() as f64).sqrt());
        let mut spots: Vec<(usize, (f64, f64))> = Vec::new();
        let clear = |spots: &[(usize, (f64, f64))], at: (f64, f64), r: f64| {
            spots.iter().all(|(j, p)| {
                ((p.0 - at.0).powi(2) + (p.1 - at.1).powi(2)).sqrt() > picks[*j].0.radius + r
            })
        };
        let az = rng.random_range(0.0..TAU);
        for (i, (s, _)) in picks.iter().enumerate() {
            for _ in 0..12 {
                let (a, d) = (
                    rng.random_range(0.0..TAU),
                    spread * rng.random::<f64>().sqrt(),
                );
                let at = (d * a.cos(), d * a.sin());
                if clear(&spots, at, s.radius) {
                    spots.push((i, at));
                    break;
                }
            }
        }
        // Object-centric occluders: in the 90° cone in front of one target, towards the camera.
        if rng.random::<f64>() < cfg.occlusion_prob && !spots.is_empty() {
            let (ti, tp) = spots[rng.random_range(0..spots.len())];
            let occluders: Vec<usize> = (0..picks.len())
                .filter(|j| !spots.iter().any(|(i, _)| i == j))
                .collect();
            for _ in 0..rng.random_range(1..=2) {
                // An object not yet placed, else a new pick of an existing shape.
                let j = if let Some(&j) = occluders.first() {
                    j
                } else {
                    rng.random_range(0..picks.len())
                };
                let rb = picks[j].0.radius;
                for _ in 0..12 {
                    let phi = az + rng.random_range(-FRAC_PI_4..=FRAC_PI_4);
                    let d = rng.random_range(1.05..=2.2) * (picks[ti].0.radius + rb);
                    let at = (tp.0 + d * phi.cos(), tp.1 + d * phi.sin());
                    if clear(&spots, at, rb) {
                        spots.push((j, at));
                        break;
                    }
                }
            }
        }
        let el = rng
            .random_range(cfg.elevation_deg[0]..=cfg.elevation_deg[1])
            .to_radians();
        let dist = log_uniform(rng, cfg.distance_mm);
        let look_at_pt = Point3::new(
            rng.random_range(-0.4..0.4) * spread,
            rng.random_range(-0.4..0.4) * spread,
            0.0,
        );
        let eye =
            look_at_pt + Vector3::new(el.cos() * az.cos(), el.cos() * az.sin(), el.sin()) * dist;
        let roll = rng.random_range(-1.0..=1.0) * cfg.roll_deg.to_radians();
        let w2c = Isometry3::from_parts(
            Translation3::identity(),
            UnitQuaternion::from_axis_angle(&Vector3::z_axis(), roll),
        ) * look_at(&eye, &look_at_pt, &Vector3::z());
        let placed = spots
            .iter()
            .map(|&(i, at)| {
                let (s, c) = picks[i];
                (s, c, w2c * standing(s, rng.random_range(0.0..TAU), at))
            })
            .filter(|(_, _, p)| {
                // In front of the camera.
                p.translation.vector.z > 50.0
            })
            .collect::<Vec<_>>();
        (placed, w2c)
    }
}

impl SampleSource for SegGenerator {
    type Sample = SegSample;
    fn make(&self, i: u64) -> Result<SegSample> {
        self.sample(i)
    }
    fn queue_len(&self) -> usize {
        self.cfg.queue
    }
}

/// A draw from `[lo, hi]` uniform in log scale (`0 < lo ≤ hi`).
fn log_uniform(rng: &mut StdRng, [lo, hi]: [f64; 2]) -> f64 {
    (rng.random_range(lo.ln()..=hi.ln())).exp()
}

/// `[x0, y0, x1, y1]` (pixel edges) of a non-empty row-major mask `w` wide.
fn mask_box(mask: &[bool], w: usize) -> [f32; 4] {
    crate::base::detection::mask_box(mask, w).unwrap_or([0.0; 4])
}
