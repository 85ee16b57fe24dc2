//! # ipose
//!
//! A pure-Rust implementation of iPose (Hosseini Jafari et al., "iPose: Instance-Aware 6D Pose
//! Estimation of Partly Occluded Objects"): instance segmentation → per-object coordinate
//! regression → geometric pose estimation.
//!
//! The module layout follows the pipeline:
//! `data` (meshes, models, datasets) → `render` (CPU rasterizer) → `geometry` (camera, PnP,
//! Kabsch, ICP, RANSAC) → `commands` (what the CLI runs).
//!
//! Units everywhere: millimetres for lengths, pixels for image coordinates, OpenCV camera
//! convention (`x_cam = R · x_model + t`, x right, y down, z forward).

pub mod commands;
pub mod data;
pub mod eval;
pub mod geometry;
pub mod nets;
pub mod pipeline;
pub mod render;
pub mod util;

pub use geometry::camera::Intrinsics;
pub use geometry::pose::Pose;
