//! Synthetic LINEMOD-like tabletop scenes, written as a complete BOP dataset.
//!
//! Objects stand upright (model +z up, base at `min_z`) on a table plane (world z = 0) with
//! random yaw and position and no interpenetration (their horizontal footprints, as circles,
//! do not overlap), several per scene so that they occlude each other. Each image's camera sits
//! on a hemisphere around the table (elevation and distance ranges from the config) looking at
//! the table centre. Backgrounds are photos when given (else procedural textures); the table
//! plane gives depth behind the objects; lighting varies per image; depth gets Gaussian noise.

use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicUsize, Ordering};
use std::sync::Mutex;

use anyhow::{bail, Context, Result};
use image::{Rgb, RgbImage};
use nalgebra::{Isometry3, Point3, Translation3, UnitQuaternion, Vector3};
use rand::rngs::StdRng;
use rand::{Rng, SeedableRng};
use serde::{Deserialize, Serialize};

use super::bop::{GtInfo, GtInstance, ImageRecord, Mask, SceneCamera, SceneWriter};
use super::model_info::{save_models_info, ObjectModel};
use super::ply::write_ply;
use super::synth_look::{lamp_image, LampScene, SynthLamps, SynthLighting};
use crate::base::camera::Intrinsics;
use crate::base::pose::{look_at, Pose};
use crate::render::{RenderItem, RenderOptions, Renderer, Shading};

/// Settings of the generator (`configs/synth.toml`). Lengths in mm, angles in degrees.
#[derive(Debug, Clone, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct SynthConfig {
    pub scenes: usize,
    pub images_per_scene: usize,
    /// Objects per scene, inclusive range (capped by the number of models).
    pub objects_per_scene: [usize; 2],
    pub elevation_deg: [f64; 2],
    pub distance_mm: [f64; 2],
    /// Objects are placed within this radius of the table centre.
    pub placement_radius_mm: f64,
    /// Extra gap between object footprints.
    pub min_gap_mm: f64,
    /// The camera looks at the table centre plus up to this much horizontal jitter.
    pub look_at_jitter_mm: f64,
    /// Half size of the square table (depth is 0 beyond it).
    pub table_half_size_mm: f64,
    /// Written depth PNG value × depth_scale = mm.
    pub depth_scale: f64,
    pub depth_noise_mm: f64,
    pub ambient: [f32; 2],
    pub intensity: [f32; 2],
    /// Standard deviation of colour noise (0–255 scale).
    pub rgb_noise: f32,
    /// The image formation: `"lambert"` (the default above: `ambient`, `intensity`) or
    /// `"lamps"` (point lamps in linear light over a photo-textured table: `[lamps]`;
    /// [`super::synth_look`]).
    pub lighting: SynthLighting,
    /// Settings of `lighting = "lamps"`.
    pub lamps: SynthLamps,
    /// Defocus: a Gaussian blur of the whole colour image with a sigma (pixels) drawn per
    /// image; `[0, 0]` (the default) keeps it sharp.
    pub blur_sigma: [f32; 2],
    /// A JPEG round trip of every colour image at a quality drawn per image (1–100);
    /// absent (the default): PNG as rendered.
    pub jpeg_quality: Option<[u8; 2]>,
    pub seed: u64,
}

impl Default for SynthConfig {
    fn default() -> Self {
        Self {
            scenes: 2,
            images_per_scene: 10,
            objects_per_scene: [3, 4],
            elevation_deg: [15.0, 75.0],
            distance_mm: [500.0, 1200.0],
            placement_radius_mm: 180.0,
            min_gap_mm: 10.0,
            look_at_jitter_mm: 40.0,
            table_half_size_mm: 800.0,
            depth_scale: 0.1,
            depth_noise_mm: 1.0,
            ambient: [0.25, 0.5],
            intensity: [0.8, 1.2],
            rgb_noise: 2.0,
            lighting: SynthLighting::Lambert,
            lamps: SynthLamps::default(),
            blur_sigma: [0.0, 0.0],
            jpeg_quality: None,
            seed: 0,
        }
    }
}

impl SynthConfig {
    /// Checks every range before anything is written; the error names the key.
    pub fn validate(&self) -> Result<()> {
        let ordered = |k: &str, a: f64, b: f64, lo: f64| {
            if !(a <= b && a >= lo && b.is_finite()) {
                bail!("{k} = [{a}, {b}]: needs {lo} ≤ min ≤ max");
            }
            Ok(())
        };
        let ordered_f32 = |k: &str, r: [f32; 2]| ordered(k, r[0] as f64, r[1] as f64, 0.0);
        let [o0, o1] = self.objects_per_scene;
        ordered("objects_per_scene", o0 as f64, o1 as f64, 1.0)?;
        ordered(
            "elevation_deg",
            self.elevation_deg[0],
            self.elevation_deg[1],
            0.0,
        )?;
        if self.elevation_deg[1] >= 90.0 {
            bail!("elevation_deg = {:?}: needs max < 90", self.elevation_deg);
        }
        ordered("distance_mm", self.distance_mm[0], self.distance_mm[1], 1.0)?;
        ordered_f32("ambient", self.ambient)?;
        ordered_f32("intensity", self.intensity)?;
        for (k, v) in [
            ("scenes", self.scenes as f64),
            ("images_per_scene", self.images_per_scene as f64),
            ("placement_radius_mm", self.placement_radius_mm),
            ("table_half_size_mm", self.table_half_size_mm),
            ("depth_scale", self.depth_scale),
        ] {
            if !(v > 0.0 && v.is_finite()) {
                bail!("{k} = {v}: needs a positive value");
            }
        }
        for (k, v) in [
            ("min_gap_mm", self.min_gap_mm),
            ("look_at_jitter_mm", self.look_at_jitter_mm),
            ("depth_noise_mm", self.depth_noise_mm),
            ("rgb_noise", self.rgb_noise as f64),
        ] {
            if !(v >= 0.0 && v.is_finite()) {
                bail!("{k} = {v}: needs a value ≥ 0");
            }
        }
        ordered_f32("blur_sigma", self.blur_sigma)?;
        if let Some([q0, q1]) = self.jpeg_quality {
            if !(1 <= q0 && q0 <= q1 && q1 <= 100) {
                bail!("jpeg_quality = [{q0}, {q1}]: needs 1 ≤ min ≤ max ≤ 100");
            }
        }
        if self.lighting == SynthLighting::Lamps {
            self.lamps.validate().map_err(anyhow::Error::msg)?;
        }
        Ok(())
    }
}

/// One object placed in a scene: world pose (world z up, table at z = 0).
#[derive(Debug, Clone)]
pub struct Placement {
    pub model: usize,
    pub world: Pose,
}

/// Horizontal radius (mm) of a model's footprint about its z axis.
pub fn footprint_radius(m: &ObjectModel) -> f64 {
    m.mesh
        .vertices
        .iter()
        .map(|v| (v.x * v.x + v.y * v.y).sqrt())
        .fold(0.0, f64::max)
}

/// Places `n` distinct models upright on the table without footprint overlap.
pub fn place_objects(
    models: &[ObjectModel],
    n: usize,
    cfg: &SynthConfig,
    rng: &mut StdRng,
) -> Vec<Placement> {
    let mut ids: Vec<usize> = (0..models.len()).collect();
    for i in (1..ids.len()).rev() {
        ids.swap(i, rng.random_range(0..=i));
    }
    let mut out: Vec<(Placement, f64, f64, f64)> = Vec::new();
    for &mi in ids.iter().take(n) {
        let r = footprint_radius(&models[mi]);
        for _ in 0..200 {
            let rad = cfg.placement_radius_mm * rng.random::<f64>().sqrt();
            let ang = rng.random::<f64>() * std::f64::consts::TAU;
            let (x, y) = (rad * ang.cos(), rad * ang.sin());
            if out.iter().all(|(_, ox, oy, orad)| {
                ((x - ox).powi(2) + (y - oy).powi(2)).sqrt() > r + orad + cfg.min_gap_mm
            }) {
                let yaw = rng.random::<f64>() * std::f64::consts::TAU;
                let world = Isometry3::from_parts(
                    Translation3::new(x, y, -models[mi].info.min_z),
                    UnitQuaternion::from_axis_angle(&Vector3::z_axis(), yaw),
                );
                out.push((Placement { model: mi, world }, x, y, r));
                break;
            }
        }
    }
    out.into_iter().map(|p| p.0).collect()
}

/// A random camera (world-to-camera pose) on the hemisphere around the table.
pub fn random_camera(cfg: &SynthConfig, rng: &mut StdRng) -> Pose {
    let el = rng
        .random_range(cfg.elevation_deg[0]..=cfg.elevation_deg[1])
        .to_radians();
    let az = rng.random::<f64>() * std::f64::consts::TAU;
    let d = rng.random_range(cfg.distance_mm[0]..=cfg.distance_mm[1]);
    let j = cfg.look_at_jitter_mm;
    let target = Point3::new(rng.random_range(-j..=j), rng.random_range(-j..=j), 40.0);
    let eye = target + Vector3::new(el.cos() * az.cos(), el.cos() * az.sin(), el.sin()) * d;
    look_at(&eye, &target, &Vector3::z())
}

/// The table plane (world z = 0, a square of half size `half_size_mm` about the origin) as a
/// camera's pixels meet it.
pub struct TablePlane {
    /// Camera-to-world rotation and the camera centre (world frame, mm).
    c2w_r: nalgebra::Matrix3<f64>,
    cam_centre: Vector3<f64>,
    half_size_mm: f64,
}

impl TablePlane {
    pub fn new(w2c: &Pose, half_size_mm: f64) -> Self {
        let c2w = w2c.inverse();
        Self {
            c2w_r: c2w.rotation.to_rotation_matrix().into_inner(),
            cam_centre: c2w.translation.vector,
            half_size_mm,
        }
    }

    /// Where pixel `(x, y)`'s ray meets the table: its depth along the optical axis (mm; the
    /// ray has z = 1 in the camera frame) and the world point. `None` for a ray that misses
    /// the table or points away from it.
    pub fn hit(&self, k: &Intrinsics, x: u32, y: u32) -> Option<(f64, Vector3<f64>)> {
        let dir_w = self.c2w_r * k.ray(x as f64, y as f64);
        if dir_w.z >= -1e-9 {
            return None;
        }
        let s = -self.cam_centre.z / dir_w.z;
        let p = self.cam_centre + dir_w * s;
        (p.x.abs() < self.half_size_mm && p.y.abs() < self.half_size_mm).then_some((s, p))
    }
}

/// Background sources: photos or procedural textures. Clones share the photos.
#[derive(Clone)]
pub struct Backgrounds {
    photos: std::sync::Arc<Vec<RgbImage>>,
}

impl Backgrounds {
    /// Whether there are photos (otherwise every sample is a procedural texture).
    pub fn has_photos(&self) -> bool {
        !self.photos.is_empty()
    }

    /// Loads every .jpg/.png in `dir` (errors name the bad file), or none for procedural.
    pub fn load(dir: Option<&Path>) -> Result<Self> {
        let mut photos = Vec::new();
        if let Some(d) = dir {
            let mut files: Vec<PathBuf> = std::fs::read_dir(d)
                .with_context(|| format!("reading {}", d.display()))?
                .filter_map(|e| e.ok().map(|e| e.path()))
                .filter(|p| {
                    let e = p
                        .extension()
                        .and_then(|e| e.to_str())
                        .unwrap_or("")
                        .to_ascii_lowercase();
                    e == "jpg" || e == "jpeg" || e == "png"
                })
                .collect();
            files.sort();
            for f in files {
                photos.push(super::bop::load_image(&f)?.to_rgb8());
            }
            if photos.is_empty() {
                bail!("{}: no .jpg or .png backgrounds", d.display());
            }
        }
        Ok(Self {
            photos: std::sync::Arc::new(photos),
        })
    }

    pub fn is_procedural(&self) -> bool {
        self.photos.is_empty()
    }

    /// A background of size w×h: a random photo, randomly flipped and cropped/resized, or a
    /// procedural texture.
    pub fn sample(&self, w: u32, h: u32, rng: &mut StdRng) -> RgbImage {
        if self.photos.is_empty() {
            return procedural_texture(w, h, rng);
        }
        let p = &self.photos[rng.random_range(0..self.photos.len())];
        let (pw, ph) = p.dimensions();
        let flip = rng.random::<bool>();
        let scale = (pw as f64 / w as f64).min(ph as f64 / h as f64) * rng.random_range(0.7..=1.0);
        let ox = rng.random::<f64>() * (pw as f64 - w as f64 * scale).max(0.0);
        let oy = rng.random::<f64>() * (ph as f64 - h as f64 * scale).max(0.0);
        RgbImage::from_fn(w, h, |x, y| {
            let xx = if flip { w - 1 - x } else { x };
            let sx = ((ox + xx as f64 * scale) as u32).min(pw - 1);
            let sy = ((oy + y as f64 * scale) as u32).min(ph - 1);
            *p.get_pixel(sx, sy)
        })
    }
}

impl Backgrounds {
    /// A random photo as it is (`None` without photos).
    pub fn random_photo(&self, rng: &mut StdRng) -> Option<&RgbImage> {
        if self.photos.is_empty() {
            return None;
        }
        Some(&self.photos[rng.random_range(0..self.photos.len())])
    }

    /// An `n × n` patch (display values 0–1) of a random square region of about `side`
    /// photo pixels (clamped to the photo), randomly flipped; a procedural texture when
    /// there are no photos.
    pub fn sample_patch(&self, n: usize, side: f64, rng: &mut StdRng) -> Vec<[f32; 3]> {
        if self.photos.is_empty() {
            let t = procedural_texture(n as u32, n as u32, rng);
            return t.pixels().map(|p| p.0.map(|v| v as f32 / 255.0)).collect();
        }
        let p = &self.photos[rng.random_range(0..self.photos.len())];
        let (pw, ph) = (p.width() as f64, p.height() as f64);
        let side = side.clamp(4.0, pw.min(ph));
        let ox = rng.random::<f64>() * (pw - side);
        let oy = rng.random::<f64>() * (ph - side);
        let flip = rng.random::<bool>();
        let s = side / n as f64;
        let mut out = Vec::with_capacity(n * n);
        for j in 0..n {
            for i in 0..n {
                let ii = if flip { n - 1 - i } else { i };
                let sx = ((ox + (ii as f64 + 0.5) * s) as u32).min(p.width() - 1);
                let sy = ((oy + (j as f64 + 0.5) * s) as u32).min(p.height() - 1);
                out.push(p.get_pixel(sx, sy).0.map(|v| v as f32 / 255.0));
            }
        }
        out
    }
}

/// Smooth random colour waves: a cheap cluttered texture. Each wave
/// `sin(a·x + b·y + φ)` is evaluated separably from per-column and per-row tables.
pub fn procedural_texture(w: u32, h: u32, rng: &mut StdRng) -> RgbImage {
    struct Wave {
        cx: Vec<(f32, f32)>,
        cy: Vec<(f32, f32)>,
        col: [f32; 3],
    }
    let waves: Vec<Wave> = (0..6)
        .map(|_| {
            let f = rng.random_range(0.005..0.05f32);
            let ph = rng.random_range(0.0..std::f32::consts::TAU);
            let dir = rng.random_range(0.0..std::f32::consts::TAU);
            let (a, b) = (f * dir.cos(), f * dir.sin());
            Wave {
                cx: (0..w).map(|x| (a * x as f32).sin_cos()).collect(),
                cy: (0..h).map(|y| (b * y as f32 + ph).sin_cos()).collect(),
                col: [
                    rng.random::<f32>(),
                    rng.random::<f32>(),
                    rng.random::<f32>(),
                ],
            }
        })
        .collect();
    let mut img = RgbImage::new(w, h);
    for (y, row) in img.rows_mut().enumerate() {
        for (x, px) in row.enumerate() {
            let mut c = [0.3f32; 3];
            for wv in &waves {
                let ((sx, cx), (sy, cy)) = (wv.cx[x], wv.cy[y]);
                let t = (sx * cy + cx * sy) * 0.5 + 0.5;
                for (ck, wk) in c.iter_mut().zip(wv.col) {
                    *ck += 0.25 * t * wk;
                }
            }
            *px = Rgb(c.map(|v| (v.clamp(0.0, 1.0) * 255.0) as u8));
        }
    }
    img
}

/// A cheap approximately standard-normal sample (Irwin–Hall sum of four uniforms, rescaled to
/// unit variance): good enough for sensor noise, and ~5× cheaper than Box–Muller.
#[inline]
pub fn noise(rng: &mut StdRng) -> f32 {
    let s: f32 =
        rng.random::<f32>() + rng.random::<f32>() + rng.random::<f32>() + rng.random::<f32>();
    (s - 2.0) * 1.732_050_8
}

/// Standard normal sample (Box–Muller).
pub fn gauss(rng: &mut StdRng) -> f64 {
    let (u1, u2): (f64, f64) = (rng.random::<f64>().max(1e-12), rng.random());
    (-2.0 * u1.ln()).sqrt() * (std::f64::consts::TAU * u2).cos()
}

/// A rendered synthetic image with its ground truth.
pub struct SynthImage {
    pub camera: SceneCamera,
    pub rgb: RgbImage,
    /// Depth in mm (noisy), 0 = missing.
    pub depth: Vec<f32>,
    pub gt: Vec<GtInstance>,
    pub info: Vec<GtInfo>,
    pub masks: Vec<Mask>,
    pub masks_visib: Vec<Mask>,
}

/// Renders one image of a scene.
pub fn render_image(
    models: &[ObjectModel],
    placements: &[Placement],
    w2c: &Pose,
    k: &Intrinsics,
    backgrounds: &Backgrounds,
    cfg: &SynthConfig,
    rng: &mut StdRng,
) -> SynthImage {
    let (w, h) = (k.width, k.height);
    let n = (w * h) as usize;
    let poses: Vec<Pose> = placements.iter().map(|p| w2c * p.world).collect();
    let items: Vec<RenderItem> = placements
        .iter()
        .zip(&poses)
        .enumerate()
        .map(|(i, (p, pose))| RenderItem {
            mesh: &models[p.model].mesh,
            pose: *pose,
            label: i as u16 + 1,
        })
        .collect();
    // Random light from the upper half seen from the camera.
    let up_cam = w2c.rotation * Vector3::z();
    let ld = (up_cam * rng.random_range(0.3..1.0)
        + Vector3::new(gauss(rng), gauss(rng), -1.5 - rng.random::<f64>()) * 0.5)
        .normalize();
    let shading = Shading {
        light_dir: ld,
        ambient: rng.random_range(cfg.ambient[0]..=cfg.ambient[1]),
        intensity: rng.random_range(cfg.intensity[0]..=cfg.intensity[1]),
    };
    let cull = placements.iter().all(|p| models[p.model].cullable);
    let opts = RenderOptions {
        cull_back_faces: cull,
        ..Default::default()
    };
    let mut r = Renderer::new();
    r.render(&items, k, &opts);
    let out = r.output(&items, k, &shading);
    let mut rgb = backgrounds.sample(w, h, rng);
    let mut depth = vec![0.0f32; n];
    // The table plane (world z = 0), where a pixel shows no object.
    let table = TablePlane::new(w2c, cfg.table_half_size_mm);
    for y in 0..h {
        for x in 0..w {
            let i = (y * w + x) as usize;
            if out.label[i] > 0 {
                let c = out.color[i];
                let rgb_noise = cfg.rgb_noise;
                let px = c.map(|v| (v * 255.0 + rgb_noise * noise(rng)).clamp(0.0, 255.0) as u8);
                rgb.put_pixel(x, y, Rgb(px));
                depth[i] = out.depth[i];
            } else {
                if let Some((s, _)) = table.hit(k, x, y) {
                    depth[i] = s as f32;
                }
            }
        }
    }
    if cfg.lighting == SynthLighting::Lamps {
        // The objects' bounding sphere (world frame) for the lamps' shadow maps.
        let mut lo = Vector3::repeat(f64::INFINITY);
        let mut hi = Vector3::repeat(f64::NEG_INFINITY);
        for p in placements {
            let t = p.world.translation.vector;
            let r = models[p.model].info.diameter / 2.0;
            lo = lo.inf(&t.add_scalar(-r));
            hi = hi.sup(&t.add_scalar(r));
        }
        // The Lambert colours above were drawn all the same (and are overwritten), so the
        // lamps' draws follow the same ones in every image.
        let scene = LampScene {
            items: &items,
            renderer: &r,
            k,
            w2c,
            table: &table,
            centre: Point3::from((lo + hi) / 2.0),
            radius: ((hi - lo) / 2.0).norm().max(1.0),
            rgb_noise: cfg.rgb_noise,
        };
        rgb = lamp_image(&scene, backgrounds, &cfg.lamps, rng);
    }
    camera_effects(&mut rgb, cfg, rng);
    if cfg.depth_noise_mm > 0.0 {
        for d in depth.iter_mut().filter(|d| **d > 0.0) {
            *d = (*d + cfg.depth_noise_mm as f32 * noise(rng)).max(0.0);
        }
    }
    // Visible masks from the combined render; full masks from one render per object.
    let mut masks = Vec::new();
    let mut masks_visib = Vec::new();
    let mut gt = Vec::new();
    let mut info = Vec::new();
    for (i, (p, pose)) in placements.iter().zip(&poses).enumerate() {
        let mv = Mask {
            width: w,
            height: h,
            data: out.label.iter().map(|&l| l == i as u16 + 1).collect(),
        };
        let single = [RenderItem {
            mesh: &models[p.model].mesh,
            pose: *pose,
            label: 1,
        }];
        r.render(
            &single,
            k,
            &RenderOptions {
                cull_back_faces: models[p.model].cullable,
                ..Default::default()
            },
        );
        let mut m = Mask::new(w, h);
        if let Some((x0, y0, x1, y1)) = r.touched() {
            for y in y0..y1 {
                for x in x0..x1 {
                    if r.depth(x, y) > 0.0 {
                        m.data[(y * w + x) as usize] = true;
                    }
                }
            }
        }
        let all = m.count() as u64;
        let valid = m
            .data
            .iter()
            .zip(&depth)
            .filter(|(b, d)| **b && **d > 0.0)
            .count() as u64;
        let vis = mv.count() as u64;
        info.push(GtInfo {
            bbox_obj: m.bbox(),
            bbox_visib: mv.bbox(),
            px_count_all: all,
            px_count_valid: valid,
            px_count_visib: vis,
            visib_fract: if all > 0 {
                vis as f64 / all as f64
            } else {
                0.0
            },
        });
        gt.push(GtInstance::new(models[p.model].id, pose));
        masks.push(m);
        masks_visib.push(mv);
    }
    let (r9, t3) = crate::base::pose::pose_to_rt(w2c);
    let camera = SceneCamera {
        cam_k: k.k_row_major(),
        depth_scale: cfg.depth_scale,
        cam_r_w2c: Some(r9),
        cam_t_w2c: Some(t3),
    };
    SynthImage {
        camera,
        rgb,
        depth,
        gt,
        info,
        masks,
        masks_visib,
    }
}

/// The camera's defocus and JPEG round trip, as `cfg` asks (nothing drawn when both are off).
fn camera_effects(rgb: &mut RgbImage, cfg: &SynthConfig, rng: &mut StdRng) {
    let [s0, s1] = cfg.blur_sigma;
    if s1 > 0.0 {
        let sigma = rng.random_range(s0..=s1);
        let (w, h) = (rgb.width() as usize, rgb.height() as usize);
        let mut buf: Vec<[f32; 3]> = rgb
            .pixels()
            .map(|p| p.0.map(|v| v as f32 / 255.0))
            .collect();
        super::appearance::gaussian_blur(&mut buf, w, h, sigma);
        for (o, p) in rgb.pixels_mut().zip(&buf) {
            *o = Rgb(p.map(|v| (v.clamp(0.0, 1.0) * 255.0).round() as u8));
        }
    }
    if let Some([q0, q1]) = cfg.jpeg_quality {
        let q = rng.random_range(q0..=q1);
        if let Some(j) = super::appearance::jpeg_round_trip(rgb, q) {
            *rgb = j;
        }
    }
}

/// Seed of one image, independent of generation order (so threads do not change results).
fn image_seed(seed: u64, scene: usize, im: usize) -> u64 {
    let mut x = seed
        ^ 0x9E37_79B9_7F4A_7C15u64.wrapping_mul(scene as u64 + 1)
        ^ (im as u64).wrapping_mul(0xBF58_476D_1CE4_E5B9);
    x ^= x >> 31;
    x = x.wrapping_mul(0x94D0_49BB_1331_11EB);
    x ^ (x >> 29)
}

/// Writes `models/` (PLY + models_info.json) and `camera.json` at the dataset root.
pub fn write_models(
    root: &Path,
    models: &[ObjectModel],
    k: &Intrinsics,
    depth_scale: f64,
) -> Result<()> {
    let mdir = root.join("models");
    std::fs::create_dir_all(&mdir).with_context(|| format!("creating {}", mdir.display()))?;
    let mut infos = std::collections::BTreeMap::new();
    for m in models {
        write_ply(&mdir.join(format!("obj_{:06}.ply", m.id)), &m.mesh)?;
        infos.insert(m.id, m.info.clone());
    }
    save_models_info(&mdir.join("models_info.json"), &infos)
        .with_context(|| format!("writing {}", mdir.display()))?;
    let names: std::collections::BTreeMap<String, &str> = models
        .iter()
        .map(|m| (m.id.to_string(), m.name.as_str()))
        .collect();
    crate::util::write_atomic(
        &mdir.join(super::model_info::NAMES_FILE),
        serde_json::to_string_pretty(&names)?.as_bytes(),
    )?;
    let cam = serde_json::json!({
        "cx": k.cx, "cy": k.cy, "fx": k.fx, "fy": k.fy,
        "width": k.width, "height": k.height, "depth_scale": depth_scale,
    });
    crate::util::write_atomic(
        &root.join("camera.json"),
        serde_json::to_string_pretty(&cam)?.as_bytes(),
    )?;
    Ok(())
}

/// Generates `cfg.scenes × cfg.images_per_scene` images into `root/split/` (BOP layout), with
/// models and camera at the root. `progress` is called after each image with (done, total).
pub fn generate(
    root: &Path,
    split: &str,
    models: &[ObjectModel],
    backgrounds: &Backgrounds,
    cfg: &SynthConfig,
    progress: &(dyn Fn(usize, usize) + Sync),
) -> Result<usize> {
    if models.is_empty() {
        bail!("no models to place");
    }
    cfg.validate()
        .map_err(|e| anyhow::anyhow!("synth config: {e}"))?;
    let k = Intrinsics::linemod();
    write_models(root, models, &k, cfg.depth_scale)?;
    let split_dir = root.join(split);
    let total = cfg.scenes * cfg.images_per_scene;
    let done = AtomicUsize::new(0);
    let threads = std::thread::available_parallelism()
        .map(|n| n.get())
        .unwrap_or(1)
        .min(8);
    for scene in 0..cfg.scenes {
        let mut srng = StdRng::seed_from_u64(image_seed(cfg.seed, scene, usize::MAX));
        let lo = cfg.objects_per_scene[0].max(1).min(models.len());
        let hi = cfg.objects_per_scene[1].max(lo).min(models.len());
        let n = srng.random_range(lo..=hi);
        let placements = place_objects(models, n, cfg, &mut srng);
        let writer = Mutex::new(SceneWriter::new(&split_dir, scene as u32)?);
        let scene_dir = writer.lock().unwrap().dir.clone();
        let next = AtomicUsize::new(0);
        let err: Mutex<Option<anyhow::Error>> = Mutex::new(None);
        std::thread::scope(|s| {
            for _ in 0..threads {
                s.spawn(|| loop {
                    let im = next.fetch_add(1, Ordering::SeqCst);
                    if im >= cfg.images_per_scene || err.lock().unwrap().is_some() {
                        break;
                    }
                    let mut rng = StdRng::seed_from_u64(image_seed(cfg.seed, scene, im));
                    let w2c = random_camera(cfg, &mut rng);
                    let img =
                        render_image(models, &placements, &w2c, &k, backgrounds, cfg, &mut rng);
                    let rec = ImageRecord {
                        im_id: im as u32,
                        camera: img.camera,
                        rgb: &img.rgb,
                        depth: Some(&img.depth),
                        gt: img.gt,
                        info: img.info,
                        masks: img.masks,
                        masks_visib: img.masks_visib,
                    };
                    if let Err(e) = SceneWriter::write_files(&scene_dir, &rec) {
                        *err.lock().unwrap() = Some(e.into());
                        break;
                    }
                    writer.lock().unwrap().record(rec);
                    let d = done.fetch_add(1, Ordering::SeqCst) + 1;
                    progress(d, total);
                });
            }
        });
        if let Some(e) = err.into_inner().unwrap() {
            return Err(e);
        }
        writer.into_inner().unwrap().flush()?;
    }
    Ok(total)
}
