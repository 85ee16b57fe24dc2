//! Perspective-n-Point: a minimal P3P solver (Grunert's formulation, solved in closed form), a
//! DLT initialiser for n ≥ 6 and Levenberg–Marquardt refinement of the reprojection error.
//!
//! Object points are in the model frame (mm), image points in pixels; the returned pose maps
//! model to camera (`x_cam = R·x_model + t`).

use nalgebra::{
    Isometry3, Matrix3, Matrix6, Point2, Point3, Rotation3, SMatrix, Translation3, UnitQuaternion,
    Vector3, Vector6,
};
use thiserror::Error;

use crate::base::camera::Intrinsics;
use crate::base::pose::{left_update, rotation_from_matrix, Pose};

/// Fewest points for the DLT initialiser.
pub const DLT_MIN_POINTS: usize = 6;
/// Fewest points for any PnP (P3P + one to disambiguate).
pub const PNP_MIN_POINTS: usize = 4;

#[derive(Debug, Error, PartialEq)]
pub enum PnpError {
    #[error("PnP needs at least {need} correspondences, got {got}")]
    TooFewPoints { need: usize, got: usize },
    #[error("object and image point lists differ in length ({0} vs {1})")]
    LengthMismatch(usize, usize),
    #[error("a correspondence is not finite")]
    NonFinite,
    #[error("the correspondences are degenerate (coincident, collinear or planar for DLT)")]
    Degenerate,
    #[error("no pose places the points in front of the camera")]
    NoSolution,
}

/// Levenberg–Marquardt settings.
#[derive(Debug, Clone, Copy)]
pub struct LmParams {
    pub max_iterations: usize,
    /// Stop when the relative decrease of the squared error falls below this.
    pub rel_tolerance: f64,
    /// Initial damping relative to the mean diagonal of JᵀJ.
    pub initial_lambda: f64,
}

impl Default for LmParams {
    fn default() -> Self {
        Self {
            max_iterations: 20,
            rel_tolerance: 1e-7,
            initial_lambda: 1e-4,
        }
    }
}

/// A PnP solution.
#[derive(Debug, Clone)]
pub struct PnpResult {
    pub pose: Pose,
    /// Root-mean-square reprojection error over the points used (px).
    pub rmse_px: f64,
    pub iterations: usize,
}

/// Up to four P3P solutions, as rotation matrix and translation (mm).
#[derive(Debug, Clone, Copy, Default)]
pub struct P3pSolutions {
    pub rt: [(Matrix3<f64>, Vector3<f64>); 4],
    pub count: usize,
}

impl P3pSolutions {
    /// The solutions as poses.
    pub fn iter(&self) -> impl Iterator<Item = Pose> + '_ {
        self.rt[..self.count].iter().map(|(r, t)| rt_to_pose(r, t))
    }
    pub fn len(&self) -> usize {
        self.count
    }
    pub fn is_empty(&self) -> bool {
        self.count == 0
    }
}

/// A pose from an (orthonormal) rotation matrix and a translation.
pub fn rt_to_pose(r: &Matrix3<f64>, t: &Vector3<f64>) -> Pose {
    let rot = UnitQuaternion::from_rotation_matrix(&Rotation3::from_matrix_unchecked(*r));
    Isometry3::from_parts(Translation3::from(*t), rot)
}

/// Unit bearing vector of a pixel.
#[inline]
pub fn bearing(k: &Intrinsics, px: &Point2<f64>) -> Vector3<f64> {
    k.ray(px.x, px.y).normalize()
}

/// Minimal P3P: poses that map the three object points onto the three unit bearing vectors.
///
/// Grunert's system for the depths `s_i` is reduced to a quartic in `v = s3/s1`, built here
/// by polynomial arithmetic and solved in closed form (Ferrari), roots polished by Newton.
pub fn p3p(obj: &[Point3<f64>; 3], bearings: &[Vector3<f64>; 3]) -> P3pSolutions {
    let mut out = P3pSolutions::default();
    let a2 = (obj[1] - obj[2]).norm_squared();
    let b2 = (obj[0] - obj[2]).norm_squared();
    let c2 = (obj[0] - obj[1]).norm_squared();
    if a2 < 1e-12 || b2 < 1e-12 || c2 < 1e-12 {
        return out;
    }
    let ca = bearings[1].dot(&bearings[2]);
    let cb = bearings[0].dot(&bearings[2]);
    let cg = bearings[0].dot(&bearings[1]);
    let k = (a2 - c2) / b2;
    // Q(v) = 1 + v² − 2 v cb ; N(v) = K·Q + 1 − v² ; D(v) = 2 (cg − v ca)  (coeffs low → high)
    let q = [1.0, -2.0 * cb, 1.0];
    let n = [k + 1.0, -2.0 * k * cb, k - 1.0];
    let d = [2.0 * cg, -2.0 * ca];
    // N² − 2 cg N D + D² − (c²/b²) Q D² = 0
    let nn = poly_mul3x3(&n, &n);
    let nd = poly_mul3x2(&n, &d);
    let dd = [d[0] * d[0], 2.0 * d[0] * d[1], d[1] * d[1]];
    let qdd = poly_mul3x3(&q, &dd);
    let r = c2 / b2;
    let mut coef = [0.0; 5];
    for i in 0..5 {
        coef[i] = nn[i] - r * qdd[i];
    }
    for i in 0..4 {
        coef[i] -= 2.0 * cg * nd[i];
    }
    for i in 0..3 {
        coef[i] += dd[i];
    }
    let (roots, nroots) = solve_quartic(coef[4], coef[3], coef[2], coef[1], coef[0]);
    for &v in &roots[..nroots] {
        let dv = d[0] + d[1] * v;
        if dv.abs() < 1e-12 {
            continue;
        }
        let u = (n[0] + n[1] * v + n[2] * v * v) / dv;
        let qv = q[0] + q[1] * v + q[2] * v * v;
        if qv <= 0.0 || v <= 0.0 || u <= 0.0 {
            continue;
        }
        let s1 = (b2 / qv).sqrt();
        let pts = [
            bearings[0] * s1,
            bearings[1] * (u * s1),
            bearings[2] * (v * s1),
        ];
        if let Some(rt) = rt_from_triangles(obj, &pts) {
            out.rt[out.count] = rt;
            out.count += 1;
        }
    }
    out
}

/// The rigid transform taking triangle `p` onto the congruent triangle `q` (orthonormal frames).
fn rt_from_triangles(
    p: &[Point3<f64>; 3],
    q: &[Vector3<f64>; 3],
) -> Option<(Matrix3<f64>, Vector3<f64>)> {
    let frame = |a: Vector3<f64>, b: Vector3<f64>, c: Vector3<f64>| -> Option<Matrix3<f64>> {
        let e1 = (b - a).try_normalize(1e-12)?;
        let e3 = e1.cross(&(c - a)).try_normalize(1e-12)?;
        let e2 = e3.cross(&e1);
        Some(Matrix3::from_columns(&[e1, e2, e3]))
    };
    let fp = frame(p[0].coords, p[1].coords, p[2].coords)?;
    let fq = frame(q[0], q[1], q[2])?;
    let r = fq * fp.transpose();
    let cp = (p[0].coords + p[1].coords + p[2].coords) / 3.0;
    let cq = (q[0] + q[1] + q[2]) / 3.0;
    Some((r, cq - r * cp))
}

fn poly_mul3x3(a: &[f64; 3], b: &[f64; 3]) -> [f64; 5] {
    let mut r = [0.0; 5];
    for i in 0..3 {
        for j in 0..3 {
            r[i + j] += a[i] * b[j];
        }
    }
    r
}

fn poly_mul3x2(a: &[f64; 3], b: &[f64; 2]) -> [f64; 4] {
    let mut r = [0.0; 4];
    for i in 0..3 {
        for j in 0..2 {
            r[i + j] += a[i] * b[j];
        }
    }
    r
}

/// Real roots of `a x⁴ + b x³ + c x² + d x + e` (Ferrari, Newton-polished). Returns the roots
/// and their count.
pub fn solve_quartic(a: f64, b: f64, c: f64, d: f64, e: f64) -> ([f64; 4], usize) {
    let mut roots = [0.0; 4];
    let mut n = 0;
    let scale = b.abs().max(c.abs()).max(d.abs()).max(e.abs());
    if a.abs() <= 1e-14 * scale {
        let (r3, n3) = solve_cubic_all(b, c, d, e);
        roots[..n3].copy_from_slice(&r3[..n3]);
        return (roots, n3);
    }
    let (b, c, d, e) = (b / a, c / a, d / a, e / a);
    let b2 = b * b;
    let p = c - 3.0 * b2 / 8.0;
    let q = d - b * c / 2.0 + b2 * b / 8.0;
    let r = e - b * d / 4.0 + b2 * c / 16.0 - 3.0 * b2 * b2 / 256.0;
    let push = |y: f64, roots: &mut [f64; 4], n: &mut usize| {
        if *n < 4 {
            roots[*n] = y - b / 4.0;
            *n += 1;
        }
    };
    if q.abs() < 1e-14 * (1.0 + p.abs() + r.abs()) {
        // Biquadratic: y² = (−p ± √(p² − 4r)) / 2.
        let disc = p * p - 4.0 * r;
        if disc >= 0.0 {
            let s = disc.sqrt();
            for z in [(-p + s) / 2.0, (-p - s) / 2.0] {
                if z >= 0.0 {
                    let y = z.sqrt();
                    push(y, &mut roots, &mut n);
                    push(-y, &mut roots, &mut n);
                }
            }
        }
    } else {
        // Resolvent cubic m³ + p m² + (p²/4 − r) m − q²/8 = 0 has a positive root.
        let m = largest_cubic_root(p, p * p / 4.0 - r, -q * q / 8.0);
        if m > 0.0 {
            let s = (2.0 * m).sqrt();
            for (sign, cst) in [
                (-1.0, p / 2.0 + m + q / (2.0 * s)),
                (1.0, p / 2.0 + m - q / (2.0 * s)),
            ] {
                // y² + sign·s·y + cst = 0
                let disc = s * s - 4.0 * cst;
                if disc >= 0.0 {
                    let sq = disc.sqrt();
                    push((-sign * s + sq) / 2.0, &mut roots, &mut n);
                    push((-sign * s - sq) / 2.0, &mut roots, &mut n);
                }
            }
        }
    }
    // Newton polish on the monic quartic.
    for x in roots[..n].iter_mut() {
        for _ in 0..2 {
            let f = (((*x + b) * *x + c) * *x + d) * *x + e;
            let df = ((4.0 * *x + 3.0 * b) * *x + 2.0 * c) * *x + d;
            if df.abs() > 1e-300 {
                let step = f / df;
                if step.is_finite() {
                    *x -= step;
                }
            }
        }
    }
    (roots, n)
}

/// Largest real root of the monic cubic `x³ + a x² + b x + c`.
fn largest_cubic_root(a: f64, b: f64, c: f64) -> f64 {
    let (r, n) = solve_cubic_all(1.0, a, b, c);
    let mut m = r[..n].iter().cloned().fold(f64::NEG_INFINITY, f64::max);
    for _ in 0..2 {
        let f = ((m + a) * m + b) * m + c;
        let df = (3.0 * m + 2.0 * a) * m + b;
        if df.abs() > 1e-300 {
            m -= f / df;
        }
    }
    m
}

/// Real roots of `a x³ + b x² + c x + d` (falls back to the quadratic when `a ≈ 0`).
fn solve_cubic_all(a: f64, b: f64, c: f64, d: f64) -> ([f64; 3], usize) {
    let mut out = [0.0; 3];
    if a.abs() < 1e-14 * (b.abs() + c.abs() + d.abs()).max(1e-300) {
        if b.abs() < 1e-300 {
            if c.abs() > 1e-300 {
                out[0] = -d / c;
                return (out, 1);
            }
            return (out, 0);
        }
        let disc = c * c - 4.0 * b * d;
        if disc < 0.0 {
            return (out, 0);
        }
        let s = disc.sqrt();
        out[0] = (-c + s) / (2.0 * b);
        out[1] = (-c - s) / (2.0 * b);
        return (out, 2);
    }
    let (a2, a1, a0) = (b / a, c / a, d / a);
    let p = a1 - a2 * a2 / 3.0;
    let q = 2.0 * a2 * a2 * a2 / 27.0 - a2 * a1 / 3.0 + a0;
    let shift = -a2 / 3.0;
    let disc = q * q / 4.0 + p * p * p / 27.0;
    if disc > 0.0 {
        let s = disc.sqrt();
        out[0] = (-q / 2.0 + s).cbrt() + (-q / 2.0 - s).cbrt() + shift;
        (out, 1)
    } else if p.abs() < 1e-300 {
        out[0] = shift;
        (out, 1)
    } else {
        let rr = 2.0 * (-p / 3.0).sqrt();
        let arg = ((3.0 * q) / (p * rr)).clamp(-1.0, 1.0);
        let phi = arg.acos() / 3.0;
        for (k, o) in out.iter_mut().enumerate() {
            *o = rr * (phi - 2.0 * std::f64::consts::PI * k as f64 / 3.0).cos() + shift;
        }
        (out, 3)
    }
}

/// `K·[R|t]` as a row-major 3×4 matrix: fast reprojection errors for scoring loops (a
/// quaternion rotation per point costs about twice as much).
#[derive(Debug, Clone, Copy)]
pub struct Projector {
    m: [f64; 12],
}

impl Projector {
    pub fn new(k: &Intrinsics, r: &Matrix3<f64>, t: &Vector3<f64>) -> Self {
        let mut m = [0.0; 12];
        for j in 0..3 {
            m[j] = k.fx * r[(0, j)] + k.cx * r[(2, j)];
            m[4 + j] = k.fy * r[(1, j)] + k.cy * r[(2, j)];
            m[8 + j] = r[(2, j)];
        }
        m[3] = k.fx * t.x + k.cx * t.z;
        m[7] = k.fy * t.y + k.cy * t.z;
        m[11] = t.z;
        Self { m }
    }

    pub fn from_pose(k: &Intrinsics, pose: &Pose) -> Self {
        Self::new(
            k,
            pose.rotation.to_rotation_matrix().matrix(),
            &pose.translation.vector,
        )
    }

    /// Squared reprojection error (px²); infinite behind the camera.
    #[inline(always)]
    pub fn err_sq(&self, p: &Point3<f64>, x: &Point2<f64>) -> f64 {
        let m = &self.m;
        let w = m[8] * p.x + m[9] * p.y + m[10] * p.z + m[11];
        if w <= 1e-9 {
            return f64::INFINITY;
        }
        let iw = 1.0 / w;
        let du = (m[0] * p.x + m[1] * p.y + m[2] * p.z + m[3]) * iw - x.x;
        let dv = (m[4] * p.x + m[5] * p.y + m[6] * p.z + m[7]) * iw - x.y;
        du * du + dv * dv
    }
}

/// Squared reprojection error of one correspondence (px²); infinite behind the camera.
#[inline]
pub fn reproj_sq(k: &Intrinsics, pose: &Pose, obj: &Point3<f64>, img: &Point2<f64>) -> f64 {
    let pc = pose * obj;
    if pc.z <= 1e-9 {
        return f64::INFINITY;
    }
    let du = k.fx * pc.x / pc.z + k.cx - img.x;
    let dv = k.fy * pc.y / pc.z + k.cy - img.y;
    du * du + dv * dv
}

fn check_inputs(obj: &[Point3<f64>], img: &[Point2<f64>], need: usize) -> Result<(), PnpError> {
    if obj.len() != img.len() {
        return Err(PnpError::LengthMismatch(obj.len(), img.len()));
    }
    if obj.len() < need {
        return Err(PnpError::TooFewPoints {
            need,
            got: obj.len(),
        });
    }
    let finite = obj.iter().all(|p| p.coords.iter().all(|v| v.is_finite()))
        && img.iter().all(|p| p.coords.iter().all(|v| v.is_finite()));
    if !finite {
        return Err(PnpError::NonFinite);
    }
    Ok(())
}

/// Linear PnP (DLT on normalised image coordinates, 3D points centred and scaled) for n ≥ 6
/// non-coplanar points. Use [`refine_lm`] afterwards.
pub fn dlt(k: &Intrinsics, obj: &[Point3<f64>], img: &[Point2<f64>]) -> Result<Pose, PnpError> {
    check_inputs(obj, img, DLT_MIN_POINTS)?;
    let n = obj.len() as f64;
    let c = obj.iter().fold(Vector3::zeros(), |a, p| a + p.coords) / n;
    let s = (obj
        .iter()
        .map(|p| (p.coords - c).norm_squared())
        .sum::<f64>()
        / n)
        .sqrt();
    if s < 1e-9 {
        return Err(PnpError::Degenerate);
    }
    let mut ata = SMatrix::<f64, 12, 12>::zeros();
    for (p, x) in obj.iter().zip(img) {
        let q = (p.coords - c) / s;
        let m = k.normalize(x.x, x.y);
        let r1 = [
            q.x,
            q.y,
            q.z,
            1.0,
            0.0,
            0.0,
            0.0,
            0.0,
            -m.x * q.x,
            -m.x * q.y,
            -m.x * q.z,
            -m.x,
        ];
        let r2 = [
            0.0,
            0.0,
            0.0,
            0.0,
            q.x,
            q.y,
            q.z,
            1.0,
            -m.y * q.x,
            -m.y * q.y,
            -m.y * q.z,
            -m.y,
        ];
        for i in 0..12 {
            for j in i..12 {
                ata[(i, j)] += r1[i] * r1[j] + r2[i] * r2[j];
            }
        }
    }
    for i in 0..12 {
        for j in 0..i {
            ata[(i, j)] = ata[(j, i)];
        }
    }
    let eig = ata.symmetric_eigen();
    let mut idx = 0;
    for i in 1..12 {
        if eig.eigenvalues[i] < eig.eigenvalues[idx] {
            idx = i;
        }
    }
    // Rank check: the second-smallest eigenvalue must be clearly above the smallest.
    let mut sorted: Vec<f64> = eig.eigenvalues.iter().cloned().collect();
    sorted.sort_by(|a, b| a.partial_cmp(b).unwrap());
    if sorted[1] <= 1e-10 * sorted[11].max(1e-300) {
        return Err(PnpError::Degenerate);
    }
    let h = eig.eigenvectors.column(idx);
    let mut m = Matrix3::new(h[0], h[1], h[2], h[4], h[5], h[6], h[8], h[9], h[10]);
    let mut tv = Vector3::new(h[3], h[7], h[11]);
    let det = m.determinant();
    if det.abs() < 1e-300 {
        return Err(PnpError::Degenerate);
    }
    if det < 0.0 {
        m = -m;
        tv = -tv;
    }
    let lambda = m.determinant().cbrt();
    let rot = rotation_from_matrix(&(m / lambda));
    let t = tv / lambda;
    // Undo the normalisation of the 3D points: x_cam ∝ R (X − c)/s + t.
    let t_final = s * t - rot * c;
    let pose = Isometry3::from_parts(Translation3::from(t_final), rot);
    let in_front = obj.iter().filter(|p| (pose * *p).z > 0.0).count();
    if in_front * 2 < obj.len() {
        return Err(PnpError::NoSolution);
    }
    Ok(pose)
}

/// Levenberg–Marquardt minimisation of the squared reprojection error, from `init`.
pub fn refine_lm(
    k: &Intrinsics,
    obj: &[Point3<f64>],
    img: &[Point2<f64>],
    init: &Pose,
    params: &LmParams,
) -> Result<PnpResult, PnpError> {
    check_inputs(obj, img, 3)?;
    let err_of = |pose: &Pose| -> f64 {
        let pr = Projector::from_pose(k, pose);
        obj.iter()
            .zip(img)
            .map(|(p, x)| pr.err_sq(p, x))
            .sum::<f64>()
    };
    let mut pose = *init;
    let mut err = err_of(&pose);
    let mut lambda = -1.0;
    let mut iterations = 0;
    for _ in 0..params.max_iterations {
        iterations += 1;
        let (jtj, jtr) = normal_equations(k, obj, img, &pose);
        if lambda < 0.0 {
            lambda = params.initial_lambda * (jtj.trace() / 6.0).max(1e-12);
        }
        let mut improved = false;
        for _ in 0..10 {
            let mut a = jtj;
            for i in 0..6 {
                a[(i, i)] += lambda * (1.0 + jtj[(i, i)]).max(1e-12);
            }
            let Some(ch) = a.cholesky() else {
                lambda *= 10.0;
                continue;
            };
            let delta = ch.solve(&(-jtr));
            let cand = left_update(
                &pose,
                &[delta[0], delta[1], delta[2], delta[3], delta[4], delta[5]],
            );
            let e = err_of(&cand);
            if e.is_finite() && e <= err {
                let rel = (err - e) / err.max(1e-300);
                pose = cand;
                err = e;
                lambda = (lambda * 0.3).max(1e-12);
                improved = true;
                if rel < params.rel_tolerance {
                    return Ok(PnpResult {
                        pose,
                        rmse_px: (err / obj.len() as f64).sqrt(),
                        iterations,
                    });
                }
                break;
            }
            lambda *= 10.0;
        }
        if !improved {
            break;
        }
    }
    if !err.is_finite() {
        return Err(PnpError::NoSolution);
    }
    Ok(PnpResult {
        pose,
        rmse_px: (err / obj.len() as f64).sqrt(),
        iterations,
    })
}

/// `steps` plain Gauss–Newton steps on the reprojection error (no damping, no error
/// evaluation): the cheap refinement used inside pre-emptive RANSAC rounds, where the start is
/// already close. Returns `None` if the normal equations are singular.
pub fn gauss_newton(
    k: &Intrinsics,
    obj: &[Point3<f64>],
    img: &[Point2<f64>],
    init: &Pose,
    steps: usize,
) -> Option<Pose> {
    let mut pose = *init;
    for _ in 0..steps {
        let (mut jtj, jtr) = normal_equations(k, obj, img, &pose);
        for i in 0..6 {
            jtj[(i, i)] *= 1.0 + 1e-9;
        }
        let d = jtj.cholesky()?.solve(&(-jtr));
        if !d.iter().all(|v| v.is_finite()) {
            return None;
        }
        pose = left_update(&pose, &[d[0], d[1], d[2], d[3], d[4], d[5]]);
    }
    Some(pose)
}

/// JᵀJ and Jᵀr of the reprojection residuals for a left se(3) increment `[ω, v]`.
fn normal_equations(
    k: &Intrinsics,
    obj: &[Point3<f64>],
    img: &[Point2<f64>],
    pose: &Pose,
) -> (Matrix6<f64>, Vector6<f64>) {
    let mut jtj = Matrix6::zeros();
    let mut jtr = Vector6::zeros();
    let r = pose.rotation.to_rotation_matrix().into_inner();
    let t = pose.translation.vector;
    for (p, x) in obj.iter().zip(img) {
        let pc = r * p.coords + t;
        if pc.z <= 1e-9 {
            continue;
        }
        let iz = 1.0 / pc.z;
        let (xc, yc, zc) = (pc.x, pc.y, pc.z);
        let ru = k.fx * xc * iz + k.cx - x.x;
        let rv = k.fy * yc * iz + k.cy - x.y;
        // d(u)/d(Xc) = [fx/z, 0, −fx x/z²], d(Xc)/d(ω) = −[Xc]×, d(Xc)/dv = I.
        let du = [k.fx * iz, 0.0, -k.fx * xc * iz * iz];
        let dv = [0.0, k.fy * iz, -k.fy * yc * iz * iz];
        let row = |d: [f64; 3]| -> [f64; 6] {
            // d · (−[Xc]×) = d × Xc ... written out: (−[X]×)ᵀ dᵀ components
            [
                d[2] * yc - d[1] * zc,
                d[0] * zc - d[2] * xc,
                d[1] * xc - d[0] * yc,
                d[0],
                d[1],
                d[2],
            ]
        };
        let ju = row(du);
        let jv = row(dv);
        for i in 0..6 {
            jtr[i] += ju[i] * ru + jv[i] * rv;
            for j in i..6 {
                jtj[(i, j)] += ju[i] * ju[j] + jv[i] * jv[j];
            }
        }
    }
    for i in 0..6 {
        for j in 0..i {
            jtj[(i, j)] = jtj[(j, i)];
        }
    }
    (jtj, jtr)
}

/// General PnP on all correspondences (no outlier rejection): DLT for n ≥ 6, else P3P on the
/// first three disambiguated by the rest; then Levenberg–Marquardt.
pub fn solve_pnp(
    k: &Intrinsics,
    obj: &[Point3<f64>],
    img: &[Point2<f64>],
    lm: &LmParams,
) -> Result<PnpResult, PnpError> {
    check_inputs(obj, img, PNP_MIN_POINTS)?;
    let init = if obj.len() >= DLT_MIN_POINTS {
        match dlt(k, obj, img) {
            Ok(p) => p,
            Err(_) => p3p_best(k, obj, img)?,
        }
    } else {
        p3p_best(k, obj, img)?
    };
    refine_lm(k, obj, img, &init, lm)
}

fn p3p_best(k: &Intrinsics, obj: &[Point3<f64>], img: &[Point2<f64>]) -> Result<Pose, PnpError> {
    // Pick three well-spread points: first, the farthest from it, the farthest from their line.
    let i0 = 0;
    let i1 = (0..obj.len())
        .max_by(|&a, &b| {
            let da = (obj[a] - obj[i0]).norm_squared();
            let db = (obj[b] - obj[i0]).norm_squared();
            da.partial_cmp(&db).unwrap()
        })
        .unwrap();
    let dir = (obj[i1] - obj[i0])
        .try_normalize(1e-9)
        .ok_or(PnpError::Degenerate)?;
    let off = |i: usize| {
        let v = obj[i] - obj[i0];
        (v - dir * v.dot(&dir)).norm()
    };
    let i2 = (0..obj.len())
        .max_by(|&a, &b| off(a).partial_cmp(&off(b)).unwrap())
        .unwrap();
    if off(i2) < 1e-6 {
        return Err(PnpError::Degenerate);
    }
    let tri = [obj[i0], obj[i1], obj[i2]];
    let bs = [
        bearing(k, &img[i0]),
        bearing(k, &img[i1]),
        bearing(k, &img[i2]),
    ];
    let sols = p3p(&tri, &bs);
    sols.iter()
        .map(|p| {
            let e = obj
                .iter()
                .zip(img)
                .map(|(o, x)| reproj_sq(k, &p, o, x))
                .sum::<f64>();
            (p, e)
        })
        .filter(|(_, e)| e.is_finite())
        .min_by(|a, b| a.1.partial_cmp(&b.1).unwrap())
        .map(|(p, _)| p)
        .ok_or(PnpError::NoSolution)
}
