//! Pinhole camera intrinsics in the OpenCV convention.
//!
//! A camera point `p = (x, y, z)` (mm, z forward) projects to the pixel `u = fx·x/z + cx`,
//! `v = fy·y/z + cy`, where integer `(u, v)` is the *centre* of pixel column `u`, row `v`.

use nalgebra::{Matrix3, Point2, Point3, Vector3};
use serde::{Deserialize, Serialize};

/// LINEMOD / Occluded-LINEMOD intrinsics (BOP `camera.json` of lm/lmo).
pub const LINEMOD_FX: f64 = 572.4114;
pub const LINEMOD_FY: f64 = 573.57043;
pub const LINEMOD_CX: f64 = 325.2611;
pub const LINEMOD_CY: f64 = 242.04899;
pub const LINEMOD_WIDTH: u32 = 640;
pub const LINEMOD_HEIGHT: u32 = 480;

/// Pinhole intrinsics plus the image size in pixels.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct Intrinsics {
    pub fx: f64,
    pub fy: f64,
    pub cx: f64,
    pub cy: f64,
    pub width: u32,
    pub height: u32,
}

impl Default for Intrinsics {
    /// The LINEMOD camera (640×480).
    fn default() -> Self {
        Self::linemod()
    }
}

impl Intrinsics {
    pub fn linemod() -> Self {
        Self {
            fx: LINEMOD_FX,
            fy: LINEMOD_FY,
            cx: LINEMOD_CX,
            cy: LINEMOD_CY,
            width: LINEMOD_WIDTH,
            height: LINEMOD_HEIGHT,
        }
    }

    /// From a row-major 3×3 `K` (BOP `cam_K`), ignoring skew.
    pub fn from_k(k: &[f64; 9], width: u32, height: u32) -> Self {
        Self {
            fx: k[0],
            fy: k[4],
            cx: k[2],
            cy: k[5],
            width,
            height,
        }
    }

    /// Row-major 3×3 `K`.
    pub fn k_row_major(&self) -> [f64; 9] {
        [self.fx, 0.0, self.cx, 0.0, self.fy, self.cy, 0.0, 0.0, 1.0]
    }

    pub fn matrix(&self) -> Matrix3<f64> {
        Matrix3::new(self.fx, 0.0, self.cx, 0.0, self.fy, self.cy, 0.0, 0.0, 1.0)
    }

    /// Projects a camera point (mm). Returns `None` behind or on the camera plane.
    #[inline]
    pub fn project(&self, p: &Point3<f64>) -> Option<Point2<f64>> {
        if p.z <= 0.0 {
            return None;
        }
        Some(Point2::new(
            self.fx * p.x / p.z + self.cx,
            self.fy * p.y / p.z + self.cy,
        ))
    }

    /// Back-projects pixel `(u, v)` with depth `z` (mm, along the optical axis) to a camera point.
    #[inline]
    pub fn backproject(&self, u: f64, v: f64, z: f64) -> Point3<f64> {
        Point3::new((u - self.cx) * z / self.fx, (v - self.cy) * z / self.fy, z)
    }

    /// The ray direction through pixel `(u, v)`, with z = 1.
    #[inline]
    pub fn ray(&self, u: f64, v: f64) -> Vector3<f64> {
        Vector3::new((u - self.cx) / self.fx, (v - self.cy) / self.fy, 1.0)
    }

    /// Normalised image coordinates (`K⁻¹·[u v 1]`, first two components).
    #[inline]
    pub fn normalize(&self, u: f64, v: f64) -> Point2<f64> {
        Point2::new((u - self.cx) / self.fx, (v - self.cy) / self.fy)
    }

    /// Whether the pixel centre lies inside the image.
    #[inline]
    pub fn contains(&self, u: f64, v: f64) -> bool {
        u >= -0.5 && v >= -0.5 && u < self.width as f64 - 0.5 && v < self.height as f64 - 0.5
    }

    /// Intrinsics of the same camera with the image scaled by `s` (for downscaled network input).
    pub fn scaled(&self, s: f64) -> Self {
        Self {
            fx: self.fx * s,
            fy: self.fy * s,
            cx: (self.cx + 0.5) * s - 0.5,
            cy: (self.cy + 0.5) * s - 0.5,
            width: (self.width as f64 * s).round() as u32,
            height: (self.height as f64 * s).round() as u32,
        }
    }
}
