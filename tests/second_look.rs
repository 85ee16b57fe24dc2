//! The second look (`ipose::nets::cls`): a crop classifier trained on the coordinate
//! networks' stream learns to tell the objects apart, and the relabelling turns a detection
//! the detector named wrongly into the object its pixels show; bad inputs are errors that say
//! what is wrong.

use std::path::PathBuf;

use image::{Rgb, RgbImage};
use nalgebra::{Point3, Vector3};

use ipose::base::camera::Intrinsics;
use ipose::base::object::ObjectModel;
use ipose::base::pose::look_at;
use ipose::data::builtin::builtin_models;
use ipose::data::synth::Backgrounds;
use ipose::nets::cls::predict::detector_score;
use ipose::nets::cls::train::{run, ClsTrainer};
use ipose::nets::cls::{relabel, ClsConfig, ClsPredictor};
use ipose::nets::common::budget::Budget;
use ipose::nets::seg::decode::Instance;
use ipose::render::{render, RenderItem, RenderOptions, Shading};

fn scratch(name: &str) -> PathBuf {
    let d = std::env::temp_dir().join(format!("ipose-cls-{}-{name}", std::process::id()));
    let _ = std::fs::remove_dir_all(&d);
    std::fs::create_dir_all(&d).unwrap();
    d
}

/// A small classifier that trains in seconds.
fn tiny() -> ClsConfig {
    let mut c = ClsConfig::default();
    c.net.input_size = 32;
    c.net.channels = vec![16, 32, 64];
    c.net.hidden = 64;
    c.train.batch_size = 16;
    c.train.warmup_steps = 20;
    c.train.val_size = 96;
    c.train.val_every = 1000;
    c.stream.workers = 1;
    c
}

/// Three of the built-in objects that differ in shape and colour.
fn objects() -> Vec<ObjectModel> {
    builtin_models()
        .into_iter()
        .filter(|m| ["block", "bottle", "horn"].contains(&m.name.as_str()))
        .collect()
}

/// A 640×480 frame of `m` alone, seen from 40° above at 450 mm, over grey: the image and the
/// object's visible mask.
fn frame_of(m: &ObjectModel, azimuth_deg: f64) -> (RgbImage, Vec<bool>) {
    let k = Intrinsics::linemod();
    let (el, az) = (40f64.to_radians(), azimuth_deg.to_radians());
    let eye = Point3::new(
        450.0 * el.cos() * az.cos(),
        450.0 * el.cos() * az.sin(),
        450.0 * el.sin(),
    );
    let pose = look_at(&eye, &Point3::origin(), &Vector3::z());
    let items = [RenderItem {
        mesh: &m.mesh,
        pose,
        label: 1,
    }];
    let out = render(&items, &k, &RenderOptions::default(), &Shading::default());
    let mut img = RgbImage::from_pixel(k.width, k.height, Rgb([110, 110, 110]));
    let mut mask = vec![false; (k.width * k.height) as usize];
    for (i, (&l, c)) in out.label.iter().zip(&out.color).enumerate() {
        if l == 1 {
            mask[i] = true;
            let (x, y) = (i as u32 % k.width, i as u32 / k.width);
            img.put_pixel(
                x,
                y,
                Rgb(c.map(|v| (v.clamp(0.0, 1.0) * 255.0).round() as u8)),
            );
        }
    }
    (img, mask)
}

fn detection(class: usize, score: f32, mask: Vec<bool>, width: usize) -> Instance {
    let bbox = ipose::base::detection::mask_box(&mask, width).unwrap_or([0.0; 4]);
    Instance::from_mask(class, score, bbox, mask)
}

#[test]
fn the_second_look_learns_the_objects_and_turns_a_wrong_label_into_the_right_one() {
    let models = objects();
    assert_eq!(models.len(), 3);
    let ids: Vec<u32> = models.iter().map(|m| m.id).collect();
    let cfg = tiny();
    let bg = || Backgrounds::load(None).unwrap();
    let mut tr = ClsTrainer::new(&cfg, &models, Intrinsics::linemod(), bg(), 7).unwrap();
    let dir = scratch("train");
    let rep = run(&mut tr, Budget::Steps(300), &dir, &mut |_| {}).unwrap();
    eprintln!(
        "300 steps: loss {:.3} -> {:.3}, held-out accuracy {:.1}% per class {:?} ({:.1} s)",
        rep.first_loss,
        rep.last_loss,
        rep.val_accuracy * 100.0,
        rep.val_class_accuracy,
        rep.seconds
    );
    // Four classes (three objects and background): chance is about a third.
    assert!(rep.last_loss < 0.6 * rep.first_loss, "{rep:?}");
    assert!(rep.val_accuracy > 0.65, "{rep:?}");

    // The same seed gives the same run.
    let mut again = ClsTrainer::new(&cfg, &models, Intrinsics::linemod(), bg(), 7).unwrap();
    let mut tr2 = ClsTrainer::new(&cfg, &models, Intrinsics::linemod(), bg(), 7).unwrap();
    let (a, b) = (again.step(10).unwrap(), tr2.step(10).unwrap());
    assert_eq!(
        a, b,
        "the first step's loss differs between two runs of one seed"
    );

    // Each object, detected as the next one: the second look's best detection names it.
    let pred = ClsPredictor::load(&dir).unwrap();
    assert_eq!(pred.meta.obj_ids, ids);
    let mut right = 0;
    for (c, m) in models.iter().enumerate() {
        for az in [30.0, 150.0] {
            let (img, mask) = frame_of(m, az);
            assert!(mask.iter().filter(|&&b| b).count() > 500);
            let wrong = (c + 1) % models.len();
            let det = detection(wrong, 0.8, mask, 640);
            let out = relabel(&pred, &img, vec![(ids[wrong], det)], &ids).unwrap();
            assert!(
                !out.is_empty() && out.len() <= 2,
                "{} detections",
                out.len()
            );
            let p = pred
                .probabilities(
                    &img,
                    &[ipose::base::mask::Mask {
                        width: 640,
                        height: 480,
                        data: out[0].1.mask.clone(),
                    }],
                )
                .unwrap()[0]
                .clone()
                .unwrap();
            let j = ids.iter().position(|&i| i == out[0].0).unwrap();
            // Score s^(1-a) p^a with a = 1/2.
            let want = (0.8 * p[j]).sqrt();
            assert!(
                (out[0].1.score - want).abs() < 1e-5,
                "{} vs {want}",
                out[0].1.score
            );
            eprintln!("{} at {az}°: best {} ({:.2})", m.name, out[0].0, p[j]);
            right += (out[0].0 == m.id) as usize;
        }
    }
    // Six views of three objects: a tiny network of 300 steps gets most of them.
    assert!(right >= 4, "{right} of 6 views relabelled right");
    let _ = std::fs::remove_dir_all(&dir);
}

#[test]
fn the_second_look_names_what_is_wrong() {
    let dir = scratch("missing");
    let e = ClsPredictor::load(&dir)
        .err()
        .expect("an empty folder has no second look");
    let msg = format!("{e:#}");
    assert!(
        msg.contains("ipose train-cls") && msg.contains("clsnet_rgb"),
        "{msg}"
    );

    let mut c = ClsConfig::default();
    c.infer.weight = 2.0;
    assert!(c.validate().unwrap_err().contains("infer.weight"));
    let mut c = ClsConfig::default();
    c.net.input_size = 60;
    assert!(c.validate().unwrap_err().contains("net.input_size"));
    let mut c = ClsConfig::default();
    c.train.background_share = 1.0;
    assert!(c.validate().unwrap_err().contains("background_share"));
    let one = vec![objects().remove(0)];
    let e = ClsTrainer::new(
        &ClsConfig::default(),
        &one,
        Intrinsics::linemod(),
        Backgrounds::load(None).unwrap(),
        0,
    )
    .err()
    .expect("one object has nothing to tell apart");
    assert!(format!("{e:#}").contains("at least 2 models"));

    // A trained network: a 2-pixel mask is kept as it is, a mask of another size is refused.
    let models = objects();
    let ids: Vec<u32> = models.iter().map(|m| m.id).collect();
    let mut tr = ClsTrainer::new(
        &tiny(),
        &models,
        Intrinsics::linemod(),
        Backgrounds::load(None).unwrap(),
        1,
    )
    .unwrap();
    let dir = scratch("bad");
    run(&mut tr, Budget::Steps(2), &dir, &mut |_| {}).unwrap();
    let pred = ClsPredictor::load(&dir).unwrap();
    let img = RgbImage::from_pixel(640, 480, Rgb([90, 90, 90]));
    let mut mask = vec![false; 640 * 480];
    mask[1000] = true;
    mask[1001] = true;
    let out = relabel(
        &pred,
        &img,
        vec![(ids[1], detection(1, 0.4, mask, 640))],
        &ids,
    )
    .unwrap();
    assert_eq!(out.len(), 1);
    assert_eq!((out[0].0, out[0].1.class, out[0].1.score), (ids[1], 1, 0.4));
    let e = relabel(
        &pred,
        &img,
        vec![(ids[0], detection(0, 0.4, vec![true; 100], 10))],
        &ids,
    )
    .unwrap_err();
    assert!(format!("{e:#}").contains("image's size"), "{e:#}");
    let _ = std::fs::remove_dir_all(&dir);
}

#[test]
fn the_detectors_evidence_for_each_class_is_its_heatmap_scaled_as_its_score() {
    // A detection of class 0 whose heatmap said 0.8 for it and 0.4 for class 2, its score
    // scaled to 0.6 since (by the mask's agreement, say).
    let mut d = Instance::from_mask(0, 0.6, [0.0, 0.0, 2.0, 2.0], vec![true; 4]);
    assert_eq!(
        detector_score(&d, 2),
        0.6,
        "no heatmap kept: the score for every class"
    );
    d.class_scores = vec![0.8, 0.1, 0.4];
    assert_eq!(detector_score(&d, 0), 0.6);
    assert!((detector_score(&d, 2) - 0.3).abs() < 1e-6);
    assert!((detector_score(&d, 1) - 0.075).abs() < 1e-6);
    assert_eq!(detector_score(&d, 5), 0.6, "a class the heatmap lacks");
}
