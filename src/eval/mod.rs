//! Evaluation: pose errors with bop_toolkit's definitions.

pub mod occlusion_map;
pub mod pose_error;
