//! The instance segmentation network (stage 1): [`net`] (backbone and heads; it re-exports
//! [`input`], [`loss`] and [`decode`]: the input planes, the training losses, detections
//! from the outputs),
//! [`config`] (its configuration, input, sidecar and checkpoint paths), [`train`] (the
//! trainer and its validation), [`run`] (one training run), [`predict`] (inference),
//! [`refine`] (the masks re-drawn by the image's colours at inference).

pub mod config;
pub mod decode;
pub mod input;
pub mod loss;
pub mod net;
pub mod predict;
pub mod refine;
pub mod run;
pub mod stream;
pub mod train;
