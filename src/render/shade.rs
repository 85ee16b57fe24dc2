//! Randomisable lighting for training renders: ambient light plus several coloured directional
//! lights, each with a Lambert and a Blinn–Phong specular term. All directions are in the
//! camera frame; colours are linear RGB in 0–1.

use nalgebra::{Point3, Vector3};

/// One directional light.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Light {
    /// Unit direction from the surface towards the light (camera frame).
    pub dir: Vector3<f64>,
    /// Colour × intensity (linear RGB; 1 = white of unit strength).
    pub color: [f32; 3],
}

/// A lighting set-up and the material's specular response.
#[derive(Debug, Clone, PartialEq)]
pub struct Lighting {
    pub ambient: [f32; 3],
    pub lights: Vec<Light>,
    /// Specular reflectance (0 = matte).
    pub specular: f32,
    /// Blinn–Phong exponent.
    pub shininess: f32,
}

impl Default for Lighting {
    /// The renderer's default: one white light from the upper left, ambient
    /// [`super::DEFAULT_AMBIENT`], matte.
    fn default() -> Self {
        let a = super::DEFAULT_AMBIENT;
        Self {
            ambient: [a; 3],
            lights: vec![Light {
                dir: Vector3::new(-0.2, -0.6, -1.0).normalize(),
                color: [1.0 - a; 3],
            }],
            specular: 0.0,
            shininess: 20.0,
        }
    }
}

/// A visible surface point (see [`super::Renderer::surface_point`]).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct SurfacePoint {
    /// Index of the drawn item.
    pub item: usize,
    /// Interpolated vertex colour (linear 0–1).
    pub albedo: [f32; 3],
    /// Unit normal in the camera frame (zero if the mesh has none there).
    pub normal: Vector3<f64>,
    /// Position in the camera frame (mm).
    pub position: Point3<f64>,
}

impl Lighting {
    /// Colour of a surface point of albedo `albedo` (not clamped: the caller's exposure and
    /// tone curve decide).
    pub fn shade(&self, p: &SurfacePoint, albedo: [f32; 3]) -> [f32; 3] {
        self.shade_visible(p, albedo, &[])
    }

    /// [`Lighting::shade`] with light `i`'s diffuse and specular terms scaled by `visible[i]`
    /// (the share of it that reaches the point past the shadow casters, in [0, 1]; lights
    /// beyond the slice reach it fully). The ambient term is never shadowed.
    pub fn shade_visible(&self, p: &SurfacePoint, albedo: [f32; 3], visible: &[f32]) -> [f32; 3] {
        let n = p.normal;
        let view = (-p.position.coords)
            .try_normalize(1e-9)
            .unwrap_or(-Vector3::z());
        // Two-sided: a normal facing away from the camera is flipped (open meshes).
        let n = if n.dot(&view) < 0.0 { -n } else { n };
        let mut out = [0.0f32; 3];
        for c in 0..3 {
            out[c] = self.ambient[c] * albedo[c];
        }
        for (i, l) in self.lights.iter().enumerate() {
            let vis = visible.get(i).copied().unwrap_or(1.0);
            let diffuse = n.dot(&l.dir).max(0.0) as f32;
            if diffuse <= 0.0 || vis <= 0.0 {
                continue;
            }
            let spec = if self.specular > 0.0 {
                let h = (l.dir + view).try_normalize(1e-9).unwrap_or(view);
                self.specular * (n.dot(&h).max(0.0) as f32).powf(self.shininess)
            } else {
                0.0
            };
            for c in 0..3 {
                out[c] += vis * l.color[c] * (diffuse * albedo[c] + spec);
            }
        }
        out
    }
}
