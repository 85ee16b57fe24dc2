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

/// A tiny BOP dataset of the built-in objects and a detector's detections of it: for each
/// image, each instance's visible mask (on an object: never a negative), a square half on an
/// object and half off it (not background either), and squares in the four corners that lie
/// off every object (the hard negatives), scored 0.2 + 0.1 per corner.
fn mined_dataset(name: &str) -> (PathBuf, PathBuf, usize) {
    use ipose::base::mask::Mask;
    use ipose::data::bop::BopDataset;
    use ipose::data::detections::{write_detections, DetectionRecord};
    use ipose::data::synth::{generate, SynthConfig};
    let root = scratch(name);
    let cfg = SynthConfig {
        scenes: 1,
        images_per_scene: 3,
        objects_per_scene: [2, 2],
        seed: 5,
        ..Default::default()
    };
    let models = builtin_models();
    generate(
        &root,
        "train",
        &models,
        &Backgrounds::load(None).unwrap(),
        &cfg,
        &|_, _| {},
    )
    .unwrap();
    let ds = BopDataset::open(&root, "train").unwrap();
    let s = &ds.scenes[0];
    let mut recs = Vec::new();
    let (mut off, mut halves) = (0, 0);
    for (&im, gts) in &s.gt {
        let objects: Vec<Mask> = (0..gts.len())
            .map(|g| s.load_mask(im, g, true).unwrap())
            .collect();
        let (w, h) = (objects[0].width, objects[0].height);
        for (g, m) in objects.iter().enumerate() {
            if m.count() == 0 {
                continue;
            }
            recs.push(DetectionRecord::new(
                s.scene_id,
                im,
                gts[g].obj_id,
                0.9,
                m,
                -1.0,
            ));
            // Half on the object: a square straddling its box's right edge.
            let [x, y, bw, bh] = m.bbox();
            let side = bw.min(bh).max(8);
            let mut half = Mask::new(w, h);
            half.fill_rect(
                x + bw - side / 2,
                y + bh / 2 - side / 2,
                x + bw + side / 2,
                y + bh / 2 + side / 2,
            );
            if ipose::nets::cls::mined::on_object_share(&half, &objects) > 0.3 {
                halves += 1;
                recs.push(DetectionRecord::new(
                    s.scene_id,
                    im,
                    gts[g].obj_id,
                    0.95,
                    &half,
                    -1.0,
                ));
            }
        }
        for (c, (x, y)) in [
            (4, 4),
            (w as i64 - 44, 4),
            (4, h as i64 - 44),
            (w as i64 - 44, h as i64 - 44),
        ]
        .into_iter()
        .enumerate()
        {
            let mut sq = Mask::new(w, h);
            sq.fill_rect(x, y, x + 40, y + 40);
            if ipose::nets::cls::mined::on_object_share(&sq, &objects) == 0.0 {
                off += 1;
            }
            recs.push(DetectionRecord::new(
                s.scene_id,
                im,
                gts[0].obj_id,
                0.2 + 0.1 * c as f64,
                &sq,
                -1.0,
            ));
        }
    }
    assert!(halves >= 2, "only {halves} detections half on an object");
    let dets = root.join("detections.json");
    write_detections(&dets, &recs).unwrap();
    (root, dets, off)
}

/// Hard negatives: exactly the detections off every annotated object are mined, the
/// best-scored first, each cut as inference cuts it; the background class then draws them
/// (mirrored or not) for `mined_share` of its samples, a run records them in its sidecar, and
/// `ipose train-cls --dataset --dataset-detections` trains with them. A detections file of
/// other images is an error naming it.
#[test]
fn the_second_look_learns_the_detectors_false_positives_as_background() {
    use ipose::commands::cls::{train as train_cls, TrainClsArgs};
    use ipose::data::bop::BopDataset;
    use ipose::data::detections::{write_detections, DetectionRecord, DetectionSet};
    use ipose::nets::cls::mined::mine_detections;
    use ipose::nets::cls::predict::look_input;
    use ipose::nets::cls::train::mirror;
    use ipose::nets::cls::ClsSource;
    let (root, dets_path, off) = mined_dataset("mined");
    assert!(off >= 4, "only {off} corner squares lie off the objects");
    let ds = BopDataset::open(&root, "train").unwrap();
    let dets = DetectionSet::load(&dets_path).unwrap();
    let cfg = tiny();
    let models = objects();
    let ids: Vec<u32> = models.iter().map(|m| m.id).collect();
    let m = mine_detections(&ds, &dets, &ids, cfg.net.input_size, cfg.train.crop_padding).unwrap();
    let total: usize = dets.by_image.values().map(|v| v.len()).sum();
    assert_eq!(m.detections, total);
    assert_eq!(
        m.on_background, off,
        "mined {} of {off} off-object squares",
        m.on_background
    );
    assert_eq!(m.negatives.len(), off);
    // The best-scored first: the last corner's square of some image (0.5), as inference cuts it.
    let s = &ds.scenes[0];
    let (&im, _) = s.gt.iter().next().unwrap();
    let frame = s.load_frame(im).unwrap();
    let last = dets
        .image(s.scene_id, im, 640, 480)
        .unwrap()
        .into_iter()
        .last()
        .unwrap();
    assert!((last.score - 0.5).abs() < 1e-9);
    let want = look_input(
        &frame.rgb,
        &last.mask,
        cfg.net.input_size,
        cfg.train.crop_padding,
    )
    .unwrap();
    assert!(
        m.negatives.iter().take(3).any(|c| *c == want),
        "the hardest negatives come first"
    );

    // Every instance of the three objects, detected by its visible mask, is a positive of its
    // object; the other objects' instances are none.
    let mut want_pos = 0;
    for (&im, gts) in &s.gt {
        let frame = s.load_frame(im).unwrap();
        for (g, gt) in gts.iter().enumerate() {
            let mask = s.load_mask(im, g, true).unwrap();
            let Some(x) = look_input(
                &frame.rgb,
                &mask,
                cfg.net.input_size,
                cfg.train.crop_padding,
            ) else {
                continue;
            };
            match ids.iter().position(|&i| i == gt.obj_id) {
                Some(c) => {
                    want_pos += 1;
                    assert!(
                        m.positives.iter().any(|(p, l)| *p == x && *l == c as u32),
                        "instance {g} of image {im} is no positive of its object"
                    );
                }
                None => assert!(!m.positives.iter().any(|(p, _)| *p == x)),
            }
        }
    }
    assert!(
        want_pos >= 1 && m.positives.len() >= want_pos,
        "{} positives, {want_pos} instances",
        m.positives.len()
    );

    // The background class draws them: with mined_share 1 every background sample is one;
    // with mined_positive_share 1 every object sample is a positive.
    let mut c = cfg.clone();
    c.train.background_share = 0.5;
    c.train.mined_share = 1.0;
    c.train.mined_positive_share = 1.0;
    let source = || {
        ClsSource::new(
            &c,
            &models,
            Intrinsics::linemod(),
            Backgrounds::load(None).unwrap(),
            3,
        )
        .unwrap()
    };
    let src = source()
        .with_negatives(m.negatives.clone())
        .unwrap()
        .with_positives(m.positives.clone())
        .unwrap();
    let n = c.net.input_size;
    let (mut bg, mut mirrored) = (0, 0);
    for i in 0..40 {
        let smp = src.sample(i).unwrap();
        if smp.label as usize != models.len() {
            assert!(
                m.positives
                    .iter()
                    .any(|(p, l)| *p == smp.input && *l == smp.label),
                "object sample {i} is no mined positive"
            );
        } else {
            bg += 1;
            let plain = m.negatives.contains(&smp.input);
            let flip = m.negatives.iter().any(|x| mirror(x, n) == smp.input);
            assert!(plain || flip, "background sample {i} is no mined crop");
            mirrored += (flip && !plain) as usize;
        }
    }
    assert!(
        bg >= 8 && mirrored >= 1,
        "{bg} background samples, {mirrored} mirrored"
    );
    // The held-out crops are never mined ones: those are training crops.
    for i in 0..40 {
        let v = src.validation_sample(i).unwrap();
        assert!(!m.negatives.contains(&v.input) && !m.positives.iter().any(|(p, _)| *p == v.input));
    }
    let e = source().with_negatives(vec![vec![0.0; 5]]).err().unwrap();
    assert!(format!("{e:#}").contains("mined negative 0"), "{e:#}");
    let e = source()
        .with_positives(vec![(vec![0.0; 3 * n * n], 3)])
        .err()
        .unwrap();
    assert!(format!("{e:#}").contains("mined positive 0"), "{e:#}");

    // The command: mines, trains, records them.
    let ck = scratch("mined-ck");
    let cfg_path = ck.join("tiny.toml");
    std::fs::write(&cfg_path, toml::to_string(&cfg).unwrap()).unwrap();
    let mut args = TrainClsArgs {
        models: None,
        objects: vec!["block".into(), "bottle".into(), "horn".into()],
        config: Some(cfg_path),
        steps: Some(20),
        dataset: Some(root.clone()),
        dataset_detections: Some(dets_path.clone()),
        checkpoints: ck.clone(),
        quiet: true,
        ..Default::default()
    };
    let rep = train_cls(&args).unwrap();
    assert_eq!(rep.steps, 20);
    let pred = ClsPredictor::load(&ck).unwrap();
    let info = pred.meta.mined.expect("the sidecar records the negatives");
    assert_eq!(
        (info.negatives, info.on_background, info.detections_seen),
        (off, off, total)
    );
    assert_eq!(info.positives, m.positives.len());

    // Detections of images the dataset does not have.
    let other = root.join("other.json");
    let mut mask = ipose::base::mask::Mask::new(640, 480);
    mask.fill_rect(0, 0, 30, 30);
    write_detections(&other, &[DetectionRecord::new(77, 0, 1, 0.5, &mask, -1.0)]).unwrap();
    args.dataset_detections = Some(other);
    let e = train_cls(&args).expect_err("detections of other images");
    let msg = format!("{e:#}");
    assert!(
        msg.contains("other.json") && msg.contains("this dataset"),
        "{msg}"
    );
    let _ = std::fs::remove_dir_all(&root);
    let _ = std::fs::remove_dir_all(&ck);
}

/// The second looks of an ensemble's members: their class probabilities are averaged
/// (`ClsPredictor::add_member`), `second_look_wanted` adds the one of each `--seg-ensemble`
/// folder that holds one and skips a folder without, and a classifier of other objects is
/// an error.
#[test]
fn an_ensembles_second_looks_average_their_probabilities() {
    let models = objects();
    let cfg = tiny();
    let bg = || Backgrounds::load(None).unwrap();
    let train = |seed: u64, name: &str| {
        let mut tr = ClsTrainer::new(&cfg, &models, Intrinsics::linemod(), bg(), seed).unwrap();
        let dir = scratch(name);
        run(&mut tr, Budget::Steps(40), &dir, &mut |_| {}).unwrap();
        dir
    };
    let (da, db) = (train(3, "ens-a"), train(4, "ens-b"));
    let empty = scratch("ens-none");
    let (a, b) = (
        ClsPredictor::load(&da).unwrap(),
        ClsPredictor::load(&db).unwrap(),
    );
    let masks: Vec<ipose::base::mask::Mask> = models
        .iter()
        .map(|m| ipose::base::mask::Mask {
            width: 640,
            height: 480,
            data: frame_of(m, 60.0).1,
        })
        .collect();
    let (img, _) = frame_of(&models[0], 60.0);
    let (pa, pb) = (
        a.probabilities(&img, &masks).unwrap(),
        b.probabilities(&img, &masks).unwrap(),
    );
    let both = ipose::nets::cls::predict::second_look_wanted(
        Some(true),
        true,
        ipose::base::modality::Modality::Rgb,
        &da,
        &[db.clone(), empty.clone()],
        true,
    )
    .unwrap()
    .unwrap();
    assert_eq!(
        both.networks(),
        2,
        "the folder without a second look is skipped"
    );
    let pm = both.probabilities(&img, &masks).unwrap();
    let mut apart = 0.0f32;
    for ((m, a), b) in pm.iter().zip(&pa).zip(&pb) {
        let (m, a, b) = (
            m.as_ref().unwrap(),
            a.as_ref().unwrap(),
            b.as_ref().unwrap(),
        );
        for ((m, a), b) in m.iter().zip(a).zip(b) {
            assert!(
                (m - 0.5 * (a + b)).abs() < 1e-5,
                "{m} is not the mean of {a} and {b}"
            );
            apart = apart.max((a - b).abs());
        }
    }
    assert!(apart > 1e-3, "two seeds give two classifiers ({apart})");
    let mut alone = ClsPredictor::load(&da).unwrap();
    let mut other = ClsPredictor::load(&db).unwrap();
    other.meta.obj_ids.reverse();
    let err = alone.add_member(other).unwrap_err().to_string();
    assert!(err.contains("same models"), "{err}");
    for d in [da, db, empty] {
        let _ = std::fs::remove_dir_all(d);
    }
}
