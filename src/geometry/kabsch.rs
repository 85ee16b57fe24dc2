//! Kabsch / Umeyama rigid alignment of 3D–3D correspondences.

use nalgebra::{Isometry3, Matrix3, Point3, Rotation3, Translation3, UnitQuaternion, Vector3};
use thiserror::Error;

use crate::base::pose::Pose;

/// Minimum number of correspondences for a rigid fit.
pub const KABSCH_MIN_POINTS: usize = 3;
/// Relative size of the second singular value below which the points are called collinear.
pub const KABSCH_DEGENERACY_RATIO: f64 = 1e-6;

#[derive(Debug, Error, PartialEq)]
pub enum KabschError {
    #[error("Kabsch needs at least {KABSCH_MIN_POINTS} correspondences, got {0}")]
    TooFewPoints(usize),
    #[error("source and target have different lengths ({0} vs {1})")]
    LengthMismatch(usize, usize),
    #[error("correspondences are coincident or collinear: the rotation is undetermined")]
    Degenerate,
    #[error("a correspondence is not finite")]
    NonFinite,
}

/// Result of a rigid fit.
#[derive(Debug, Clone)]
pub struct KabschResult {
    /// The transform with `target ≈ pose · source`.
    pub pose: Pose,
    /// Root-mean-square residual (same units as the inputs, mm).
    pub rmse: f64,
}

/// Least-squares rigid transform `T` minimising `Σ |T·src_i − dst_i|²` (reflection-safe).
pub fn kabsch(src: &[Point3<f64>], dst: &[Point3<f64>]) -> Result<KabschResult, KabschError> {
    if src.len() != dst.len() {
        return Err(KabschError::LengthMismatch(src.len(), dst.len()));
    }
    let n = src.len();
    if n < KABSCH_MIN_POINTS {
        return Err(KabschError::TooFewPoints(n));
    }
    let mut cs = Vector3::zeros();
    let mut cd = Vector3::zeros();
    for (s, d) in src.iter().zip(dst) {
        if !(s.coords.iter().all(|v| v.is_finite()) && d.coords.iter().all(|v| v.is_finite())) {
            return Err(KabschError::NonFinite);
        }
        cs += s.coords;
        cd += d.coords;
    }
    cs /= n as f64;
    cd /= n as f64;
    let mut h = Matrix3::zeros();
    for (s, d) in src.iter().zip(dst) {
        h += (s.coords - cs) * (d.coords - cd).transpose();
    }
    let svd = h.svd(true, true);
    let sv = svd.singular_values;
    // Two non-zero singular values are needed in *both* point sets; H's rank captures the
    // smaller of the two.
    let scale = sv[0].max(1e-300);
    if sv[0] <= 1e-12 || sv[1] / scale < KABSCH_DEGENERACY_RATIO {
        return Err(KabschError::Degenerate);
    }
    let (u, vt) = (svd.u.unwrap(), svd.v_t.unwrap());
    let v = vt.transpose();
    let mut d = Matrix3::identity();
    if (v * u.transpose()).determinant() < 0.0 {
        d[(2, 2)] = -1.0;
    }
    let r = v * d * u.transpose();
    let rot = UnitQuaternion::from_rotation_matrix(&Rotation3::from_matrix_unchecked(r));
    let t = cd - rot * cs;
    let pose = Isometry3::from_parts(Translation3::from(t), rot);
    let mut sq = 0.0;
    for (s, d) in src.iter().zip(dst) {
        sq += (pose * s - d).norm_squared();
    }
    Ok(KabschResult {
        pose,
        rmse: (sq / n as f64).sqrt(),
    })
}
