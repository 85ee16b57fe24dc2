//! The rasterizer against an independent ray–triangle reference.

use ipose::data::builtin::builtin_models;
use ipose::data::{Mesh, ObjectModel};
use ipose::geometry::camera::Intrinsics;
use ipose::geometry::pose::random_pose;
use ipose::render::{RenderItem, RenderOptions, Renderer, Window};
use nalgebra::{Point3, Vector3};
use rand::rngs::StdRng;
use rand::{Rng, SeedableRng};

/// Nearest ray hit (Möller–Trumbore) through pixel centre (u, v): (z, model point).
fn ray_hit(
    mesh: &Mesh,
    pose: &ipose::Pose,
    k: &Intrinsics,
    u: f64,
    v: f64,
) -> Option<(f64, Point3<f64>)> {
    let dir = k.ray(u, v);
    let mut best: Option<(f64, Point3<f64>)> = None;
    for f in &mesh.faces {
        let [a, b, c] = f.map(|i| pose * mesh.vertices[i as usize]);
        let (e1, e2) = (b - a, c - a);
        let p = dir.cross(&e2);
        let det = e1.dot(&p);
        if det.abs() < 1e-12 {
            continue;
        }
        let inv = 1.0 / det;
        let s = -a.coords;
        let bu = s.dot(&p) * inv;
        if !(0.0..=1.0).contains(&bu) {
            continue;
        }
        let q = s.cross(&e1);
        let bv = dir.dot(&q) * inv;
        if bv < 0.0 || bu + bv > 1.0 {
            continue;
        }
        let t = e2.dot(&q) * inv;
        if t > 0.0 && best.map(|b| t < b.0).unwrap_or(true) {
            let [ma, mb, mc] = f.map(|i| mesh.vertices[i as usize].coords);
            let m = ma * (1.0 - bu - bv) + mb * bu + mc * bv;
            best = Some((t, Point3::from(m)));
        }
    }
    best
}

fn check_against_rays(model: &ObjectModel, seed: u64) {
    let k = Intrinsics::linemod();
    let mut rng = StdRng::seed_from_u64(seed);
    let pose = random_pose(&mut rng, (450.0, 800.0), 0.05);
    let items = [RenderItem {
        mesh: &model.mesh,
        pose,
        label: 1,
    }];
    let mut r = Renderer::new();
    r.render(&items, &k, &RenderOptions::default());
    let (x0, y0, x1, y1) = r.touched().expect("object visible");
    let (mut hits, mut misses) = (0, 0);
    let (mut max_dz, mut max_dxyz) = (0.0f64, 0.0f64);
    for _ in 0..300 {
        // Sample inside the object's box (plus a margin) so hits and misses both occur.
        let x = rng.random_range(x0.saturating_sub(5)..(x1 + 5).min(k.width));
        let y = rng.random_range(y0.saturating_sub(5)..(y1 + 5).min(k.height));
        let reference = ray_hit(&model.mesh, &pose, &k, x as f64, y as f64);
        let d = r.depth(x, y);
        match reference {
            Some((z, m)) => {
                assert!(
                    d > 0.0,
                    "{}: pixel ({x},{y}) hit by the ray but not rendered",
                    model.name
                );
                max_dz = max_dz.max((d as f64 - z).abs());
                let p = r.xyz(&items, x, y).unwrap();
                max_dxyz = max_dxyz.max((p - m).norm());
                hits += 1;
            }
            None => {
                assert_eq!(
                    d, 0.0,
                    "{}: pixel ({x},{y}) rendered but missed by the ray",
                    model.name
                );
                misses += 1;
            }
        }
    }
    assert!(
        hits > 50 && misses > 5,
        "{}: {hits} hits, {misses} misses",
        model.name
    );
    assert!(max_dz < 0.01, "{}: depth error {max_dz} mm", model.name);
    assert!(
        max_dxyz < 0.01,
        "{}: object-coordinate error {max_dxyz} mm",
        model.name
    );
}

#[test]
fn renderer_matches_ray_casting_on_builtin_objects() {
    for (i, m) in builtin_models().iter().enumerate() {
        check_against_rays(m, 10 + i as u64);
    }
}

#[test]
fn renderer_matches_ray_casting_on_lmo_ape() {
    let Some(p) = ipose::util::shared_or_skip("lmo/models/obj_000001.ply") else {
        return;
    };
    let mesh = Mesh::load(&p).unwrap();
    let model = ObjectModel::new(1, "ape", mesh, None);
    check_against_rays(&model, 3);
}

#[test]
fn window_and_culling_give_the_same_pixels() {
    let k = Intrinsics::linemod();
    let model = &builtin_models()[1];
    let mut rng = StdRng::seed_from_u64(5);
    let pose = random_pose(&mut rng, (500.0, 700.0), 0.05);
    let items = [RenderItem {
        mesh: &model.mesh,
        pose,
        label: 7,
    }];
    let mut full = Renderer::new();
    full.render(&items, &k, &RenderOptions::default());
    let (x0, y0, x1, y1) = full.touched().unwrap();
    let win = Window::clipped(
        x0 as i64 + 10,
        y0 as i64 + 5,
        x1 as i64 - 10,
        y1 as i64 - 5,
        &k,
    )
    .unwrap();
    let mut part = Renderer::new();
    // Render something else first so that the dirty-region clearing is exercised.
    part.render(
        &[RenderItem {
            mesh: &builtin_models()[0].mesh,
            pose,
            label: 1,
        }],
        &k,
        &RenderOptions::default(),
    );
    part.render(
        &items,
        &k,
        &RenderOptions {
            window: Some(win),
            cull_back_faces: true,
            ..Default::default()
        },
    );
    let mut n = 0;
    for y in 0..k.height {
        for x in 0..k.width {
            if win.contains(x, y) {
                assert_eq!(full.depth(x, y), part.depth(x, y), "({x},{y})");
                assert_eq!(full.label(x, y), part.label(x, y));
                n += (full.label(x, y) == 7) as usize;
            } else {
                assert_eq!(part.depth(x, y), 0.0);
            }
        }
    }
    assert!(n > 100);
}

#[test]
fn occlusion_between_items_follows_depth() {
    let k = Intrinsics::linemod();
    let ms = builtin_models();
    let near = nalgebra::Isometry3::translation(0.0, 0.0, 500.0);
    let far = nalgebra::Isometry3::translation(10.0, 0.0, 800.0);
    let items = [
        RenderItem {
            mesh: &ms[3].mesh,
            pose: far,
            label: 2,
        },
        RenderItem {
            mesh: &ms[0].mesh,
            pose: near,
            label: 1,
        },
    ];
    let mut r = Renderer::new();
    r.render(&items, &k, &RenderOptions::default());
    let (cx, cy) = (k.cx.round() as u32, k.cy.round() as u32);
    assert_eq!(r.label(cx, cy), 1);
    assert!((r.depth(cx, cy) - 500.0).abs() < 40.0);
    // Far object still visible to the side.
    let side = (0..k.width).filter(|&x| r.label(x, cy) == 2).count();
    assert!(side > 10);
    let light = ipose::render::Shading {
        light_dir: Vector3::new(0.0, 0.0, -1.0),
        ..Default::default()
    };
    let c = r.color(&items, cx, cy, &light).unwrap();
    assert!(c.iter().any(|&v| v > 0.05));
}

/// A shadow map of an object lit from above (camera −y): a point under it is in shadow, a
/// point beside it and every surface point facing the light are lit (no self-shadowing
/// acne), and a filter softens the shadow's edge into shares between 0 and 1 where hard
/// shadows have none.
#[test]
fn shadow_maps_shadow_what_lies_behind_an_object_and_nothing_else() {
    use ipose::render::ShadowMap;
    let model = builtin_models()
        .into_iter()
        .find(|m| m.name == "block")
        .unwrap();
    let k = Intrinsics::linemod();
    let pose = ipose::Pose::translation(0.0, 0.0, 800.0);
    let items = [RenderItem {
        mesh: &model.mesh,
        pose,
        label: 1,
    }];
    let light = Vector3::new(0.0, -1.0, 0.0);
    let centre = Point3::new(0.0, 0.0, 800.0);
    let radius = model.mesh.diameter();
    let hard = ShadowMap::new(&items, &light, &centre, radius, 256, 0).unwrap();
    let soft = ShadowMap::new(&items, &light, &centre, radius, 256, 3).unwrap();
    // Under the object along the light's rays, and well beside it.
    assert_eq!(hard.visibility(&Point3::new(0.0, 150.0, 800.0)), 0.0);
    assert_eq!(hard.visibility(&Point3::new(0.0, 150.0, 1000.0)), 1.0);
    assert_eq!(hard.visibility(&Point3::new(radius, 150.0, 800.0)), 1.0);
    // Above it (between the object and the light) nothing casts a shadow.
    assert_eq!(hard.visibility(&Point3::new(0.0, -150.0, 800.0)), 1.0);
    // The object's own lit side, seen from the camera.
    let mut r = Renderer::new();
    r.render(&items, &k, &RenderOptions::default());
    let (mut facing, mut lit) = (0, 0);
    for y in 0..k.height {
        for x in 0..k.width {
            if let Some(sp) = r.surface_point(&items, &k, x, y) {
                if sp.normal.dot(&light) > 0.5 {
                    facing += 1;
                    lit += (hard.visibility(&sp.position) == 1.0) as usize;
                }
            }
        }
    }
    eprintln!("surface pixels facing the light: {facing}, lit {lit}");
    assert!(facing > 200, "{facing}");
    assert!(lit as f64 >= 0.98 * facing as f64, "{lit} of {facing}");
    // Across the shadow's edge on a plane under the object.
    let (mut hard_mid, mut soft_mid) = (0, 0);
    for i in 0..400 {
        let p = Point3::new(-radius + i as f64 * radius / 200.0, 150.0, 800.0);
        let (h, s) = (hard.visibility(&p), soft.visibility(&p));
        hard_mid += (h > 0.0 && h < 1.0) as usize;
        soft_mid += (s > 0.0 && s < 1.0) as usize;
        assert!((0.0..=1.0).contains(&s));
    }
    assert_eq!(hard_mid, 0);
    assert!(soft_mid >= 4, "{soft_mid}");
}
