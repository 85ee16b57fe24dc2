//! Networks (candle), one folder per network and one for what they share:
//!
//! * [`common`]: custom conv ops, the training engine, Adam, RoIAlign, learning-rate
//!   schedules, time budgets, checkpoint sets and model-set manifests.
//! * [`coord`]: the object-coordinate network (stage 2) — the net, crops and samples, the
//!   trainer and its run, and the predictor (inference).
//! * [`seg`]: the instance segmentation network (stage 1) — the net, its config and
//!   checkpoint paths, the trainer and its run, and the predictor (inference).
//! * [`stream`]: the worker-queue sample streams of both trainers and the randomised scenes
//!   they render.

pub mod common;
pub mod coord;
pub mod seg;
pub mod stream;
