//! Shadow maps for directional lights: which surface points a light reaches past the rendered
//! objects, so that training renders get the cast shadows real tabletops have (objects on the
//! table and on each other).
//!
//! The scene is rendered from a camera far along the light's direction (distance
//! [`SHADOW_DISTANCE_FACTOR`] × the scene's radius, so the projection is nearly parallel, as a
//! directional light's rays are); a point is in shadow where the map holds a surface nearer
//! to the light than the point by more than the bias. Visibility is percentage-closer
//! filtered over a square of texels, so edges are soft as an area light's are.
//!
//! Frames: every point and direction is in the *viewing camera's* frame (mm), as
//! [`super::SurfacePoint`] gives them.

use nalgebra::{Point3, Vector3};

use super::{RenderItem, RenderOptions, Renderer};
use crate::base::camera::Intrinsics;
use crate::base::pose::{look_at, Pose};

/// The light's camera stands this many scene radii from the scene's centre.
pub const SHADOW_DISTANCE_FACTOR: f64 = 20.0;
/// Depth bias in texels' widths (a surface sloped up to ~60° to the light does not shadow
/// itself), plus [`SHADOW_BIAS_MM`].
pub const SHADOW_BIAS_TEXELS: f64 = 2.0;
/// Constant part of the depth bias (mm).
pub const SHADOW_BIAS_MM: f64 = 2.0;

/// Whether a map of `items` over a sphere of `radius` mm in `size`² texels cannot be made: an
/// empty scene, a sphere that is not one, or fewer than 2 texels a side.
fn degenerate(items: &[RenderItem], radius: f64, size: u32) -> bool {
    items.is_empty() || radius.is_nan() || radius <= 0.0 || size < 2
}

/// One light's shadow map: a directional light's ([`ShadowMap::new`]) or a point lamp's
/// ([`ShadowMap::from_point`]).
#[derive(Debug)]
pub struct ShadowMap {
    r: Renderer,
    /// Viewing camera → light camera.
    to_light: Pose,
    k: Intrinsics,
    bias_mm: f64,
    /// Half width of the filter (texels): 0 = hard shadows.
    filter: i64,
}

impl ShadowMap {
    /// Renders `items` (model-to-camera poses) from the light coming from unit direction
    /// `dir` (from the surfaces towards the light, camera frame), the map of `size`² texels
    /// covering the sphere of `radius` mm about `centre`. `filter` is the half width of the
    /// percentage-closer filter in texels. `None` for an empty scene or a degenerate light.
    pub fn new(
        items: &[RenderItem],
        dir: &Vector3<f64>,
        centre: &Point3<f64>,
        radius: f64,
        size: u32,
        filter: u32,
    ) -> Option<Self> {
        let dir = dir.try_normalize(1e-9)?;
        if degenerate(items, radius, size) {
            return None;
        }
        let dist = SHADOW_DISTANCE_FACTOR * radius;
        let eye = centre + dir * dist;
        let f = size as f64 / 2.0 * (dist - radius) / radius;
        Some(Self::from_eye(items, &eye, centre, radius, f, size, filter))
    }

    /// The shadow map of a point lamp at camera-frame position `lamp` (mm): a perspective
    /// view from the lamp itself, its `size`² texels covering the sphere of `radius` mm about
    /// `centre`. `None` for an empty scene, a degenerate sphere or a lamp inside the sphere.
    pub fn from_point(
        items: &[RenderItem],
        lamp: &Point3<f64>,
        centre: &Point3<f64>,
        radius: f64,
        size: u32,
        filter: u32,
    ) -> Option<Self> {
        let dist = (lamp - centre).norm();
        if degenerate(items, radius, size) || dist <= radius {
            return None;
        }
        // The sphere's silhouette has half-angle asin(r / d): tan = r / sqrt(d² − r²).
        let f = size as f64 / 2.0 * (dist * dist - radius * radius).sqrt() / radius;
        Some(Self::from_eye(items, lamp, centre, radius, f, size, filter))
    }

    /// The map seen from `eye` towards `centre` with focal length `f` (texels).
    fn from_eye(
        items: &[RenderItem],
        eye: &Point3<f64>,
        centre: &Point3<f64>,
        radius: f64,
        f: f64,
        size: u32,
        filter: u32,
    ) -> Self {
        // Any up vector not along the light works; look_at falls back itself.
        let to_light = look_at(eye, centre, &Vector3::new(0.0, -1.0, 0.0));
        let half = size as f64 / 2.0;
        let k = Intrinsics {
            fx: f,
            fy: f,
            cx: half,
            cy: half,
            width: size,
            height: size,
        };
        let moved: Vec<RenderItem> = items
            .iter()
            .map(|it| RenderItem {
                mesh: it.mesh,
                pose: to_light * it.pose,
                label: it.label,
            })
            .collect();
        let mut r = Renderer::new();
        r.render(&moved, &k, &RenderOptions::default());
        // A texel spans 2·radius/size mm at the scene's centre.
        let texel = 2.0 * radius / size as f64;
        Self {
            r,
            to_light,
            k,
            bias_mm: SHADOW_BIAS_TEXELS * texel + SHADOW_BIAS_MM,
            filter: filter as i64,
        }
    }

    /// Share of the light that reaches camera-frame point `p`: 1 lit, 0 in full shadow, in
    /// between on a filtered edge. Points outside the map are lit.
    pub fn visibility(&self, p: &Point3<f64>) -> f32 {
        let q = self.to_light * p;
        if q.z <= 0.0 {
            return 1.0;
        }
        let u = (self.k.fx * q.x / q.z + self.k.cx).floor() as i64;
        let v = (self.k.fy * q.y / q.z + self.k.cy).floor() as i64;
        let (w, h) = (self.k.width as i64, self.k.height as i64);
        let limit = (q.z - self.bias_mm) as f32;
        let (mut lit, mut n) = (0u32, 0u32);
        for dy in -self.filter..=self.filter {
            for dx in -self.filter..=self.filter {
                let (x, y) = (u + dx, v + dy);
                n += 1;
                if x < 0 || y < 0 || x >= w || y >= h {
                    lit += 1;
                    continue;
                }
                let d = self.r.depth(x as u32, y as u32);
                if d <= 0.0 || d >= limit {
                    lit += 1;
                }
            }
        }
        lit as f32 / n as f32
    }
}
