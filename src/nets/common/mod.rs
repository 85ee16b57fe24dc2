//! What both networks use: custom ops, the training engine, the optimiser, RoIAlign,
//! schedules, budgets, checkpoint sets and the model-set manifest.

pub mod adam;
pub mod budget;
pub mod checkpoint;
pub mod engine;
pub mod model_set;
pub mod ops;
pub mod roi;
pub mod schedule;
