//! Learning-rate schedules shared by both networks' trainers: a linear warm-up, then a
//! constant rate or a cosine decay over the run's steps.

use serde::{Deserialize, Serialize};

/// Learning-rate schedules.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum LrSchedule {
    Constant,
    /// Cosine decay from `lr` to `lr × min_lr_factor` over the run's steps.
    Cosine,
}

/// Learning rate of step `t` (0-based) of a run of `total` steps: a linear warm-up from 0 to
/// `lr` over `warmup` steps, then `schedule` (cosine: down to `lr × min_factor` at `total`).
pub fn scheduled_lr(
    lr: f64,
    schedule: LrSchedule,
    warmup: u64,
    min_factor: f64,
    t: u64,
    total: u64,
) -> f64 {
    if t < warmup {
        return lr * (t + 1) as f64 / warmup as f64;
    }
    match schedule {
        LrSchedule::Constant => lr,
        LrSchedule::Cosine => {
            let span = total.saturating_sub(warmup).max(1) as f64;
            let f = ((t - warmup) as f64 / span).min(1.0);
            let lo = lr * min_factor;
            lo + 0.5 * (lr - lo) * (1.0 + (std::f64::consts::PI * f).cos())
        }
    }
}
