//! The second look (stage 1, RGB): a crop classifier that decides each detection's class again
//! from the detection's own pixels at full resolution.
//!
//! The segmentation network sees a 640×480 photo at 384×288 (scale 1.5), where the ape and
//! the cat are ~36 pixels high and its centre heatmap's class planes decide the class from a
//! few cells; out of domain most of its errors are then a right box with the wrong class
//! between objects of similar colour (cat → ape, eggbox → can, eggbox → glue,
//! `docs/stage1.md`). The second look cuts the detection out of the full-resolution image by
//! its mask — the instance-aware crop the coordinate networks get ([`crate::nets::coord::crops`]:
//! tight box made square, padded, resized, the pixels outside the mask zeroed) — and a small
//! CNN gives the probabilities of every object and of *background* (the mask is no object).
//!
//! It trains on the coordinate networks' own stream ([`crate::nets::coord::stream`]), one
//! generator per object: the crops a mask-cut detection gives at test time, rendered at crop
//! resolution under random light, material, background, occluders and mask errors; the
//! background class on photo patches cut by random blob masks. So it learns from the same
//! renders that transfer to real photos for stage 2.
//!
//! With `train-cls --dataset` ([`mined`]) it also learns from the segmentation network's own
//! detections of training images: those on the background as background, those of an object
//! as that object, cut by the detector's masks.
//!
//! At inference ([`predict::relabel`]) every detection becomes a detection of each class the
//! classifier gives at least `min_class_prob`, scored `s^(1−a) · p^a` (`s` the detector's
//! score, `p` the classifier's probability, `a` = `weight`), with the mask head's mask of
//! that class; then NMS within each class by mask IoU.

pub mod config;
pub mod mined;
pub mod net;
pub mod predict;
pub mod train;

pub use config::{ClsConfig, ClsInferConfig, ClsNetConfig, ClsTrainConfig};
pub use net::ClsNet;
pub use predict::{relabel, ClsPredictor};
pub use train::{checkpoint_paths, ClsMeta, ClsReport, ClsSource, ClsTrainer};
