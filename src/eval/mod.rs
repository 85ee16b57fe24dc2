//! Evaluation: pose errors with bop_toolkit's definitions, and stage 1's detection figures.

pub mod ablation;
pub mod bop_results;
pub mod detection;
pub mod draw;
pub mod metrics;
pub mod occlusion_map;
pub mod pose_error;
pub mod runner;
