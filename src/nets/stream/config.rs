//! Settings of the sample stream.

use serde::{Deserialize, Serialize};

use crate::data::appearance::{AppearanceConfig, DepthSensorConfig};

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
    /// Material: albedo raised to a power drawn log-uniformly from this range (colours read
    /// as sRGB or as linear by another renderer, another camera's tone curve); `[1, 1]`: off.
    pub albedo_gamma: [f32; 2],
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
            albedo_gamma: [1.0, 1.0],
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
        check_range("distance_mm", self.distance_mm, 50.0, 1e5)?;
        check_range("elevation_deg", self.elevation_deg, 0.0, 89.0)?;
        check_range("crop_scale", self.crop_scale, 0.3, 4.0)?;
        let f = |a: [f32; 2]| [a[0] as f64, a[1] as f64];
        check_range("ambient", f(self.ambient), 0.0, 2.0)?;
        check_range("light_intensity", f(self.light_intensity), 0.0, 5.0)?;
        check_range("specular", f(self.specular), 0.0, 2.0)?;
        check_range(
            "albedo_gamma",
            f(self.albedo_gamma),
            MIN_ALBEDO_GAMMA,
            MAX_ALBEDO_GAMMA,
        )?;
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

/// Bounds of the albedo power range a config may ask for.
pub const MIN_ALBEDO_GAMMA: f64 = 0.2;
pub const MAX_ALBEDO_GAMMA: f64 = 5.0;

/// `stream.NAME = [min, max]` must satisfy `lo ≤ min ≤ max ≤ hi`; the error names the key.
pub(super) fn check_range(name: &str, r: [f64; 2], lo: f64, hi: f64) -> Result<(), String> {
    if !(r[0] <= r[1] && r[0] >= lo && r[1] <= hi) {
        Err(format!(
            "stream.{name} = {r:?}: needs {lo} ≤ min ≤ max ≤ {hi}"
        ))
    } else {
        Ok(())
    }
}
