//! Point lamps: a second lighting model, unlike [`super::Lighting`]'s directional lights, for
//! renders that should not share the training renders' image formation (`ipose synth`'s
//! `lighting = "lamps"`).
//!
//! Each lamp is a point with inverse-square falloff, so the light on a table falls off away
//! from the spot under the lamp; the ambient term is a hemisphere (a sky colour on surfaces
//! facing up, a bounced ground colour on surfaces facing down); highlights are Blinn–Phong.
//! Shading is done in linear light: albedos are decoded by the caller and the sum is
//! display-encoded by the caller's camera.
//!
//! Frames: positions (mm) and directions are in the viewing camera's frame.

use nalgebra::{Point3, Vector3};

/// Distance (mm) at which a lamp's `color` is its irradiance on a surface facing it.
pub const LAMP_REFERENCE_MM: f64 = 1000.0;
/// Nearer than this (mm) a lamp's falloff is clamped (no infinite irradiance at the bulb).
pub const LAMP_MIN_DISTANCE_MM: f64 = 50.0;

/// One point lamp.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Lamp {
    /// Position in the camera frame (mm).
    pub position: Point3<f64>,
    /// Linear RGB irradiance at [`LAMP_REFERENCE_MM`] on a surface facing the lamp.
    pub color: [f32; 3],
}

impl Lamp {
    /// Unit direction from `p` towards the lamp and the irradiance it gives a surface facing
    /// it there (linear RGB, before the cosine).
    pub fn at(&self, p: &Point3<f64>) -> (Vector3<f64>, [f32; 3]) {
        let d = self.position - p;
        let dist = d.norm().max(LAMP_MIN_DISTANCE_MM);
        let falloff = ((LAMP_REFERENCE_MM / dist).powi(2)) as f32;
        (d / dist, self.color.map(|c| c * falloff))
    }
}

/// Lamps, a hemisphere ambient and a specular response.
#[derive(Debug, Clone, PartialEq)]
pub struct LampLighting {
    pub lamps: Vec<Lamp>,
    /// Unit world-up direction in the camera frame (the hemisphere's axis).
    pub up: Vector3<f64>,
    /// Ambient irradiance on a surface facing up (linear RGB).
    pub sky: [f32; 3],
    /// Ambient irradiance on a surface facing down (light bounced off the floor).
    pub ground: [f32; 3],
    /// Specular reflectance (0 = matte).
    pub specular: f32,
    /// Blinn–Phong exponent.
    pub shininess: f32,
}

impl LampLighting {
    /// The hemisphere ambient on a surface of unit normal `n`.
    pub fn ambient(&self, n: &Vector3<f64>) -> [f32; 3] {
        let t = (0.5 + 0.5 * n.dot(&self.up)).clamp(0.0, 1.0) as f32;
        std::array::from_fn(|c| t * self.sky[c] + (1.0 - t) * self.ground[c])
    }

    /// Linear colour of a point at `p` with unit normal `n` and linear albedo `albedo`;
    /// `visible[i]` scales lamp `i` (its share past the shadow casters; lamps beyond the
    /// slice reach the point fully). Two-sided: a normal facing away from the camera is
    /// flipped. Not clamped.
    pub fn shade(
        &self,
        p: &Point3<f64>,
        n: &Vector3<f64>,
        albedo: [f32; 3],
        visible: &[f32],
    ) -> [f32; 3] {
        self.shade_with(p, n, albedo, visible, self.specular)
    }

    /// [`LampLighting::shade`] with specular reflectance `specular`.
    fn shade_with(
        &self,
        p: &Point3<f64>,
        n: &Vector3<f64>,
        albedo: [f32; 3],
        visible: &[f32],
        specular: f32,
    ) -> [f32; 3] {
        let view = (-p.coords).try_normalize(1e-9).unwrap_or(-Vector3::z());
        let n = if n.dot(&view) < 0.0 { -n } else { *n };
        let amb = self.ambient(&n);
        let mut out: [f32; 3] = std::array::from_fn(|c| amb[c] * albedo[c]);
        for (i, lamp) in self.lamps.iter().enumerate() {
            let vis = visible.get(i).copied().unwrap_or(1.0);
            let (l, e) = lamp.at(p);
            let cos = n.dot(&l).max(0.0) as f32;
            if cos <= 0.0 || vis <= 0.0 {
                continue;
            }
            let spec = if specular > 0.0 {
                let h = (l + view).try_normalize(1e-9).unwrap_or(view);
                specular * (n.dot(&h).max(0.0) as f32).powf(self.shininess)
            } else {
                0.0
            };
            for c in 0..3 {
                out[c] += vis * e[c] * (cos * albedo[c] + spec);
            }
        }
        out
    }

    /// Total irradiance (ambient and every lamp, unshadowed) on a surface at `p` facing
    /// `n`, averaged over the channels: what an exposure normalises.
    pub fn irradiance(&self, p: &Point3<f64>, n: &Vector3<f64>) -> f32 {
        let matte = self.shade_with(p, n, [1.0; 3], &[], 0.0);
        (matte[0] + matte[1] + matte[2]) / 3.0
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn one_lamp(height: f64) -> LampLighting {
        LampLighting {
            lamps: vec![Lamp {
                position: Point3::new(0.0, 0.0, 1000.0 - height),
                color: [1.0; 3],
            }],
            up: -Vector3::z(),
            sky: [0.2; 3],
            ground: [0.0; 3],
            specular: 0.0,
            shininess: 20.0,
        }
    }

    #[test]
    fn light_falls_off_with_the_square_of_the_distance() {
        // A surface at depth 1000 mm facing the camera (normal −z, lamp towards the camera).
        let p = Point3::new(0.0, 0.0, 1000.0);
        let n = -Vector3::z();
        let near = one_lamp(500.0).shade(&p, &n, [1.0; 3], &[]);
        let far = one_lamp(1000.0).shade(&p, &n, [1.0; 3], &[]);
        // Ambient 0.2 (the surface faces "up" = −z here) plus 4 and 1.
        assert!((near[0] - 4.2).abs() < 1e-4, "{near:?}");
        assert!((far[0] - 1.2).abs() < 1e-4, "{far:?}");
        // A lamp behind the surface gives only the ambient; a shadowed one too.
        let back = one_lamp(-500.0).shade(&p, &n, [1.0; 3], &[]);
        assert!((back[0] - 0.2).abs() < 1e-4, "{back:?}");
        let shadowed = one_lamp(500.0).shade(&p, &n, [1.0; 3], &[0.0]);
        assert!((shadowed[0] - 0.2).abs() < 1e-4, "{shadowed:?}");
    }

    #[test]
    fn hemisphere_and_highlight() {
        let mut l = one_lamp(1000.0);
        l.ground = [0.05; 3];
        let p = Point3::new(0.0, 0.0, 1000.0);
        // Facing down (+z is down here): the ground colour only.
        let a = l.ambient(&Vector3::z());
        assert!((a[1] - 0.05).abs() < 1e-6);
        // A specular term adds to the lit colour but not to the irradiance.
        let matte = l.irradiance(&p, &-Vector3::z());
        l.specular = 0.5;
        let shiny = l.shade(&p, &-Vector3::z(), [0.5; 3], &[]);
        assert!((l.irradiance(&p, &-Vector3::z()) - matte).abs() < 1e-6);
        assert!(shiny[0] > 0.5 * matte + 0.4, "{shiny:?} vs {matte}");
    }
}
