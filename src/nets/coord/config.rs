//! The coordinate network's configuration (`configs/coordnet.toml`), the constants of its
//! samples and metric, and its checkpoint's sidecar, shared by the stream, the data, the
//! trainer and the predictor.

use std::path::{Path, PathBuf};

use serde::{Deserialize, Serialize};

use crate::nets::common::schedule::{scheduled_lr, LrSchedule};
use crate::nets::coord::crops::CoordNorm;
use crate::nets::coord::net::{CoordNetConfig, Modality};
use crate::nets::coord::stream::StreamConfig;

/// Inlier distance of the paper's coordinate metric (mm).
pub const INLIER_MM: f32 = 20.0;
/// Default weight of the visible-mask loss. The Huber gradient of a pixel is at most
/// `huber_delta` (0.05) per coordinate and shrinks as the coordinates converge, the
/// cross-entropy's stays up to 1: measured on the ape (RGB, docs/stage2.md), a weight of 0.1
/// let the head take over the shared layers (held-out inlier rate 41% after 5 minutes against
/// 91% without the head), 0.01 left the coordinates as they are.
pub const DEFAULT_VISIBLE_WEIGHT: f64 = 0.01;
/// Default weight of the symmetry head's loss (as [`DEFAULT_VISIBLE_WEIGHT`], a weight the
/// shared layers bear beside the Huber loss).
pub const DEFAULT_SYMMETRY_WEIGHT: f64 = 0.01;
/// Continuous symmetries are discretised to at most this many targets for the loss.
pub const MAX_LOSS_SYMMETRIES: usize = 36;

/// Optimisation and data settings (the `[train]` table of `configs/coordnet.toml`).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct TrainConfig {
    pub batch_size: usize,
    pub steps: u64,
    pub lr: f64,
    pub beta1: f64,
    pub beta2: f64,
    pub eps: f64,
    /// Huber threshold in normalised coordinate units.
    pub huber_delta: f64,
    /// Crop padding (fraction of the box side).
    pub crop_padding: f64,
    /// Training crops prepared up front (instances × augmentations).
    pub pool_size: usize,
    pub val_size: usize,
    /// Also validate on the held-out crops with the object-centric occlusion applied.
    pub val_occluded: bool,
    /// Object-centric occlusion augmentation (turn off with `--no-augment`).
    pub augment: bool,
    /// Share of training crops that get occluders.
    pub augment_prob: f64,
    pub val_every: u64,
    pub save_every: u64,
    /// Share of images held out for validation (the last ones of each scene).
    pub val_fraction: f64,
    /// Learning-rate schedule after the warm-up.
    pub lr_schedule: LrSchedule,
    /// Steps of linear warm-up from 0 to `lr`.
    pub warmup_steps: u64,
    /// The cosine schedule ends at `lr × min_lr_factor`.
    pub min_lr_factor: f64,
    /// Weight of the visible-mask loss (binary cross-entropy) beside the Huber loss, for a
    /// network with `[net] visible_mask`.
    pub visible_weight: f64,
    /// Weight of the symmetry head's loss (binary cross-entropy) beside the Huber loss, for a
    /// network with `[net] symmetry_head`.
    pub symmetry_weight: f64,
}

impl TrainConfig {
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

    /// Probability that a training sample gets the object-centric occlusion (0 when off).
    pub fn occlusion_prob(&self) -> f64 {
        if self.augment {
            self.augment_prob
        } else {
            0.0
        }
    }

    /// Checks the values a run depends on; the error names the key.
    pub fn validate(&self) -> std::result::Result<(), String> {
        let pos = [
            ("batch_size", self.batch_size as u64),
            ("val_every", self.val_every),
            ("save_every", self.save_every),
            ("pool_size", self.pool_size as u64),
        ];
        for (k, v) in pos {
            if v == 0 {
                return Err(format!("train.{k} = 0: needs at least 1"));
            }
        }
        if !(self.lr > 0.0 && self.lr.is_finite()) {
            return Err(format!("train.lr = {}: needs a positive number", self.lr));
        }
        if !(0.0..=1.0).contains(&self.min_lr_factor) {
            return Err(format!(
                "train.min_lr_factor = {}: needs 0 ≤ f ≤ 1",
                self.min_lr_factor
            ));
        }
        if !(0.0..1.0).contains(&self.val_fraction) || !(0.0..=1.0).contains(&self.augment_prob) {
            return Err(
                "train.val_fraction needs 0 ≤ f < 1 and train.augment_prob 0 ≤ p ≤ 1".into(),
            );
        }
        for (key, w) in [
            ("visible_weight", self.visible_weight),
            ("symmetry_weight", self.symmetry_weight),
        ] {
            if !(w >= 0.0 && w.is_finite()) {
                return Err(format!("train.{key} = {w}: needs a finite number ≥ 0"));
            }
        }
        if !(self.huber_delta > 0.0) || !(self.crop_padding >= 0.0) {
            return Err("train.huber_delta must be > 0 and train.crop_padding ≥ 0".into());
        }
        Ok(())
    }
}

impl Default for TrainConfig {
    fn default() -> Self {
        Self {
            batch_size: 16,
            steps: 1000,
            lr: 1e-3,
            beta1: 0.9,
            beta2: 0.999,
            eps: 1e-8,
            huber_delta: 0.05,
            crop_padding: 0.15,
            pool_size: 512,
            val_size: 64,
            val_occluded: true,
            augment: true,
            augment_prob: 0.6,
            val_every: 100,
            save_every: 250,
            val_fraction: 0.2,
            lr_schedule: LrSchedule::Cosine,
            warmup_steps: 100,
            min_lr_factor: 0.05,
            visible_weight: DEFAULT_VISIBLE_WEIGHT,
            symmetry_weight: DEFAULT_SYMMETRY_WEIGHT,
        }
    }
}

/// `configs/coordnet.toml`.
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct CoordConfig {
    pub net: CoordNetConfig,
    pub train: TrainConfig,
    pub stream: StreamConfig,
}

impl CoordConfig {
    pub fn validate(&self) -> std::result::Result<(), String> {
        self.net.validate()?;
        self.train.validate()?;
        if self.stream.loss_whole_object && !self.net.mask_plane {
            return Err(
                "stream.loss_whole_object = true needs net.mask_plane = true (without \
                 the plane the crop's pixels outside the input mask are zero)"
                    .into(),
            );
        }
        self.stream.validate()
    }
}

/// Sidecar of a checkpoint: what is needed to rebuild and resume.
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct CoordCheckpointMeta {
    pub object: String,
    pub obj_id: u32,
    pub modality: Modality,
    /// The run's config. A sidecar written before `[net] visible_mask` or `symmetry_head`
    /// existed lacks the key: its network has no such head, whatever the default for new
    /// configs.
    #[serde(deserialize_with = "sidecar_config")]
    pub config: CoordConfig,
    pub norm: CoordNorm,
    pub diameter: f64,
    pub step: u64,
    pub seed: u64,
    /// (step, train loss, validation inlier rate)
    pub history: Vec<(u64, f64, Option<f64>)>,
    /// (step, inlier rate on the occluded held-out crops)
    #[serde(default)]
    pub history_occluded: Vec<(u64, f64)>,
    /// (step, inlier rate on the out-of-domain validation set, and on its occluded instances)
    #[serde(default)]
    pub history_ood: Vec<(u64, Option<f64>, Option<f64>)>,
    /// Steps of the run the learning-rate schedule spans.
    #[serde(default)]
    pub total_steps: u64,
}

/// Reads a sidecar's config, where a missing `net.visible_mask` or `net.symmetry_head` means
/// off (see
/// [`CoordCheckpointMeta::config`]).
fn sidecar_config<'de, D: serde::Deserializer<'de>>(
    d: D,
) -> std::result::Result<CoordConfig, D::Error> {
    crate::nets::common::checkpoint::config_with_legacy_net_keys(
        d,
        &["visible_mask", "symmetry_head"],
    )
}

/// Checkpoint file paths for an object and modality under `dir`.
pub fn checkpoint_paths(
    dir: &Path,
    object: &str,
    modality: Modality,
) -> (PathBuf, PathBuf, PathBuf) {
    let base = format!("{object}_{}", modality.name());
    (
        dir.join(format!("{base}.safetensors")),
        dir.join(format!("{base}.json")),
        dir.join(format!("{base}.optim.safetensors")),
    )
}
