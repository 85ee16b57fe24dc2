//! Metrics on hand-computed cases, the BOP19 CSV round trip, detection AP, and the geometric
//! upper bound of the pipeline with ground-truth sources on a synthetic occluded test set.

use ipose::base::modality::Modality;
use ipose::data::bop::BopDataset;
use ipose::data::builtin::builtin_models;
use ipose::data::synth::{generate, Backgrounds, SynthConfig};
use ipose::eval::bop_results::{parse_csv, to_csv, BopResult};
use ipose::eval::metrics::{average_precision, box_iou, Detection};
use ipose::eval::pose_error::{add, adi, mspd, mssd, proj};
use ipose::eval::runner::{evaluate_variant, summarize, EvalOptions};
use ipose::geometry::camera::Intrinsics;
use ipose::pipeline::{CoordSource, Pipeline, SegSource, Stages, Variant};
use ipose::Pose;
use nalgebra::{Isometry3, Point3, Translation3, UnitQuaternion, Vector3};

fn at(x: f64, y: f64, z: f64) -> Pose {
    Isometry3::from_parts(Translation3::new(x, y, z), UnitQuaternion::identity())
}

#[test]
fn pose_errors_on_hand_computed_cases() {
    let pts = [Point3::new(10.0, 0.0, 0.0), Point3::new(-10.0, 0.0, 0.0)];
    let gt = at(0.0, 0.0, 1000.0);
    // A 3 mm shift: ADD = 3 mm, MSSD = 3 mm.
    let est = at(3.0, 0.0, 1000.0);
    assert!((add(&est, &gt, &pts) - 3.0).abs() < 1e-12);
    assert!((mssd(&est, &gt, &pts, &[]) - 3.0).abs() < 1e-12);
    // 2D projection: 3 mm at 1 m with f = 500 → 1.5 px for both points.
    let k = Intrinsics {
        fx: 500.0,
        fy: 500.0,
        cx: 320.0,
        cy: 240.0,
        width: 640,
        height: 480,
    };
    assert!((proj(&est, &gt, &pts, &k) - 1.5).abs() < 1e-9);
    assert!((mspd(&est, &gt, &pts, &[], &k) - 1.5).abs() < 1e-9);
    // A 180° rotation about z of a symmetric pair: ADD = 20 mm, ADD-S = 0.
    let rot = Isometry3::from_parts(
        Translation3::new(0.0, 0.0, 1000.0),
        UnitQuaternion::from_axis_angle(&Vector3::z_axis(), std::f64::consts::PI),
    );
    assert!((add(&rot, &gt, &pts) - 20.0).abs() < 1e-9);
    assert!(adi(&rot, &gt, &pts) < 1e-9);
    // MSSD/MSPD take the minimum over symmetries: with the 180° symmetry declared, 0.
    let sym = Isometry3::from_parts(
        Translation3::identity(),
        UnitQuaternion::from_axis_angle(&Vector3::z_axis(), std::f64::consts::PI),
    );
    assert!((mssd(&rot, &gt, &pts, &[]) - 20.0).abs() < 1e-9);
    assert!(mssd(&rot, &gt, &pts, &[Pose::identity(), sym]) < 1e-9);
    assert!(mspd(&rot, &gt, &pts, &[Pose::identity(), sym], &k) < 1e-9);
    // ADD-S on an asymmetric set is still ≤ ADD.
    let pts3 = [
        Point3::new(10.0, 0.0, 0.0),
        Point3::new(0.0, 5.0, 0.0),
        Point3::new(0.0, 0.0, 7.0),
    ];
    assert!(adi(&est, &gt, &pts3) <= add(&est, &gt, &pts3) + 1e-12);
}

#[test]
fn lmo_eggbox_symmetry_makes_the_flipped_pose_correct() {
    let Some(dir) = ipose::util::shared_or_skip("lmo/models") else {
        return;
    };
    let models = ipose::data::model_info::load_models_dir(&dir).unwrap();
    let egg = models.iter().find(|m| m.name == "eggbox").unwrap();
    let syms = egg.info.symmetry_transforms().unwrap();
    assert_eq!(syms.len(), 2);
    let gt = at(0.0, 0.0, 800.0);
    let flipped = gt * syms[1];
    let pts = &egg.mesh.vertices;
    assert!(
        add(&flipped, &gt, pts) > 0.3 * egg.diameter(),
        "flip moves points"
    );
    assert!(mssd(&flipped, &gt, pts, &syms) < 1e-6);
    let s = adi(&flipped, &gt, pts);
    assert!(
        s < 0.01 * egg.diameter(),
        "ADD-S of the symmetric flip is {s:.2} mm"
    );
}

#[test]
fn bop19_csv_round_trips_and_rejects_bad_lines() {
    let r = vec![
        BopResult {
            scene_id: 2,
            im_id: 15,
            obj_id: 5,
            score: 0.75,
            pose: at(1.5, -2.25, 800.125),
            time: 0.0123,
        },
        BopResult {
            scene_id: 2,
            im_id: 16,
            obj_id: 1,
            score: 1.0,
            pose: Isometry3::from_parts(
                Translation3::new(0.0, 1.0, 2.0),
                UnitQuaternion::from_euler_angles(0.3, -0.2, 1.1),
            ),
            time: -1.0,
        },
    ];
    let text = to_csv(&r);
    assert!(text.starts_with("scene_id,im_id,obj_id,score,R,t,time\n"));
    let back = parse_csv(&text).unwrap();
    assert_eq!(back.len(), 2);
    for (a, b) in r.iter().zip(&back) {
        assert_eq!(
            (a.scene_id, a.im_id, a.obj_id),
            (b.scene_id, b.im_id, b.obj_id)
        );
        assert!((a.score - b.score).abs() < 1e-6 && (a.time - b.time).abs() < 1e-6);
        assert!(ipose::geometry::pose::rotation_error_deg(&a.pose, &b.pose) < 1e-5);
        assert!(ipose::geometry::pose::translation_error(&a.pose, &b.pose) < 1e-5);
    }
    // Second line of data: fields separated by spaces inside R and t, commas between fields.
    let line = text.lines().nth(1).unwrap();
    assert_eq!(line.split(',').nth(4).unwrap().split(' ').count(), 9);
    let bad = text.replace("0.750000", "x");
    assert!(parse_csv(&bad).unwrap_err().to_string().contains("line 2"));
    assert!(parse_csv("scene_id,im_id\n").is_err());
}

#[test]
fn average_precision_on_hand_made_detections() {
    let gts = vec![
        vec![[0.0, 0.0, 10.0, 10.0]],
        vec![[20.0, 20.0, 10.0, 10.0], [50.0, 50.0, 10.0, 10.0]],
    ];
    assert!(
        (box_iou(&[0.0, 0.0, 10.0, 10.0], &[5.0, 0.0, 10.0, 10.0]) - 50.0 / 150.0).abs() < 1e-12
    );
    // All three found, best scores first: AP = 1.
    let perfect = vec![
        Detection {
            image: 0,
            score: 0.9,
            bbox: [0.0, 0.0, 10.0, 10.0],
        },
        Detection {
            image: 1,
            score: 0.8,
            bbox: [21.0, 20.0, 10.0, 10.0],
        },
        Detection {
            image: 1,
            score: 0.7,
            bbox: [50.0, 51.0, 10.0, 10.0],
        },
    ];
    assert!((average_precision(&perfect, &gts, 0.5) - 1.0).abs() < 1e-12);
    // A false positive ranked first, and one GT missed: precision at recall 1/3 and 2/3 is
    // 1/2 and 2/3 → AP = (1/3)(2/3) + (1/3)(2/3) = 4/9 after the envelope.
    let mixed = vec![
        Detection {
            image: 0,
            score: 0.95,
            bbox: [100.0, 100.0, 10.0, 10.0],
        },
        Detection {
            image: 0,
            score: 0.9,
            bbox: [0.0, 0.0, 10.0, 10.0],
        },
        Detection {
            image: 1,
            score: 0.8,
            bbox: [20.0, 20.0, 10.0, 10.0],
        },
    ];
    assert!((average_precision(&mixed, &gts, 0.5) - 4.0 / 9.0).abs() < 1e-12);
    // A duplicate of a matched GT is a false positive.
    let dup = vec![
        Detection {
            image: 0,
            score: 0.9,
            bbox: [0.0, 0.0, 10.0, 10.0],
        },
        Detection {
            image: 0,
            score: 0.8,
            bbox: [0.0, 0.0, 10.0, 10.0],
        },
    ];
    assert!((average_precision(&dup, &gts, 0.5) - 1.0 / 3.0).abs() < 1e-12);
}

#[test]
fn ground_truth_sources_reach_the_geometric_upper_bound() {
    let root = std::env::temp_dir().join(format!("ipose-eval-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&root);
    let cfg = SynthConfig {
        scenes: 2,
        images_per_scene: 5,
        objects_per_scene: [4, 4],
        seed: 21,
        ..Default::default()
    };
    generate(
        &root,
        "test",
        &builtin_models(),
        &Backgrounds::load(None).unwrap(),
        &cfg,
        &|_, _| {},
    )
    .unwrap();
    let ds = BopDataset::open(&root, "test").unwrap();
    let models = ds.models().unwrap();
    let mut pipe = Pipeline::new(&models, &root.join("no-checkpoints"));
    let occluded = ds
        .scenes
        .iter()
        .flat_map(|s| s.gt_info.as_ref().unwrap().values().flatten())
        .filter(|i| i.visib_fract < 0.9)
        .count();
    assert!(occluded > 0, "the test set must contain occluded instances");
    for modality in [Modality::Rgbd, Modality::Rgb] {
        let v = Variant {
            seg: SegSource::Gt,
            coords: CoordSource::Gt,
            modality,
            stages: Stages::Refine,
        };
        let recs = evaluate_variant(
            &ds,
            &mut pipe,
            &v,
            &EvalOptions::default(),
            &mut |_, _| {},
            &mut |_, _| {},
        )
        .unwrap();
        assert!(recs.len() >= 30);
        let s = summarize(&v, &recs, &models);
        for r in recs
            .iter()
            .filter(|r| !r.correct.map(|c| c.add && c.proj5).unwrap_or(false))
        {
            eprintln!(
                "{modality:?} miss: obj {} visib {:.2} errors {:?} failure {:?}",
                r.obj_id, r.visib_fract, r.errors, r.failure
            );
        }
        match modality {
            Modality::Rgbd => assert!(s.average.add >= 0.99, "RGB-D ADD {:.3}", s.average.add),
            Modality::Rgb => assert!(
                s.average.proj5 >= 0.99,
                "RGB 2D proj@5px {:.3}",
                s.average.proj5
            ),
        }
    }
    // The coordinate network source fails cleanly without a checkpoint.
    let v = Variant {
        seg: SegSource::Gt,
        coords: CoordSource::Net,
        modality: Modality::Rgb,
        stages: Stages::Refine,
    };
    let recs = evaluate_variant(
        &ds,
        &mut pipe,
        &v,
        &EvalOptions {
            max_images: Some(1),
            ..Default::default()
        },
        &mut |_, _| {},
        &mut |_, _| {},
    )
    .unwrap();
    assert!(recs
        .iter()
        .all(|r| r.est.is_none() && r.failure.as_deref().unwrap_or("").contains("ipose train")));
}
