//! Evaluation: pose errors with bop_toolkit's definitions.

pub mod ablation;
pub mod bop_results;
pub mod draw;
pub mod metrics;
pub mod occlusion_map;
pub mod pose_error;
pub mod runner;
