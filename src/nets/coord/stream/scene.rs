//! Synthetic samples: a random tabletop world around the target, rendered straight into a
//! crop-sized view.

use std::f64::consts::{FRAC_PI_2, FRAC_PI_4, PI, TAU};

use nalgebra::{Isometry3, Point3, Translation3, UnitQuaternion, Vector3};
use rand::rngs::StdRng;
use rand::Rng;

use super::{Generator, View, COARSE_SIZE};
use crate::base::camera::Intrinsics;
use crate::base::object::ObjectModel;
use crate::base::pose::{look_at, Pose};
use crate::data::appearance::luma_601;
use crate::nets::common::look::{random_lighting, toned, Material, ShadeTone};
use crate::nets::coord::crops::CropWindow;
use crate::render::{Lighting, RenderItem, RenderOptions, Renderer};

impl Generator {
    /// A random synthetic scene around the target, rendered into a crop-sized view.
    pub(super) fn synthetic_view(
        &self,
        occluded: bool,
        r: &mut Renderer,
        rng: &mut StdRng,
    ) -> Option<View> {
        let cfg = &self.cfg;
        let tm = &self.models[self.target];
        let k = self.k;
        // The target on the table, base at the world origin.
        let world_of = |m: &ObjectModel, yaw: f64, at: (f64, f64)| -> Pose {
            let c = m.info.min() + m.info.size() / 2.0;
            let base = Vector3::new(c.x, c.y, m.info.min_z);
            let rot = UnitQuaternion::from_axis_angle(&Vector3::z_axis(), yaw);
            Isometry3::from_parts(
                Translation3::from(Vector3::new(at.0, at.1, 0.0) - rot * base),
                rot,
            )
        };
        let t_world = world_of(tm, rng.random_range(0.0..TAU), (0.0, 0.0));
        // Camera on the upper hemisphere, looking at the target's centre.
        let el = rng
            .random_range(cfg.elevation_deg[0]..=cfg.elevation_deg[1])
            .to_radians();
        let az = rng.random_range(0.0..TAU);
        let d = rng.random_range(cfg.distance_mm[0]..=cfg.distance_mm[1]);
        let centre = t_world * Point3::from(tm.info.min() + tm.info.size() / 2.0);
        let eye = centre + Vector3::new(el.cos() * az.cos(), el.cos() * az.sin(), el.sin()) * d;
        let w2c0 = look_at(&eye, &centre, &Vector3::z());
        // In-plane roll, then turn the camera so the target lands at a random pixel.
        let roll = rng.random_range(-1.0..=1.0) * cfg.roll_deg.to_radians();
        let b = cfg
            .border_px
            .min(k.width as f64 / 2.0 - 1.0)
            .min(k.height as f64 / 2.0 - 1.0);
        let (u, v) = (
            rng.random_range(b..=k.width as f64 - b),
            rng.random_range(b..=k.height as f64 - b),
        );
        let ray = k.ray(u, v).normalize();
        let turn = UnitQuaternion::rotation_between(&Vector3::z(), &ray)
            .unwrap_or_else(UnitQuaternion::identity);
        let w2c = Isometry3::from_parts(
            Translation3::identity(),
            turn * UnitQuaternion::from_axis_angle(&Vector3::z_axis(), roll),
        ) * w2c0;
        let target_pose = w2c * t_world;
        let tbox = projected_box(tm, &target_pose, &k)?;
        // Other objects on the table: behind the target, and occluders in the front cone.
        let to_cam = Vector3::new(eye.x, eye.y, 0.0).try_normalize(1e-9)?;
        let phi_cam = to_cam.y.atan2(to_cam.x);
        let others: Vec<usize> = (0..self.models.len())
            .filter(|&i| self.models[i].id != tm.id)
            .collect();
        let mut placed: Vec<(usize, (f64, f64), Pose)> = Vec::new();
        let ra = self.radii[self.target];
        let place = |front: bool, rng: &mut StdRng, placed: &mut Vec<(usize, (f64, f64), Pose)>| {
            if others.is_empty() {
                return;
            }
            for _ in 0..12 {
                let mi = others[rng.random_range(0..others.len())];
                let rb = self.radii[mi];
                let (phi, dist) = if front {
                    (
                        phi_cam + rng.random_range(-FRAC_PI_4..=FRAC_PI_4),
                        rng.random_range(1.05..=2.2) * (ra + rb),
                    )
                } else {
                    (
                        phi_cam + PI + rng.random_range(-FRAC_PI_2..=FRAC_PI_2),
                        rng.random_range(1.05..=3.5) * (ra + rb),
                    )
                };
                let at = (dist * phi.cos(), dist * phi.sin());
                let clear = placed.iter().all(|(pm, p, _)| {
                    ((p.0 - at.0).powi(2) + (p.1 - at.1).powi(2)).sqrt() > self.radii[*pm] + rb
                });
                if !clear {
                    continue;
                }
                let pose = w2c * world_of(&self.models[mi], rng.random_range(0.0..TAU), at);
                if front {
                    // An occluder beside the target hides nothing: require box overlap.
                    let Some(ob) = projected_box(&self.models[mi], &pose, &k) else {
                        continue;
                    };
                    let ox = (ob.2.min(tbox.2) - ob.0.max(tbox.0)).max(0.0);
                    let oy = (ob.3.min(tbox.3) - ob.1.max(tbox.1)).max(0.0);
                    if ox * oy < 0.15 * (tbox.2 - tbox.0) * (tbox.3 - tbox.1) {
                        continue;
                    }
                }
                placed.push((mi, at, pose));
                return;
            }
        };
        for _ in 0..rng.random_range(cfg.behind[0]..=cfg.behind[1]) {
            place(false, rng, &mut placed);
        }
        let n_behind = placed.len();
        if occluded {
            for _ in 0..rng.random_range(cfg.occluders[0]..=cfg.occluders[1]) {
                place(true, rng, &mut placed);
            }
        }
        // Coarse pass over the target's projected box: its visible box and fraction.
        let side0 = (tbox.2 - tbox.0).max(tbox.3 - tbox.1) * 1.1;
        let coarse = CropWindow::from_box(tbox.0, tbox.1, tbox.2 - tbox.0, tbox.3 - tbox.1, 0.1);
        let kc = crop_intrinsics(&k, &coarse, COARSE_SIZE);
        let scoring = |i: usize, p: &Pose, label: u16| RenderItem {
            mesh: &self.models[i].scoring_mesh,
            pose: *p,
            label,
        };
        let alone = {
            r.render(
                &[scoring(self.target, &target_pose, 1)],
                &kc,
                &RenderOptions::default(),
            );
            count_label(r, COARSE_SIZE, 1)
        };
        if alone < 4 || side0 < 4.0 {
            return None;
        }
        let vis_box = loop {
            let mut items = vec![scoring(self.target, &target_pose, 1)];
            items.extend(placed.iter().map(|(mi, _, p)| scoring(*mi, p, 2)));
            r.render(&items, &kc, &RenderOptions::default());
            let vis = count_label(r, COARSE_SIZE, 1);
            let frac = vis as f64 / alone as f64;
            if placed.len() > n_behind && (frac < cfg.min_visib || vis < 4) {
                placed.pop();
                continue;
            }
            if vis < 4 {
                return None;
            }
            break label_box(r, COARSE_SIZE, 1, &coarse);
        };
        // The window a mask-based crop would take, jittered.
        // Render at crop resolution, or at image resolution when the crop is smaller.
        let (win, n) = self.crop_window(vis_box, rng);
        let kv = crop_intrinsics(&k, &win, n);
        let mut items: Vec<RenderItem> = vec![RenderItem {
            mesh: &self.target_mesh,
            pose: target_pose,
            label: 1,
        }];
        items.extend(placed.iter().map(|(mi, _, p)| scoring(*mi, p, 2)));
        let cull =
            self.target_cullable && placed.iter().all(|(mi, _, _)| self.models[*mi].cullable);
        r.render(
            &items,
            &kv,
            &RenderOptions {
                cull_back_faces: cull,
                ..Default::default()
            },
        );
        // Lighting and materials of this sample.
        let lighting = self.random_lighting(&w2c, rng);
        let materials: Vec<Material> = (0..items.len())
            .map(|_| Material::random(cfg.albedo_jitter, cfg.albedo_gamma, rng))
            .collect();
        let bg = self
            .backgrounds
            .sample_patch(n, win.side * rng.random_range(0.6..=1.6), rng);
        let tone = ShadeTone::random(cfg.shade_gamma, rng);
        let mut view = View::blank(n, win.side / n as f64, true, Some((target_pose, kv)));
        view.rgb = bg;
        view.others = vec![false; n * n];
        // The table plane (world z = 0) behind everything, for depth.
        let c2w = w2c.inverse();
        let cam_w = c2w.translation.vector;
        let rot_w = c2w.rotation;
        for y in 0..n as u32 {
            for x in 0..n as u32 {
                let i = y as usize * n + x as usize;
                match r.surface_point(&items, &kv, x, y) {
                    Some(sp) => {
                        let alb = materials[sp.item].albedo(sp.albedo);
                        view.rgb[i] = toned(lighting.shade(&sp, alb), tone.as_ref());
                        view.lum[i] = luma_601(alb);
                        view.depth[i] = sp.position.z as f32;
                        if sp.item != 0 {
                            view.others[i] = true;
                        } else if let Some(p) = r.xyz(&items, x, y) {
                            view.visib[i] = true;
                            view.coords[i] = [p.x as f32, p.y as f32, p.z as f32];
                        }
                    }
                    None => {
                        let dir = rot_w * kv.ray(x as f64, y as f64);
                        if dir.z < -1e-9 {
                            let s = -cam_w.z / dir.z;
                            view.depth[i] = (s as f32).min(5000.0);
                        }
                    }
                }
            }
        }
        Some(view)
    }

    fn random_lighting(&self, w2c: &Pose, rng: &mut StdRng) -> Lighting {
        random_lighting(&self.cfg.light_ranges(), w2c, rng)
    }
}

/// Intrinsics of a square crop window rendered at `n × n`: crop pixel (i, j) is the ray of
/// image position [`CropWindow::to_image`]`(i, j, n)`.
pub fn crop_intrinsics(k: &Intrinsics, win: &CropWindow, n: usize) -> Intrinsics {
    let s = win.side / n as f64;
    Intrinsics {
        fx: k.fx / s,
        fy: k.fy / s,
        cx: (k.cx - win.x0 + 0.5) / s - 0.5,
        cy: (k.cy - win.y0 + 0.5) / s - 0.5,
        width: n as u32,
        height: n as u32,
    }
}

fn count_label(r: &Renderer, n: usize, label: u16) -> usize {
    let mut c = 0;
    for y in 0..n as u32 {
        for x in 0..n as u32 {
            c += (r.label(x, y) == label) as usize;
        }
    }
    c
}

/// Box `(x, y, w, h)` in image pixels of the pixels labelled `label` in an `n × n` render of
/// window `win`.
fn label_box(r: &Renderer, n: usize, label: u16, win: &CropWindow) -> (f64, f64, f64, f64) {
    let (mut x0, mut y0, mut x1, mut y1) = (usize::MAX, usize::MAX, 0, 0);
    for y in 0..n {
        for x in 0..n {
            if r.label(x as u32, y as u32) == label {
                x0 = x0.min(x);
                y0 = y0.min(y);
                x1 = x1.max(x);
                y1 = y1.max(y);
            }
        }
    }
    let s = win.side / n as f64;
    (
        win.x0 + x0 as f64 * s,
        win.y0 + y0 as f64 * s,
        (x1 + 1 - x0) as f64 * s,
        (y1 + 1 - y0) as f64 * s,
    )
}

/// Image rectangle `(x0, y0, x1, y1)` of a model's projected 3D box; `None` if behind the
/// camera or entirely off the image.
fn projected_box(m: &ObjectModel, pose: &Pose, k: &Intrinsics) -> Option<(f64, f64, f64, f64)> {
    let r = crate::data::augment::projected_box(m, pose, k)?;
    let inside = r.2 > 0.0 && r.3 > 0.0 && r.0 < k.width as f64 && r.1 < k.height as f64;
    inside.then_some(r)
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::SeedableRng;

    #[test]
    fn material_gamma_raises_the_albedo_to_its_power_and_a_single_value_draws_nothing() {
        let mut a = StdRng::seed_from_u64(3);
        let mut b = StdRng::seed_from_u64(3);
        // No jitter, a fixed power of 2.2 (sRGB decoding): 0.5 → 0.5^2.2, hue kept.
        let m = Material::random(0.0, [2.2, 2.2], &mut a);
        let v = m.albedo([0.5, 0.25, 1.0]);
        for (got, x) in v.iter().zip([0.5f32, 0.25, 1.0]) {
            assert!((got - x.powf(2.2)).abs() < 1e-6, "{got} vs {}", x.powf(2.2));
        }
        // A single-valued range draws no number: only the 3 gains and the saturation.
        for _ in 0..4 {
            let _ = b.random_range(-1.0..=1.0f32);
        }
        assert_eq!(a.random::<u64>(), b.random::<u64>());
        // A range draws log-uniformly inside it.
        let mut r = StdRng::seed_from_u64(9);
        for _ in 0..200 {
            let m = Material::random(0.0, [0.5, 2.0], &mut r);
            assert!((0.5..=2.0).contains(&m.gamma));
        }
    }
}
