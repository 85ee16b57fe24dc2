//! How long a training run lasts: a step count, a time budget, or a time budget with a step
//! cap. One meaning for `--minutes` in every command: the time is the budget, and a config's
//! `steps` does not cap it; only an explicit `--steps` does.

use serde::Serialize;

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
    /// Until this step (total, counting the steps of a resumed run).
    Steps(u64),
    /// About this many minutes from now, and at most until step `cap` when one is given
    /// (`--steps` beside `--minutes`). Every [`BUDGET_PROBE_STEPS`] steps the run's end step
    /// is re-estimated from the speed so far (and recorded in the sidecar), so that the
    /// learning-rate schedule spans the whole budget even when the machine's speed changes;
    /// the run stops when the time is spent. The step count, and so the result, depends on
    /// the machine: use `Steps` for a reproducible run.
    Minutes { minutes: f64, cap: Option<u64> },
}

/// Why a run stopped.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize)]
#[serde(rename_all = "snake_case")]
pub enum StopReason {
    /// The step count was reached (`Steps`, or the cap of a time budget).
    Steps,
    /// The time budget was spent.
    Time,
}

impl Budget {
    /// The budget a command line asks for: `--minutes` (capped by `--steps` when both are
    /// given), else `--steps`, else the config's `steps`.
    pub fn from_args(
        steps: Option<u64>,
        minutes: Option<f64>,
        config_steps: u64,
    ) -> Result<Self, String> {
        match minutes {
            Some(m) if m.is_finite() && m > 0.0 => Ok(Budget::Minutes {
                minutes: m,
                cap: steps,
            }),
            Some(m) => Err(format!("--minutes {m}: needs a positive number")),
            None => Ok(Budget::Steps(steps.unwrap_or(config_steps))),
        }
    }

    /// The step cap (`None` for a time budget without `--steps`).
    pub fn cap(&self) -> Option<u64> {
        match *self {
            Budget::Steps(s) => Some(s),
            Budget::Minutes { cap, .. } => cap,
        }
    }

    pub fn minutes(&self) -> Option<f64> {
        match *self {
            Budget::Steps(_) => None,
            Budget::Minutes { minutes, .. } => Some(minutes),
        }
    }
}

/// A budget applied to one run that began at step `start`: the estimated end step (the
/// schedule's span and the progress total) and the stop test. Times are passed in (seconds
/// since the run began), so the arithmetic is testable without a clock.
#[derive(Debug, Clone)]
pub struct BudgetClock {
    pub budget: Budget,
    pub start: u64,
    end: u64,
}

impl BudgetClock {
    pub fn new(budget: Budget, start: u64) -> Self {
        let end = match budget {
            Budget::Steps(s) => s,
            // Until the first probe: a provisional span, never beyond the cap.
            Budget::Minutes { cap, .. } => {
                let e = start + BUDGET_PROBE_STEPS;
                cap.map_or(e, |c| e.min(c))
            }
        };
        Self { budget, start, end }
    }

    /// The step the run is estimated to end at (at most the cap).
    pub fn end_step(&self) -> u64 {
        self.end
    }

    /// Called after each step with the step reached and the seconds spent: re-estimates the
    /// end step every [`BUDGET_PROBE_STEPS`] steps under a time budget.
    pub fn after_step(&mut self, step: u64, spent_s: f64) {
        if let Budget::Minutes { minutes, cap } = self.budget {
            if step > self.start && (step - self.start).is_multiple_of(BUDGET_PROBE_STEPS) {
                let e = budget_end_step(self.start, step, spent_s, minutes).max(step);
                self.end = cap.map_or(e, |c| e.min(c));
            }
        }
    }

    /// Why the run should stop after reaching `step` having spent `spent_s` seconds, or
    /// `None` to go on.
    pub fn stop(&self, step: u64, spent_s: f64) -> Option<StopReason> {
        if self.budget.cap().is_some_and(|c| step >= c) {
            return Some(StopReason::Steps);
        }
        match self.budget {
            Budget::Minutes { minutes, .. } if spent_s >= minutes * 60.0 => Some(StopReason::Time),
            _ => None,
        }
    }

    /// After a step: [`Self::after_step`] and [`Self::stop`] at once. Returns why the run
    /// stops (if it does) and the progress total: the step itself when the run ends here,
    /// else the estimated end step.
    pub fn advance(&mut self, step: u64, spent_s: f64) -> (Option<StopReason>, u64) {
        self.after_step(step, spent_s);
        let stop = self.stop(step, spent_s);
        let total = if stop.is_some() {
            step
        } else {
            self.end.max(step)
        };
        (stop, total)
    }

    /// Seconds left of a time budget (`None` for a step budget).
    pub fn seconds_left(&self, spent_s: f64) -> Option<f64> {
        self.budget.minutes().map(|m| (m * 60.0 - spent_s).max(0.0))
    }

    /// A line for a user when a time budget ended before its time (at the `--steps` cap).
    pub fn early_end_note(&self, reason: StopReason, step: u64, spent_s: f64) -> Option<String> {
        match (self.budget, reason) {
            (Budget::Minutes { minutes, .. }, StopReason::Steps) if spent_s < minutes * 60.0 => {
                Some(format!(
                    "stopped at step {step} (the --steps cap) after {:.1} of {minutes} minutes",
                    spent_s / 60.0
                ))
            }
            _ => None,
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_command_line_picks_the_budget() {
        assert_eq!(Budget::from_args(None, None, 600), Ok(Budget::Steps(600)));
        assert_eq!(Budget::from_args(Some(7), None, 600), Ok(Budget::Steps(7)));
        // The config's steps never cap a time budget; --steps does.
        assert_eq!(
            Budget::from_args(None, Some(2.0), 600),
            Ok(Budget::Minutes {
                minutes: 2.0,
                cap: None
            })
        );
        assert_eq!(
            Budget::from_args(Some(50), Some(2.0), 600).unwrap().cap(),
            Some(50)
        );
        assert!(Budget::from_args(None, Some(0.0), 600).is_err());
        assert!(Budget::from_args(None, Some(f64::NAN), 600).is_err());
    }

    #[test]
    fn a_time_budget_estimates_its_end_and_stops_on_time_not_at_the_config_steps() {
        // 2 minutes at 0.25 s/step from step 100 (a resumed run): 480 steps, end at 580.
        let mut c = BudgetClock::new(
            Budget::Minutes {
                minutes: 2.0,
                cap: None,
            },
            100,
        );
        assert_eq!(c.end_step(), 120);
        c.after_step(110, 2.5);
        assert_eq!(c.end_step(), 120, "only every probe's steps");
        c.after_step(120, 5.0);
        assert_eq!(c.end_step(), 580);
        assert_eq!(c.seconds_left(5.0), Some(115.0));
        // The machine slows down (20 steps in 10 s): re-estimated from the speed so far.
        c.after_step(140, 15.0);
        assert_eq!(c.end_step(), 140 + (105.0 * 40.0 / 15.0) as u64);
        // Past any step count, only the time stops it.
        assert_eq!(c.stop(100_000, 119.9), None);
        assert_eq!(c.stop(150, 120.0), Some(StopReason::Time));
        assert_eq!(c.early_end_note(StopReason::Time, 150, 120.0), None);
    }

    #[test]
    fn a_step_cap_bounds_a_time_budget_and_says_so() {
        let mut c = BudgetClock::new(
            Budget::Minutes {
                minutes: 10.0,
                cap: Some(50),
            },
            0,
        );
        assert_eq!(c.end_step(), 20);
        c.after_step(20, 1.0);
        assert_eq!(c.end_step(), 50, "the estimate (12000) is capped");
        assert_eq!(c.stop(49, 2.0), None);
        assert_eq!(c.stop(50, 2.5), Some(StopReason::Steps));
        let note = c.early_end_note(StopReason::Steps, 50, 2.5).unwrap();
        assert!(
            note.contains("--steps") && note.contains("of 10 minutes"),
            "{note}"
        );
        // A step budget: the end is the step count, and no time left is reported.
        let s = BudgetClock::new(Budget::Steps(30), 10);
        assert_eq!(s.end_step(), 30);
        assert_eq!(s.seconds_left(1.0), None);
        assert_eq!(s.stop(29, 1e9), None);
        assert_eq!(s.stop(30, 0.0), Some(StopReason::Steps));
    }
}
