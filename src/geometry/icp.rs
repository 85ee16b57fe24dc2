//! Point-to-plane ICP.
//!
//! Registers a *source* cloud to a *target* surface given as points with unit normals
//! (kd-tree correspondences, Gauss–Newton on the linearised point-to-plane distance).
//! In iPose's RGB-D stage the source is the observed cloud and the target the model (or the
//! rendered visible surface), which avoids the bias of snapping a full model to a one-sided
//! view.

use nalgebra::{Matrix6, Point3, Vector3, Vector6};
use thiserror::Error;

use super::kdtree::KdTree;
use crate::base::pose::{left_update, Pose};

/// Point subsampling factor of the coarse iterations.
const COARSE_FACTOR: usize = 4;
/// Updates smaller than this (rad, mm) end the coarse iterations.
const COARSE_EXIT_ROT: f64 = 2e-3;
const COARSE_EXIT_T: f64 = 0.5;

/// Levenberg damping of the normal equations, relative to their mean diagonal: keeps steps
/// small along directions the surface does not constrain.
const DAMPING: f64 = 1e-6;

/// Fewest correspondences for a point-to-plane step (6 unknowns, with margin).
pub const ICP_MIN_CORRESPONDENCES: usize = 12;

#[derive(Debug, Error, PartialEq)]
pub enum IcpError {
    #[error("ICP source cloud is empty or has fewer than {ICP_MIN_CORRESPONDENCES} points")]
    TooFewSourcePoints,
    #[error("ICP target has {0} points and {1} normals")]
    NormalsMismatch(usize, usize),
    #[error("ICP target is empty")]
    EmptyTarget,
    #[error("fewer than {ICP_MIN_CORRESPONDENCES} correspondences within the distance limit")]
    TooFewCorrespondences,
    #[error("a source point is not finite")]
    NonFinite,
}

/// ICP settings. Distances in mm.
#[derive(Debug, Clone, Copy)]
pub struct IcpParams {
    pub max_iterations: usize,
    /// Correspondences farther than this are ignored (and counted as outliers in `error`).
    pub max_correspondence_dist: f64,
    /// The limit shrinks towards `3·rmse` but never below this.
    pub min_correspondence_dist: f64,
    /// Stop when an update rotates less than this (radians) and moves less than `eps_t` (mm).
    pub eps_rot: f64,
    pub eps_t: f64,
    /// At most this many source points (evenly strided) per iteration.
    pub max_points_per_iteration: usize,
    /// At most this many source points (evenly strided) for the final error.
    pub max_points_eval: usize,
}

impl Default for IcpParams {
    fn default() -> Self {
        Self {
            max_iterations: 30,
            max_correspondence_dist: 20.0,
            min_correspondence_dist: 2.0,
            eps_rot: 1e-5,
            eps_t: 1e-3,
            max_points_per_iteration: 1000,
            max_points_eval: 2000,
        }
    }
}

/// ICP result.
#[derive(Debug, Clone)]
pub struct IcpResult {
    /// Source-to-target transform.
    pub pose: Pose,
    /// RMS point-to-plane residual of the inlier correspondences (mm).
    pub rmse: f64,
    /// Share of source points with a correspondence within `max_correspondence_dist`.
    pub inlier_fraction: f64,
    /// Truncated error `sqrt(mean(min(d², max_dist²)))` over *all* source points (mm): a
    /// robust score for comparing ICP runs from different starts.
    pub error: f64,
    pub iterations: usize,
}

/// A target surface: points, unit normals and a kd-tree over the points.
#[derive(Debug, Clone)]
pub struct IcpTarget {
    pub points: Vec<Point3<f64>>,
    pub normals: Vec<Vector3<f64>>,
    /// Centroid of the points (the linearisation centre).
    pub centroid: Point3<f64>,
    tree: KdTree,
}

impl IcpTarget {
    pub fn new(points: Vec<Point3<f64>>, normals: Vec<Vector3<f64>>) -> Result<Self, IcpError> {
        if points.len() != normals.len() {
            return Err(IcpError::NormalsMismatch(points.len(), normals.len()));
        }
        if points.is_empty() {
            return Err(IcpError::EmptyTarget);
        }
        let tree = KdTree::new(&points);
        let centroid = Point3::from(
            points.iter().fold(Vector3::zeros(), |a, p| a + p.coords) / points.len() as f64,
        );
        Ok(Self {
            points,
            normals,
            centroid,
            tree,
        })
    }

    pub fn tree(&self) -> &KdTree {
        &self.tree
    }
}

/// Point-to-plane ICP of `source` onto `target` starting from `init` (source → target).
pub fn icp_point_to_plane(
    source: &[Point3<f64>],
    target: &IcpTarget,
    init: &Pose,
    params: &IcpParams,
) -> Result<IcpResult, IcpError> {
    if source.len() < ICP_MIN_CORRESPONDENCES {
        return Err(IcpError::TooFewSourcePoints);
    }
    if source
        .iter()
        .any(|p| !p.coords.iter().all(|v| v.is_finite()))
    {
        return Err(IcpError::NonFinite);
    }
    let fine_stride = source
        .len()
        .div_ceil(params.max_points_per_iteration.max(1))
        .max(1);
    // Coarse-to-fine: a quarter of the points while the updates are large.
    let coarse_stride =
        if source.len() / (fine_stride * COARSE_FACTOR) >= 4 * ICP_MIN_CORRESPONDENCES {
            fine_stride * COARSE_FACTOR
        } else {
            fine_stride
        };
    let mut stride = coarse_stride;
    let mut pose = *init;
    // Linearise about the target's centroid so that rotations turn about the surface, not the
    // frame origin (far away for camera-frame targets): well conditioned for blob-like shapes.
    let c = target.centroid;
    let mut thr = params.max_correspondence_dist;
    let mut iterations = 0;
    for _ in 0..params.max_iterations {
        iterations += 1;
        let mut jtj = Matrix6::zeros();
        let mut jtr = Vector6::zeros();
        let mut count = 0usize;
        let mut sq_sum = 0.0;
        for s in source.iter().step_by(stride) {
            let p = pose * s;
            let Some((j, _)) = target.tree.nearest_within(&p, thr) else {
                continue;
            };
            let n = &target.normals[j];
            let r = n.dot(&(p - target.points[j]));
            let rc = (p - c).cross(n);
            let row = [rc.x, rc.y, rc.z, n.x, n.y, n.z];
            for a in 0..6 {
                jtr[a] += row[a] * r;
                for b in a..6 {
                    jtj[(a, b)] += row[a] * row[b];
                }
            }
            sq_sum += r * r;
            count += 1;
        }
        if count < ICP_MIN_CORRESPONDENCES {
            return Err(IcpError::TooFewCorrespondences);
        }
        let damp = DAMPING * jtj.trace() / 6.0;
        for a in 0..6 {
            for b in 0..a {
                jtj[(a, b)] = jtj[(b, a)];
            }
            jtj[(a, a)] += damp + 1e-12;
        }
        let Some(ch) = jtj.cholesky() else { break };
        let d = ch.solve(&(-jtr));
        // pose ← T(c) · exp(δ) · T(−c) · pose
        let to_c = Pose::translation(c.x, c.y, c.z);
        pose = to_c
            * left_update(
                &(to_c.inverse() * pose),
                &[d[0], d[1], d[2], d[3], d[4], d[5]],
            );
        let rmse = (sq_sum / count as f64).sqrt();
        thr = (3.0 * rmse).clamp(params.min_correspondence_dist, thr);
        let rot = Vector3::new(d[0], d[1], d[2]).norm();
        let tr = Vector3::new(d[3], d[4], d[5]).norm();
        if stride != fine_stride {
            if rot < COARSE_EXIT_ROT && tr < COARSE_EXIT_T {
                stride = fine_stride;
            }
        } else if rot < params.eps_rot && tr < params.eps_t {
            break;
        }
    }
    let eval_stride = source.len().div_ceil(params.max_points_eval.max(1)).max(1);
    Ok(evaluate_strided(
        source,
        target,
        &pose,
        params.max_correspondence_dist,
        iterations,
        eval_stride,
    ))
}

/// Scores `pose` on all source points (see [`IcpResult::error`]).
pub fn evaluate(
    source: &[Point3<f64>],
    target: &IcpTarget,
    pose: &Pose,
    max_dist: f64,
    iterations: usize,
) -> IcpResult {
    evaluate_strided(source, target, pose, max_dist, iterations, 1)
}

fn evaluate_strided(
    source: &[Point3<f64>],
    target: &IcpTarget,
    pose: &Pose,
    max_dist: f64,
    iterations: usize,
    stride: usize,
) -> IcpResult {
    let md2 = max_dist * max_dist;
    let (mut inl, mut sq_in, mut trunc, mut n) = (0usize, 0.0, 0.0, 0usize);
    for s in source.iter().step_by(stride) {
        n += 1;
        let p = pose * s;
        match target.tree.nearest_within(&p, max_dist) {
            Some((j, d2)) => {
                let r = target.normals[j].dot(&(p - target.points[j]));
                inl += 1;
                sq_in += r * r;
                trunc += d2.min(md2);
            }
            None => trunc += md2,
        }
    }
    let n = n.max(1) as f64;
    IcpResult {
        pose: *pose,
        rmse: if inl > 0 {
            (sq_in / inl as f64).sqrt()
        } else {
            f64::INFINITY
        },
        inlier_fraction: inl as f64 / n,
        error: (trunc / n).sqrt(),
        iterations,
    }
}
