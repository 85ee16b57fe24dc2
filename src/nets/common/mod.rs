//! What both networks use: custom ops, the optimiser, weight averaging, RoIAlign,
//! schedules, budgets, checkpoint sets, the model-set manifest, the worker-queue sample
//! stream and the streams' random lighting and materials.

pub mod adam;
pub mod average;
pub mod budget;
pub mod checkpoint;
pub mod init;
pub mod look;
pub mod model_set;
pub mod ops;
pub mod roi;
pub mod schedule;
pub mod stream;
