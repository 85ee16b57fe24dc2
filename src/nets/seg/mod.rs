//! The instance segmentation network (stage 1): [`net`] (backbone, heads, decoding),
//! [`config`] (its configuration, input, sidecar and checkpoint paths), [`train`] (the
//! trainer and its validation), [`run`] (one training run), [`predict`] (inference).

pub mod config;
pub mod net;
pub mod predict;
pub mod run;
pub mod train;
