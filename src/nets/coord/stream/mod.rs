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
//! procedural texture), the camera response ([`crate::data::appearance::AppearanceConfig`]) and,
//! for RGB-D, the depth sensor ([`crate::data::appearance::DepthSensorConfig`]) are all
//! randomised. The input mask is jittered (eroded,
//! dilated, partly wrong) the way a predicted mask is; the loss mask is the target's true
//! visible pixels inside it.
//!
//! Crops of a given BOP dataset can be mixed in (`dataset_ratio`): they get the same crop,
//! mask and appearance jitter, or — given a detector's detections of the dataset's images —
//! the matched detection's mask and box as a detector would give them at test time
//! (`detector_mask_prob`).
//!
//! Sample `i` is a function of the seed and `i` only, whatever the number of workers, so a run
//! is reproducible and a resumed run continues the same stream.

pub(crate) mod config;
mod dataset;
mod masks;
pub(crate) mod scene;

use dataset::{load_patches, Patch};
use masks::jitter_mask;

pub use config::StreamConfig;
pub use scene::crop_intrinsics;

use anyhow::{anyhow, bail, Result};
use nalgebra::Point3;
use rand::rngs::StdRng;
use rand::Rng;

use crate::base::camera::Intrinsics;
use crate::base::detection::MATCH_IOU;
use crate::base::mask::Mask;
use crate::base::mesh::Mesh;
use crate::base::modality::Modality;
use crate::base::object::{ObjectModel, CULLABLE_CONSISTENCY};
use crate::base::pose::Pose;
use crate::data::appearance::{augment, depth_sensor};
use crate::data::bop::BopDataset;
use crate::data::detections::DetectionSet;
use crate::data::synth::{footprint_radius, Backgrounds};
use crate::nets::coord::crops::{make_input, CoordNorm, CropWindow};
use crate::nets::coord::crops::{CoordSample, MIN_VISIBLE_PIXELS};
use crate::render::Renderer;

pub use crate::nets::common::stream::{sub_rng, worker_count, SampleSource, Stream};

/// Faces of the target mesh the stream renders (a crop of at most 64×64 pixels gains nothing
/// from more; the LM-O models have 12k–46k). Its object coordinates deviate from the full
/// mesh's surface by at most the decimation's cell size (see `Mesh::decimated`).
pub const STREAM_MESH_FACES: usize = 6000;
/// Resolution of the coarse pass that finds the target's visible box.
const COARSE_SIZE: usize = 32;
/// Draws per sample before giving up (a draw fails when the target is hidden or off-image).
const MAX_DRAWS: usize = 24;
/// Seed domain of the held-out in-domain validation samples (never used in training).
const VAL_DOMAIN: u64 = 0x005E_ED0F_7A11_DA7E;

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
    /// Pixels of other objects (occluders, distractors; empty where unknown).
    others: Vec<bool>,
    /// The input mask when it is given (a detector's, for dataset views); `None`: the true
    /// mask jittered.
    input_mask: Option<Vec<bool>>,
    /// Whether `depth` is a clean render (gets the sensor model) or already a sensor's.
    clean_depth: bool,
    /// Synthetic views: the target's pose and the view's intrinsics (`n × n`).
    pose: Option<(Pose, Intrinsics)>,
}

impl View {
    /// An empty `n × n` view (black, no depth, no target pixels) of `scale` image pixels per
    /// view pixel.
    fn blank(n: usize, scale: f64, clean_depth: bool, pose: Option<(Pose, Intrinsics)>) -> Self {
        let np = n * n;
        Self {
            n,
            scale,
            rgb: vec![[0.0; 3]; np],
            depth: vec![0.0; np],
            lum: vec![0.5; np],
            visib: vec![false; np],
            coords: vec![[0.0; 3]; np],
            others: Vec::new(),
            input_mask: None,
            clean_depth,
            pose,
        }
    }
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

/// The sample generator: everything a worker needs, immutable and shared.
pub struct Generator {
    pub cfg: StreamConfig,
    pub modality: Modality,
    pub size: usize,
    pub padding: f64,
    /// The input's mask as a plane, the crop not cut (`[net] mask_plane`).
    pub mask_plane: bool,
    /// Probability that a training sample gets object-centric occluders (0 = augmentation off).
    pub occlusion_prob: f64,
    pub seed: u64,
    /// Camera of the synthetic samples.
    pub k: Intrinsics,
    models: Vec<ObjectModel>,
    target: usize,
    /// The target's mesh as the stream renders it ([`STREAM_MESH_FACES`]) and whether its
    /// back faces may be culled.
    target_mesh: Mesh,
    target_cullable: bool,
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
    /// The input's mask as a plane, the crop not cut (`[net] mask_plane`).
    pub mask_plane: bool,
    pub occlusion_prob: f64,
    pub seed: u64,
    pub k: Intrinsics,
    pub models: &'a [ObjectModel],
    pub target: &'a ObjectModel,
    pub syms: Vec<Pose>,
    pub backgrounds: Backgrounds,
    /// Optional dataset whose crops of the target are mixed in.
    pub dataset: Option<&'a BopDataset>,
    /// Optional detections of the dataset's images (a detector's output, e.g. `ipose eval
    /// --seg net`'s `detections.json`): a crop whose instance a detection of its object
    /// matches takes that mask as its input mask (`detector_mask_prob`).
    pub detections: Option<&'a DetectionSet>,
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
            Some(ds) if spec.cfg.dataset_ratio > 0.0 => load_patches(
                ds,
                spec.models,
                spec.target,
                spec.cfg.dataset_cache,
                spec.detections,
            )?,
            _ => Vec::new(),
        };
        if spec.dataset.is_some() && spec.cfg.dataset_ratio > 0.0 && patches.is_empty() {
            bail!(
                "the dataset has no instance of '{}' with at least {MIN_VISIBLE_PIXELS} visible pixels",
                spec.target.name
            );
        }
        if let Some(set) = spec.detections {
            if !patches.is_empty() && !patches.iter().any(|p| p.has_detection()) {
                bail!(
                    "{}: no detection of '{}' matches one of its {} dataset instances (mask IoU ≥ {MATCH_IOU}): are these detections of this dataset's images?",
                    set.path.display(),
                    spec.target.name,
                    patches.len()
                );
            }
        }
        let target_mesh = spec.target.mesh.decimated(STREAM_MESH_FACES);
        let target_cullable = spec.target.cullable
            && target_mesh.orientation_consistency() > CULLABLE_CONSISTENCY
            && target_mesh.signed_volume() > 0.0;
        Ok(Self {
            target_mesh,
            target_cullable,
            radii: spec.models.iter().map(footprint_radius).collect(),
            norm: CoordNorm::of(spec.target),
            cfg: spec.cfg,
            modality: spec.modality,
            size: spec.size,
            padding: spec.padding,
            mask_plane: spec.mask_plane,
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

    /// Number of dataset crops that a detection matches (their input mask can be the
    /// detector's).
    pub fn detector_masked_instances(&self) -> usize {
        self.patches.iter().filter(|p| p.has_detection()).count()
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

    /// The window a mask-based crop of the box `(x, y, w, h)` would take (padding as at test
    /// time), jittered in centre and side, and the view resolution to render or sample it at:
    /// the network size, or the window's own size in image pixels when that is smaller.
    fn crop_window(&self, b: (f64, f64, f64, f64), rng: &mut StdRng) -> (CropWindow, usize) {
        let cfg = &self.cfg;
        let mut win = CropWindow::from_box(b.0, b.1, b.2, b.3, self.padding);
        let sc = rng.random_range(cfg.crop_scale[0]..=cfg.crop_scale[1]);
        let (cx, cy) = (
            win.x0 + win.side / 2.0 + rng.random_range(-1.0..=1.0) * cfg.crop_shift * win.side,
            win.y0 + win.side / 2.0 + rng.random_range(-1.0..=1.0) * cfg.crop_shift * win.side,
        );
        win.side *= sc;
        win.x0 = cx - win.side / 2.0;
        win.y0 = cy - win.side / 2.0;
        (win, (win.side.ceil() as usize).clamp(8, self.size))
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
        let input_mask = match v.input_mask.take() {
            Some(data) => Mask {
                width: n as u32,
                height: n as u32,
                data,
            },
            None => jitter_mask(&truth, &v.others, v.scale, cfg, rng),
        };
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
            self.mask_plane,
        );
        // Targets: each crop pixel takes its nearest view pixel (as `make_target` does).
        let s = self.size;
        let plane = s * s;
        let mut mask = vec![0f32; plane];
        let mut visible = vec![false; plane];
        let mut fg = vec![-1f32; plane];
        let mut src = vec![usize::MAX; plane];
        // The loss on every visible pixel of the target (`loss_whole_object`), or on those
        // of the input mask.
        let whole = cfg.loss_whole_object && self.mask_plane;
        for j in 0..s {
            for i in 0..s {
                let (x, y) = win.to_image(i, j, s);
                let (xi, yi) = (x.round().max(0.0) as usize, y.round().max(0.0) as usize);
                let o = yi.min(n - 1) * n + xi.min(n - 1);
                visible[j * s + i] = truth.data[o];
                if input_mask.data[o] {
                    fg[j * s + i] = truth.data[o] as u8 as f32;
                }
                if truth.data[o] && (input_mask.data[o] || whole) {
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
                fg,
            },
            visible,
        ))
    }
}

impl SampleSource for Generator {
    type Sample = CoordSample;
    fn make(&self, i: u64) -> Result<CoordSample> {
        self.sample(i)
    }
    fn queue_len(&self) -> usize {
        self.cfg.queue
    }
}

/// The coordinate network's stream.
pub type CoordStream = Stream<Generator>;
