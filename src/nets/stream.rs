//! An endless stream of randomised training crops for the coordinate network, produced on
//! worker threads while the network trains.
//!
//! Each synthetic sample is a small world of its own: the target stands upright on a table
//! (model +z up, base at `min_z`, random yaw), seen from a random point of the upper
//! hemisphere (elevation, azimuth, distance) with a random in-plane roll and at a random image
//! position (so off-axis perspective is covered). Other models stand on the same table: some
//! behind the target and, for occluded samples, the paper's object-centric plausible occluders
//! in the 90° cone in front of it (towards the camera). The crop is rendered *directly* at crop
//! resolution through the crop's own intrinsics (two cheap passes: a coarse one that finds the
//! target's visible box, then the crop window that a mask-based crop at test time would take,
//! jittered in position and scale). Lighting (ambient plus 1–3 coloured lights with a specular
//! term), material (vertex-colour gains and saturation), the background (a photo patch or a
//! procedural texture), the camera response ([`AppearanceConfig`]) and, for RGB-D, the depth
//! sensor ([`DepthSensorConfig`]) are all randomised. The input mask is jittered (eroded,
//! dilated, partly wrong) the way a predicted mask is; the loss mask is the target's true
//! visible pixels inside it.
//!
//! Crops of a given BOP dataset can be mixed in (`dataset_ratio`): they get the same crop,
//! mask and appearance jitter.
//!
//! Sample `i` is a function of the seed and `i` only, whatever the number of workers, so a run
//! is reproducible and a resumed run continues the same stream.

use std::collections::BTreeMap;
use std::f64::consts::{FRAC_PI_2, FRAC_PI_4, PI, TAU};
use std::sync::{Arc, Condvar, Mutex};

use anyhow::{anyhow, bail, Result};
use image::RgbImage;
use nalgebra::{Isometry3, Point3, Translation3, UnitQuaternion, Vector3};
use rand::rngs::StdRng;
use rand::{Rng, SeedableRng};
use serde::{Deserialize, Serialize};

use super::coordnet::Modality;
use super::crops::{make_input, CoordNorm, CropWindow};
use super::train_coord::{CoordSample, MIN_VISIBLE_PIXELS};
use crate::base::camera::Intrinsics;
use crate::base::mask::Mask;
use crate::base::object::ObjectModel;
use crate::base::pose::{look_at, Pose};
use crate::data::appearance::{augment, depth_sensor, AppearanceConfig, DepthSensorConfig};
use crate::data::augment::{index_instances, load_instance};
use crate::data::bop::BopDataset;
use crate::data::synth::{footprint_radius, Backgrounds};
use crate::render::{Light, Lighting, RenderItem, RenderOptions, Renderer};

/// Resolution of the coarse pass that finds the target's visible box.
const COARSE_SIZE: usize = 32;
/// Draws per sample before giving up (a draw fails when the target is hidden or off-image).
const MAX_DRAWS: usize = 24;
/// Golden-ratio increment that spreads sample indices over seeds.
const SEED_MIX: u64 = 0x9E37_79B9_7F4A_7C15;
/// Seed domain of the held-out in-domain validation samples (never used in training).
const VAL_DOMAIN: u64 = 0x5EED_0F_7A11_DA7E;

/// Settings of the stream (the `[stream]` table of `configs/coordnet.toml`). Lengths in mm,
/// angles in degrees; pixel sizes are image pixels.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct StreamConfig {
    /// Train on the stream (`false`: the fixed pool of dataset crops of earlier versions).
    pub enabled: bool,
    /// Generator threads (0 = one per two cores, at least one).
    pub workers: usize,
    /// Samples generated ahead of the trainer.
    pub queue: usize,
    /// Share of samples taken from `--dataset` crops (when a dataset is given).
    pub dataset_ratio: f64,
    /// Dataset instances kept in memory for the mix (the first ones, in dataset order).
    pub dataset_cache: usize,
    pub distance_mm: [f64; 2],
    pub elevation_deg: [f64; 2],
    /// In-plane camera roll: ±this.
    pub roll_deg: f64,
    /// The target's centre lands at least this far from the image border.
    pub border_px: f64,
    /// Distractors standing behind the target (inclusive range).
    pub behind: [usize; 2],
    /// Object-centric occluders in front of an occluded sample (inclusive range).
    pub occluders: [usize; 2],
    /// An occluded sample keeps at least this visible fraction (else occluders are removed).
    pub min_visib: f64,
    pub lights: [usize; 2],
    pub ambient: [f32; 2],
    pub light_intensity: [f32; 2],
    /// Light colour: each channel 1 ± this.
    pub light_tint: f32,
    pub specular: [f32; 2],
    /// Material: per-channel albedo gain 1 ± this, saturation 1 ± this.
    pub albedo_jitter: f32,
    /// Crop window: centre shift up to ± this fraction of its side...
    pub crop_shift: f64,
    /// ...and side scaled by a factor in this range.
    pub crop_scale: [f64; 2],
    /// Probability that the input mask is eroded or dilated, by up to `mask_jitter_px`.
    pub mask_jitter_prob: f64,
    pub mask_jitter_px: f64,
    /// Probability that a blob is added to or cut from the input mask (a partly wrong mask).
    pub mask_blob_prob: f64,
    pub appearance: AppearanceConfig,
    pub depth_sensor: DepthSensorConfig,
}

impl Default for StreamConfig {
    fn default() -> Self {
        Self {
            enabled: true,
            workers: 0,
            queue: 64,
            dataset_ratio: 0.5,
            dataset_cache: 400,
            distance_mm: [350.0, 1500.0],
            elevation_deg: [5.0, 85.0],
            roll_deg: 35.0,
            border_px: 30.0,
            behind: [0, 3],
            occluders: [1, 2],
            min_visib: 0.25,
            lights: [1, 3],
            ambient: [0.1, 0.55],
            light_intensity: [0.5, 1.2],
            light_tint: 0.25,
            specular: [0.0, 0.5],
            albedo_jitter: 0.15,
            crop_shift: 0.08,
            crop_scale: [0.9, 1.25],
            mask_jitter_prob: 0.6,
            mask_jitter_px: 4.0,
            mask_blob_prob: 0.2,
            appearance: AppearanceConfig::default(),
            depth_sensor: DepthSensorConfig::default(),
        }
    }
}

impl StreamConfig {
    /// Checks every range; the error names the key.
    pub fn validate(&self) -> Result<(), String> {
        let range = |name: &str, r: [f64; 2], lo: f64, hi: f64| {
            if !(r[0] <= r[1] && r[0] >= lo && r[1] <= hi) {
                Err(format!(
                    "stream.{name} = {r:?}: needs {lo} ≤ min ≤ max ≤ {hi}"
                ))
            } else {
                Ok(())
            }
        };
        range("distance_mm", self.distance_mm, 50.0, 1e5)?;
        range("elevation_deg", self.elevation_deg, 0.0, 89.0)?;
        range("crop_scale", self.crop_scale, 0.3, 4.0)?;
        let f = |a: [f32; 2]| [a[0] as f64, a[1] as f64];
        range("ambient", f(self.ambient), 0.0, 2.0)?;
        range("light_intensity", f(self.light_intensity), 0.0, 5.0)?;
        range("specular", f(self.specular), 0.0, 2.0)?;
        for (name, r) in [
            ("behind", self.behind),
            ("occluders", self.occluders),
            ("lights", self.lights),
        ] {
            if r[0] > r[1] || r[1] > 8 {
                return Err(format!("stream.{name} = {r:?}: needs min ≤ max ≤ 8"));
            }
        }
        if self.lights[1] == 0 {
            return Err("stream.lights: at least one light".into());
        }
        for (name, p) in [
            ("dataset_ratio", self.dataset_ratio),
            ("min_visib", self.min_visib),
            ("mask_jitter_prob", self.mask_jitter_prob),
            ("mask_blob_prob", self.mask_blob_prob),
        ] {
            if !(0.0..=1.0).contains(&p) {
                return Err(format!("stream.{name} = {p}: needs 0 ≤ p ≤ 1"));
            }
        }
        if self.queue == 0 {
            return Err("stream.queue = 0: needs at least 1".into());
        }
        if !(self.roll_deg >= 0.0 && self.crop_shift >= 0.0 && self.mask_jitter_px >= 0.0) {
            return Err("stream: roll_deg, crop_shift and mask_jitter_px must be ≥ 0".into());
        }
        self.appearance.validate()?;
        self.depth_sensor.validate()
    }
}

/// What kind of sample to draw.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum SampleKind {
    /// Training: occluded with probability `occlusion_prob`, dataset crops at `dataset_ratio`.
    Train,
    /// Held-out in-domain validation: synthetic, no occluders.
    ValClean,
    /// Held-out in-domain validation: synthetic, with object-centric occluders.
    ValOccluded,
}

/// One crop-sized view before it becomes a network sample.
struct View {
    n: usize,
    /// Image pixels per view pixel.
    scale: f64,
    rgb: Vec<[f32; 3]>,
    depth: Vec<f32>,
    /// Albedo luminance (for the depth sensor's dark-surface dropouts).
    lum: Vec<f32>,
    /// Target's true visible pixels and their object coordinates (model frame, mm).
    visib: Vec<bool>,
    coords: Vec<[f32; 3]>,
    /// Whether `depth` is a clean render (gets the sensor model) or already a sensor's.
    clean_depth: bool,
    /// Synthetic views: the target's pose and the view's intrinsics (`n × n`).
    pose: Option<(Pose, Intrinsics)>,
}

/// A sample with what made it (for checks): the target's pose and the intrinsics of the
/// network-size crop (`None` for dataset crops), the true visible pixels at network size.
#[derive(Debug, Clone)]
pub struct Inspection {
    pub sample: CoordSample,
    pub pose: Option<Pose>,
    pub k: Option<Intrinsics>,
    pub visible: Vec<bool>,
}

/// A dataset instance kept for the mix: a square patch around it at image resolution.
struct Patch {
    rgb: RgbImage,
    depth: Option<Vec<f32>>,
    visib: Mask,
    /// Object coordinates (mm) per patch pixel where visible.
    coords: Vec<[f32; 3]>,
    /// The visible box in patch pixels.
    bbox: [i64; 4],
}

/// The sample generator: everything a worker needs, immutable and shared.
pub struct Generator {
    pub cfg: StreamConfig,
    pub modality: Modality,
    pub size: usize,
    pub padding: f64,
    /// Probability that a training sample gets object-centric occluders (0 = augmentation off).
    pub occlusion_prob: f64,
    pub seed: u64,
    /// Camera of the synthetic samples.
    pub k: Intrinsics,
    models: Vec<ObjectModel>,
    target: usize,
    radii: Vec<f64>,
    syms: Vec<Pose>,
    norm: CoordNorm,
    backgrounds: Backgrounds,
    patches: Vec<Patch>,
}

/// Everything the generator is built from.
pub struct GeneratorSpec<'a> {
    pub cfg: StreamConfig,
    pub modality: Modality,
    pub size: usize,
    pub padding: f64,
    pub occlusion_prob: f64,
    pub seed: u64,
    pub k: Intrinsics,
    pub models: &'a [ObjectModel],
    pub target: &'a ObjectModel,
    pub syms: Vec<Pose>,
    pub backgrounds: Backgrounds,
    /// Optional dataset whose crops of the target are mixed in.
    pub dataset: Option<&'a BopDataset>,
}

fn sub_rng(seed: u64, i: u64, salt: u64) -> StdRng {
    StdRng::seed_from_u64(seed ^ i.wrapping_mul(SEED_MIX) ^ salt.rotate_left(17))
}

impl Generator {
    pub fn new(spec: GeneratorSpec) -> Result<Self> {
        spec.cfg.validate().map_err(|e| anyhow!("config: {e}"))?;
        let target = spec
            .models
            .iter()
            .position(|m| m.id == spec.target.id)
            .ok_or_else(|| anyhow!("object '{}' is not among the models", spec.target.name))?;
        let patches = match spec.dataset {
            Some(ds) if spec.cfg.dataset_ratio > 0.0 => {
                load_patches(ds, spec.models, spec.target, spec.cfg.dataset_cache)?
            }
            _ => Vec::new(),
        };
        if spec.dataset.is_some() && spec.cfg.dataset_ratio > 0.0 && patches.is_empty() {
            bail!(
                "the dataset has no instance of '{}' with at least {MIN_VISIBLE_PIXELS} visible pixels",
                spec.target.name
            );
        }
        Ok(Self {
            radii: spec.models.iter().map(footprint_radius).collect(),
            norm: CoordNorm::of(spec.target),
            cfg: spec.cfg,
            modality: spec.modality,
            size: spec.size,
            padding: spec.padding,
            occlusion_prob: spec.occlusion_prob,
            seed: spec.seed,
            k: spec.k,
            models: spec.models.to_vec(),
            target,
            syms: spec.syms,
            backgrounds: spec.backgrounds,
            patches,
        })
    }

    /// Number of dataset crops available to the mix.
    pub fn dataset_instances(&self) -> usize {
        self.patches.len()
    }

    /// Training sample `i` of the stream.
    pub fn sample(&self, i: u64) -> Result<CoordSample> {
        self.sample_kind(i, SampleKind::Train)
    }

    /// Held-out validation sample `i` (from a seed domain training never draws from).
    pub fn validation_sample(&self, i: u64, occluded: bool) -> Result<CoordSample> {
        let kind = if occluded {
            SampleKind::ValOccluded
        } else {
            SampleKind::ValClean
        };
        self.sample_kind(i, kind)
    }

    /// Sample `i` of a kind.
    pub fn sample_kind(&self, i: u64, kind: SampleKind) -> Result<CoordSample> {
        self.inspect(i, kind).map(|x| x.sample)
    }

    /// Sample `i` of a kind with its pose and crop intrinsics.
    pub fn inspect(&self, i: u64, kind: SampleKind) -> Result<Inspection> {
        let salt = match kind {
            SampleKind::Train => 0,
            SampleKind::ValClean => VAL_DOMAIN,
            SampleKind::ValOccluded => VAL_DOMAIN ^ 0xA5A5,
        };
        let mut rng = sub_rng(self.seed, i, salt);
        let mut r = Renderer::new();
        for _ in 0..MAX_DRAWS {
            let from_dataset = kind == SampleKind::Train
                && !self.patches.is_empty()
                && rng.random::<f64>() < self.cfg.dataset_ratio;
            let view = if from_dataset {
                self.dataset_view(&mut rng)
            } else {
                let occluded = match kind {
                    SampleKind::Train => rng.random::<f64>() < self.occlusion_prob,
                    SampleKind::ValClean => false,
                    SampleKind::ValOccluded => true,
                };
                self.synthetic_view(occluded, &mut r, &mut rng)
            };
            if let Some(v) = view {
                let (n, pose) = (v.n, v.pose);
                if let Some((sample, visible)) = self.finish(v, &mut rng) {
                    let full = CropWindow {
                        x0: 0.0,
                        y0: 0.0,
                        side: n as f64,
                    };
                    return Ok(Inspection {
                        sample,
                        pose: pose.map(|p| p.0),
                        k: pose.map(|p| crop_intrinsics(&p.1, &full, self.size)),
                        visible,
                    });
                }
            }
        }
        bail!(
            "could not draw a sample of '{}' in {MAX_DRAWS} tries (object too small or always off-image?)",
            self.models[self.target].name
        )
    }

    /// A random synthetic scene around the target, rendered into a crop-sized view.
    fn synthetic_view(&self, occluded: bool, r: &mut Renderer, rng: &mut StdRng) -> Option<View> {
        let cfg = &self.cfg;
        let tm = &self.models[self.target];
        let k = self.k;
        // The target on the table, base at the world origin.
        let world_of = |m: &ObjectModel, yaw: f64, at: (f64, f64)| -> Pose {
            let c = m.info.min() + m.info.size() / 2.0;
            let base = Vector3::new(c.x, c.y, m.info.min_z);
            let rot = UnitQuaternion::from_axis_angle(&Vector3::z_axis(), yaw);
            Isometry3::from_parts(
                Translation3::from(Vector3::new(at.0, at.1, 0.0) - rot * base),
                rot,
            )
        };
        let t_world = world_of(tm, rng.random_range(0.0..TAU), (0.0, 0.0));
        // Camera on the upper hemisphere, looking at the target's centre.
        let el = rng
            .random_range(cfg.elevation_deg[0]..=cfg.elevation_deg[1])
            .to_radians();
        let az = rng.random_range(0.0..TAU);
        let d = rng.random_range(cfg.distance_mm[0]..=cfg.distance_mm[1]);
        let centre = t_world * Point3::from(tm.info.min() + tm.info.size() / 2.0);
        let eye = centre + Vector3::new(el.cos() * az.cos(), el.cos() * az.sin(), el.sin()) * d;
        let w2c0 = look_at(&eye, &centre, &Vector3::z());
        // In-plane roll, then turn the camera so the target lands at a random pixel.
        let roll = rng.random_range(-1.0..=1.0) * cfg.roll_deg.to_radians();
        let b = cfg
            .border_px
            .min(k.width as f64 / 2.0 - 1.0)
            .min(k.height as f64 / 2.0 - 1.0);
        let (u, v) = (
            rng.random_range(b..=k.width as f64 - b),
            rng.random_range(b..=k.height as f64 - b),
        );
        let ray = k.ray(u, v).normalize();
        let turn = UnitQuaternion::rotation_between(&Vector3::z(), &ray)
            .unwrap_or_else(UnitQuaternion::identity);
        let w2c = Isometry3::from_parts(
            Translation3::identity(),
            turn * UnitQuaternion::from_axis_angle(&Vector3::z_axis(), roll),
        ) * w2c0;
        let target_pose = w2c * t_world;
        let tbox = projected_box(tm, &target_pose, &k)?;
        // Other objects on the table: behind the target, and occluders in the front cone.
        let to_cam = Vector3::new(eye.x, eye.y, 0.0).try_normalize(1e-9)?;
        let phi_cam = to_cam.y.atan2(to_cam.x);
        let others: Vec<usize> = (0..self.models.len())
            .filter(|&i| self.models[i].id != tm.id)
            .collect();
        let mut placed: Vec<(usize, (f64, f64), Pose)> = Vec::new();
        let ra = self.radii[self.target];
        let place = |front: bool, rng: &mut StdRng, placed: &mut Vec<(usize, (f64, f64), Pose)>| {
            if others.is_empty() {
                return;
            }
            for _ in 0..12 {
                let mi = others[rng.random_range(0..others.len())];
                let rb = self.radii[mi];
                let (phi, dist) = if front {
                    (
                        phi_cam + rng.random_range(-FRAC_PI_4..=FRAC_PI_4),
                        rng.random_range(1.05..=2.2) * (ra + rb),
                    )
                } else {
                    (
                        phi_cam + PI + rng.random_range(-FRAC_PI_2..=FRAC_PI_2),
                        rng.random_range(1.05..=3.5) * (ra + rb),
                    )
                };
                let at = (dist * phi.cos(), dist * phi.sin());
                let clear = placed.iter().all(|(pm, p, _)| {
                    ((p.0 - at.0).powi(2) + (p.1 - at.1).powi(2)).sqrt() > self.radii[*pm] + rb
                });
                if !clear {
                    continue;
                }
                let pose = w2c * world_of(&self.models[mi], rng.random_range(0.0..TAU), at);
                if front {
                    // An occluder beside the target hides nothing: require box overlap.
                    let Some(ob) = projected_box(&self.models[mi], &pose, &k) else {
                        continue;
                    };
                    let ox = (ob.2.min(tbox.2) - ob.0.max(tbox.0)).max(0.0);
                    let oy = (ob.3.min(tbox.3) - ob.1.max(tbox.1)).max(0.0);
                    if ox * oy < 0.15 * (tbox.2 - tbox.0) * (tbox.3 - tbox.1) {
                        continue;
                    }
                }
                placed.push((mi, at, pose));
                return;
            }
        };
        for _ in 0..rng.random_range(cfg.behind[0]..=cfg.behind[1]) {
            place(false, rng, &mut placed);
        }
        let n_behind = placed.len();
        if occluded {
            for _ in 0..rng.random_range(cfg.occluders[0]..=cfg.occluders[1]) {
                place(true, rng, &mut placed);
            }
        }
        // Coarse pass over the target's projected box: its visible box and fraction.
        let side0 = (tbox.2 - tbox.0).max(tbox.3 - tbox.1) * 1.1;
        let coarse = CropWindow::from_box(tbox.0, tbox.1, tbox.2 - tbox.0, tbox.3 - tbox.1, 0.1);
        let kc = crop_intrinsics(&k, &coarse, COARSE_SIZE);
        let scoring = |i: usize, p: &Pose, label: u16| RenderItem {
            mesh: &self.models[i].scoring_mesh,
            pose: *p,
            label,
        };
        let alone = {
            r.render(
                &[scoring(self.target, &target_pose, 1)],
                &kc,
                &RenderOptions::default(),
            );
            count_label(r, COARSE_SIZE, 1)
        };
        if alone < 4 || side0 < 4.0 {
            return None;
        }
        let vis_box = loop {
            let mut items = vec![scoring(self.target, &target_pose, 1)];
            items.extend(placed.iter().map(|(mi, _, p)| scoring(*mi, p, 2)));
            r.render(&items, &kc, &RenderOptions::default());
            let vis = count_label(r, COARSE_SIZE, 1);
            let frac = vis as f64 / alone as f64;
            if placed.len() > n_behind && (frac < cfg.min_visib || vis < 4) {
                placed.pop();
                continue;
            }
            if vis < 4 {
                return None;
            }
            break label_box(r, COARSE_SIZE, 1, &coarse);
        };
        // The window a mask-based crop would take, jittered.
        let (bx, by, bw, bh) = vis_box;
        let mut win = CropWindow::from_box(bx, by, bw, bh, self.padding);
        let sc = rng.random_range(cfg.crop_scale[0]..=cfg.crop_scale[1]);
        let (cx, cy) = (
            win.x0 + win.side / 2.0 + rng.random_range(-1.0..=1.0) * cfg.crop_shift * win.side,
            win.y0 + win.side / 2.0 + rng.random_range(-1.0..=1.0) * cfg.crop_shift * win.side,
        );
        win.side *= sc;
        win.x0 = cx - win.side / 2.0;
        win.y0 = cy - win.side / 2.0;
        // Render at crop resolution, or at image resolution when the crop is smaller.
        let n = (win.side.ceil() as usize).clamp(8, self.size);
        let kv = crop_intrinsics(&k, &win, n);
        let mut items: Vec<RenderItem> = vec![RenderItem {
            mesh: &tm.mesh,
            pose: target_pose,
            label: 1,
        }];
        items.extend(placed.iter().map(|(mi, _, p)| scoring(*mi, p, 2)));
        let cull = tm.cullable && placed.iter().all(|(mi, _, _)| self.models[*mi].cullable);
        r.render(
            &items,
            &kv,
            &RenderOptions {
                cull_back_faces: cull,
                ..Default::default()
            },
        );
        // Lighting and materials of this sample.
        let lighting = self.random_lighting(&w2c, rng);
        let materials: Vec<([f32; 3], f32)> = (0..items.len())
            .map(|_| {
                let j = cfg.albedo_jitter;
                (
                    [0; 3].map(|_| 1.0 + rng.random_range(-1.0..=1.0f32) * j),
                    1.0 + rng.random_range(-1.0..=1.0f32) * j,
                )
            })
            .collect();
        let bg = self
            .backgrounds
            .sample_patch(n, win.side * rng.random_range(0.6..=1.6), rng);
        let np = n * n;
        let mut view = View {
            n,
            scale: win.side / n as f64,
            rgb: bg,
            depth: vec![0.0; np],
            lum: vec![0.5; np],
            visib: vec![false; np],
            coords: vec![[0.0; 3]; np],
            clean_depth: true,
            pose: Some((target_pose, kv)),
        };
        // The table plane (world z = 0) behind everything, for depth.
        let c2w = w2c.inverse();
        let cam_w = c2w.translation.vector;
        let rot_w = c2w.rotation;
        for y in 0..n as u32 {
            for x in 0..n as u32 {
                let i = y as usize * n + x as usize;
                match r.surface_point(&items, &kv, x, y) {
                    Some(sp) => {
                        let (gain, sat) = materials[sp.item];
                        let a = sp.albedo;
                        let g = (a[0] + a[1] + a[2]) / 3.0;
                        let alb =
                            [0, 1, 2].map(|c| ((g + (a[c] - g) * sat) * gain[c]).clamp(0.0, 1.0));
                        view.rgb[i] = lighting.shade(&sp, alb).map(|v| v.clamp(0.0, 1.0));
                        view.lum[i] = 0.299 * alb[0] + 0.587 * alb[1] + 0.114 * alb[2];
                        view.depth[i] = sp.position.z as f32;
                        if sp.item == 0 {
                            if let Some(p) = r.xyz(&items, x, y) {
                                view.visib[i] = true;
                                view.coords[i] = [p.x as f32, p.y as f32, p.z as f32];
                            }
                        }
                    }
                    None => {
                        let dir = rot_w * kv.ray(x as f64, y as f64);
                        if dir.z < -1e-9 {
                            let s = -cam_w.z / dir.z;
                            view.depth[i] = (s as f32).min(5000.0);
                        }
                    }
                }
            }
        }
        Some(view)
    }

    fn random_lighting(&self, w2c: &Pose, rng: &mut StdRng) -> Lighting {
        let cfg = &self.cfg;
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

    /// A jittered crop of a dataset instance, resampled to the network size.
    fn dataset_view(&self, rng: &mut StdRng) -> Option<View> {
        let cfg = &self.cfg;
        let p = &self.patches[rng.random_range(0..self.patches.len())];
        let [bx, by, bw, bh] = p.bbox;
        let mut win =
            CropWindow::from_box(bx as f64, by as f64, bw as f64, bh as f64, self.padding);
        let sc = rng.random_range(cfg.crop_scale[0]..=cfg.crop_scale[1]);
        let (cx, cy) = (
            win.x0 + win.side / 2.0 + rng.random_range(-1.0..=1.0) * cfg.crop_shift * win.side,
            win.y0 + win.side / 2.0 + rng.random_range(-1.0..=1.0) * cfg.crop_shift * win.side,
        );
        win.side *= sc;
        win.x0 = cx - win.side / 2.0;
        win.y0 = cy - win.side / 2.0;
        let n = (win.side.ceil() as usize).clamp(8, self.size);
        let (pw, ph) = p.rgb.dimensions();
        let np = n * n;
        let mut view = View {
            n,
            scale: win.side / n as f64,
            rgb: vec![[0.0; 3]; np],
            depth: vec![0.0; np],
            lum: vec![0.5; np],
            visib: vec![false; np],
            coords: vec![[0.0; 3]; np],
            clean_depth: false,
            pose: None,
        };
        for j in 0..n {
            for i in 0..n {
                let (x, y) = win.to_image(i, j, n);
                let (xi, yi) = (x.round(), y.round());
                if xi < 0.0 || yi < 0.0 || xi >= pw as f64 || yi >= ph as f64 {
                    continue;
                }
                let (xu, yu) = (xi as u32, yi as u32);
                let o = j * n + i;
                let px = p.rgb.get_pixel(xu, yu).0;
                view.rgb[o] = px.map(|v| v as f32 / 255.0);
                let pi = (yu * pw + xu) as usize;
                if let Some(d) = &p.depth {
                    view.depth[o] = d[pi];
                }
                if p.visib.data[pi] {
                    view.visib[o] = true;
                    view.coords[o] = p.coords[pi];
                }
            }
        }
        Some(view)
    }

    /// Appearance, depth sensor and mask jitter on a view; the network sample.
    fn finish(&self, mut v: View, rng: &mut StdRng) -> Option<(CoordSample, Vec<bool>)> {
        let cfg = &self.cfg;
        let n = v.n;
        if v.visib.iter().filter(|&&b| b).count() < MIN_VISIBLE_PIXELS.min(n * n / 16) {
            return None;
        }
        let rgb = augment(&mut v.rgb, n, n, v.scale as f32, &cfg.appearance, rng);
        let depth = if self.modality == Modality::Rgbd {
            if v.clean_depth {
                depth_sensor(&mut v.depth, &v.lum, n, n, &cfg.depth_sensor, rng);
            }
            Some(v.depth)
        } else {
            None
        };
        let truth = Mask {
            width: n as u32,
            height: n as u32,
            data: v.visib,
        };
        let input_mask = jitter_mask(&truth, v.scale, cfg, rng);
        if input_mask.count() < 4 {
            return None;
        }
        let win = CropWindow {
            x0: 0.0,
            y0: 0.0,
            side: n as f64,
        };
        let input = make_input(
            &rgb,
            depth.as_deref(),
            Some(&input_mask),
            &win,
            self.size,
            self.modality,
            self.models[self.target].diameter(),
        );
        // Targets: each crop pixel takes its nearest view pixel (as `make_target` does).
        let s = self.size;
        let plane = s * s;
        let mut mask = vec![0f32; plane];
        let mut visible = vec![false; plane];
        let mut src = vec![usize::MAX; plane];
        for j in 0..s {
            for i in 0..s {
                let (x, y) = win.to_image(i, j, s);
                let (xi, yi) = (x.round().max(0.0) as usize, y.round().max(0.0) as usize);
                let o = yi.min(n - 1) * n + xi.min(n - 1);
                visible[j * s + i] = truth.data[o];
                if truth.data[o] && input_mask.data[o] {
                    mask[j * s + i] = 1.0;
                    src[j * s + i] = o;
                }
            }
        }
        let mut targets = vec![0f32; self.syms.len() * 3 * plane];
        for (ks, sym) in self.syms.iter().enumerate() {
            let inv = sym.inverse();
            let t = &mut targets[ks * 3 * plane..(ks + 1) * 3 * plane];
            for (o, &si) in src.iter().enumerate() {
                if si == usize::MAX {
                    continue;
                }
                let p = v.coords[si];
                let q = inv * Point3::new(p[0] as f64, p[1] as f64, p[2] as f64);
                let nq = self.norm.normalize(&[q.x as f32, q.y as f32, q.z as f32]);
                for a in 0..3 {
                    t[a * plane + o] = nq[a];
                }
            }
        }
        if mask.iter().filter(|&&m| m > 0.5).count() < 4 {
            return None;
        }
        Some((
            CoordSample {
                input,
                targets,
                mask,
            },
            visible,
        ))
    }
}

/// Intrinsics of a square crop window rendered at `n × n`: crop pixel (i, j) is the ray of
/// image position [`CropWindow::to_image`]`(i, j, n)`.
pub fn crop_intrinsics(k: &Intrinsics, win: &CropWindow, n: usize) -> Intrinsics {
    let s = win.side / n as f64;
    Intrinsics {
        fx: k.fx / s,
        fy: k.fy / s,
        cx: (k.cx - win.x0 + 0.5) / s - 0.5,
        cy: (k.cy - win.y0 + 0.5) / s - 0.5,
        width: n as u32,
        height: n as u32,
    }
}

fn count_label(r: &Renderer, n: usize, label: u16) -> usize {
    let mut c = 0;
    for y in 0..n as u32 {
        for x in 0..n as u32 {
            c += (r.label(x, y) == label) as usize;
        }
    }
    c
}

/// Box `(x, y, w, h)` in image pixels of the pixels labelled `label` in an `n × n` render of
/// window `win`.
fn label_box(r: &Renderer, n: usize, label: u16, win: &CropWindow) -> (f64, f64, f64, f64) {
    let (mut x0, mut y0, mut x1, mut y1) = (usize::MAX, usize::MAX, 0, 0);
    for y in 0..n {
        for x in 0..n {
            if r.label(x as u32, y as u32) == label {
                x0 = x0.min(x);
                y0 = y0.min(y);
                x1 = x1.max(x);
                y1 = y1.max(y);
            }
        }
    }
    let s = win.side / n as f64;
    (
        win.x0 + x0 as f64 * s,
        win.y0 + y0 as f64 * s,
        (x1 + 1 - x0) as f64 * s,
        (y1 + 1 - y0) as f64 * s,
    )
}

/// Image rectangle `(x0, y0, x1, y1)` of a model's projected 3D box; `None` if behind the
/// camera or entirely off the image.
fn projected_box(m: &ObjectModel, pose: &Pose, k: &Intrinsics) -> Option<(f64, f64, f64, f64)> {
    let (mn, sz) = (m.info.min(), m.info.size());
    let mut r = (
        f64::INFINITY,
        f64::INFINITY,
        f64::NEG_INFINITY,
        f64::NEG_INFINITY,
    );
    for c in 0..8 {
        let p = Point3::new(
            mn.x + sz.x * (c & 1) as f64,
            mn.y + sz.y * ((c >> 1) & 1) as f64,
            mn.z + sz.z * ((c >> 2) & 1) as f64,
        );
        let uv = k.project(&(pose * p))?;
        r = (r.0.min(uv.x), r.1.min(uv.y), r.2.max(uv.x), r.3.max(uv.y));
    }
    let inside = r.2 > 0.0 && r.3 > 0.0 && r.0 < k.width as f64 && r.1 < k.height as f64;
    inside.then_some(r)
}

/// The input mask a segmentation would give: the true mask eroded or dilated (radius in image
/// pixels, converted to view pixels) and sometimes with a blob added or cut.
fn jitter_mask(truth: &Mask, scale: f64, cfg: &StreamConfig, rng: &mut StdRng) -> Mask {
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

/// Square patches (twice the visible box) around the usable instances of `target`.
fn load_patches(
    ds: &BopDataset,
    models: &[ObjectModel],
    target: &ObjectModel,
    cap: usize,
) -> Result<Vec<Patch>> {
    let mut r = Renderer::new();
    let mut out = Vec::new();
    for inst in index_instances(ds, models)
        .iter()
        .filter(|i| i.obj_id == target.id)
    {
        if out.len() >= cap {
            break;
        }
        let s = load_instance(ds, inst)?;
        if s.mask_visib.count() < MIN_VISIBLE_PIXELS {
            continue;
        }
        let [x, y, w, h] = s.mask_visib.bbox();
        let (iw, ih) = s.frame.rgb.dimensions();
        let side = w.max(h) * 2;
        let (cx, cy) = (x + w / 2, y + h / 2);
        let (x0, y0) = ((cx - side / 2).max(0), (cy - side / 2).max(0));
        let (x1, y1) = (
            (cx + side / 2).min(iw as i64),
            (cy + side / 2).min(ih as i64),
        );
        let (pw, ph) = ((x1 - x0) as u32, (y1 - y0) as u32);
        let (x0u, y0u) = (x0 as u32, y0 as u32);
        let rgb = image::imageops::crop_imm(&s.frame.rgb, x0u, y0u, pw, ph).to_image();
        let depth = s.frame.depth.as_ref().map(|d| {
            let mut o = Vec::with_capacity((pw * ph) as usize);
            for yy in 0..ph {
                for xx in 0..pw {
                    o.push(d[((y0u + yy) * iw + x0u + xx) as usize]);
                }
            }
            o
        });
        let item = r.render_model(target, &inst.pose, &s.frame.k);
        let mut visib = Mask::new(pw, ph);
        let mut coords = vec![[0f32; 3]; (pw * ph) as usize];
        for yy in 0..ph {
            for xx in 0..pw {
                let (gx, gy) = (x0u + xx, y0u + yy);
                if !s.mask_visib.get(gx, gy) {
                    continue;
                }
                if let Some(p) = r.xyz(&item, gx, gy) {
                    let o = (yy * pw + xx) as usize;
                    visib.data[o] = true;
                    coords[o] = [p.x as f32, p.y as f32, p.z as f32];
                }
            }
        }
        out.push(Patch {
            rgb,
            depth,
            visib,
            coords,
            bbox: [x - x0, y - y0, w, h],
        });
    }
    Ok(out)
}

struct Queue {
    next_job: u64,
    taken: u64,
    ready: BTreeMap<u64, Result<CoordSample, String>>,
    stop: bool,
}

struct Shared {
    gen: Arc<Generator>,
    q: Mutex<Queue>,
    cv_ready: Condvar,
    cv_space: Condvar,
    cap: u64,
}

/// Samples `start, start + 1, …` of a [`Generator`], produced ahead by worker threads and
/// handed out in order.
pub struct CoordStream {
    shared: Arc<Shared>,
    workers: Vec<std::thread::JoinHandle<()>>,
    next: u64,
}

impl CoordStream {
    /// Starts `workers` threads (0 = generate on the caller's thread) at sample `start`.
    pub fn start(gen: Arc<Generator>, start: u64, workers: usize) -> Self {
        let cap = gen.cfg.queue.max(1) as u64;
        let shared = Arc::new(Shared {
            gen,
            q: Mutex::new(Queue {
                next_job: start,
                taken: start,
                ready: BTreeMap::new(),
                stop: false,
            }),
            cv_ready: Condvar::new(),
            cv_space: Condvar::new(),
            cap,
        });
        let workers = (0..workers)
            .map(|_| {
                let sh = shared.clone();
                std::thread::spawn(move || worker(&sh))
            })
            .collect();
        Self {
            shared,
            workers,
            next: start,
        }
    }

    /// Index of the next sample [`CoordStream::take`] returns.
    pub fn position(&self) -> u64 {
        self.next
    }

    /// The next sample (waits for a worker if needed).
    pub fn take(&mut self) -> Result<CoordSample> {
        let i = self.next;
        self.next += 1;
        if self.workers.is_empty() {
            return self.shared.gen.sample(i);
        }
        let mut q = self.shared.q.lock().expect("stream queue");
        let r = loop {
            if let Some(r) = q.ready.remove(&i) {
                break r;
            }
            q = self.shared.cv_ready.wait(q).expect("stream queue");
        };
        q.taken = i + 1;
        self.shared.cv_space.notify_all();
        r.map_err(|e| anyhow!(e))
    }
}

fn worker(sh: &Shared) {
    loop {
        let job = {
            let mut q = sh.q.lock().expect("stream queue");
            while !q.stop && q.next_job >= q.taken + sh.cap {
                q = sh.cv_space.wait(q).expect("stream queue");
            }
            if q.stop {
                return;
            }
            q.next_job += 1;
            q.next_job - 1
        };
        let r = sh.gen.sample(job).map_err(|e| format!("{e:#}"));
        let mut q = sh.q.lock().expect("stream queue");
        q.ready.insert(job, r);
        sh.cv_ready.notify_all();
    }
}

impl Drop for CoordStream {
    fn drop(&mut self) {
        if let Ok(mut q) = self.shared.q.lock() {
            q.stop = true;
        }
        self.shared.cv_space.notify_all();
        for w in self.workers.drain(..) {
            let _ = w.join();
        }
    }
}

/// Worker threads for `requested` (0 = one per two cores, at least one).
pub fn worker_count(requested: usize) -> usize {
    if requested > 0 {
        return requested;
    }
    let cores = std::thread::available_parallelism()
        .map(|n| n.get())
        .unwrap_or(2);
    (cores / 2).max(1)
}
