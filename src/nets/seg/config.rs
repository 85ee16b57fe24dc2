//! The segmentation network's configuration, its input, its checkpoint sidecar and where its
//! checkpoint sets live: what training and inference share.

use std::path::{Path, PathBuf};

use anyhow::Result;
use image::RgbImage;
use serde::{Deserialize, Serialize};

use crate::base::modality::Modality;
use crate::nets::common::schedule::{scheduled_lr, LrSchedule};
use crate::nets::seg::decode::DetectParams;
use crate::nets::seg::net::SegNetConfig;
use crate::nets::seg::stream::SegStreamConfig;

/// Most inference scales a config may list.
pub const MAX_INFER_SCALES: usize = 4;
/// How several inference scales' detections are merged (`[train] infer_scale_merge`).
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, Serialize, Deserialize, clap::ValueEnum)]
#[serde(rename_all = "lowercase")]
pub enum ScaleMerge {
    /// Per-class NMS over every scale's detections: the best-scored is kept.
    #[default]
    Nms,
    /// As an ensemble's networks: each detection scored by the mean over the scales of their
    /// best detection of it (0 for a scale without one).
    Mean,
}

/// Largest `infer_split_px` (network pixels).
pub const MAX_INFER_SPLIT_PX: f32 = 4096.0;
/// Smallest and largest inference scale.
pub const MIN_INFER_SCALE: f32 = 0.25;
pub const MAX_INFER_SCALE: f32 = 4.0;
/// The power that decodes a camera's display-encoded (sRGB-like) image to linear light.
pub const CAMERA_DECODE_GAMMA: f32 = 2.2;
/// Smallest and largest input decoding power (`infer_gamma`).
pub const MIN_INFER_GAMMA: f32 = 0.2;
pub const MAX_INFER_GAMMA: f32 = 5.0;

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct SegTrainConfig {
    pub batch_size: usize,
    pub steps: u64,
    pub lr: f64,
    /// Scene images used (the rest of the pool is paste-on-background composites).
    pub pool_size: usize,
    pub paste_fraction: f64,
    pub paste_objects: usize,
    pub val_images: usize,
    pub val_fraction: f64,
    pub val_every: u64,
    pub save_every: u64,
    pub score_threshold: f32,
    pub nms_iou: f32,
    pub max_detections: usize,
    /// Inference scales: the image is run at the training input size times each, and the
    /// detections are merged by NMS. Scales above 1 give small objects more pixels.
    pub infer_scales: Vec<f32>,
    /// With several inference scales, each object is taken from one of them only: the
    /// largest at which its box (√ of its area) spans at most this many network pixels, or
    /// the smallest scale when it spans more at every one (`predict::responsible_scale`;
    /// SNIP's valid ranges). A large object run at a large scale outgrows the centre
    /// heatmap's reach, while a small one run at a small scale has too few pixels. 0: every
    /// scale's detections merged by NMS alone. A sidecar without the key reads as 0.
    pub infer_split_px: f32,
    /// How the inference scales' detections are merged: `nms` (per-class NMS over all of
    /// them, the best-scored kept) or `mean` (as an ensemble's networks,
    /// `predict::merge_ensemble`: each scale run through the whole inference on its own, and
    /// each kept detection scored by the mean over the scales of their best same-class
    /// detection overlapping it, so that what one scale alone finds counts for less). With
    /// one scale both are the same. A sidecar without the key reads as `nms`.
    pub infer_scale_merge: ScaleMerge,
    /// Test-time flipping: each scale also runs on the image mirrored left-right, and the
    /// two views' heatmaps, box sizes, centre offsets and mask logits are averaged (twice
    /// the inference time). A sidecar without the key (an older checkpoint) flips too.
    pub infer_flip: bool,
    /// Input decoding at inference: every colour value `v` (0–1) of an image becomes
    /// `v^infer_gamma` before the network sees it. ipose renders its objects in linear light
    /// (the shading written as it is), while a camera — and a renderer that writes sRGB —
    /// encodes the light for display (≈ `v^(1/2.2)`), so 2.2 ([`CAMERA_DECODE_GAMMA`])
    /// undoes that encoding and brings the objects' brightness back into the range training
    /// shows (docs/stage1.md, *Where the colour gap lies*); 1 leaves the image as it is, as
    /// ipose's own renders (`ipose synth`) are made. Applies to `eval`, `predict`, `segment`
    /// and `train-seg`'s `--val-dataset` validation, not to the training images or the
    /// held-out images of the training dataset. A sidecar without the key reads as 1.
    pub infer_gamma: f32,
    /// Mask refinement at inference ([`crate::nets::seg::refine`]): each detection's mask
    /// re-drawn within a band around its outline by the colours of the image (as it is, not
    /// decoded), so that the outline follows the image's edges rather than the mask head's
    /// blur. Boxes, classes and scores stay the network's. Applies where `infer_gamma`
    /// does; a sidecar without the key reads as off.
    pub infer_refine: bool,
    /// With `infer_refine`, each detection's score is multiplied by its mask's agreement with
    /// the image's colours: the IoU of the mask before and after the refinement
    /// ([`crate::nets::seg::refine::mask_agreement`]), so that a detection whose outline no
    /// colour edge supports (most are on the background) ranks lower. Classes, boxes and
    /// masks are unchanged; without `infer_refine` it does nothing. A sidecar without the key
    /// reads as off.
    pub infer_refine_score: bool,
    /// Each detection's box becomes its (refined) mask's tight box, as the detections files
    /// ipose writes and BOP's give it, instead of the box the network regressed. A sidecar
    /// without the key reads as off.
    pub infer_mask_box: bool,
    /// Soft suppression across classes at inference
    /// ([`crate::nets::seg::predict::suppress_across_classes`]): after the per-class NMS and
    /// the scores above, a detection whose mask overlaps a better-scored one of another class
    /// by an IoU above 0.5 has its score multiplied by `1 − IoU`, so that one object detected
    /// as two classes ranks the weaker class's detection below that class's right ones.
    /// Nothing is dropped. A sidecar without the key reads as off.
    pub infer_cross_class: bool,
    pub mask_weight: f64,
    pub reg_weight: f64,
    /// Weight of the RoI classifier's loss (`net.roi_classifier`).
    pub cls_weight: f64,
    /// Re-label and re-score the detections with the RoI classifier at inference (when the
    /// network has one).
    pub roi_rescore: bool,
    /// Learning-rate schedule after the warm-up.
    pub lr_schedule: LrSchedule,
    /// Probability that a training batch mixes the feature styles of its images after the
    /// first two stages (MixStyle: [`crate::nets::seg::net::mix_style`]); 0 = off.
    pub mixstyle_prob: f64,
    /// MixStyle's `λ ~ Beta(α, α)` (the paper's 0.1: mostly near one image's style or the
    /// other's).
    pub mixstyle_alpha: f64,
    /// Steps of linear warm-up from 0 to `lr`.
    pub warmup_steps: u64,
    /// The cosine schedule ends at `lr × min_lr_factor`.
    pub min_lr_factor: f64,
    /// Weight averaging (SWA; [`crate::nets::common::average`]): from this fraction of the
    /// run's steps on, the weights are written as a snapshot every `average_every` steps
    /// (into the checkpoint's `STEM.snapshots/`), and at the end of the run the network
    /// becomes the uniform mean of those snapshots and the final weights. The raw final
    /// weights stay there as the last snapshot, which `--resume` continues from. 0: off.
    /// Under a time budget the fraction is of the steps the budget is estimated to allow.
    pub average_from: f64,
    /// Steps between two snapshots when `average_from` is on.
    pub average_every: u64,
}

impl SegTrainConfig {
    /// Learning rate of step `t` (0-based) of a run of `total` steps.
    pub fn lr_at(&self, t: u64, total: u64) -> f64 {
        scheduled_lr(
            self.lr,
            self.lr_schedule,
            self.warmup_steps,
            self.min_lr_factor,
            t,
            total,
        )
    }

    /// The inference settings.
    pub fn detect_params(&self) -> DetectParams {
        DetectParams {
            score_threshold: self.score_threshold,
            nms_iou: self.nms_iou,
            max_detections: self.max_detections,
            roi_rescore: self.roi_rescore,
        }
    }

    /// Checks the values a run depends on; the error names the key and the allowed range.
    pub fn validate(&self) -> std::result::Result<(), String> {
        for (k, v) in [
            ("batch_size", self.batch_size as u64),
            ("pool_size", self.pool_size as u64),
            ("val_every", self.val_every),
            ("save_every", self.save_every),
            ("average_every", self.average_every),
            ("max_detections", self.max_detections as u64),
        ] {
            if v == 0 {
                return Err(format!("train.{k} = 0: needs at least 1"));
            }
        }
        if !(self.lr > 0.0 && self.lr.is_finite()) {
            return Err(format!("train.lr = {}: needs a positive number", self.lr));
        }
        for (k, v) in [
            ("paste_fraction", self.paste_fraction),
            ("val_fraction", self.val_fraction),
            ("min_lr_factor", self.min_lr_factor),
            ("mixstyle_prob", self.mixstyle_prob),
            ("score_threshold", self.score_threshold as f64),
            ("nms_iou", self.nms_iou as f64),
        ] {
            if !(0.0..=1.0).contains(&v) {
                return Err(format!("train.{k} = {v}: needs 0 ≤ value ≤ 1"));
            }
        }
        if !(0.0..1.0).contains(&self.average_from) {
            return Err(format!(
                "train.average_from = {}: needs 0 (off) ≤ value < 1 (a fraction of the run)",
                self.average_from
            ));
        }
        if !(MIN_INFER_GAMMA..=MAX_INFER_GAMMA).contains(&self.infer_gamma) {
            return Err(format!(
                "train.infer_gamma = {}: needs {MIN_INFER_GAMMA} ≤ value ≤ {MAX_INFER_GAMMA} \
                 (1: the image as it is; {CAMERA_DECODE_GAMMA}: a camera's image decoded)",
                self.infer_gamma
            ));
        }
        if self.infer_scales.is_empty()
            || self.infer_scales.len() > MAX_INFER_SCALES
            || self
                .infer_scales
                .iter()
                .any(|s| !(MIN_INFER_SCALE..=MAX_INFER_SCALE).contains(s))
        {
            return Err(format!(
                "train.infer_scales = {:?}: needs 1 to {MAX_INFER_SCALES} scales, each in \
                 {MIN_INFER_SCALE}..={MAX_INFER_SCALE}",
                self.infer_scales
            ));
        }
        if !(0.0..=MAX_INFER_SPLIT_PX).contains(&self.infer_split_px) {
            return Err(format!(
                "train.infer_split_px = {}: needs 0 (off) ≤ value ≤ {MAX_INFER_SPLIT_PX} \
                 network pixels",
                self.infer_split_px
            ));
        }
        if self.infer_scale_merge == ScaleMerge::Mean && self.infer_split_px > 0.0 {
            return Err(format!(
                "train.infer_scale_merge = \"mean\" scores each detection by every scale, \
                 train.infer_split_px = {} takes it from one: set infer_split_px = 0 or \
                 infer_scale_merge = \"nms\"",
                self.infer_split_px
            ));
        }
        if !(self.mixstyle_alpha > 0.0 && self.mixstyle_alpha.is_finite()) {
            return Err(format!(
                "train.mixstyle_alpha = {}: needs a positive number",
                self.mixstyle_alpha
            ));
        }
        if !(self.mask_weight >= 0.0 && self.reg_weight >= 0.0 && self.cls_weight >= 0.0) {
            return Err("train.mask_weight, reg_weight and cls_weight must be ≥ 0".into());
        }
        Ok(())
    }
}

impl Default for SegTrainConfig {
    fn default() -> Self {
        Self {
            batch_size: 4,
            steps: 600,
            lr: 2e-3,
            pool_size: 192,
            paste_fraction: 0.4,
            paste_objects: 5,
            val_images: 24,
            val_fraction: 0.2,
            val_every: 100,
            save_every: 200,
            score_threshold: 0.1,
            nms_iou: 0.5,
            max_detections: 20,
            infer_scales: vec![1.0],
            infer_split_px: 0.0,
            infer_scale_merge: ScaleMerge::Nms,
            infer_flip: true,
            infer_gamma: 1.0,
            infer_refine: false,
            infer_refine_score: false,
            infer_mask_box: false,
            infer_cross_class: false,
            mask_weight: 1.0,
            reg_weight: 1.0,
            cls_weight: 1.0,
            roi_rescore: true,
            lr_schedule: LrSchedule::Cosine,
            mixstyle_prob: 0.0,
            mixstyle_alpha: 0.1,
            warmup_steps: 100,
            min_lr_factor: 0.05,
            average_from: 0.0,
            average_every: 200,
        }
    }
}

#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct SegConfig {
    pub net: SegNetConfig,
    pub train: SegTrainConfig,
    pub stream: SegStreamConfig,
}

/// Resizes an image to the network input, normalised `[3, H, W]`.
pub fn image_input(rgb: &RgbImage, w: usize, h: usize) -> Vec<f32> {
    let (iw, ih) = rgb.dimensions();
    let plane = w * h;
    let mut out = vec![0f32; 3 * plane];
    for y in 0..h {
        for x in 0..w {
            let sx = (((x as f64 + 0.5) * iw as f64 / w as f64) as u32).min(iw - 1);
            let sy = (((y as f64 + 0.5) * ih as f64 / h as f64) as u32).min(ih - 1);
            let p = rgb.get_pixel(sx, sy).0;
            for c in 0..3 {
                out[c * plane + y * w + x] = (p[c] as f32 / 255.0
                    - crate::nets::seg::input::INPUT_MEAN)
                    / crate::nets::seg::input::INPUT_STD;
            }
        }
    }
    out
}

/// The colour part of the network input of a full-resolution image, resized to `w × h`:
/// [`image_input`], then the planes of [`SegNetConfig::colour_planes`] (contrast, decoded).
pub fn colour_input(net: &SegNetConfig, rgb: &RgbImage, w: usize, h: usize) -> Vec<f32> {
    let mut x = image_input(rgb, w, h);
    net.colour_planes().push(&mut x, w, h);
    x
}

/// The network input `[C, H, W]` of a full-resolution image (and its depth in mm, needed
/// when the network takes depth), resized to `w × h`.
pub fn net_input(
    net: &SegNetConfig,
    rgb: &RgbImage,
    depth: Option<&[f32]>,
    w: usize,
    h: usize,
) -> Result<Vec<f32>> {
    let mut x = colour_input(net, rgb, w, h);
    if net.depth {
        let d = depth.ok_or_else(|| {
            anyhow::anyhow!(
                "this segmentation network takes depth ([net] depth = true) and the image has none"
            )
        })?;
        let (iw, ih) = rgb.dimensions();
        x.extend(crate::nets::seg::input::depth_input(
            d,
            iw as usize,
            ih as usize,
            w,
            h,
            &net.reliefs(),
        )?);
    }
    Ok(x)
}

#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct SegCheckpointMeta {
    pub obj_ids: Vec<u32>,
    pub names: Vec<String>,
    /// The run's config. A sidecar written before `[net] depth_relief` (or `mask_fine`)
    /// existed lacks the key: its network has no relief plane (no stride-4 mask features),
    /// whatever the default for new configs.
    #[serde(deserialize_with = "sidecar_config")]
    pub config: SegConfig,
    pub step: u64,
    pub seed: u64,
    /// (step, loss, box AP50, mask AP50)
    pub history: Vec<(u64, f64, Option<f64>, Option<f64>)>,
    /// (step, box AP50, mask AP50, recall of ≥50%-visible instances) on `--val-dataset`.
    #[serde(default)]
    pub history_ood: Vec<(u64, f64, f64, f64)>,
    /// Steps the learning-rate schedule spans (the run's total; under a time budget the
    /// latest estimate). 0 in sidecars of earlier ipose: then `train.steps`.
    #[serde(default)]
    pub total_steps: u64,
    /// Set when the weights are a mean of snapshots (`train.average_from`); the raw weights
    /// of `step` are then its last snapshot.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub averaged: Option<crate::nets::common::average::Averaged>,
}

/// Reads a sidecar's config, where a missing `net.depth_relief` (`depth_relief_wide`,
/// `mask_fine`, `rgb_contrast`, `rgb_decoded`) means off (see
/// [`SegCheckpointMeta::config`]).
fn sidecar_config<'de, D: serde::Deserializer<'de>>(
    d: D,
) -> std::result::Result<SegConfig, D::Error> {
    crate::nets::common::checkpoint::config_with_legacy_net_keys(
        d,
        &[
            "depth_relief",
            "depth_relief_wide",
            "mask_fine",
            "rgb_contrast",
            "rgb_decoded",
        ],
    )
}

/// The checkpoint set of the segmentation network trained without depth (`segnet_rgb.*`) or
/// with it (`segnet_rgbd.*`): both live in one checkpoints folder.
pub fn seg_paths(dir: &Path, depth: bool) -> (PathBuf, PathBuf, PathBuf) {
    let stem = if depth { "segnet_rgbd" } else { "segnet_rgb" };
    (
        dir.join(format!("{stem}.safetensors")),
        dir.join(format!("{stem}.json")),
        dir.join(format!("{stem}.optim.safetensors")),
    )
}

/// The set an earlier ipose wrote (`segnet.*`, one per folder), still read where the named
/// set is absent.
pub fn legacy_seg_paths(dir: &Path) -> (PathBuf, PathBuf, PathBuf) {
    (
        dir.join("segnet.safetensors"),
        dir.join("segnet.json"),
        dir.join("segnet.optim.safetensors"),
    )
}

/// Whether the sidecar at `json` is of a network that takes depth (`false` when it cannot be
/// read: loading it says why).
pub(crate) fn sidecar_takes_depth(json: &Path) -> bool {
    std::fs::read_to_string(json)
        .ok()
        .and_then(|t| serde_json::from_str::<SegCheckpointMeta>(&t).ok())
        .is_some_and(|m| m.config.net.depth)
}

/// The segmentation network a pipeline of `modality` uses in `dir`, with whether it takes
/// depth: for RGB the RGB network; for RGB-D the depth network, else the RGB one (a colour
/// detector serves the RGB-D pipeline too). An earlier ipose's `segnet.*` is taken where it
/// fits and the named set is absent.
pub fn seg_for(dir: &Path, modality: Modality) -> Option<((PathBuf, PathBuf, PathBuf), bool)> {
    let named = |depth: bool| {
        let p = seg_paths(dir, depth);
        p.0.exists().then_some((p, depth))
    };
    let legacy = || {
        let p = legacy_seg_paths(dir);
        if !p.0.exists() {
            return None;
        }
        let d = sidecar_takes_depth(&p.1);
        Some((p, d))
    };
    match modality {
        Modality::Rgb => named(false).or_else(|| legacy().filter(|(_, d)| !d)),
        Modality::Rgbd => named(true).or_else(legacy).or_else(|| named(false)),
    }
}

/// Why a pipeline of `modality` has no segmentation network in `dir` (`None` when it has
/// one): none at all, or only one that takes depth for an RGB pipeline.
pub fn seg_refusal(dir: &Path, modality: Modality) -> Option<String> {
    if seg_for(dir, modality).is_some() {
        return None;
    }
    if modality == Modality::Rgb && seg_for(dir, Modality::Rgbd).is_some() {
        return Some(format!(
            "the segmentation network in {} takes depth ([net] depth = true): it serves RGB-D only; give depth (--depth FILE --depth-scale S) for an RGB-D run, or train one without depth for RGB (`ipose train-seg`)",
            dir.display()
        ));
    }
    Some(format!(
        "no {} segmentation network in {} (train it with `ipose train-seg`{})",
        modality.name(),
        dir.display(),
        if modality == Modality::Rgbd {
            ", with `[net] depth = true` for depth input"
        } else {
            ""
        }
    ))
}
