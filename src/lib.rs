//! # ipose
//!
//! A pure-Rust implementation of iPose (Hosseini Jafari et al., "iPose: Instance-Aware 6D Pose
//! Estimation of Partly Occluded Objects"): instance segmentation → per-object coordinate
//! regression → geometric pose estimation.
//!
//! The module layout follows the pipeline, each folder using only those before it:
//! `base` (camera, pose, mesh, object model, mask, detections) → `render` (CPU rasterizer) →
//! `data` (mesh and BOP I/O, synthesis, augmentation) and `geometry` (Kabsch, PnP, ICP, the
//! RGB and RGB-D poses) → `nets` (segmentation and coordinate networks, the sample stream) →
//! `pipeline` (stage 1 → 2 → 3 with pluggable sources) → `eval` (pose errors, metrics,
//! runner) → `commands` (what the CLI runs).
//!
//! Units everywhere: millimetres for lengths, pixels for image coordinates, OpenCV camera
//! convention (`x_cam = R · x_model + t`, x right, y down, z forward).

// `!(x > 0.0)` is this crate's way of saying "not positive, or NaN" in its input checks: the
// negated comparison is the point, not a slip.
#![allow(clippy::neg_cmp_op_on_partial_ord)]

pub mod base;
pub mod commands;
pub mod data;
pub mod eval;
pub mod geometry;
pub mod nets;
pub mod pipeline;
pub mod render;
pub mod util;

pub use base::camera::Intrinsics;
pub use base::pose::Pose;
