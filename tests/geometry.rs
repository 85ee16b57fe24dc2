//! Geometric solvers: Kabsch, P3P/PnP, ICP, and iPose's RGB and RGB-D poses recovered from
//! rendered observations of a built-in object and of the real LM-O ape.

use ipose::data::builtin::builtin_models;
use ipose::data::{Mesh, ObjectModel};
use ipose::eval::pose_error::{add, proj};
use ipose::geometry::camera::Intrinsics;
use ipose::geometry::icp::{icp_point_to_plane, IcpParams, IcpTarget};
use ipose::geometry::kabsch::{kabsch, KabschError};
use ipose::geometry::pnp::{bearing, p3p, solve_pnp, solve_quartic, LmParams, PnpError};
use ipose::geometry::pose::{random_pose, rotation_error_deg, translation_error};
use ipose::geometry::rgb_pose::{estimate_rgb_pose, RgbPoseError, RgbPoseParams};
use ipose::geometry::rgbd_pose::{
    estimate_rgbd_pose, RgbdModel, RgbdObservation, RgbdPoseError, RgbdPoseParams,
};
use ipose::render::{observe, RenderItem, Renderer};
use nalgebra::{Point2, Point3, Vector3};
use rand::rngs::StdRng;
use rand::{Rng, SeedableRng};

fn gauss(rng: &mut StdRng) -> f64 {
    // Box–Muller.
    let (u1, u2): (f64, f64) = (rng.random::<f64>().max(1e-12), rng.random());
    (-2.0 * u1.ln()).sqrt() * (std::f64::consts::TAU * u2).cos()
}

fn ape() -> Option<ObjectModel> {
    let p = ipose::util::shared_or_skip("lmo/models/obj_000001.ply")?;
    let info = ipose::data::model_info::load_models_info(
        &p.parent()
            .unwrap()
            .parent()
            .unwrap()
            .join("models_info.json"),
    )
    .unwrap();
    Some(ObjectModel::new(
        1,
        "ape",
        Mesh::load(&p).unwrap(),
        info.get(&1).cloned(),
    ))
}

#[test]
fn quartic_roots_are_exact() {
    // (x−1)(x+2)(x−3)(x+0.5) = x⁴ − 1.5x³ − 6x² + 3.5x + 3
    let (r, n) = solve_quartic(1.0, -1.5, -6.0, 3.5, 3.0);
    let mut r = r[..n].to_vec();
    r.sort_by(|a, b| a.partial_cmp(b).unwrap());
    assert_eq!(n, 4);
    for (a, b) in r.iter().zip([-2.0, -0.5, 1.0, 3.0]) {
        assert!((a - b).abs() < 1e-9, "{r:?}");
    }
}

#[test]
fn kabsch_recovers_a_random_transform_and_rejects_degenerate_input() {
    let mut rng = StdRng::seed_from_u64(1);
    let gt = random_pose(&mut rng, (300.0, 900.0), 0.2);
    let src: Vec<Point3<f64>> = (0..50)
        .map(|_| {
            Point3::new(
                rng.random_range(-50.0..50.0),
                rng.random_range(-50.0..50.0),
                rng.random_range(-50.0..50.0),
            )
        })
        .collect();
    let dst: Vec<Point3<f64>> = src.iter().map(|p| gt * p).collect();
    let r = kabsch(&src, &dst).unwrap();
    assert!(rotation_error_deg(&r.pose, &gt) < 1e-6 && translation_error(&r.pose, &gt) < 1e-6);
    assert!(r.rmse < 1e-6);
    // Reflection-safe: a mirrored target still gives a proper rotation.
    let mirrored: Vec<Point3<f64>> = dst.iter().map(|p| Point3::new(-p.x, p.y, p.z)).collect();
    let m = kabsch(&src, &mirrored).unwrap();
    assert!((m.pose.rotation.to_rotation_matrix().matrix().determinant() - 1.0).abs() < 1e-9);
    let line: Vec<Point3<f64>> = (0..5)
        .map(|i| Point3::new(i as f64, 2.0 * i as f64, 0.0))
        .collect();
    assert_eq!(kabsch(&line, &line).unwrap_err(), KabschError::Degenerate);
    let same = vec![Point3::new(1.0, 2.0, 3.0); 4];
    assert_eq!(kabsch(&same, &same).unwrap_err(), KabschError::Degenerate);
    assert_eq!(
        kabsch(&src[..2], &dst[..2]).unwrap_err(),
        KabschError::TooFewPoints(2)
    );
    let mut nan = src.clone();
    nan[3].x = f64::NAN;
    assert_eq!(kabsch(&nan, &dst).unwrap_err(), KabschError::NonFinite);
}

#[test]
fn p3p_contains_the_true_pose() {
    let k = Intrinsics::linemod();
    let mut rng = StdRng::seed_from_u64(2);
    let mut found = 0;
    for _ in 0..200 {
        let gt = random_pose(&mut rng, (500.0, 1000.0), 0.1);
        let obj: [Point3<f64>; 3] = std::array::from_fn(|_| {
            Point3::new(
                rng.random_range(-50.0..50.0),
                rng.random_range(-50.0..50.0),
                rng.random_range(-50.0..50.0),
            )
        });
        let b: [Vector3<f64>; 3] =
            std::array::from_fn(|i| bearing(&k, &k.project(&(gt * obj[i])).unwrap()));
        let sols = p3p(&obj, &b);
        if sols
            .iter()
            .any(|p| rotation_error_deg(&p, &gt) < 1e-3 && translation_error(&p, &gt) < 1e-2)
        {
            found += 1;
        }
    }
    assert!(
        found >= 198,
        "true pose among P3P solutions in {found}/200 cases"
    );
}

#[test]
fn pnp_dlt_lm_recovers_pose_and_rejects_degenerate_input() {
    let k = Intrinsics::linemod();
    let mut rng = StdRng::seed_from_u64(3);
    let gt = random_pose(&mut rng, (600.0, 900.0), 0.1);
    let obj: Vec<Point3<f64>> = (0..100)
        .map(|_| {
            Point3::new(
                rng.random_range(-50.0..50.0),
                rng.random_range(-50.0..50.0),
                rng.random_range(-50.0..50.0),
            )
        })
        .collect();
    let img: Vec<Point2<f64>> = obj.iter().map(|p| k.project(&(gt * p)).unwrap()).collect();
    let r = solve_pnp(&k, &obj, &img, &LmParams::default()).unwrap();
    assert!(
        rotation_error_deg(&r.pose, &gt) < 1e-4,
        "{}",
        rotation_error_deg(&r.pose, &gt)
    );
    assert!(translation_error(&r.pose, &gt) < 1e-3);
    // With 4 points (P3P + disambiguation).
    let r4 = solve_pnp(&k, &obj[..4], &img[..4], &LmParams::default()).unwrap();
    assert!(rotation_error_deg(&r4.pose, &gt) < 1e-3);
    assert_eq!(
        solve_pnp(&k, &obj[..3], &img[..3], &LmParams::default()).unwrap_err(),
        PnpError::TooFewPoints { need: 4, got: 3 }
    );
    let line: Vec<Point3<f64>> = (0..8)
        .map(|i| Point3::new(i as f64 * 10.0, 0.0, 0.0))
        .collect();
    let limg: Vec<Point2<f64>> = line.iter().map(|p| k.project(&(gt * p)).unwrap()).collect();
    assert!(solve_pnp(&k, &line, &limg, &LmParams::default()).is_err());
    let mut nan = img.clone();
    nan[0].x = f64::NAN;
    assert_eq!(
        solve_pnp(&k, &obj, &nan, &LmParams::default()).unwrap_err(),
        PnpError::NonFinite
    );
}

/// 2D–3D correspondences from a rendered view: `outlier_ratio` of the coordinates replaced by
/// random points in the object's box, `noise_px` Gaussian noise on the pixels.
fn rgb_problem(
    model: &ObjectModel,
    seed: u64,
    outlier_ratio: f64,
    noise_px: f64,
) -> (ipose::Pose, Vec<Point3<f64>>, Vec<Point2<f64>>) {
    let k = Intrinsics::linemod();
    let mut rng = StdRng::seed_from_u64(seed);
    let gt = random_pose(&mut rng, (600.0, 1000.0), 0.08);
    let obs = observe(
        &[RenderItem {
            mesh: &model.mesh,
            pose: gt,
            label: 1,
        }],
        1,
        &k,
    );
    let (mn, sz) = (model.info.min(), model.info.size());
    let mut obj = Vec::new();
    let mut img = Vec::new();
    for (&(x, y), c) in obs.pixels.iter().zip(&obs.coords) {
        let c = if rng.random::<f64>() < outlier_ratio {
            Point3::from(
                mn + Vector3::new(
                    rng.random::<f64>() * sz.x,
                    rng.random::<f64>() * sz.y,
                    rng.random::<f64>() * sz.z,
                ),
            )
        } else {
            *c
        };
        obj.push(c);
        img.push(Point2::new(
            x as f64 + noise_px * gauss(&mut rng),
            y as f64 + noise_px * gauss(&mut rng),
        ));
    }
    (gt, obj, img)
}

fn check_rgb(model: &ObjectModel, seeds: std::ops::Range<u64>) {
    let k = Intrinsics::linemod();
    for seed in seeds {
        let (gt, obj, img) = rgb_problem(model, seed, 0.0, 0.0);
        let r = estimate_rgb_pose(
            &k,
            &obj,
            &img,
            &RgbPoseParams {
                seed,
                ..Default::default()
            },
        )
        .unwrap();
        let e = proj(&r.pose, &gt, &model.mesh.vertices, &k);
        assert!(
            e < 1.0,
            "{} seed {seed}: clean 2D projection error {e} px",
            model.name
        );
        let (gt, obj, img) = rgb_problem(model, seed + 100, 0.5, 1.0);
        let r = estimate_rgb_pose(
            &k,
            &obj,
            &img,
            &RgbPoseParams {
                seed,
                ..Default::default()
            },
        )
        .unwrap();
        let e = proj(&r.pose, &gt, &model.mesh.vertices, &k);
        assert!(
            e < 2.0,
            "{} seed {seed}: 50% outliers + 1 px noise, 2D projection error {e} px",
            model.name
        );
        let inl = r.inliers.len() as f64 / obj.len() as f64;
        assert!(inl > 0.4 && inl < 0.65, "inlier share {inl}");
    }
}

#[test]
fn rgb_pose_on_builtin_objects() {
    let ms = builtin_models();
    check_rgb(&ms[0], 0..3);
    check_rgb(&ms[2], 3..5);
}

#[test]
fn rgb_pose_on_lmo_ape() {
    let Some(m) = ape() else { return };
    check_rgb(&m, 20..24);
}

#[test]
fn rgb_pose_degenerate_inputs_are_errors() {
    let k = Intrinsics::linemod();
    let p = RgbPoseParams::default();
    let obj = vec![Point3::new(0.0, 0.0, 0.0); 3];
    let img = vec![Point2::new(1.0, 1.0); 3];
    assert_eq!(
        estimate_rgb_pose(&k, &obj, &img, &p).unwrap_err(),
        RgbPoseError::TooFewCorrespondences(3)
    );
    assert_eq!(
        estimate_rgb_pose(&k, &[], &[], &p).unwrap_err(),
        RgbPoseError::TooFewCorrespondences(0)
    );
    let obj = vec![Point3::new(f64::NAN, 0.0, 0.0); 50];
    let img = vec![Point2::new(1.0, 1.0); 50];
    assert_eq!(
        estimate_rgb_pose(&k, &obj, &img, &p).unwrap_err(),
        RgbPoseError::TooFewCorrespondences(0)
    );
    // Coincident points: no hypothesis.
    let obj = vec![Point3::new(1.0, 2.0, 3.0); 50];
    let p2 = RgbPoseParams {
        max_tries: 500,
        ..p
    };
    assert!(matches!(
        estimate_rgb_pose(&k, &obj, &img, &p2).unwrap_err(),
        RgbPoseError::NoHypothesis(..)
    ));
    // Collinear points: no hypothesis.
    let obj: Vec<_> = (0..50).map(|i| Point3::new(i as f64, 0.0, 0.0)).collect();
    let img: Vec<_> = (0..50)
        .map(|i| Point2::new(300.0 + i as f64, 200.0))
        .collect();
    assert!(estimate_rgb_pose(&k, &obj, &img, &p2).is_err());
}

fn check_rgbd(model: &ObjectModel, seeds: std::ops::Range<u64>, outlier_ratio: f64) {
    let k = Intrinsics::linemod();
    let rmodel = RgbdModel::new(model);
    let mut renderer = Renderer::new();
    for seed in seeds {
        let mut rng = StdRng::seed_from_u64(seed);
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
        let d = model.diameter();
        for c in obs.coords.iter_mut() {
            if rng.random::<f64>() < outlier_ratio {
                *c += Vector3::new(gauss(&mut rng), gauss(&mut rng), gauss(&mut rng)) * (0.3 * d);
            } else {
                *c += Vector3::new(gauss(&mut rng), gauss(&mut rng), gauss(&mut rng)) * 1.0;
            }
        }
        for v in obs.depth.iter_mut().filter(|v| **v > 0.0) {
            *v += 0.5 * gauss(&mut rng) as f32;
        }
        let o = RgbdObservation {
            k: &k,
            depth: &obs.depth,
            pixels: &obs.pixels,
            coords: &obs.coords,
        };
        let r = estimate_rgbd_pose(
            &o,
            &rmodel,
            &RgbdPoseParams {
                seed,
                ..Default::default()
            },
            &mut renderer,
        )
        .unwrap();
        let e = add(&r.pose, &gt, &model.mesh.vertices);
        assert!(
            e < 0.01 * d,
            "{} seed {seed}: ADD {e:.3} mm (diameter {d:.1})",
            model.name
        );
    }
}

#[test]
fn rgbd_pose_on_builtin_objects() {
    let ms = builtin_models();
    check_rgbd(&ms[0], 0..2, 0.3);
    check_rgbd(&ms[3], 2..4, 0.3);
}

#[test]
fn rgbd_pose_on_lmo_ape() {
    let Some(m) = ape() else { return };
    check_rgbd(&m, 10..13, 0.3);
}

#[test]
fn rgbd_pose_degenerate_inputs_are_errors() {
    let k = Intrinsics::linemod();
    let model = &builtin_models()[0];
    let rm = RgbdModel::new(model);
    let mut r = Renderer::new();
    let p = RgbdPoseParams::default();
    let depth = vec![0.0f32; (k.width * k.height) as usize];
    let pixels: Vec<(u32, u32)> = (0..40).map(|i| (100 + i, 100)).collect();
    let coords = vec![Point3::new(0.0, 0.0, 0.0); 40];
    // All-zero depth.
    let o = RgbdObservation {
        k: &k,
        depth: &depth,
        pixels: &pixels,
        coords: &coords,
    };
    assert_eq!(
        estimate_rgbd_pose(&o, &rm, &p, &mut r).unwrap_err(),
        RgbdPoseError::NoDepth
    );
    // A 2-pixel mask.
    let o = RgbdObservation {
        k: &k,
        depth: &depth,
        pixels: &pixels[..2],
        coords: &coords[..2],
    };
    assert_eq!(
        estimate_rgbd_pose(&o, &rm, &p, &mut r).unwrap_err(),
        RgbdPoseError::MaskTooSmall(2)
    );
    // Empty mask.
    let o = RgbdObservation {
        k: &k,
        depth: &depth,
        pixels: &[],
        coords: &[],
    };
    assert_eq!(
        estimate_rgbd_pose(&o, &rm, &p, &mut r).unwrap_err(),
        RgbdPoseError::MaskTooSmall(0)
    );
    // NaN coordinates from a network.
    let depth1 = vec![700.0f32; (k.width * k.height) as usize];
    let nan = vec![Point3::new(f64::NAN, 0.0, 0.0); 40];
    let o = RgbdObservation {
        k: &k,
        depth: &depth1,
        pixels: &pixels,
        coords: &nan,
    };
    assert_eq!(
        estimate_rgbd_pose(&o, &rm, &p, &mut r).unwrap_err(),
        RgbdPoseError::TooFewValid(0)
    );
    // Coincident coordinates: Kabsch is degenerate everywhere, no hypothesis.
    let o = RgbdObservation {
        k: &k,
        depth: &depth1,
        pixels: &pixels,
        coords: &coords,
    };
    let p2 = RgbdPoseParams {
        max_tries: 300,
        ..p
    };
    assert!(matches!(
        estimate_rgbd_pose(&o, &rm, &p2, &mut r).unwrap_err(),
        RgbdPoseError::NoHypothesis(_)
    ));
    // Size mismatch.
    let o = RgbdObservation {
        k: &k,
        depth: &depth1[..10],
        pixels: &pixels,
        coords: &coords,
    };
    assert!(matches!(
        estimate_rgbd_pose(&o, &rm, &p, &mut r).unwrap_err(),
        RgbdPoseError::Shape(_)
    ));
}

#[test]
fn icp_converges_from_15_degrees() {
    let k = Intrinsics::linemod();
    let Some(model) = ape().or_else(|| Some(builtin_models()[0].clone())) else {
        return;
    };
    let mut rng = StdRng::seed_from_u64(9);
    let gt = random_pose(&mut rng, (600.0, 800.0), 0.05);
    let obs = observe(
        &[RenderItem {
            mesh: &model.mesh,
            pose: gt,
            label: 1,
        }],
        1,
        &k,
    );
    let cloud: Vec<Point3<f64>> = obs
        .pixels
        .iter()
        .map(|&(x, y)| {
            k.backproject(
                x as f64,
                y as f64,
                obs.depth[(y * k.width + x) as usize] as f64,
            )
        })
        .collect();
    let target = IcpTarget::new(model.mesh.vertices.clone(), model.mesh.normals.clone()).unwrap();
    let axis = Vector3::new(
        rng.random::<f64>(),
        rng.random::<f64>(),
        rng.random::<f64>(),
    )
    .normalize();
    let w = axis * 15f64.to_radians();
    let t = Vector3::new(1.0, -1.0, 1.0).normalize() * 15.0;
    // Rotate about the object's own origin, then shift.
    let start = nalgebra::Isometry3::from_parts(
        (gt.translation.vector + t).into(),
        nalgebra::UnitQuaternion::from_scaled_axis(w) * gt.rotation,
    );
    let params = IcpParams {
        max_correspondence_dist: 0.3 * model.diameter(),
        ..Default::default()
    };
    let r = icp_point_to_plane(&cloud, &target, &start.inverse(), &params).unwrap();
    let est = r.pose.inverse();
    assert!(
        rotation_error_deg(&est, &gt) < 1.0,
        "{}",
        rotation_error_deg(&est, &gt)
    );
    assert!(
        translation_error(&est, &gt) < 2.0,
        "{}",
        translation_error(&est, &gt)
    );
    assert!(r.inlier_fraction > 0.95);
}
