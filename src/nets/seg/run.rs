//! One training run of the segmentation network: steps, validation and checkpoints at the
//! configured cadence, progress reports, and a typed result.

use std::path::Path;
use std::time::Instant;

use anyhow::Result;
use serde::Serialize;

use crate::nets::common::average::Averaged;
use crate::nets::common::budget::{Budget, BudgetClock, StopReason};
use crate::nets::seg::train::{SegLosses, SegMetrics, SegTrainer};

/// What a progress callback sees.
#[derive(Debug, Clone, Serialize)]
pub struct SegProgress {
    pub step: u64,
    pub total: u64,
    /// The losses of the last step.
    pub loss: SegLosses,
    pub ms_per_step: f64,
    /// Learning rate of the last step.
    pub lr: f64,
    /// The last held-out box and mask AP@0.5 (the dataset's held-out images).
    pub validation: Option<SegMetrics>,
    /// The same on another dataset's images (`--val-dataset`).
    pub validation_ood: Option<SegMetrics>,
    /// Seconds left of a time budget.
    pub seconds_left: Option<f64>,
}

/// The result of a run.
#[derive(Debug, Clone, Serialize)]
pub struct SegTrainReport {
    pub objects: Vec<String>,
    pub steps: u64,
    pub final_loss: f64,
    pub validation: Option<SegMetrics>,
    pub validation_ood: Option<SegMetrics>,
    pub train_seconds: f64,
    pub images_per_second: f64,
    pub checkpoint: String,
    /// Why the run stopped.
    pub stopped_by: StopReason,
    /// Said when a time budget ended before its time (at the `--steps` cap).
    pub note: Option<String>,
    /// The snapshots the network is the mean of (`train.average_from`).
    pub averaged: Option<Averaged>,
}

/// Trains `tr` until the budget is spent, validating every `val_every` steps and at the end,
/// saving every `save_every` steps and at the end (into `checkpoints`). Under a time budget
/// the learning-rate schedule spans the steps the budget is estimated to allow (re-estimated
/// every [`BUDGET_PROBE_STEPS`](crate::nets::common::budget::BUDGET_PROBE_STEPS) steps, at most the `--steps` cap), so that a cosine decay ends
/// when the time does. With `average_from`, snapshots are written from that fraction of the
/// run on and the network becomes their mean at the end, before the last validation.
pub fn run(
    tr: &mut SegTrainer,
    budget: Budget,
    checkpoints: &Path,
    on_progress: &mut dyn FnMut(&SegProgress),
) -> Result<SegTrainReport> {
    let t0 = Instant::now();
    let start = tr.meta.step;
    let (val_every, save_every, bs, avg_from, avg_every) = {
        let t = &tr.meta.config.train;
        (
            t.val_every.max(1),
            t.save_every.max(1),
            t.batch_size,
            t.average_from,
            t.average_every.max(1),
        )
    };
    let averaging = avg_from > 0.0;
    if averaging && start == 0 {
        crate::nets::common::average::clear_snapshots(&tr.snapshot_dir(checkpoints))?;
    }
    // The first step averaged in a run that ends at `end`.
    let avg_start = |end: u64| (avg_from * end as f64).ceil() as u64;
    let mut clock = BudgetClock::new(budget, start);
    let mut p = SegProgress {
        step: start,
        total: clock.end_step(),
        loss: SegLosses::NONE,
        ms_per_step: 0.0,
        lr: 0.0,
        validation: None,
        validation_ood: None,
        seconds_left: clock.seconds_left(0.0),
    };
    let mut stopped_by = clock.stop(start, 0.0);
    while stopped_by.is_none() {
        let ts = Instant::now();
        tr.meta.total_steps = clock.end_step();
        p.loss = tr.step()?;
        p.lr = tr.adam.params.lr;
        p.ms_per_step = ts.elapsed().as_secs_f64() * 1e3;
        let s = tr.meta.step;
        (stopped_by, p.total) = clock.advance(s, t0.elapsed().as_secs_f64());
        let last = stopped_by.is_some();
        p.step = s;
        if averaging && last {
            tr.average_snapshots(checkpoints, avg_start(s))?;
        } else if averaging && s.is_multiple_of(avg_every) && s >= avg_start(p.total) {
            tr.write_snapshot(checkpoints)?;
        }
        let m = if s.is_multiple_of(val_every) || last {
            let o = tr.validate_ood()?;
            if let Some(o) = &o {
                tr.meta.history_ood.push((
                    s,
                    o.mean_box_ap50,
                    o.mean_mask_ap50,
                    o.recall50_visible,
                ));
                p.validation_ood = Some(o.clone());
            }
            tr.validate()?
        } else {
            None
        };
        if m.is_some() {
            p.validation = m.clone();
        }
        tr.meta.history.push((
            s,
            p.loss.total,
            m.as_ref().map(|m| m.mean_box_ap50),
            m.as_ref().map(|m| m.mean_mask_ap50),
        ));
        p.seconds_left = clock.seconds_left(t0.elapsed().as_secs_f64());
        on_progress(&p);
        if last {
            tr.meta.total_steps = s;
        }
        if s.is_multiple_of(save_every) || last {
            tr.save(checkpoints)?;
        }
    }
    if tr.meta.step == start {
        // Nothing trained (a finished run resumed): an averaged network is averaged again
        // from the raw weights its resume loaded.
        if averaging && start > 0 {
            tr.average_snapshots(checkpoints, avg_start(start))?;
        }
        tr.save(checkpoints)?;
    }
    let secs = t0.elapsed().as_secs_f64();
    let stopped_by = stopped_by.unwrap_or(StopReason::Steps);
    Ok(SegTrainReport {
        objects: tr.meta.names.clone(),
        steps: tr.meta.step,
        final_loss: p.loss.total,
        validation: p.validation,
        validation_ood: p.validation_ood,
        train_seconds: secs,
        images_per_second: (tr.meta.step - start) as f64 * bs as f64 / secs.max(1e-9),
        checkpoint: tr.paths(checkpoints).0.display().to_string(),
        stopped_by,
        note: clock.early_end_note(stopped_by, tr.meta.step, secs),
        averaged: tr.meta.averaged,
    })
}
