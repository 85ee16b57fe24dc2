//! Networks (candle): fast conv ops, the object-coordinate network, its optimiser and training.

pub mod adam;
pub mod budget;
pub mod checkpoint;
pub mod coord_data;
pub mod coord_predict;
pub mod coord_run;
pub mod coordnet;
pub mod crops;
pub mod engine;
pub mod model_set;
pub mod ops;
pub mod roi;
pub mod seg_run;
pub mod seg_config;
pub mod seg_predict;
pub mod segnet;
pub mod stream;
pub mod train_coord;
pub mod train_seg;
