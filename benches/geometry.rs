//! Geometry and rendering benchmarks at LINEMOD intrinsics (640×480), single thread.
//! Run with `cargo bench --bench geometry`.

mod common;

use common::{gauss, median, report, time_ms};
use ipose::data::builtin::builtin_model_detailed;
use ipose::geometry::camera::Intrinsics;
use ipose::geometry::icp::{icp_point_to_plane, IcpParams, IcpTarget};
use ipose::geometry::pose::{random_pose, random_rotation, rotation_error_deg, translation_error};
use ipose::geometry::rgb_pose::{estimate_rgb_pose, RgbPoseParams};
use ipose::geometry::rgbd_pose::{estimate_rgbd_pose, RgbdModel, RgbdObservation, RgbdPoseParams};
use ipose::render::{observe, RenderItem, RenderOptions, Renderer};
use nalgebra::{Isometry3, Point2, Point3, UnitQuaternion, Vector3};
use rand::rngs::StdRng;
use rand::{Rng, SeedableRng};

fn bench_rgb_pose() {
    // 2000 correspondences, 50% outliers (right pixel, random 3D point in the object's box),
    // 1 px noise, a 100 mm object at 0.6–1.0 m.
    let k = Intrinsics::linemod();
    let mut rng = StdRng::seed_from_u64(1);
    let mut times = Vec::new();
    let (mut rerr, mut terr) = (Vec::new(), Vec::new());
    for p in 0..40 {
        let gt = random_pose(&mut rng, (600.0, 1000.0), 0.08);
        let mut obj = Vec::new();
        let mut img = Vec::new();
        while obj.len() < 2000 {
            let x = Point3::new(
                rng.random_range(-50.0..50.0),
                rng.random_range(-50.0..50.0),
                rng.random_range(-50.0..50.0),
            );
            let u = k.project(&(gt * x)).unwrap();
            let o = if obj.len() % 2 == 0 {
                x
            } else {
                Point3::new(
                    rng.random_range(-50.0..50.0),
                    rng.random_range(-50.0..50.0),
                    rng.random_range(-50.0..50.0),
                )
            };
            obj.push(o);
            img.push(Point2::new(u.x + gauss(&mut rng), u.y + gauss(&mut rng)));
        }
        let params = RgbPoseParams {
            seed: p,
            ..Default::default()
        };
        let mut res = None;
        let t = time_ms(1, 5, || {
            res = Some(estimate_rgb_pose(&k, &obj, &img, &params).unwrap())
        });
        times.push(median(&t));
        let r = res.unwrap();
        rerr.push(rotation_error_deg(&r.pose, &gt));
        terr.push(translation_error(&r.pose, &gt));
    }
    times.sort_by(|a, b| a.partial_cmp(b).unwrap());
    report(
        "rgb pose (2000 corr, 50% outliers, 1px)",
        &times,
        &format!("err median {:.3}° / {:.3} mm", median(&rerr), median(&terr)),
        "≤ 1.5 ms, ≤ 0.3°, ≤ 1 mm; OpenCV ~8 ms",
    );
}

fn bench_icp() {
    // 3000 observed points ↔ 5000-point model, 15° / 15 mm off.
    let k = Intrinsics::linemod();
    let model = builtin_model_detailed("pebble", 70, 72).unwrap();
    let target = IcpTarget::new(model.mesh.vertices.clone(), model.mesh.normals.clone()).unwrap();
    let mut rng = StdRng::seed_from_u64(2);
    let mut times = Vec::new();
    let (mut rerr, mut terr) = (Vec::new(), Vec::new());
    for _ in 0..20 {
        let gt = random_pose(&mut rng, (350.0, 450.0), 0.05);
        let obs = observe(
            &[RenderItem {
                mesh: &model.mesh,
                pose: gt,
                label: 1,
            }],
            1,
            &k,
        );
        let stride = obs.pixels.len().div_ceil(3000).max(1);
        let cloud: Vec<Point3<f64>> = obs
            .pixels
            .iter()
            .step_by(stride)
            .map(|&(x, y)| {
                k.backproject(
                    x as f64,
                    y as f64,
                    obs.depth[(y * k.width + x) as usize] as f64,
                )
            })
            .take(3000)
            .collect();
        let axis = Vector3::new(gauss(&mut rng), gauss(&mut rng), gauss(&mut rng)).normalize();
        let dir = Vector3::new(gauss(&mut rng), gauss(&mut rng), gauss(&mut rng)).normalize();
        let start = Isometry3::from_parts(
            (gt.translation.vector + dir * 15.0).into(),
            UnitQuaternion::from_scaled_axis(axis * 15f64.to_radians()) * gt.rotation,
        );
        let params = IcpParams {
            max_correspondence_dist: 0.3 * model.diameter(),
            ..Default::default()
        };
        let mut res = None;
        let t = time_ms(1, 5, || {
            res = Some(icp_point_to_plane(&cloud, &target, &start.inverse(), &params).unwrap())
        });
        times.push(median(&t));
        let est = res.unwrap().pose.inverse();
        rerr.push(rotation_error_deg(&est, &gt));
        terr.push(translation_error(&est, &gt));
    }
    times.sort_by(|a, b| a.partial_cmp(b).unwrap());
    report(
        &format!(
            "icp point-to-plane (3000 obs, {} model pts)",
            model.mesh.vertices.len()
        ),
        &times,
        &format!("err median {:.3}° / {:.3} mm", median(&rerr), median(&terr)),
        "≤ 2 ms; Open3D ~14 ms",
    );
}

fn bench_render() {
    let k = Intrinsics::linemod();
    let model = builtin_model_detailed("bottle", 70, 72).unwrap();
    let mut rng = StdRng::seed_from_u64(3);
    let pose = Isometry3::from_parts(
        Vector3::new(0.0, 0.0, 700.0).into(),
        random_rotation(&mut rng),
    );
    let items = [RenderItem {
        mesh: &model.mesh,
        pose,
        label: 1,
    }];
    let mut r = Renderer::new();
    let mut xyz = vec![[0f32; 3]; (k.width * k.height) as usize];
    // The pipeline culls back faces of closed, outward-oriented meshes (ObjectModel::cullable).
    assert!(model.cullable);
    let opts = RenderOptions {
        cull_back_faces: model.cullable,
        ..Default::default()
    };
    let times = time_ms(20, 200, || {
        r.render(&items, &k, &opts);
        // Resolve object coordinates for every drawn pixel (depth + XYZ).
        if let Some((x0, y0, x1, y1)) = r.touched() {
            for y in y0..y1 {
                for x in x0..x1 {
                    if let Some(p) = r.xyz(&items, x, y) {
                        xyz[(y * k.width + x) as usize] = [p.x as f32, p.y as f32, p.z as f32];
                    }
                }
            }
        }
    });
    let px = (0..k.height)
        .flat_map(|y| (0..k.width).map(move |x| (x, y)))
        .filter(|&(x, y)| r.depth(x, y) > 0.0)
        .count();
    report(
        &format!(
            "render depth+xyz, {} tris, full frame, culled",
            model.mesh.faces.len()
        ),
        &times,
        &format!("{px} object pixels"),
        "≤ 0.5 ms; pyrender ~6.7 ms",
    );
    let times = time_ms(20, 200, || r.render(&items, &k, &RenderOptions::default()));
    report("render depth only, no culling", &times, "", "-");
}

fn bench_rgbd_pose() {
    let k = Intrinsics::linemod();
    let model = builtin_model_detailed("block", 50, 64).unwrap();
    let rm = RgbdModel::new(&model);
    let mut renderer = Renderer::new();
    let mut rng = StdRng::seed_from_u64(4);
    let mut times = Vec::new();
    let mut adds = Vec::new();
    for s in 0..10 {
        let gt = random_pose(&mut rng, (600.0, 1000.0), 0.08);
        let mut obs = observe(
            &[RenderItem {
                mesh: &model.mesh,
                pose: gt,
                label: 1,
            }],
            1,
            &k,
        );
        for c in obs.coords.iter_mut() {
            if rng.random::<f64>() < 0.3 {
                *c += Vector3::new(gauss(&mut rng), gauss(&mut rng), gauss(&mut rng)) * 40.0;
            } else {
                *c += Vector3::new(gauss(&mut rng), gauss(&mut rng), gauss(&mut rng));
            }
        }
        let o = RgbdObservation {
            k: &k,
            depth: &obs.depth,
            pixels: &obs.pixels,
            coords: &obs.coords,
        };
        let p = RgbdPoseParams {
            seed: s,
            ..Default::default()
        };
        let mut res = None;
        let t = time_ms(1, 3, || {
            res = Some(estimate_rgbd_pose(&o, &rm, &p, &mut renderer).unwrap())
        });
        times.push(median(&t));
        adds.push(ipose::eval::pose_error::add(
            &res.unwrap().pose,
            &gt,
            &model.mesh.vertices,
        ));
    }
    times.sort_by(|a, b| a.partial_cmp(b).unwrap());
    report(
        "rgbd pose (210 hyps scored, 20 ICP, refine)",
        &times,
        &format!(
            "ADD median {:.3} mm (d = {:.0} mm)",
            median(&adds),
            model.diameter()
        ),
        "≤ 50 ms",
    );
}

fn bench_colour_turn() {
    // Stage 3's turn of a symmetric pose by colour: the bundled LM-O glue (one half-turn
    // symmetry) at 0.8–1.2 m, its image rendered with the default shading; each pose handed
    // in turned, so the step renders both variants and turns back.
    use ipose::pipeline::symmetry::turn_by_colour;
    use ipose::render::Shading;
    let models = ipose::data::lmo::models().unwrap();
    let glue = models.iter().find(|m| m.name == "glue").unwrap();
    let turn = glue.info.symmetry_transforms().unwrap()[1];
    let k = Intrinsics::linemod();
    let mut rng = StdRng::seed_from_u64(5);
    let mut r = Renderer::new();
    let (mut times, mut right, mut pixels) = (Vec::new(), 0, Vec::new());
    for _ in 0..20 {
        let gt = random_pose(&mut rng, (800.0, 1200.0), 0.05);
        let items = r.render_model(glue, &gt, &k);
        let mut rgb = image::RgbImage::from_pixel(k.width, k.height, image::Rgb([100; 3]));
        let mut px = Vec::new();
        for y in 0..k.height {
            for x in 0..k.width {
                if let Some(c) = r.color(&items, x, y, &Shading::default()) {
                    rgb.put_pixel(x, y, image::Rgb(c.map(|v| (v * 255.0) as u8)));
                    px.push((x, y));
                }
            }
        }
        let frame = ipose::data::bop::Frame {
            k,
            rgb,
            depth: None,
        };
        let mut out = None;
        let t = time_ms(1, 5, || {
            out = Some(turn_by_colour(&mut r, glue, &(gt * turn), &frame, &px, 0.0))
        });
        times.push(median(&t));
        let (p, _) = out.unwrap();
        right += (rotation_error_deg(&p, &gt) < 1.0) as usize;
        pixels.push(px.len() as f64);
    }
    times.sort_by(|a, b| a.partial_cmp(b).unwrap());
    report(
        "colour turn (LM-O glue, 2 variants)",
        &times,
        &format!(
            "turned back {right}/20, median {:.0} mask px",
            median(&pixels)
        ),
        "≤ 5 ms per symmetric instance",
    );
}

fn main() {
    let filter = std::env::args().skip(1).find(|a| !a.starts_with('-'));
    let run = |name: &str| filter.as_deref().map(|f| name.contains(f)).unwrap_or(true);
    println!("ipose geometry benches (1 thread, LINEMOD camera)");
    if run("rgb_pose") {
        bench_rgb_pose();
    }
    if run("icp") {
        bench_icp();
    }
    if run("render") {
        bench_render();
    }
    if run("rgbd_pose") {
        bench_rgbd_pose();
    }
    if run("colour_turn") {
        bench_colour_turn();
    }
}
