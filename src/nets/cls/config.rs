//! Settings of the second look (`configs/clsnet.toml`; every key optional, these defaults).

use serde::{Deserialize, Serialize};

use crate::nets::coord::stream::StreamConfig;

/// Largest input side a config may ask for (pixels).
pub const MAX_INPUT_SIZE: usize = 256;
/// Largest layer width a config may ask for.
pub const MAX_WIDTH: usize = 2048;

/// The whole configuration.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, Default)]
#[serde(default, deny_unknown_fields)]
pub struct ClsConfig {
    pub net: ClsNetConfig,
    pub train: ClsTrainConfig,
    pub infer: ClsInferConfig,
    /// The crops' stream: the coordinate networks' (`configs/coordnet.toml`'s `[stream]`).
    pub stream: StreamConfig,
}

/// Architecture: stride-2 3×3 convolutions (ReLU) from `input_size` down, the last map
/// flattened, one hidden fully connected layer (ReLU), a linear layer to the objects plus
/// background.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct ClsNetConfig {
    /// Square input side (pixels); a multiple of 2^(number of convolutions).
    pub input_size: usize,
    /// Output channels of the stride-2 convolutions.
    pub channels: Vec<usize>,
    /// Width of the hidden fully connected layer.
    pub hidden: usize,
}

impl Default for ClsNetConfig {
    fn default() -> Self {
        Self {
            input_size: 64,
            channels: vec![32, 64, 128, 256],
            hidden: 256,
        }
    }
}

/// Training.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct ClsTrainConfig {
    pub batch_size: usize,
    pub steps: u64,
    pub lr: f64,
    pub warmup_steps: u64,
    /// The cosine schedule ends at `lr` × this.
    pub min_lr_factor: f64,
    /// Square crop around the mask box, enlarged by this fraction (as the coordinate
    /// networks' `crop_padding`).
    pub crop_padding: f64,
    /// Share of object crops that get the object-centric occluders.
    pub occlusion_prob: f64,
    /// Share of samples of the background class (photo patches cut by random blob masks).
    pub background_share: f64,
    /// With the detector's own detections of training images (`train-cls --dataset`,
    /// [`super::mined`]): the share of the background samples drawn from those on the
    /// background.
    pub mined_share: f64,
    /// With them: the share of the object samples drawn from those that match an instance,
    /// cut by the detector's mask and labelled with the instance's object.
    pub mined_positive_share: f64,
    /// Held-out crops the validation classifies (half of them occluded).
    pub val_size: usize,
    pub val_every: u64,
}

impl Default for ClsTrainConfig {
    fn default() -> Self {
        Self {
            batch_size: 32,
            steps: 6000,
            lr: 1e-3,
            warmup_steps: 100,
            min_lr_factor: 0.05,
            crop_padding: 0.15,
            occlusion_prob: 0.6,
            background_share: 0.15,
            mined_share: 0.5,
            mined_positive_share: 0.25,
            val_size: 256,
            val_every: 500,
        }
    }
}

/// How the classifier re-decides detections.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct ClsInferConfig {
    /// A class the classifier gives a detection at least this probability becomes a
    /// detection of that class.
    pub min_class_prob: f32,
    /// Weight `a` of the classifier in a detection's score `s^(1−a) · p^a`.
    pub weight: f32,
    /// `s` for each class is the detector's own evidence for that class: its score for the
    /// class it gave, and for another class the centre heatmap's probability of that class
    /// scaled as its score was (a product of the two experts); `false`: the detection's
    /// score for every class.
    pub detector_per_class: bool,
    /// Two detections of one class whose masks overlap by more than this IoU are one: the
    /// lower-scored is dropped.
    pub nms_iou: f64,
}

impl Default for ClsInferConfig {
    fn default() -> Self {
        Self {
            min_class_prob: 0.1,
            weight: 0.5,
            detector_per_class: true,
            nms_iou: 0.5,
        }
    }
}

impl ClsConfig {
    pub fn validate(&self) -> Result<(), String> {
        let n = &self.net;
        let depth = n.channels.len();
        if depth == 0 || depth > 6 {
            return Err(format!(
                "net.channels needs 1 to 6 values, got {}",
                n.channels.len()
            ));
        }
        if n.input_size == 0
            || n.input_size > MAX_INPUT_SIZE
            || !n.input_size.is_multiple_of(1 << depth)
        {
            return Err(format!(
                "net.input_size = {}: needs a multiple of {} up to {MAX_INPUT_SIZE}",
                n.input_size,
                1 << depth
            ));
        }
        if n.channels
            .iter()
            .chain([&n.hidden])
            .any(|&c| c == 0 || c > MAX_WIDTH)
        {
            return Err(format!("net.channels and net.hidden need 1 to {MAX_WIDTH}"));
        }
        let t = &self.train;
        if t.batch_size == 0 || t.steps == 0 {
            return Err("train.batch_size and train.steps must be positive".into());
        }
        if !(t.lr.is_finite() && t.lr > 0.0) {
            return Err(format!("train.lr = {}: needs a positive number", t.lr));
        }
        for (k, v) in [
            ("train.min_lr_factor", t.min_lr_factor),
            ("train.occlusion_prob", t.occlusion_prob),
            ("train.background_share", t.background_share),
            ("train.mined_share", t.mined_share),
            ("train.mined_positive_share", t.mined_positive_share),
        ] {
            if !(0.0..=1.0).contains(&v) {
                return Err(format!("{k} = {v}: needs 0 to 1"));
            }
        }
        if t.background_share >= 1.0 {
            return Err("train.background_share must leave room for the objects (< 1)".into());
        }
        if !(0.0..=2.0).contains(&t.crop_padding) {
            return Err(format!(
                "train.crop_padding = {}: needs 0 to 2",
                t.crop_padding
            ));
        }
        if t.val_size == 0 || t.val_every == 0 {
            return Err("train.val_size and train.val_every must be positive".into());
        }
        let i = &self.infer;
        if !(0.0..=1.0).contains(&i.min_class_prob) || i.min_class_prob <= 0.0 {
            return Err(format!(
                "infer.min_class_prob = {}: needs more than 0, at most 1",
                i.min_class_prob
            ));
        }
        if !(0.0..=1.0).contains(&i.weight) {
            return Err(format!("infer.weight = {}: needs 0 to 1", i.weight));
        }
        if !(0.0..=1.0).contains(&i.nms_iou) {
            return Err(format!("infer.nms_iou = {}: needs 0 to 1", i.nms_iou));
        }
        self.stream.validate().map_err(|e| format!("stream: {e}"))
    }
}
