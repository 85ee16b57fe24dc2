//! Geometry: the non-learned stage 3 of iPose (the camera and pose types are in
//! [`crate::base`], re-exported here).
//!
//! * [`kabsch`]: rigid alignment of 3D–3D correspondences.
//! * [`pnp`]: P3P (Grunert), DLT and Levenberg–Marquardt refinement of 2D–3D correspondences.
//! * [`kdtree`] and [`icp`]: nearest neighbours and point-to-plane ICP.
//! * [`rgb_pose`]: iPose's RGB pose (PnP hypotheses + pre-emptive RANSAC).
//! * [`rgbd_pose`]: iPose's RGB-D pose (Kabsch hypotheses, render scoring, ICP, refinement).
//! * [`verify`]: the confidence of a pose (silhouette, reprojection or depth agreement).

pub mod icp;
pub mod kabsch;
pub mod kdtree;
pub mod pnp;
pub mod rgb_pose;
pub mod rgbd_pose;
pub mod verify;

pub use crate::base::{camera, pose};
