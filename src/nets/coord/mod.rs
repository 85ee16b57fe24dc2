//! The object-coordinate network (stage 2): [`net`] (the encoder-decoder), [`config`] (its
//! configuration and constants), [`crops`] (the input crop, normalisation and sample), [`data`] (samples and pools), [`engine`] (its explicit forward and backward training pass), [`train`] (the trainer),
//! [`run`] (one training run), [`predict`] (inference).

pub mod config;
pub mod crops;
pub mod data;
pub mod engine;
pub mod net;
pub mod predict;
pub mod run;
pub mod stream;
pub mod train;
