//! One training run of a coordinate network: steps (or a time budget), validation and
//! checkpoints at the configured cadence, progress reports, and a typed result.

use std::path::Path;
use std::time::Instant;

use anyhow::Result;
use serde::Serialize;

use super::train_coord::CoordTrainer;

/// Steps timed before a time budget is first turned into a step count, and between updates
/// of that count.
pub const BUDGET_PROBE_STEPS: u64 = 20;

/// The step a run that began at step `start` and is at step `step` after `spent_s` seconds
/// reaches when `minutes` are spent at the speed so far.
pub fn budget_end_step(start: u64, step: u64, spent_s: f64, minutes: f64) -> u64 {
    let left = (minutes * 60.0 - spent_s).max(0.0);
    step + (left * (step - start) as f64 / spent_s.max(1e-6)) as u64
}

/// How long to train.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Budget {
    /// Until this step (total, counting steps of a resumed run).
    Steps(u64),
    /// About this many minutes from now: every [`BUDGET_PROBE_STEPS`] steps the run's step
    /// count is re-estimated from the speed so far (and recorded in the sidecar), so that the
    /// learning-rate schedule spans the whole budget even when the machine's speed changes.
    /// The step count, and so the result, then depends on the machine: use `Steps` for a
    /// reproducible run.
    Minutes(f64),
}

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
    pub train_seconds: f64,
    pub images_per_second: f64,
    /// Seconds the trainer waited for the sample stream.
    pub stream_wait_seconds: f64,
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
    let mut total = match budget {
        Budget::Steps(s) => s,
        Budget::Minutes(_) => start + BUDGET_PROBE_STEPS,
    };
    if let Budget::Steps(s) = budget {
        tr.meta.total_steps = s;
    }
    let mut last = Progress {
        step: start,
        total,
        loss: f64::NAN,
        ms_per_step: 0.0,
        lr: 0.0,
        val: None,
        val_occluded: None,
        ood: None,
        ood_occluded: None,
        elapsed_s: 0.0,
    };
    let minutes = match budget {
        Budget::Minutes(m) => Some(m),
        Budget::Steps(_) => None,
    };
    while tr.meta.step < total {
        let ts = Instant::now();
        if minutes.is_some() {
            tr.meta.total_steps = total;
        }

        last.loss = tr.step()?;
        last.lr = tr.engine.adam.lr;
        last.ms_per_step = ts.elapsed().as_secs_f64() * 1e3;
        let s = tr.meta.step;
        if let Some(m) = minutes {
            if (s - start) % BUDGET_PROBE_STEPS == 0 {
                total = budget_end_step(start, s, t0.elapsed().as_secs_f64(), m);
            }
        }
        last.step = s;
        last.total = total;
        let end = s >= total;
        let mut val = None;
        if s % val_every == 0 || end {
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
        on_progress(&last);
        if s % save_every == 0 || end {
            tr.save(checkpoints)?;
        }
    }
    if tr.meta.step == start {
        tr.save(checkpoints)?;
    }
    let secs = t0.elapsed().as_secs_f64();
    let run = tr.meta.step - start;
    Ok(TrainReport {
        object: tr.meta.object.clone(),
        modality: tr.meta.modality.name().into(),
        steps: tr.meta.step,
        final_loss: last.loss,
        val_inlier_rate: last.val,
        val_occluded_inlier_rate: last.val_occluded,
        ood_inlier_rate: last.ood,
        ood_occluded_inlier_rate: last.ood_occluded,
        train_seconds: secs,
        images_per_second: run as f64 * bs as f64 / secs.max(1e-9),
        stream_wait_seconds: tr.stream_wait_s,
    })
}
