//! iPose's RGB pose: PnP hypotheses from 2D–3D correspondences (mask pixel ↔ predicted object
//! coordinate) and pre-emptive RANSAC (Nistér's scheme as in Brachmann et al.).
//!
//! 1. Draw 4 correspondences, solve P3P on three, keep the solution that reprojects all four
//!    within `inlier_threshold_px`, until `hypotheses` are collected.
//! 2. Score every hypothesis on the first `N` of the (once shuffled) correspondences, drop the
//!    worse half, refine the survivors by LM on their inliers, double `N`; repeat until one is
//!    left.
//! 3. Refine the winner on all its inliers, recompute the inliers, and refine again.

use nalgebra::{Point2, Point3};
use rand::rngs::StdRng;
use rand::{Rng, SeedableRng};
use thiserror::Error;

use super::pnp::{
    bearing, gauss_newton, p3p, refine_lm, rt_to_pose, LmParams, PnpError, Projector,
};
use crate::base::camera::Intrinsics;
use crate::base::pose::Pose;

/// Correspondences per minimal sample (P3P + one check point).
pub const RGB_SAMPLE_SIZE: usize = 4;

#[derive(Debug, Error, PartialEq)]
pub enum RgbPoseError {
    #[error("RGB pose needs at least {RGB_SAMPLE_SIZE} finite correspondences, got {0}")]
    TooFewCorrespondences(usize),
    #[error("object and image point lists differ in length ({0} vs {1})")]
    LengthMismatch(usize, usize),
    #[error("no hypothesis passed the {0} px check in {1} tries (outliers or degenerate points)")]
    NoHypothesis(f64, usize),
    #[error("refinement failed: {0}")]
    Refine(#[from] PnpError),
}

/// Parameters; `Default` holds the paper's numbers.
#[derive(Debug, Clone, Copy)]
pub struct RgbPoseParams {
    /// Hypotheses to collect (256 in the paper).
    pub hypotheses: usize,
    /// Reprojection error below which a correspondence is an inlier, τ_in (px).
    pub inlier_threshold_px: f64,
    /// Cap on minimal samples drawn while collecting hypotheses.
    pub max_tries: usize,
    /// Correspondences scored in the first pre-emptive round (doubles every round).
    pub initial_batch: usize,
    /// Gauss–Newton steps when refining survivors inside the pre-emptive rounds.
    pub round_gn_steps: usize,
    /// Refine-on-inliers / recompute-inliers rounds for the winner.
    pub final_refinements: usize,
    pub lm: LmParams,
    pub seed: u64,
}

impl Default for RgbPoseParams {
    fn default() -> Self {
        Self {
            hypotheses: 256,
            inlier_threshold_px: 3.0,
            max_tries: 20_000,
            initial_batch: 64,
            round_gn_steps: 1,
            final_refinements: 3,
            lm: LmParams::default(),
            seed: 0,
        }
    }
}

/// Result of the RGB pose.
#[derive(Debug, Clone)]
pub struct RgbPoseResult {
    pub pose: Pose,
    /// Indices (into the input) of the final inliers.
    pub inliers: Vec<usize>,
    /// RMS reprojection error over the inliers (px).
    pub rmse_px: f64,
    /// Hypotheses collected and minimal samples drawn.
    pub hypotheses: usize,
    pub tries: usize,
    /// Pre-emptive rounds run.
    pub rounds: usize,
}

/// Estimates a pose from 2D–3D correspondences (`obj` in mm, model frame; `img` in px).
/// Non-finite correspondences are ignored.
pub fn estimate_rgb_pose(
    k: &Intrinsics,
    obj: &[Point3<f64>],
    img: &[Point2<f64>],
    params: &RgbPoseParams,
) -> Result<RgbPoseResult, RgbPoseError> {
    if obj.len() != img.len() {
        return Err(RgbPoseError::LengthMismatch(obj.len(), img.len()));
    }
    let mut rng = StdRng::seed_from_u64(params.seed);
    // Valid correspondences, shuffled once so that every scoring batch is a contiguous prefix.
    let mut order: Vec<usize> = (0..obj.len())
        .filter(|&i| {
            obj[i]
                .coords
                .iter()
                .chain(img[i].coords.iter())
                .all(|v| v.is_finite())
        })
        .collect();
    let n = order.len();
    if n < RGB_SAMPLE_SIZE {
        return Err(RgbPoseError::TooFewCorrespondences(n));
    }
    for i in (1..n).rev() {
        order.swap(i, rng.random_range(0..=i));
    }
    let sobj: Vec<Point3<f64>> = order.iter().map(|&i| obj[i]).collect();
    let simg: Vec<Point2<f64>> = order.iter().map(|&i| img[i]).collect();
    let bear: Vec<_> = simg.iter().map(|p| bearing(k, p)).collect();
    let tau2 = params.inlier_threshold_px * params.inlier_threshold_px;

    // 1. Hypotheses.
    let mut hyps: Vec<Pose> = Vec::with_capacity(params.hypotheses);
    let mut tries = 0;
    while hyps.len() < params.hypotheses && tries < params.max_tries {
        tries += 1;
        let s = sample_distinct::<RGB_SAMPLE_SIZE>(&mut rng, n);
        let tri = [sobj[s[0]], sobj[s[1]], sobj[s[2]]];
        let bs = [bear[s[0]], bear[s[1]], bear[s[2]]];
        let sols = p3p(&tri, &bs);
        let mut best: Option<(usize, Projector, f64)> = None;
        for (i, (r, t)) in sols.rt[..sols.count].iter().enumerate() {
            let pr = Projector::new(k, r, t);
            let e4 = pr.err_sq(&sobj[s[3]], &simg[s[3]]);
            if e4 < tau2 && best.map(|b| e4 < b.2).unwrap_or(true) {
                best = Some((i, pr, e4));
            }
        }
        if let Some((i, pr, _)) = best {
            if s[..3].iter().all(|&j| pr.err_sq(&sobj[j], &simg[j]) < tau2) {
                let (r, t) = &sols.rt[i];
                hyps.push(rt_to_pose(r, t));
            }
        }
    }
    if hyps.is_empty() {
        return Err(RgbPoseError::NoHypothesis(
            params.inlier_threshold_px,
            tries,
        ));
    }
    let hypotheses = hyps.len();

    // 2. Pre-emptive RANSAC.
    let mut batch = params.initial_batch.max(RGB_SAMPLE_SIZE);
    let mut rounds = 0;
    let mut scored: Vec<(usize, Pose)> = Vec::with_capacity(hyps.len());
    let mut inl_o: Vec<Point3<f64>> = Vec::new();
    let mut inl_i: Vec<Point2<f64>> = Vec::new();
    while hyps.len() > 1 {
        rounds += 1;
        let m = batch.min(n);
        scored.clear();
        for h in &hyps {
            let pr = Projector::from_pose(k, h);
            let c = (0..m)
                .filter(|&j| pr.err_sq(&sobj[j], &simg[j]) < tau2)
                .count();
            scored.push((c, *h));
        }
        // Stable sort: ties keep generation order (determinism).
        scored.sort_by_key(|a| std::cmp::Reverse(a.0));
        let keep = hyps.len().div_ceil(2);
        hyps.clear();
        for (_, h) in scored.iter().take(keep) {
            let mut h = *h;
            if keep > 1 {
                inl_o.clear();
                inl_i.clear();
                let pr = Projector::from_pose(k, &h);
                for j in 0..m {
                    if pr.err_sq(&sobj[j], &simg[j]) < tau2 {
                        inl_o.push(sobj[j]);
                        inl_i.push(simg[j]);
                    }
                }
                if inl_o.len() >= 6 {
                    if let Some(p) = gauss_newton(k, &inl_o, &inl_i, &h, params.round_gn_steps) {
                        h = p;
                    }
                }
            }
            hyps.push(h);
        }
        batch *= 2;
    }

    // 3. Final refinement on all inliers, repeated.
    let mut pose = hyps[0];
    let mut rmse = f64::INFINITY;
    for _ in 0..params.final_refinements.max(1) {
        inl_o.clear();
        inl_i.clear();
        let pr = Projector::from_pose(k, &pose);
        for j in 0..n {
            if pr.err_sq(&sobj[j], &simg[j]) < tau2 {
                inl_o.push(sobj[j]);
                inl_i.push(simg[j]);
            }
        }
        if inl_o.len() < RGB_SAMPLE_SIZE {
            break;
        }
        let r = refine_lm(k, &inl_o, &inl_i, &pose, &params.lm)?;
        pose = r.pose;
        rmse = r.rmse_px;
    }
    let pr = Projector::from_pose(k, &pose);
    let inliers: Vec<usize> = (0..n)
        .filter(|&j| pr.err_sq(&sobj[j], &simg[j]) < tau2)
        .map(|j| order[j])
        .collect();
    Ok(RgbPoseResult {
        pose,
        inliers,
        rmse_px: rmse,
        hypotheses,
        tries,
        rounds,
    })
}

/// `K` distinct indices in `0..n` (n ≥ K).
#[inline]
pub(crate) fn sample_distinct<const K: usize>(rng: &mut StdRng, n: usize) -> [usize; K] {
    let mut s = [0usize; K];
    let mut i = 0;
    while i < K {
        let c = rng.random_range(0..n);
        if !s[..i].contains(&c) {
            s[i] = c;
            i += 1;
        }
    }
    s
}
