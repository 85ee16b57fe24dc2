//! What the CLI runs: each subcommand is a function taking its own argument struct.

pub mod ablate;
pub mod demo;
pub mod eval;
pub mod occlusion_map;
pub mod progress;
pub mod render;
pub mod seg;
pub mod synth;
pub mod train;
