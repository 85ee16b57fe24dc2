//! Evaluation: pose errors with bop_toolkit's definitions.

pub mod pose_error;
