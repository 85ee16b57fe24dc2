//! Rigid poses: `x_cam = R · x_model + t`, translation in mm.

use nalgebra::{Isometry3, Matrix3, Point3, Rotation3, Translation3, UnitQuaternion, Vector3};
use rand::Rng;

/// A model-to-camera rigid transform (`x_cam = R·x_model + t`, t in mm).
pub type Pose = Isometry3<f64>;

/// Builds a pose from a row-major rotation (BOP `cam_R_m2c`) and a translation in mm
/// (`cam_t_m2c`). The rotation is re-orthonormalised (BOP files hold ~6 digits).
pub fn pose_from_rt(r: &[f64; 9], t: &[f64; 3]) -> Pose {
    let m = Matrix3::from_row_slice(r);
    Isometry3::from_parts(
        Translation3::new(t[0], t[1], t[2]),
        rotation_from_matrix(&m),
    )
}

/// Row-major rotation and translation (mm) of a pose, as BOP writes them.
pub fn pose_to_rt(p: &Pose) -> ([f64; 9], [f64; 3]) {
    let m = p.rotation.to_rotation_matrix().into_inner();
    let mut r = [0.0; 9];
    for i in 0..3 {
        for j in 0..3 {
            r[i * 3 + j] = m[(i, j)];
        }
    }
    (r, [p.translation.x, p.translation.y, p.translation.z])
}

/// Nearest rotation (in the Frobenius sense) to an arbitrary 3×3 matrix, reflection-safe.
pub fn rotation_from_matrix(m: &Matrix3<f64>) -> UnitQuaternion<f64> {
    let svd = m.svd(true, true);
    let (u, vt) = (svd.u.unwrap(), svd.v_t.unwrap());
    let mut d = Matrix3::identity();
    if (u * vt).determinant() < 0.0 {
        d[(2, 2)] = -1.0;
    }
    UnitQuaternion::from_rotation_matrix(&Rotation3::from_matrix_unchecked(u * d * vt))
}

/// Angle of `a⁻¹·b`'s rotation, in degrees.
pub fn rotation_error_deg(a: &Pose, b: &Pose) -> f64 {
    a.rotation.angle_to(&b.rotation).to_degrees()
}

/// Distance between the translations, in mm.
pub fn translation_error(a: &Pose, b: &Pose) -> f64 {
    (a.translation.vector - b.translation.vector).norm()
}

/// Applies the se(3) increment `[ω, v]` on the left: `exp(δ)·pose` (ω in radians, v in mm).
pub fn left_update(pose: &Pose, delta: &[f64; 6]) -> Pose {
    let w = Vector3::new(delta[0], delta[1], delta[2]);
    let v = Vector3::new(delta[3], delta[4], delta[5]);
    let dr = UnitQuaternion::from_scaled_axis(w);
    let inc = Isometry3::from_parts(Translation3::from(v), dr);
    inc * pose
}

/// A rotation matrix whose third row is the camera's view direction: a camera at `eye` looking
/// at `target` with `up` roughly pointing up in the world (image y points down). Returns the
/// world-to-camera pose.
pub fn look_at(eye: &Point3<f64>, target: &Point3<f64>, up: &Vector3<f64>) -> Pose {
    let z = (target - eye).normalize();
    let mut x = z.cross(up);
    if x.norm() < 1e-9 {
        x = z.cross(&Vector3::new(1.0, 0.0, 0.0));
    }
    let x = x.normalize();
    let y = z.cross(&x);
    let r = Matrix3::from_rows(&[x.transpose(), y.transpose(), z.transpose()]);
    let rot = UnitQuaternion::from_rotation_matrix(&Rotation3::from_matrix_unchecked(r));
    let t = -(rot * eye.coords);
    Isometry3::from_parts(Translation3::from(t), rot)
}

/// A uniformly random rotation (Shoemake's quaternion method).
pub fn random_rotation<R: Rng>(rng: &mut R) -> UnitQuaternion<f64> {
    let (u1, u2, u3): (f64, f64, f64) = (rng.random(), rng.random(), rng.random());
    let tau = std::f64::consts::TAU;
    let (a, b) = ((1.0 - u1).sqrt(), u1.sqrt());
    let q = nalgebra::Quaternion::new(
        b * (tau * u3).cos(),
        a * (tau * u2).sin(),
        a * (tau * u2).cos(),
        b * (tau * u3).sin(),
    );
    UnitQuaternion::from_quaternion(q)
}

/// A random pose with the object centred near the optical axis at a distance in `dist` (mm),
/// its centre projected within `±spread` of the image centre (fraction of the distance).
pub fn random_pose<R: Rng>(rng: &mut R, dist: (f64, f64), spread: f64) -> Pose {
    let z = rng.random_range(dist.0..dist.1);
    let x = rng.random_range(-spread..spread) * z;
    let y = rng.random_range(-spread..spread) * z;
    Isometry3::from_parts(Translation3::new(x, y, z), random_rotation(rng))
}

/// Largest deviation from orthonormality (|RᵀR − I| per entry, |det R − 1|) accepted in a
/// rotation read from a file. BOP's published annotations are stored with few digits: LM-O's
/// BOP19 test frames reach 1.37e-2 (359 of 1517 rotations above 1e-3), and T-LESS, YCB-V, HB
/// and ITODD were written the same way. A reflection (det −1), a scaled or a sheared matrix
/// is far beyond it.
pub const ROTATION_TOLERANCE: f64 = 2e-2;

/// Deviations up to this are a float's rounding in a file written with full precision; a
/// rotation beyond it (and within [`ROTATION_TOLERANCE`]) is counted as re-orthonormalised.
pub const ROTATION_ROUNDING: f64 = 1e-6;

/// Checks that a row-major 3×3 matrix read from a file is a rotation: finite, orthonormal
/// within [`ROTATION_TOLERANCE`] and with determinant +1 (not a reflection). Returns its
/// deviation from orthonormality (the larger of max |RᵀR − I| and |det R − 1|); users of the
/// matrix take the nearest rotation ([`rotation_from_matrix`]).
pub fn check_rotation(r: &[f64]) -> Result<f64, String> {
    if r.len() != 9 {
        return Err(format!("a rotation needs 9 values, got {}", r.len()));
    }
    if r.iter().any(|v| !v.is_finite()) {
        return Err("the rotation has a non-finite value".into());
    }
    let m = Matrix3::from_row_slice(r);
    let e = (m.transpose() * m - Matrix3::identity()).abs().max();
    let det = m.determinant();
    let dev = e.max((det - 1.0).abs());
    if dev > ROTATION_TOLERANCE {
        let what = if det < 0.0 {
            "a reflection, not a rotation"
        } else {
            "not a rotation"
        };
        return Err(format!(
            "the matrix is {what} (|RᵀR − I| = {e:.2e}, det = {det:.4}; rounding up to {ROTATION_TOLERANCE:.0e} is accepted)"
        ));
    }
    Ok(dev)
}

/// The rotations of one file that were stored with few digits and re-orthonormalised.
#[derive(Debug, Clone, Copy, Default, PartialEq)]
pub struct RotationRepairs {
    /// Rotations whose deviation exceeded [`ROTATION_ROUNDING`].
    pub count: usize,
    /// Rotations read.
    pub of: usize,
    /// The largest deviation seen.
    pub worst: f64,
}

impl RotationRepairs {
    /// Records one rotation's deviation (from [`check_rotation`]).
    pub fn record(&mut self, deviation: f64) {
        self.of += 1;
        if deviation > ROTATION_ROUNDING {
            self.count += 1;
        }
        self.worst = self.worst.max(deviation);
    }

    /// One line for a user, or `None` when nothing was repaired.
    pub fn note(&self, file: &std::path::Path) -> Option<String> {
        (self.count > 0).then(|| {
            format!(
                "{}: {} of {} rotations stored with few digits were re-orthonormalised (worst |RᵀR − I| or |det − 1| = {:.2e})",
                file.display(),
                self.count,
                self.of,
                self.worst
            )
        })
    }
}
