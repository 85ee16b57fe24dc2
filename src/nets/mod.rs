//! Networks (candle), one folder per network and one for what they share:
//!
//! * [`cls`]: the second look (stage 1, RGB) — a crop classifier that decides each
//!   detection's class again from its mask-cut pixels at full resolution, trained on the
//!   coordinate networks' stream.
//! * [`common`]: custom conv ops, Adam, RoIAlign, learning-rate schedules, time budgets,
//!   checkpoint sets, model-set manifests and the worker-queue sample stream.
//! * [`coord`]: the object-coordinate network (stage 2) — the net, crops and samples, its
//!   stream of randomised scenes, the training engine, the trainer and its run, and the
//!   predictor (inference).
//! * [`seg`]: the instance segmentation network (stage 1) — the net, its input, losses and
//!   decoding, its config and checkpoint paths, its stream of randomised images, the trainer
//!   and its run, and the predictor (inference).

pub mod cls;
pub mod common;
pub mod coord;
pub mod seg;
