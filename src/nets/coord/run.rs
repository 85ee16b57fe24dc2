//! One training run of a coordinate network: steps (or a time budget), validation and
//! checkpoints at the configured cadence, progress reports, and a typed result.

use std::path::Path;
use std::time::Instant;

use anyhow::Result;
use serde::Serialize;

use crate::nets::coord::train::CoordTrainer;

use crate::nets::common::budget::BudgetClock;
pub use crate::nets::common::budget::{budget_end_step, Budget, StopReason, BUDGET_PROBE_STEPS};

/// What a progress callback sees.
#[derive(Debug, Clone, Serialize)]
pub struct Progress {
    pub step: u64,
    pub total: u64,
    pub loss: f64,
    pub ms_per_step: f64,
    pub lr: f64,
    pub val: Option<f64>,
    pub val_occluded: Option<f64>,
    pub ood: Option<f64>,
    pub ood_occluded: Option<f64>,
    pub elapsed_s: f64,
    /// Seconds left of a time budget.
    pub seconds_left: Option<f64>,
}

/// The result of a run.
#[derive(Debug, Clone, Serialize)]
pub struct TrainReport {
    pub object: String,
    pub modality: String,
    pub steps: u64,
    pub final_loss: f64,
    /// In-domain held-out inlier rate (share of mask pixels within 20 mm).
    pub val_inlier_rate: Option<f64>,
    pub val_occluded_inlier_rate: Option<f64>,
    /// Out-of-domain (`--val-dataset`) inlier rate, and on its occluded instances.
    pub ood_inlier_rate: Option<f64>,
    pub ood_occluded_inlier_rate: Option<f64>,
    /// For an object with one symmetry: the share of held-out crops, and of out-of-domain
    /// ones, whose coordinates (with the symmetry head's turn, if the network has one) name
    /// the ground truth's symmetric variant (`CoordTrainer::validate_variant`).
    pub val_variant_accuracy: Option<f64>,
    pub ood_variant_accuracy: Option<f64>,
    pub train_seconds: f64,
    pub images_per_second: f64,
    /// Seconds the trainer waited for the sample stream.
    pub stream_wait_seconds: f64,
    /// Why the run stopped.
    pub stopped_by: StopReason,
    /// Said when a time budget ended before its time (at the `--steps` cap).
    pub note: Option<String>,
}

/// Trains `tr` until the budget is spent, validating every `val_every` steps and at the end,
/// saving every `save_every` steps and at the end (into `checkpoints`).
pub fn run(
    tr: &mut CoordTrainer,
    budget: Budget,
    checkpoints: &Path,
    on_progress: &mut dyn FnMut(&Progress),
) -> Result<TrainReport> {
    let t0 = Instant::now();
    let start = tr.meta.step;
    let (val_every, save_every, bs) = {
        let t = &tr.meta.config.train;
        (t.val_every.max(1), t.save_every.max(1), t.batch_size)
    };
    let mut clock = BudgetClock::new(budget, start);
    tr.meta.total_steps = clock.end_step();
    let mut last = Progress {
        step: start,
        total: clock.end_step(),
        loss: f64::NAN,
        ms_per_step: 0.0,
        lr: 0.0,
        val: None,
        val_occluded: None,
        ood: None,
        ood_occluded: None,
        elapsed_s: 0.0,
        seconds_left: clock.seconds_left(0.0),
    };
    let mut stopped_by = clock.stop(start, 0.0);
    while stopped_by.is_none() {
        let ts = Instant::now();
        tr.meta.total_steps = clock.end_step();
        last.loss = tr.step()?;
        last.lr = tr.engine.adam.lr;
        last.ms_per_step = ts.elapsed().as_secs_f64() * 1e3;
        let s = tr.meta.step;
        (stopped_by, last.total) = clock.advance(s, t0.elapsed().as_secs_f64());
        let end = stopped_by.is_some();
        last.step = s;
        let mut val = None;
        if s.is_multiple_of(val_every) || end {
            val = tr.validate()?;
            last.val = val.or(last.val);
            if let Some(v) = tr.validate_occluded()? {
                last.val_occluded = Some(v);
                tr.meta.history_occluded.push((s, v));
            }
            let (o, oo) = tr.validate_ood()?;
            if o.is_some() || oo.is_some() {
                last.ood = o;
                last.ood_occluded = oo;
                tr.meta.history_ood.push((s, o, oo));
            }
        }
        tr.meta.history.push((s, last.loss, val));
        last.elapsed_s = t0.elapsed().as_secs_f64();
        last.seconds_left = clock.seconds_left(last.elapsed_s);
        on_progress(&last);
        if end {
            // The schedule's span is the run's real length.
            tr.meta.total_steps = s;
        }
        if s.is_multiple_of(save_every) || end {
            tr.save(checkpoints)?;
        }
    }
    if tr.meta.step == start {
        tr.save(checkpoints)?;
    }
    let secs = t0.elapsed().as_secs_f64();
    let run = tr.meta.step - start;
    let (val_variant, ood_variant) = tr.validate_variant()?;
    Ok(TrainReport {
        object: tr.meta.object.clone(),
        modality: tr.meta.modality.name().into(),
        steps: tr.meta.step,
        final_loss: last.loss,
        val_inlier_rate: last.val,
        val_occluded_inlier_rate: last.val_occluded,
        ood_inlier_rate: last.ood,
        ood_occluded_inlier_rate: last.ood_occluded,
        val_variant_accuracy: val_variant,
        ood_variant_accuracy: ood_variant,
        train_seconds: secs,
        images_per_second: run as f64 * bs as f64 / secs.max(1e-9),
        stream_wait_seconds: tr.stream_wait_s,
        stopped_by: stopped_by.unwrap_or(StopReason::Steps),
        note: clock.early_end_note(stopped_by.unwrap_or(StopReason::Steps), tr.meta.step, secs),
    })
}
