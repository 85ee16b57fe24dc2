//! Settings of the sample stream.

use serde::{Deserialize, Serialize};

use crate::data::appearance::{AppearanceConfig, DepthSensorConfig};
use crate::nets::common::look::{
    check_range, check_shade_gamma, check_view, LightRanges, DEFAULT_ALBEDO_JITTER,
};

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
    /// Share of the dataset crops that a `--dataset-detections` detection matches (mask IoU
    /// ≥ [`crate::base::detection::MATCH_IOU`]) which take that detection's mask as their
    /// input mask and its box as their crop (the others get the jittered true mask).
    pub detector_mask_prob: f64,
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
    /// Material: albedo raised to a power drawn log-uniformly from this range (colours read
    /// as sRGB or as linear by another renderer, another camera's tone curve); `[1, 1]`: off.
    pub albedo_gamma: [f32; 2],
    /// The tone curve of the rendered pixels: each sample's shaded colours raised to a power
    /// drawn log-uniformly from this range (`look::ShadeTone`: ≈ 1/2.2 is a camera's display
    /// encoding, 1 the renderer's own output); `[1, 1]` draws nothing.
    pub shade_gamma: [f32; 2],
    /// Crop window: centre shift up to ± this fraction of its side...
    pub crop_shift: f64,
    /// ...and side scaled by a factor in this range.
    pub crop_scale: [f64; 2],
    /// Probability that the input mask is eroded or dilated, by up to `mask_jitter_px`.
    pub mask_jitter_prob: f64,
    pub mask_jitter_px: f64,
    /// Probability that a blob is added to or cut from the input mask (a partly wrong mask).
    pub mask_blob_prob: f64,
    /// Probability that the input mask takes in the pixels of a neighbouring object (those
    /// within a dilation of the mask: a detector's mask that leaks into an occluder or a
    /// neighbour). Synthetic views only.
    pub mask_neighbour_prob: f64,
    /// Probability that the input mask loses what lies beyond a random line through it
    /// (10–50% of it: a detector that misses a part, e.g. beyond an occluder's edge).
    pub mask_cut_prob: f64,
    /// Probability that the input mask is the filled box of the true one (a detector whose
    /// mask head failed, or a box-only detector).
    pub mask_box_prob: f64,
    /// With `[net] mask_plane`: the loss on every visible pixel of the target in the crop,
    /// not only on those the input mask holds, so that the coordinates of the object do not
    /// depend on where a detector's mask drew its outline (`false`: the mask's pixels on the
    /// object, iPose's loss).
    pub loss_whole_object: bool,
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
            detector_mask_prob: 1.0,
            distance_mm: [350.0, 1500.0],
            elevation_deg: [5.0, 85.0],
            roll_deg: 35.0,
            border_px: 30.0,
            behind: [0, 3],
            occluders: [1, 2],
            min_visib: 0.25,
            lights: LightRanges::default().lights,
            ambient: LightRanges::default().ambient,
            light_intensity: LightRanges::default().light_intensity,
            light_tint: LightRanges::default().light_tint,
            specular: LightRanges::default().specular,
            albedo_jitter: DEFAULT_ALBEDO_JITTER,
            albedo_gamma: [1.0, 1.0],
            shade_gamma: [1.0, 1.0],
            crop_shift: 0.08,
            crop_scale: [0.9, 1.25],
            mask_jitter_prob: 0.6,
            mask_jitter_px: 4.0,
            mask_blob_prob: 0.2,
            mask_neighbour_prob: DETECTOR_MASK_PROB,
            mask_cut_prob: DETECTOR_MASK_PROB,
            mask_box_prob: 0.05,
            loss_whole_object: false,
            appearance: AppearanceConfig::default(),
            depth_sensor: DepthSensorConfig::default(),
        }
    }
}

impl StreamConfig {
    /// The lighting ranges of this config.
    pub fn light_ranges(&self) -> LightRanges {
        LightRanges {
            lights: self.lights,
            ambient: self.ambient,
            light_intensity: self.light_intensity,
            light_tint: self.light_tint,
            specular: self.specular,
        }
    }

    /// Checks every range; the error names the key.
    pub fn validate(&self) -> Result<(), String> {
        check_view(
            self.distance_mm,
            self.elevation_deg,
            self.roll_deg,
            self.albedo_gamma,
        )?;
        self.light_ranges().validate()?;
        check_shade_gamma(self.shade_gamma)?;
        check_range("crop_scale", self.crop_scale, 0.3, 4.0)?;
        for (name, r) in [("behind", self.behind), ("occluders", self.occluders)] {
            if r[0] > r[1] || r[1] > 8 {
                return Err(format!("stream.{name} = {r:?}: needs min ≤ max ≤ 8"));
            }
        }
        for (name, p) in [
            ("dataset_ratio", self.dataset_ratio),
            ("detector_mask_prob", self.detector_mask_prob),
            ("min_visib", self.min_visib),
            ("mask_jitter_prob", self.mask_jitter_prob),
            ("mask_blob_prob", self.mask_blob_prob),
            ("mask_neighbour_prob", self.mask_neighbour_prob),
            ("mask_cut_prob", self.mask_cut_prob),
            ("mask_box_prob", self.mask_box_prob),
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

/// Default probability of each of the structured mask errors of a detector
/// (`mask_neighbour_prob`, `mask_cut_prob`).
pub const DETECTOR_MASK_PROB: f64 = 0.15;
