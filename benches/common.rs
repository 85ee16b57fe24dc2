//! Shared helpers for the benches: timing and synthetic problems.
#![allow(dead_code)]

use std::time::Instant;

use rand::rngs::StdRng;
use rand::Rng;

/// Runs `f` `reps` times after `warmup` runs; returns the per-call times in ms, sorted.
pub fn time_ms<F: FnMut()>(warmup: usize, reps: usize, mut f: F) -> Vec<f64> {
    for _ in 0..warmup {
        f();
    }
    let mut t = Vec::with_capacity(reps);
    for _ in 0..reps {
        let s = Instant::now();
        f();
        t.push(s.elapsed().as_secs_f64() * 1e3);
    }
    t.sort_by(|a, b| a.partial_cmp(b).unwrap());
    t
}

pub fn median(v: &[f64]) -> f64 {
    let mut s = v.to_vec();
    s.sort_by(|a, b| a.partial_cmp(b).unwrap());
    if s.is_empty() {
        return f64::NAN;
    }
    s[s.len() / 2]
}

pub fn gauss(rng: &mut StdRng) -> f64 {
    let (u1, u2): (f64, f64) = (rng.random::<f64>().max(1e-12), rng.random());
    (-2.0 * u1.ln()).sqrt() * (std::f64::consts::TAU * u2).cos()
}

pub fn report(name: &str, times: &[f64], extra: &str, goal: &str) {
    println!(
        "{name:<48} median {:>8.3} ms   p10 {:>8.3}   p90 {:>8.3}   {extra}   (goal {goal})",
        median(times),
        times[times.len() / 10],
        times[times.len() * 9 / 10],
    );
}
