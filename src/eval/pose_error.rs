//! Pose errors, as defined in bop_toolkit's `pose_error.py`. Points are model points (mm);
//! poses map model to camera.

use nalgebra::Point3;

use crate::base::camera::Intrinsics;
use crate::base::pose::Pose;
use crate::geometry::kdtree::KdTree;

/// ADD: mean distance between the model points under the two poses (mm).
pub fn add(est: &Pose, gt: &Pose, pts: &[Point3<f64>]) -> f64 {
    if pts.is_empty() {
        return f64::NAN;
    }
    pts.iter().map(|p| (est * p - gt * p).norm()).sum::<f64>() / pts.len() as f64
}

/// ADD-S (ADI): mean distance from each GT-posed point to the closest estimated-posed point (mm).
pub fn adi(est: &Pose, gt: &Pose, pts: &[Point3<f64>]) -> f64 {
    if pts.is_empty() {
        return f64::NAN;
    }
    let est_pts: Vec<Point3<f64>> = pts.iter().map(|p| est * p).collect();
    let tree = KdTree::new(&est_pts);
    pts.iter()
        .map(|p| {
            tree.nearest(&(gt * p))
                .map(|(_, d2)| d2.sqrt())
                .unwrap_or(f64::NAN)
        })
        .sum::<f64>()
        / pts.len() as f64
}

/// 2D projection error: mean distance between the projections of the model points (px).
pub fn proj(est: &Pose, gt: &Pose, pts: &[Point3<f64>], k: &Intrinsics) -> f64 {
    let mut s = 0.0;
    let mut n = 0usize;
    for p in pts {
        match (k.project(&(est * p)), k.project(&(gt * p))) {
            (Some(a), Some(b)) => {
                s += (a - b).norm();
                n += 1;
            }
            _ => return f64::INFINITY,
        }
    }
    if n == 0 {
        f64::NAN
    } else {
        s / n as f64
    }
}

/// MSSD: minimum over symmetries of the maximum 3D distance (mm).
pub fn mssd(est: &Pose, gt: &Pose, pts: &[Point3<f64>], syms: &[Pose]) -> f64 {
    let ident = [Pose::identity()];
    let syms = if syms.is_empty() { &ident[..] } else { syms };
    syms.iter()
        .map(|s| {
            let g = gt * s;
            pts.iter()
                .map(|p| (est * p - g * p).norm())
                .fold(0.0, f64::max)
        })
        .fold(f64::INFINITY, f64::min)
}

/// MSPD: minimum over symmetries of the maximum 2D projection distance (px).
pub fn mspd(est: &Pose, gt: &Pose, pts: &[Point3<f64>], syms: &[Pose], k: &Intrinsics) -> f64 {
    let ident = [Pose::identity()];
    let syms = if syms.is_empty() { &ident[..] } else { syms };
    syms.iter()
        .map(|s| {
            let g = gt * s;
            pts.iter()
                .map(|p| match (k.project(&(est * p)), k.project(&(g * p))) {
                    (Some(a), Some(b)) => (a - b).norm(),
                    _ => f64::INFINITY,
                })
                .fold(0.0, f64::max)
        })
        .fold(f64::INFINITY, f64::min)
}

/// Rotation error (degrees) and translation error (mm).
pub fn re_te(est: &Pose, gt: &Pose) -> (f64, f64) {
    (
        crate::base::pose::rotation_error_deg(est, gt),
        crate::base::pose::translation_error(est, gt),
    )
}
