//! Stage 1: RoIAlign against a direct bilinear computation and finite differences, NMS on
//! hand-made boxes, a tiny training run of the segmentation network on its image stream that
//! finds the objects in images of scenes it never saw, an exact resume of its training, and
//! the depth input of an RGB-D network (its planes on hand-made depth, and errors without).

use candle_core::{Device, Tensor, Var};
use ipose::base::modality::Modality;
use ipose::data::bop::BopDataset;
use ipose::data::builtin::builtin_models;
use ipose::data::synth::{generate, Backgrounds, SynthConfig};
use ipose::nets::common::roi::{nms, roi_align};
use ipose::nets::seg::config::{SegConfig, SegTrainConfig};
use ipose::nets::seg::net::SegNetConfig;
use ipose::nets::seg::stream::{SegGenerator, SegGeneratorSpec, SegStreamConfig};
use ipose::nets::seg::train::{prepare, val_images, SegLosses, SegTrainer};
use rand::rngs::StdRng;
use rand::{Rng, SeedableRng};

fn bilinear(f: &[f32], w: usize, h: usize, x: f32, y: f32) -> f32 {
    let (x, y) = (x.clamp(0.0, (w - 1) as f32), y.clamp(0.0, (h - 1) as f32));
    let (x0, y0) = (x.floor() as usize, y.floor() as usize);
    let (x1, y1) = ((x0 + 1).min(w - 1), (y0 + 1).min(h - 1));
    let (fx, fy) = (x - x0 as f32, y - y0 as f32);
    (f[y0 * w + x0] * (1.0 - fx) + f[y0 * w + x1] * fx) * (1.0 - fy)
        + (f[y1 * w + x0] * (1.0 - fx) + f[y1 * w + x1] * fx) * fy
}

#[test]
fn roi_align_matches_direct_bilinear_and_finite_differences() {
    let (c, h, w) = (3, 9, 11);
    let mut rng = StdRng::seed_from_u64(1);
    let vals: Vec<f32> = (0..c * h * w)
        .map(|_| rng.random_range(-1.0..1.0))
        .collect();
    let feat = Var::from_tensor(&Tensor::from_vec(vals.clone(), (c, h, w), &Device::Cpu).unwrap())
        .unwrap();
    let boxes = [[1.3f32, 0.7, 6.2, 5.9], [0.0, 2.0, 10.0, 8.5]];
    let out = roi_align(feat.as_tensor(), &boxes, 4).unwrap();
    assert_eq!(out.dims(), &[2, 3, 4, 4]);
    let o = out.flatten_all().unwrap().to_vec1::<f32>().unwrap();
    for (bi, b) in boxes.iter().enumerate() {
        for ch in 0..c {
            for j in 0..4 {
                for i in 0..4 {
                    let x = b[0] + (i as f32 + 0.5) * (b[2] - b[0]) / 4.0;
                    let y = b[1] + (j as f32 + 0.5) * (b[3] - b[1]) / 4.0;
                    let want = bilinear(&vals[ch * h * w..(ch + 1) * h * w], w, h, x, y);
                    let got = o[((bi * c + ch) * 4 + j) * 4 + i];
                    assert!(
                        (want - got).abs() < 1e-5,
                        "box {bi} ch {ch} ({i},{j}): {got} vs {want}"
                    );
                }
            }
        }
    }
    // Gradient with respect to the features against finite differences.
    let r: Vec<f32> = (0..o.len()).map(|_| rng.random_range(-1.0..1.0)).collect();
    let rt = Tensor::from_vec(r, out.dims(), &Device::Cpu).unwrap();
    let g = (out * &rt).unwrap().sum_all().unwrap().backward().unwrap();
    let gv = g
        .get(feat.as_tensor())
        .unwrap()
        .flatten_all()
        .unwrap()
        .to_vec1::<f32>()
        .unwrap();
    let f = |v: Vec<f32>| {
        let t = Tensor::from_vec(v, (c, h, w), &Device::Cpu).unwrap();
        (roi_align(&t, &boxes, 4).unwrap() * &rt)
            .unwrap()
            .sum_all()
            .unwrap()
            .to_scalar::<f32>()
            .unwrap() as f64
    };
    for idx in [0usize, 13, 25, 40, 57, 120, 200, 290] {
        let mut a = vals.clone();
        a[idx] += 1e-2;
        let mut b = vals.clone();
        b[idx] -= 1e-2;
        let fd = (f(a) - f(b)) / 2e-2;
        assert!(
            (fd - gv[idx] as f64).abs() < 1e-3,
            "feature {idx}: fd {fd} vs {}",
            gv[idx]
        );
    }
}

#[test]
fn nms_on_hand_made_boxes() {
    let boxes = [
        [0.0f32, 0.0, 10.0, 10.0],
        [1.0, 1.0, 11.0, 11.0],
        [20.0, 20.0, 30.0, 30.0],
        [0.5, 0.5, 10.5, 10.5],
        [1.0, 0.0, 11.0, 10.0],
    ];
    let scores = [0.9f32, 0.8, 0.7, 0.95, 0.6];
    let classes = [0usize, 0, 0, 0, 1];
    // Box 3 (best) suppresses 0 and 1 (IoU > 0.5); box 2 is far; box 4 is another class.
    assert_eq!(nms(&boxes, &scores, &classes, 0.5), vec![3, 2, 4]);
    // With a high threshold nothing of class 0 is suppressed except near-duplicates.
    assert_eq!(nms(&boxes, &scores, &classes, 0.95), vec![3, 0, 1, 2, 4]);
}

#[test]
fn tiny_segmentation_training_run_learns_and_finds_objects_in_unseen_images() {
    ipose::util::tune_allocator();
    let root = std::env::temp_dir().join(format!("ipose-seg-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&root);
    // Training images and held-out test images of other scenes (other seed).
    for (split, seed, images) in [("train", 4, 10), ("test", 99, 16)] {
        let scfg = SynthConfig {
            scenes: 1,
            images_per_scene: images,
            objects_per_scene: [4, 4],
            seed,
            ..Default::default()
        };
        generate(
            &root,
            split,
            &builtin_models(),
            &Backgrounds::load(None).unwrap(),
            &scfg,
            &|_, _| {},
        )
        .unwrap();
    }
    let ds = BopDataset::open(&root, "train").unwrap();
    let models = ds.models().unwrap();
    let ids: Vec<u32> = models.iter().map(|m| m.id).collect();
    let cfg = SegConfig {
        net: SegNetConfig {
            input_width: 128,
            input_height: 96,
            channels: vec![16, 32, 48, 64],
            ..Default::default()
        },
        train: SegTrainConfig {
            batch_size: 4,
            pool_size: 10,
            paste_fraction: 0.3,
            val_fraction: 0.0,
            lr: 3e-3,
            steps: STEPS as u64,
            score_threshold: 0.2,
            ..Default::default()
        },
        stream: SegStreamConfig {
            workers: 1,
            objects: [2, 5],
            ..Default::default()
        },
    };
    let (pool, _) = prepare(&ds, &ids, &cfg, 0).unwrap();
    let k = ds.scenes[0].load_frame(0).unwrap().k;
    let gen = SegGenerator::new(SegGeneratorSpec {
        cfg: cfg.stream.clone(),
        width: 128,
        height: 96,
        k,
        models: &models,
        distractors: Vec::new(),
        backgrounds: Backgrounds::load(None).unwrap(),
        seed: 5,
        depth: false,
        reliefs: Vec::new(),
        colour: Default::default(),
    })
    .unwrap();
    let test = BopDataset::open(&root, "test").unwrap();
    let refs: Vec<&ipose::base::object::ObjectModel> = models.iter().collect();
    let held_out = val_images(&test, &refs, 16).unwrap();
    let mut tr = SegTrainer::new(
        cfg,
        ids.clone(),
        models.iter().map(|m| m.name.clone()).collect(),
        pool,
        Vec::new(),
        3,
    )
    .unwrap()
    .with_stream(gen);
    tr.ood = held_out.clone();
    let before = tr.validate_ood().unwrap().unwrap();
    let mut hist = Vec::new();
    let mut lrs = Vec::new();
    for _ in 0..STEPS {
        hist.push(tr.step().unwrap());
        lrs.push(tr.adam.params.lr);
    }
    // The trainer follows the configured schedule, starting with the warm-up.
    let tc = &tr.meta.config.train;
    assert!((lrs[0] - tc.lr / tc.warmup_steps as f64).abs() < 1e-12);
    for (t, lr) in lrs.iter().enumerate() {
        assert_eq!(*lr, tc.lr_at(t as u64, STEPS as u64), "lr of step {t}");
    }
    let avg = |r: std::ops::Range<usize>, f: fn(&SegLosses) -> f64| {
        hist[r.clone()].iter().map(f).sum::<f64>() / r.len() as f64
    };
    let n = hist.len();
    for (name, f) in [
        ("focal", (|h: &SegLosses| h.heat) as fn(&SegLosses) -> f64),
        ("box", |h| h.reg),
        ("mask", |h| h.mask),
    ] {
        let (a, b) = (avg(0..20, f), avg(n - 20..n, f));
        eprintln!("{name} loss {a:.3} → {b:.3} ({:.2}×)", b / a);
        assert!(b < 0.8 * a, "{name} loss {a:.3} → {b:.3} did not drop");
    }
    let m = tr.validate_ood().unwrap().unwrap();
    eprintln!(
        "held-out: box mAP {:.3} → {:.3}, mask mAP {:.3} → {:.3}, recall {:.3} → {:.3}",
        before.mean_box_ap50,
        m.mean_box_ap50,
        before.mean_mask_ap50,
        m.mean_mask_ap50,
        before.recall50_visible,
        m.recall50_visible
    );
    assert!(
        before.mean_box_ap50 < THRESH_BOX && before.recall50_visible < THRESH_RECALL,
        "an untrained net already scores"
    );
    assert!(
        m.mean_box_ap50 > THRESH_BOX,
        "box mAP@0.5 on unseen images {:.3}",
        m.mean_box_ap50
    );
    assert!(
        m.mean_mask_ap50 > THRESH_MASK,
        "mask mAP@0.5 on unseen images {:.3}",
        m.mean_mask_ap50
    );
    assert!(
        m.recall50_visible > THRESH_RECALL,
        "recall of well-visible instances in unseen images {:.3}",
        m.recall50_visible
    );
    // Multi-scale inference on an unseen full-size image: detections merged by NMS, best
    // first, masks at full resolution, no more than the configured maximum.
    let frame = test.scenes[0].load_frame(0).unwrap();
    let (fw, fh) = frame.rgb.dimensions();
    let single = tr.predict(&frame.rgb, None).unwrap();
    tr.meta.config.train.infer_scales = vec![1.0, 1.5];
    let multi = tr.predict(&frame.rgb, None).unwrap();
    let max_det = tr.meta.config.train.max_detections;
    assert!(!multi.is_empty() && multi.len() <= max_det);
    assert!(multi.len() >= single.len().min(max_det) / 2);
    for w in multi.windows(2) {
        assert!(w[0].score >= w[1].score, "detections not sorted by score");
    }
    for d in &multi {
        assert_eq!(d.mask.len(), (fw * fh) as usize);
        assert_eq!(d.mask_pixels, d.mask.iter().filter(|&&v| v).count());
        assert!(d.class < ids.len());
    }
    // Split by size (`infer_split_px`): every detection is one of its responsible scale's,
    // with the same box.
    let at = |tr: &mut SegTrainer, scales: Vec<f32>, split: f32| {
        tr.meta.config.train.infer_scales = scales;
        tr.meta.config.train.infer_split_px = split;
        tr.predict(&frame.rgb, None).unwrap()
    };
    let (one, one_half) = (at(&mut tr, vec![1.0], 0.0), at(&mut tr, vec![1.5], 0.0));
    let ratios = [1.0, 1.5].map(|s| {
        ipose::nets::seg::predict::scaled_input_size(&tr.meta.config.net, s).0 as f32 / fw as f32
    });
    // The split at the median detection's size at scale 1.5, so both scales have a share.
    let box_size = |d: &ipose::base::detection::Instance| {
        let [x0, y0, x1, y1] = d.bbox;
        ((x1 - x0) * (y1 - y0)).sqrt()
    };
    let mut sizes: Vec<f32> = one.iter().chain(&one_half).map(box_size).collect();
    sizes.sort_by(f32::total_cmp);
    let split_px = sizes[sizes.len() / 2] * ratios[1];
    let split = at(&mut tr, vec![1.0, 1.5], split_px);
    let mut from = [0; 2];
    for d in &split {
        let size = box_size(d);
        let si = ipose::nets::seg::predict::responsible_scale(size, &ratios, split_px);
        let own = if si == 0 { &one } else { &one_half };
        assert!(
            own.iter().any(|o| o.bbox == d.bbox && o.class == d.class),
            "a {size:.0}-pixel detection not among scale {si}'s"
        );
        from[si] += 1;
    }
    eprintln!(
        "split at {split_px:.1} network pixels: {} detections from scale 1, {} from 1.5 (of {} \
         and {})",
        from[0],
        from[1],
        one.len(),
        one_half.len()
    );
    let _ = std::fs::remove_dir_all(&root);
}

/// An ensemble's merge: what several networks find together is one detection scored by their
/// mean, what one alone finds counts for its share, other classes are kept apart.
#[test]
fn an_ensemble_merges_what_the_networks_agree_on_and_averages_their_scores() {
    use ipose::base::detection::Instance;
    use ipose::nets::seg::predict::merge_ensemble;
    let det = |class, score, bbox| Instance {
        class,
        score,
        bbox,
        mask: Vec::new(),
        mask_pixels: 0,
        class_scores: Vec::new(),
        mask_probs: Vec::new(),
    };
    let a = vec![
        det(0, 0.8, [10.0, 10.0, 50.0, 50.0]),
        det(1, 0.6, [100.0, 100.0, 140.0, 130.0]),
    ];
    let b = vec![
        det(0, 0.4, [12.0, 11.0, 52.0, 49.0]), // the same object as a's first
        det(2, 0.5, [12.0, 11.0, 52.0, 49.0]), // the same place, another class
        det(1, 0.9, [300.0, 10.0, 340.0, 60.0]),
    ];
    let c = vec![det(0, 0.6, [11.0, 9.0, 49.0, 51.0])];
    let m = merge_ensemble(vec![a, b, c], 0.5, 20);
    let got: Vec<(usize, f32, f32)> = m.iter().map(|d| (d.class, d.score, d.bbox[0])).collect();
    println!("{got:?}");
    assert_eq!(m.len(), 4, "{got:?}");
    // Class 0 found by all three: a's box (the best), the mean score.
    assert_eq!((m[0].class, m[0].bbox[0]), (0, 10.0));
    assert!((m[0].score - 0.6).abs() < 1e-6);
    // The rest found by one network each: a third of their scores, best first.
    let rest: Vec<(usize, f32)> = m[1..].iter().map(|d| (d.class, d.score)).collect();
    for (got, want) in rest.iter().zip([(1, 0.3), (1, 0.2), (2, 0.5 / 3.0)]) {
        assert_eq!(got.0, want.0, "{rest:?}");
        assert!((got.1 - want.1).abs() < 1e-6, "{rest:?}");
    }
    assert_eq!(merge_ensemble(vec![m.clone()], 0.5, 2).len(), 2);
}

/// Each object size has one responsible inference scale: the one that gives it the most
/// network pixels without exceeding the split, else the smallest.
#[test]
fn each_object_size_is_taken_from_one_scale() {
    use ipose::nets::seg::predict::responsible_scale;
    // Scales 1, 1.5 and 2 of a 256-wide network on a 640-wide image, in any order.
    let ratios = [0.4, 0.8, 0.6];
    assert_eq!(responsible_scale(50.0, &ratios, 64.0), 1); // 40 px at 0.8
    assert_eq!(responsible_scale(100.0, &ratios, 64.0), 2); // 80 at 0.8, 60 at 0.6
    assert_eq!(responsible_scale(150.0, &ratios, 64.0), 0); // 90 at 0.6, 60 at 0.4
    assert_eq!(responsible_scale(400.0, &ratios, 64.0), 0); // too large everywhere: smallest
    assert_eq!(responsible_scale(80.0, &[0.6], 10.0), 0);
    let mut t = ipose::nets::seg::config::SegTrainConfig {
        infer_split_px: -1.0,
        ..Default::default()
    };
    assert!(t.validate().unwrap_err().contains("infer_split_px"));
    t.infer_split_px = f32::NAN;
    assert!(t.validate().is_err());
}

/// Training steps of the tiny run.
const STEPS: usize = 300;
/// Held-out figures the tiny run must beat: an untrained network scores 0; this run reaches
/// box 0.018, mask 0.006, recall 0.047 on 16 images of other scenes. The figures of a 300-step
/// run are chaotic: only reordering the float sums of the RoIAlign backward pass moved them
/// to 0.021 / 0.019 / 0.078 or 0.032 / 0.032 / 0.109 (and small changes of the stream or the
/// schedule, by ±50%). The thresholds sit at about half of the lowest.
const THRESH_BOX: f64 = 0.009;
const THRESH_MASK: f64 = 0.003;
const THRESH_RECALL: f64 = 0.025;

/// A tiny trainer on the stream alone (no dataset pool); `depth`: an RGB-D network.
fn stream_trainer(models: &[ipose::base::object::ObjectModel], depth: bool) -> SegTrainer {
    stream_trainer_with(
        models,
        SegNetConfig {
            depth,
            ..tiny_net()
        },
    )
}

/// The tests' tiny network: 64×48 input, narrow stages, no RoI classifier.
fn tiny_net() -> SegNetConfig {
    SegNetConfig {
        input_width: 64,
        input_height: 48,
        channels: vec![8, 16, 16, 32],
        roi_classifier: false,
        ..Default::default()
    }
}

/// `losses` are finite and the mean of the last 10 is below 0.8× the mean of the first 10.
fn assert_loss_drops(what: &str, losses: &[f64]) {
    assert!(losses.iter().all(|l| l.is_finite()), "{what}: {losses:?}");
    let mean = |v: &[f64]| v.iter().sum::<f64>() / v.len() as f64;
    let (first, last) = (mean(&losses[..10]), mean(&losses[losses.len() - 10..]));
    eprintln!("{what}: {first:.3} → {last:.3} ({:.2}×)", last / first);
    assert!(last < 0.8 * first, "{what}: {first:.3} → {last:.3}");
}

/// Saves `tr` to `dir` and loads it as a predictor: the same network config, and the same
/// detections (at score threshold 0) on the ramp image with `depth`.
fn assert_reloads_the_same(
    tr: &mut SegTrainer,
    dir: &std::path::Path,
    modality: Modality,
    depth: Option<&[f32]>,
) {
    tr.save(dir).unwrap();
    let mut p = ipose::nets::seg::predict::SegPredictor::load(dir, modality).unwrap();
    assert_eq!(p.meta.config.net, tr.meta.config.net);
    let img = ramp_image();
    tr.meta.config.train.score_threshold = 0.0;
    p.meta.config.train.score_threshold = 0.0;
    let alone = p.predict(&img, depth).unwrap();
    assert_same_detections(&tr.predict(&img, depth).unwrap(), &alone);
    // An ensemble of the network with itself finds what it finds alone, scored the same;
    // a member of other objects is refused, naming them.
    let mut twin = ipose::nets::seg::predict::SegPredictor::load(dir, modality).unwrap();
    twin.meta.config.train.score_threshold = 0.0;
    let mut stranger = ipose::nets::seg::predict::SegPredictor::load(dir, modality).unwrap();
    stranger.meta.obj_ids.push(999);
    p.add_member(twin).unwrap();
    assert_eq!(p.networks(), 2);
    assert_same_detections(&alone, &p.predict(&img, depth).unwrap());
    let e = p.add_member(stranger).unwrap_err().to_string();
    assert!(e.contains("999"), "{e}");
}

/// A tiny trainer on the stream alone with this network.
fn stream_trainer_with(
    models: &[ipose::base::object::ObjectModel],
    net: SegNetConfig,
) -> SegTrainer {
    let (width, height, depth, reliefs, colour) = (
        net.input_width,
        net.input_height,
        net.depth,
        net.reliefs(),
        net.colour_planes(),
    );
    let cfg = SegConfig {
        net,
        train: SegTrainConfig {
            batch_size: 2,
            steps: 8,
            warmup_steps: 2,
            ..Default::default()
        },
        stream: SegStreamConfig {
            workers: 1,
            objects: [1, 3],
            ..Default::default()
        },
    };
    let gen = SegGenerator::new(SegGeneratorSpec {
        cfg: cfg.stream.clone(),
        width,
        height,
        k: ipose::base::camera::Intrinsics::default(),
        models,
        distractors: Vec::new(),
        backgrounds: Backgrounds::load(None).unwrap(),
        seed: 11,
        depth,
        reliefs,
        colour,
    })
    .unwrap();
    SegTrainer::new(
        cfg,
        models.iter().map(|m| m.id).collect(),
        models.iter().map(|m| m.name.clone()).collect(),
        Vec::new(),
        Vec::new(),
        7,
    )
    .unwrap()
    .with_stream(gen)
}

/// The 160×120 test image of the detection tests (a colour ramp).
fn ramp_image() -> image::RgbImage {
    image::RgbImage::from_fn(160, 120, |x, y| {
        image::Rgb([(x * 3 % 256) as u8, (y * 5 % 256) as u8, 128])
    })
}

/// Depth (mm) of a `w × h` table 900 mm away with a 40×40 box standing 80 mm out of it.
fn table_with_box(w: usize, h: usize) -> Vec<f32> {
    (0..w * h)
        .map(|i| {
            if (60..100).contains(&(i % w)) && (40..80).contains(&(i / w)) {
                820.0
            } else {
                900.0
            }
        })
        .collect()
}

/// Two detection lists are the same, field for field and mask for mask, and not empty.
fn assert_same_detections(
    a: &[ipose::nets::seg::decode::Instance],
    b: &[ipose::nets::seg::decode::Instance],
) {
    assert!(!a.is_empty());
    assert_eq!(a.len(), b.len());
    for (x, y) in a.iter().zip(b) {
        assert_eq!((x.class, x.bbox, x.score), (y.class, y.bbox, y.score));
        assert!(x.mask == y.mask);
    }
}

#[test]
fn segmentation_training_resumes_exactly_and_the_saved_net_detects_the_same() {
    let models = builtin_models();
    let dir = std::env::temp_dir().join(format!("ipose-seg-resume-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&dir);
    let (straight, cut) = (dir.join("straight"), dir.join("cut"));
    // Eight uninterrupted steps …
    let mut a = stream_trainer(&models, false);
    let la: Vec<f64> = (0..8).map(|_| a.step().unwrap().total).collect();
    a.save(&straight).unwrap();
    // … against four, a save, a fresh trainer that resumes, and four more.
    let mut b = stream_trainer(&models, false);
    let mut lb: Vec<f64> = (0..4).map(|_| b.step().unwrap().total).collect();
    b.save(&cut).unwrap();
    let mut c = stream_trainer(&models, false);
    c.resume(&cut).unwrap();
    assert_eq!(c.meta.step, 4);
    lb.extend((0..4).map(|_| c.step().unwrap().total));
    c.save(&cut).unwrap();
    assert_eq!(la, lb, "resumed training differs");
    for f in ["segnet_rgb.safetensors", "segnet_rgb.optim.safetensors"] {
        assert!(
            std::fs::read(straight.join(f)).unwrap() == std::fs::read(cut.join(f)).unwrap(),
            "{f} differs after the resume"
        );
    }
    // A predictor loaded from the checkpoint detects exactly what the trainer does.
    let img = ramp_image();
    let mut p = ipose::nets::seg::predict::SegPredictor::load(&straight, Modality::Rgb).unwrap();
    // Every peak counts, so that the barely trained net detects something.
    a.meta.config.train.score_threshold = 0.0;
    p.meta.config.train.score_threshold = 0.0;
    assert_same_detections(
        &a.predict(&img, None).unwrap(),
        &p.predict(&img, None).unwrap(),
    );
    let _ = std::fs::remove_dir_all(&dir);
}

#[test]
fn the_relief_plane_shows_a_small_bump_on_a_table_at_full_contrast() {
    use ipose::nets::seg::input::{
        depth_input, depth_planes, RELIEF, RELIEF_CLAMP, RELIEF_UNIT_MM, RELIEF_WIDE,
    };
    // A table 1000 mm away with a 3×3 bump 50 mm nearer at (9..12, 9..12), one missing pixel.
    let (w, h) = (20, 20);
    let mut d = vec![1000f32; w * h];
    for y in 9..12 {
        for x in 9..12 {
            d[y * w + x] = 950.0;
        }
    }
    d[0] = 0.0;
    let x = depth_input(&d, w, h, w, h, &[RELIEF]).unwrap();
    assert_eq!(x.len(), 3 * w * h);
    let planes = depth_planes(&d, w, h, w, h).unwrap();
    assert_eq!(
        &x[..2 * w * h],
        &planes[..],
        "the two depth planes come first"
    );
    assert_eq!(depth_input(&d, w, h, w, h, &[]).unwrap(), planes);
    let r = &x[2 * w * h..];
    // At the bump's centre the 9×9 neighbourhood holds 9 bump pixels and 72 table pixels.
    let mean = (9.0 * 950.0 + 72.0 * 1000.0) / 81.0;
    let want = (mean - 950.0) / RELIEF_UNIT_MM;
    assert!(
        (r[10 * w + 10] - want).abs() < 1e-4,
        "{} vs {want}",
        r[10 * w + 10]
    );
    // In the depth plane the same bump is a ripple of 50 / 300 = 0.17.
    assert!(r[10 * w + 10] > 1.5 && r[10 * w + 10] <= RELIEF_CLAMP);
    // Beside the bump the table reads as lying behind its neighbourhood.
    assert!(r[10 * w + 13] < 0.0);
    // Far from the bump, and at the missing pixel, nothing.
    assert_eq!(r[3 * w + 17], 0.0);
    assert_eq!(r[0], 0.0);
    assert_eq!(r[1], 0.0, "a missing neighbour is left out of the mean");
    // The object-scale relief follows, from the same two planes: at the bump's centre its
    // 25×25 window is clipped to 20×20 (rows and columns 0..20), 399 valid pixels.
    let both = depth_input(&d, w, h, w, h, &[RELIEF, RELIEF_WIDE]).unwrap();
    assert_eq!(&both[..3 * w * h], &x[..]);
    let wide = &both[3 * w * h..];
    let mean = (9.0 * 950.0 + 390.0 * 1000.0) / 399.0;
    let want = (mean - 950.0) / RELIEF_WIDE.unit_mm;
    assert!(
        (wide[10 * w + 10] - want).abs() < 1e-4,
        "{} vs {want}",
        wide[10 * w + 10]
    );
    // It sees the bump from pixels the 9×9 window does not reach.
    assert!(wide[3 * w + 17] < 0.0);
    assert_eq!(wide[0], 0.0);
}

#[test]
fn depth_planes_are_relative_to_the_median_and_mark_missing_pixels() {
    use ipose::nets::seg::input::{depth_planes, DepthInputError, DEPTH_CLAMP, DEPTH_UNIT_MM};
    // 4×2 depth (mm), one missing pixel; sampled to 2×1 the nearest pixels are columns 1
    // and 3 of row 1 (centres at 1.0 and 3.0 source pixels).
    let d = [800.0, 900.0, 1000.0, 0.0, 1100.0, 1200.0, 0.0, 5000.0];
    let full = depth_planes(&d, 4, 2, 4, 2).unwrap();
    assert_eq!(full.len(), 2 * 8);
    // Valid values 800 900 1000 1100 1200 5000: the upper median is 1100.
    let want = |v: f32| ((v - 1100.0) / DEPTH_UNIT_MM).clamp(-DEPTH_CLAMP, DEPTH_CLAMP);
    for (i, &v) in d.iter().enumerate() {
        if v > 0.0 {
            assert!(
                (full[i] - want(v)).abs() < 1e-6,
                "pixel {i}: {} vs {}",
                full[i],
                want(v)
            );
            assert_eq!(full[8 + i], 1.0);
        } else {
            assert_eq!((full[i], full[8 + i]), (0.0, -1.0), "pixel {i}");
        }
    }
    assert_eq!(full[7], DEPTH_CLAMP, "a far wall is clamped");
    let small = depth_planes(&d, 4, 2, 2, 1).unwrap();
    // Samples 1200 and 5000; median (upper) 5000.
    assert_eq!(small[1], 0.0);
    assert!((small[0] - ((1200.0 - 5000.0) / DEPTH_UNIT_MM).max(-DEPTH_CLAMP)).abs() < 1e-6);
    assert_eq!(
        depth_planes(&[0.0; 8], 4, 2, 4, 2),
        Err(DepthInputError::Empty)
    );
    assert_eq!(
        depth_planes(&[f32::NAN, -1.0], 2, 1, 2, 1),
        Err(DepthInputError::Empty)
    );
    assert!(matches!(
        depth_planes(&d, 3, 2, 4, 2),
        Err(DepthInputError::Size {
            got: 8,
            need: 6,
            ..
        })
    ));
}

#[test]
fn a_depth_network_trains_on_the_stream_and_refuses_images_without_depth() {
    let models = builtin_models();
    let dir = std::env::temp_dir().join(format!("ipose-seg-depth-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&dir);
    let mut tr = stream_trainer(&models, true);
    let losses: Vec<f64> = (0..6).map(|_| tr.step().unwrap().total).collect();
    assert!(losses.iter().all(|l| l.is_finite()), "{losses:?}");
    tr.save(&dir).unwrap();
    // Saved as the depth network: it serves RGB-D, and an RGB pipeline is refused.
    assert!(dir.join("segnet_rgbd.safetensors").exists());
    assert!(ipose::nets::seg::config::seg_for(&dir, Modality::Rgbd).is_some_and(|(_, d)| d));
    let why = ipose::nets::seg::config::seg_refusal(&dir, Modality::Rgb).unwrap();
    assert!(why.contains("takes depth"), "{why}");
    let mut p = ipose::nets::seg::predict::SegPredictor::load(&dir, Modality::Rgbd).unwrap();
    assert!(p.takes_depth());
    p.meta.config.train.score_threshold = 0.0;
    let img = ramp_image();
    let (w, h) = (img.width() as usize, img.height() as usize);
    let err = p.predict(&img, None).unwrap_err().to_string();
    assert!(err.contains("takes depth"), "{err}");
    let err = format!(
        "{:#}",
        p.predict(&img, Some(&vec![0.0; w * h])).unwrap_err()
    );
    assert!(err.contains("no valid pixel"), "{err}");
    let err = format!("{:#}", p.predict(&img, Some(&[900.0; 10])).unwrap_err());
    assert!(err.contains("needs"), "{err}");
    // A table 900 mm away with a box standing out of it: detections, and they depend on
    // the depth (the same image with a flat depth gives other scores).
    let bump = table_with_box(w, h);
    let with_bump = p.predict(&img, Some(&bump)).unwrap();
    let flat = p.predict(&img, Some(&vec![900.0; w * h])).unwrap();
    assert!(!with_bump.is_empty());
    let scores =
        |d: &[ipose::nets::seg::decode::Instance]| d.iter().map(|x| x.score).collect::<Vec<_>>();
    assert_ne!(
        scores(&with_bump),
        scores(&flat),
        "the depth planes change nothing"
    );
    // `ipose segment` asks for the depth, and with it writes the detections.
    let png = dir.join("img.png");
    img.save(&png).unwrap();
    let dpng = dir.join("depth.png");
    image::ImageBuffer::<image::Luma<u16>, Vec<u16>>::from_fn(w as u32, h as u32, |x, y| {
        image::Luma([(bump[y as usize * w + x as usize] * 10.0) as u16])
    })
    .save(&dpng)
    .unwrap();
    let segment = |extra: &[&str]| {
        std::process::Command::new(env!("CARGO_BIN_EXE_ipose"))
            .args(["segment", "--image"])
            .arg(&png)
            .arg("--checkpoints")
            .arg(&dir)
            .arg("--out")
            .arg(dir.join("out"))
            .args(extra)
            .output()
            .unwrap()
    };
    let no_depth = segment(&[]);
    assert!(!no_depth.status.success());
    let msg = String::from_utf8_lossy(&no_depth.stderr);
    assert!(
        msg.contains("takes depth") && msg.contains("--depth"),
        "{msg}"
    );
    let d = dpng.to_str().unwrap();
    let ok = segment(&["--depth", d, "--depth-scale", "0.1"]);
    assert!(
        ok.status.success(),
        "{}",
        String::from_utf8_lossy(&ok.stderr)
    );
    assert!(dir.join("out/detections.json").exists());
    let bad = segment(&["--depth", png.to_str().unwrap(), "--depth-scale", "0.1"]);
    let msg = String::from_utf8_lossy(&bad.stderr);
    assert!(msg.contains("16-bit"), "{msg}");
    // An RGB network is unaffected by a depth it does not take.
    let mut rgb = stream_trainer(&models, false);
    rgb.step().unwrap();
    rgb.meta.config.train.score_threshold = 0.0;
    let a = scores(&rgb.predict(&img, None).unwrap());
    assert_eq!(a, scores(&rgb.predict(&img, Some(&bump)).unwrap()));
    let _ = std::fs::remove_dir_all(&dir);
}

/// Steps of the fine-mask test's run.
const FINE_STEPS: usize = 150;

#[test]
fn a_network_with_both_relief_planes_and_a_fine_mask_head_learns_masks_and_reloads() {
    use ipose::nets::seg::input::{DEPTH_PLANES, RELIEF, RELIEF_WIDE};
    let models = builtin_models();
    let dir = std::env::temp_dir().join(format!("ipose-seg-fine-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&dir);
    let net = SegNetConfig {
        depth: true,
        depth_relief_wide: true,
        mask_fine: true,
        ..tiny_net()
    };
    assert_eq!(net.reliefs(), vec![RELIEF, RELIEF_WIDE]);
    assert_eq!(net.in_channels(), 3 + DEPTH_PLANES + 2);
    let mut tr = stream_trainer_with(&models, net.clone());
    tr.meta.total_steps = FINE_STEPS as u64;
    // The mask head takes the fused stride-8 features and the stride-4 ones.
    let mask1 = tr.varmap.data().lock().unwrap()["mask1.weight"]
        .as_tensor()
        .dims()
        .to_vec();
    assert_eq!(mask1, vec![16, 16 + 16, 3, 3]);
    let masks: Vec<f64> = (0..FINE_STEPS).map(|_| tr.step().unwrap().mask).collect();
    assert_loss_drops("mask_fine: mask loss", &masks);
    // The sidecar keeps both keys: a predictor rebuilds the same network and detects the same.
    assert_eq!(tr.meta.config.net, net);
    let img = ramp_image();
    let depth = table_with_box(img.width() as usize, img.height() as usize);
    assert_reloads_the_same(&mut tr, &dir, Modality::Rgbd, Some(&depth));
    let _ = std::fs::remove_dir_all(&dir);
}

/// The colour's contrast planes: a change of the light's gain and offset leaves them (nearly:
/// the ε under the standard deviation) as they are, a flat patch reads 0, an edge reads at
/// near full contrast once a few dozen grey levels high, and they commute with mirroring (test-time
/// flipping mirrors the input after them).
#[test]
fn the_contrast_planes_ignore_the_lights_gain_and_offset_and_commute_with_mirroring() {
    use ipose::nets::seg::input::{
        contrast_planes, normalise_image, CONTRAST_CLAMP, CONTRAST_PLANES,
    };
    let (w, h) = (40usize, 30usize);
    // A dim and a bright version of one scene: a grey step and a sinusoidal shading.
    let scene = |gain: f32, offset: f32| {
        image::RgbImage::from_fn(w as u32, h as u32, |x, y| {
            let base = if x < 20 { 60.0 } else { 140.0 } + 20.0 * ((y as f32) * 0.7).sin();
            let v = |k: f32| (gain * (base + k) + offset).round().clamp(0.0, 255.0) as u8;
            image::Rgb([v(0.0), v(10.0), v(-20.0)])
        })
    };
    let dim = contrast_planes(&normalise_image(&scene(0.5, 10.0)), w, h);
    let bright = contrast_planes(&normalise_image(&scene(1.2, 20.0)), w, h);
    assert_eq!(dim.len(), CONTRAST_PLANES * w * h);
    let worst = dim
        .iter()
        .zip(&bright)
        .map(|(a, b)| (a - b).abs())
        .fold(0f32, f32::max);
    // The raw inputs differ by up to ~1.6 normalised units; the contrast planes by little.
    let raw_gap = normalise_image(&scene(0.5, 10.0))
        .iter()
        .zip(&normalise_image(&scene(1.2, 20.0)))
        .map(|(a, b)| (a - b).abs())
        .fold(0f32, f32::max);
    eprintln!("contrast planes: dim vs bright differ by ≤ {worst:.3} (raw input {raw_gap:.3})");
    assert!(raw_gap > 1.0 && worst < 0.35, "{worst} (raw {raw_gap})");
    // At a plain step (x = 19 | 20, red channel) dark then bright at near full contrast
    // (4 of 9 columns on the other side: |z| = (4/9)/√(4/9·5/9) ≈ 0.89, less the ε's damping:
    // 0.77 for 80 grey levels, 0.86 for 190).
    let at = |p: &[f32], x: usize, y: usize| p[y * w + x];
    for (lo, hi) in [(40u8, 120u8), (30, 220)] {
        let step = image::RgbImage::from_fn(w as u32, h as u32, |x, _| {
            image::Rgb([if x < 20 { lo } else { hi }; 3])
        });
        let s = contrast_planes(&normalise_image(&step), w, h);
        let (l, r) = (at(&s, 19, 15), at(&s, 20, 15));
        assert!(l < -0.7 && r > 0.7, "step {lo}→{hi}: {l} {r}");
    }
    assert!(dim.iter().all(|v| v.abs() <= CONTRAST_CLAMP));
    // A flat image reads 0.
    let flat = image::RgbImage::from_pixel(w as u32, h as u32, image::Rgb([90, 120, 200]));
    assert!(contrast_planes(&normalise_image(&flat), w, h)
        .iter()
        .all(|v| v.abs() < 1e-4));
    // Mirroring before or after.
    let img = ramp_image();
    let (iw, ih) = (img.width() as usize, img.height() as usize);
    let mirrored = image::imageops::flip_horizontal(&img);
    let a = contrast_planes(&normalise_image(&img), iw, ih);
    let b = contrast_planes(&normalise_image(&mirrored), iw, ih);
    for c in 0..CONTRAST_PLANES {
        for y in 0..ih {
            for x in 0..iw {
                let (u, v) = (a[(c * ih + y) * iw + x], b[(c * ih + y) * iw + iw - 1 - x]);
                assert!((u - v).abs() < 1e-4, "plane {c} ({x}, {y}): {u} vs {v}");
            }
        }
    }
}

/// Steps of the runs of the networks with more colour planes.
const COLOUR_PLANE_STEPS: usize = 120;

/// A network with more colour planes (`net`, `key` on) takes them in its first layer, trains on
/// the stream, reloads the same, and an older sidecar without the key has none.
fn trains_and_reloads_with_colour_planes(
    net: SegNetConfig,
    key: &str,
    off: fn(&SegNetConfig) -> bool,
) {
    let models = builtin_models();
    let dir = std::env::temp_dir().join(format!("ipose-seg-{key}-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&dir);
    let channels = net.in_channels();
    assert!(channels > 3, "{key}: {channels}");
    let mut tr = stream_trainer_with(&models, net.clone());
    tr.meta.total_steps = COLOUR_PLANE_STEPS as u64;
    let enc1 = tr.varmap.data().lock().unwrap()["enc1.weight"]
        .as_tensor()
        .dims()
        .to_vec();
    assert_eq!(enc1[1], channels, "{key}: {enc1:?}");
    let losses: Vec<f64> = (0..COLOUR_PLANE_STEPS)
        .map(|_| tr.step().unwrap().total)
        .collect();
    assert_loss_drops(&format!("{key}: loss"), &losses);
    assert_eq!(tr.meta.config.net, net);
    assert_reloads_the_same(&mut tr, &dir, Modality::Rgb, None);
    let old: ipose::nets::seg::config::SegCheckpointMeta = serde_json::from_str(
        r#"{"obj_ids": [1], "names": ["ape"], "step": 10, "seed": 0, "history": [],
            "config": {"net": {}, "train": {}, "stream": {}}}"#,
    )
    .unwrap();
    assert!(off(&old.config.net), "{key}");
    let _ = std::fs::remove_dir_all(&dir);
}

#[test]
fn a_network_with_the_contrast_planes_trains_on_the_stream_and_reloads() {
    let net = SegNetConfig {
        rgb_contrast: true,
        ..tiny_net()
    };
    assert_eq!(net.in_channels(), 6);
    trains_and_reloads_with_colour_planes(net, "rgb_contrast", |n| !n.rgb_contrast);
}

#[test]
fn a_network_with_the_decoded_planes_trains_on_the_stream_and_reloads() {
    let net = SegNetConfig {
        rgb_decoded: true,
        ..tiny_net()
    };
    assert_eq!(net.in_channels(), 6);
    trains_and_reloads_with_colour_planes(net, "rgb_decoded", |n| !n.rgb_decoded);
}

/// The decoded planes (`[net] rgb_decoded`): after the colour and its contrast planes, each
/// value `v` as `v^2.2`, computed from the image as it is — so the darkest levels stay apart,
/// where the image decoded to 8 bits (`--seg-gamma 2.2`) merges them — and mirrored with it.
#[test]
fn the_decoded_planes_are_the_colour_in_linear_light_and_keep_the_darks_apart() {
    use ipose::nets::seg::config::net_input;
    use ipose::nets::seg::input::{INPUT_MEAN, INPUT_STD};
    use ipose::nets::seg::predict::decode_image;
    // Every level 0..=31 once per row, the three channels apart.
    let (w, h) = (32usize, 4usize);
    let img = image::RgbImage::from_fn(w as u32, h as u32, |x, y| {
        image::Rgb([x as u8, (x + 8 * y) as u8, 200 - x as u8])
    });
    let net = SegNetConfig {
        rgb_contrast: true,
        rgb_decoded: true,
        ..tiny_net()
    };
    assert_eq!(net.in_channels(), 9);
    let x = net_input(&net, &img, None, w, h).unwrap();
    assert_eq!(x.len(), 9 * w * h);
    let plane = w * h;
    let level = |u: f32| u * INPUT_STD + INPUT_MEAN;
    for c in 0..3 {
        for i in 0..plane {
            let v = level(x[c * plane + i]);
            let d = level(x[(6 + c) * plane + i]);
            assert!(
                (d - v.powf(2.2)).abs() < 1e-5,
                "plane {c}, pixel {i}: {d} vs {v}^2.2"
            );
        }
    }
    // The red channel's 32 darkest levels (row 0): distinct in the planes, 3 levels once
    // decoded to 8 bits.
    let distinct = |mut v: Vec<f32>| {
        v.sort_by(f32::total_cmp);
        v.dedup();
        v.len()
    };
    let planes = distinct((0..w).map(|i| x[6 * plane + i]).collect());
    let bytes = distinct(
        decode_image(&img, 2.2)
            .pixels()
            .take(w)
            .map(|p| p.0[0] as f32)
            .collect(),
    );
    eprintln!("levels 0–31: {planes} distinct in the decoded planes, {bytes} decoded to 8 bits");
    assert_eq!(planes, w);
    assert!(bytes < w / 4, "{bytes}");
    // Mirroring before or after.
    let m = net_input(&net, &image::imageops::flip_horizontal(&img), None, w, h).unwrap();
    for c in 6..9 {
        for y in 0..h {
            for i in 0..w {
                let (a, b) = (x[(c * h + y) * w + i], m[(c * h + y) * w + w - 1 - i]);
                assert!((a - b).abs() < 1e-6, "plane {c} ({i}, {y})");
            }
        }
    }
}

/// MixStyle: with every λ = 1 the identity; with λ = 0 and the batch swapped each image keeps
/// its own normalised pattern in the other's per-channel mean and standard deviation; the
/// gradient reaches the input; λ is drawn U-shaped (Beta(0.1, 0.1)) and the order is a
/// permutation.
#[test]
fn mixstyle_swaps_the_feature_statistics_and_keeps_the_content() {
    use candle_core::{Device, Tensor, Var};
    use ipose::nets::seg::net::{mix_style, StyleMix};
    use rand::SeedableRng;
    let (n, c, h, w) = (2usize, 3usize, 5usize, 7usize);
    let vals: Vec<f32> = (0..n * c * h * w)
        .map(|i| ((i * 37 % 11) as f32) * if i < c * h * w { 0.3 } else { 2.0 } + i as f32 * 0.01)
        .collect();
    let x = Var::from_tensor(&Tensor::from_vec(vals, (n, c, h, w), &Device::Cpu).unwrap()).unwrap();
    let stats = |t: &Tensor, i: usize, ch: usize| {
        let v: Vec<f32> = t
            .get(i)
            .unwrap()
            .get(ch)
            .unwrap()
            .flatten_all()
            .unwrap()
            .to_vec1()
            .unwrap();
        let m = v.iter().sum::<f32>() / v.len() as f32;
        let sd = (v.iter().map(|a| (a - m).powi(2)).sum::<f32>() / v.len() as f32).sqrt();
        (m, sd, v.iter().map(|a| (a - m) / sd).collect::<Vec<f32>>())
    };
    let same = mix_style(
        &x,
        &StyleMix {
            perm: vec![1, 0],
            lambda: vec![1.0, 1.0],
        },
    )
    .unwrap();
    let d = (&same - x.as_tensor())
        .unwrap()
        .abs()
        .unwrap()
        .max_all()
        .unwrap()
        .to_scalar::<f32>()
        .unwrap();
    assert!(d < 1e-3, "λ = 1 moved the features by {d}");
    let swapped = mix_style(
        &x,
        &StyleMix {
            perm: vec![1, 0],
            lambda: vec![0.0, 0.0],
        },
    )
    .unwrap();
    for ch in 0..c {
        for (i, j) in [(0, 1), (1, 0)] {
            let (m_out, sd_out, z_out) = stats(&swapped, i, ch);
            let (m_in, sd_in, _) = stats(x.as_tensor(), j, ch);
            let (_, _, z_own) = stats(x.as_tensor(), i, ch);
            assert!(
                (m_out - m_in).abs() < 1e-3 * (1.0 + m_in.abs()),
                "mean {m_out} vs {m_in}"
            );
            assert!(
                (sd_out - sd_in).abs() < 1e-3 * (1.0 + sd_in),
                "sd {sd_out} vs {sd_in}"
            );
            let dz = z_out
                .iter()
                .zip(&z_own)
                .map(|(a, b)| (a - b).abs())
                .fold(0f32, f32::max);
            assert!(dz < 1e-3, "pattern moved by {dz}");
        }
    }
    let g = swapped.sum_all().unwrap().backward().unwrap();
    let gx = g.get(&x).expect("a gradient reaches the input");
    assert!(
        gx.abs()
            .unwrap()
            .sum_all()
            .unwrap()
            .to_scalar::<f32>()
            .unwrap()
            > 0.0
    );
    let mut rng = rand::rngs::StdRng::seed_from_u64(3);
    let m = StyleMix::draw(2000, 0.1, &mut rng);
    let mut p = m.perm.clone();
    p.sort_unstable();
    assert_eq!(p, (0..2000).collect::<Vec<u32>>());
    assert!(
        m.perm
            .iter()
            .enumerate()
            .filter(|(i, &v)| *i as u32 != v)
            .count()
            > 1900
    );
    let mid = m
        .lambda
        .iter()
        .filter(|&&l| (0.1..=0.9).contains(&l))
        .count() as f64
        / 2000.0;
    let mean = m.lambda.iter().map(|&l| l as f64).sum::<f64>() / 2000.0;
    eprintln!(
        "Beta(0.1, 0.1): {:.1}% in 0.1–0.9, mean {mean:.3}",
        100.0 * mid
    );
    // Beta(0.1, 0.1) puts ~25% of its mass in 0.1–0.9 (a uniform λ would put 80%).
    assert!(mid < 0.35 && (mean - 0.5).abs() < 0.05, "{mid} {mean}");
    assert!(m.lambda.iter().all(|l| (0.0..=1.0).contains(l)));
}

/// Steps of the MixStyle network's run.
const MIXSTYLE_STEPS: usize = 100;

#[test]
fn a_network_trained_with_mixstyle_learns_and_its_config_is_checked() {
    let models = builtin_models();
    let mut tr = stream_trainer(&models, false);
    tr.meta.config.train.mixstyle_prob = 1.0;
    tr.meta.total_steps = MIXSTYLE_STEPS as u64;
    let losses: Vec<f64> = (0..MIXSTYLE_STEPS)
        .map(|_| tr.step().unwrap().total)
        .collect();
    assert_loss_drops("mixstyle: loss", &losses);
    for (p, a) in [(1.5, 0.1), (0.5, 0.0), (0.5, f64::NAN)] {
        let cfg = ipose::nets::seg::config::SegTrainConfig {
            mixstyle_prob: p,
            mixstyle_alpha: a,
            ..Default::default()
        };
        let e = cfg.validate().unwrap_err();
        assert!(e.contains("mixstyle"), "{e}");
    }
}

/// Share of the instance boxes of `n` stream images from a seed domain training never drew
/// whose most likely object class by the RoI classifier is their own.
fn roi_class_accuracy(tr: &SegTrainer, models: &[ipose::base::object::ObjectModel], n: u64) -> f64 {
    let cfg = &tr.meta.config;
    let gen = SegGenerator::new(SegGeneratorSpec {
        cfg: cfg.stream.clone(),
        width: cfg.net.input_width,
        height: cfg.net.input_height,
        k: ipose::base::camera::Intrinsics::default(),
        models,
        distractors: Vec::new(),
        backgrounds: Backgrounds::load(None).unwrap(),
        seed: 1234,
        depth: false,
        reliefs: Vec::new(),
        colour: Default::default(),
    })
    .unwrap();
    let (w, h) = (cfg.net.input_width, cfg.net.input_height);
    let (mut right, mut all) = (0usize, 0usize);
    for i in 0..n {
        let s = gen.sample(i).unwrap();
        if s.targets.is_empty() {
            continue;
        }
        let x =
            candle_core::Tensor::from_vec(s.input.clone(), (1, 3, h, w), &candle_core::Device::Cpu)
                .unwrap();
        let out = tr.net.dense(&x).unwrap();
        let rois: Vec<(usize, [f32; 4])> = s
            .targets
            .iter()
            .map(|t| (0, t.bbox.map(|v| v / ipose::nets::seg::net::STRIDE as f32)))
            .collect();
        let logits = tr.net.roi_class_logits(&out.features, &rois).unwrap();
        // As at inference: the most likely of the object classes (background is the last).
        let classes = logits.dim(1).unwrap() - 1;
        let best: Vec<u32> = logits
            .narrow(1, 0, classes)
            .unwrap()
            .argmax(1)
            .unwrap()
            .to_vec1()
            .unwrap();
        for (t, b) in s.targets.iter().zip(best) {
            all += 1;
            right += (b as usize == t.class) as usize;
        }
    }
    right as f64 / all.max(1) as f64
}

#[test]
fn a_roi_classifier_learns_the_classes_of_unseen_instances_and_relabels_the_detections() {
    let models = builtin_models();
    let net = SegNetConfig {
        input_width: 128,
        input_height: 96,
        channels: vec![8, 16, 32, 32],
        roi_classifier: true,
        roi_classifier_hidden: 64,
        ..Default::default()
    };
    let mut tr = stream_trainer_with(&models, net);
    tr.meta.config.train.steps = CLS_STEPS;
    tr.meta.config.train.warmup_steps = 10;
    let before = roi_class_accuracy(&tr, &models, 40);
    let hist: Vec<SegLosses> = (0..CLS_STEPS).map(|_| tr.step().unwrap()).collect();
    let avg = |r: std::ops::Range<usize>| {
        hist[r.clone()].iter().map(|h| h.cls).sum::<f64>() / r.len() as f64
    };
    let n = hist.len();
    let (a, b) = (avg(0..20), avg(n - 20..n));
    let after = roi_class_accuracy(&tr, &models, 40);
    eprintln!(
        "RoI class loss {a:.3} → {b:.3}; accuracy on unseen instances {before:.3} → {after:.3}"
    );
    assert!(
        b < CLS_MAX_LOSS_RATIO * a,
        "class loss {a:.3} → {b:.3} did not drop"
    );
    // Four objects: a guess is right a quarter of the time.
    assert!(
        after > CLS_MIN_ACCURACY,
        "accuracy {after:.3} on unseen instances"
    );
    // A network without one has no classifier to call; with one, inference re-labels: the
    // detections differ from the heatmap's own, and each detection's class is one the
    // classifier finds likely.
    let plain = stream_trainer(&models, false);
    assert!(plain
        .net
        .roi_class_logits(
            &plain
                .net
                .dense(
                    &candle_core::Tensor::zeros(
                        (1, 3, 48, 64),
                        candle_core::DType::F32,
                        &candle_core::Device::Cpu
                    )
                    .unwrap()
                )
                .unwrap()
                .features,
            &[(0, [0.0, 0.0, 2.0, 2.0])]
        )
        .is_err());
    let img = image::RgbImage::from_fn(160, 120, |x, y| {
        image::Rgb([(x * 3 % 256) as u8, (y * 5 % 256) as u8, 90])
    });
    tr.meta.config.train.score_threshold = 0.0;
    let relabelled = tr.predict(&img, None).unwrap();
    tr.meta.config.train.roi_rescore = false;
    let heat_only = tr.predict(&img, None).unwrap();
    assert!(!relabelled.is_empty() && !heat_only.is_empty());
    let key = |d: &[ipose::nets::seg::decode::Instance]| {
        d.iter()
            .map(|x| (x.class, x.score.to_bits()))
            .collect::<Vec<_>>()
    };
    assert_ne!(key(&relabelled), key(&heat_only));
    for w in relabelled.windows(2) {
        assert!(w[0].score >= w[1].score, "detections not sorted by score");
    }
}

/// Steps of the RoI classifier test, and the held-out accuracy it must beat: a guess is right
/// a quarter of the time, the untrained classifier 0.23; this run reaches 0.44.
const CLS_STEPS: u64 = 300;
const CLS_MIN_ACCURACY: f64 = 0.35;
/// The class loss must fall below this share of its start. Measured 0.70× on an AMD EPYC
/// (AVX2), the same with 1 and 3 threads; a classifier that does not learn stays near 1×.
/// 0.7 sat on the measured figure and failed there by rounding; 0.85 keeps a margin for
/// another CPU's vector path while a broken gradient still fails it.
const CLS_MAX_LOSS_RATIO: f64 = 0.85;

#[test]
fn a_checkpoint_config_without_the_newer_keys_has_none_of_their_parts() {
    // Sidecars written before the classifier existed lack the key: their networks have none.
    let cfg: SegNetConfig = serde_json::from_str(r#"{"input_width": 256}"#).unwrap();
    assert!(!cfg.roi_classifier);
    // Nor the depth relief plane, which is on by default for new configs: a depth network
    // of then takes 3 + 2 planes.
    let fresh: SegNetConfig = serde_json::from_str(r#"{"depth": true}"#).unwrap();
    assert!(fresh.depth_relief);
    assert_eq!(fresh.in_channels(), 6);
    let sidecar = |net: &str| {
        format!(
            r#"{{"obj_ids": [1], "names": ["ape"], "step": 10, "seed": 0, "history": [],
                "config": {{"net": {net}, "train": {{}}, "stream": {{}}}}}}"#
        )
    };
    let old: ipose::nets::seg::config::SegCheckpointMeta =
        serde_json::from_str(&sidecar(r#"{"depth": true}"#)).unwrap();
    assert!(!old.config.net.depth_relief);
    assert_eq!(old.config.net.in_channels(), 5);
    assert!(!old.config.net.depth_relief_wide);
    // Nor the stride-4 mask features: its mask head takes the fused features alone.
    assert!(!old.config.net.mask_fine);
    assert_eq!(old.config.net.mask_fine_channels(), 0);
    let fine: ipose::nets::seg::config::SegCheckpointMeta =
        serde_json::from_str(&sidecar(r#"{"depth": true, "mask_fine": true}"#)).unwrap();
    assert_eq!(fine.config.net.mask_fine_channels(), 32);
    let new: ipose::nets::seg::config::SegCheckpointMeta =
        serde_json::from_str(&sidecar(r#"{"depth": true, "depth_relief": true}"#)).unwrap();
    assert_eq!(new.config.net.in_channels(), 6);
    let wide: ipose::nets::seg::config::SegCheckpointMeta = serde_json::from_str(&sidecar(
        r#"{"depth": true, "depth_relief": true, "depth_relief_wide": true}"#,
    ))
    .unwrap();
    assert_eq!(wide.config.net.in_channels(), 7);
    // Without depth the key changes nothing.
    let rgb = SegNetConfig {
        depth: false,
        ..fresh
    };
    assert_eq!(rgb.in_channels(), 3);
    assert!(rgb.validate().is_ok());
    let p = ipose::nets::seg::net::init_varmap(&cfg, 3, 0).unwrap();
    assert!(!p
        .data()
        .lock()
        .unwrap()
        .keys()
        .any(|k| k.starts_with("cls")));
    let with = SegNetConfig {
        roi_classifier: true,
        ..cfg
    };
    let p = ipose::nets::seg::net::init_varmap(&with, 3, 0).unwrap();
    let names: Vec<String> = p.data().lock().unwrap().keys().cloned().collect();
    for k in [
        "cls1.weight",
        "cls2.weight",
        "cls_fc.weight",
        "cls_out.weight",
        "cls_out.bias",
    ] {
        assert!(names.iter().any(|n| n == k), "{k} missing");
    }
}

/// Test-time flipping averages each view with the other mirrored back, so it is exactly
/// mirror-equivariant: the flipped prediction on the mirror image is the mirror of the
/// flipped prediction on the image (same classes and scores, boxes mirrored, masks
/// mirrored). Without flipping the two differ, so the check can fail. Run at the network's
/// input size, where the input resampling is the identity.
#[test]
fn test_time_flipping_gives_the_mirror_of_its_detections_on_the_mirror_image() {
    let models = builtin_models();
    let net = SegNetConfig {
        depth: true,
        mask_fine: true,
        ..tiny_net()
    };
    let mut tr = stream_trainer_with(&models, net);
    tr.meta.total_steps = 30;
    for _ in 0..30 {
        tr.step().unwrap();
    }
    let (w, h) = (64usize, 48usize);
    let img = image::imageops::resize(&ramp_image(), w as u32, h as u32, image::imageops::Nearest);
    let depth = table_with_box(w, h);
    let depth_m: Vec<f32> = (0..w * h)
        .map(|i| depth[i / w * w + (w - 1 - i % w)])
        .collect();
    let mirrored = image::imageops::flip_horizontal(&img);
    let t = &mut tr.meta.config.train;
    (t.score_threshold, t.infer_scales) = (0.0, vec![1.0]);
    // Sorted by score, as detections come.
    let run = |tr: &SegTrainer, flip: bool| {
        let mut tr_flip = tr.meta.config.train.clone();
        tr_flip.infer_flip = flip;
        let cfg = SegConfig {
            train: tr_flip,
            ..tr.meta.config.clone()
        };
        let a = ipose::nets::seg::predict::predict(&tr.net, &cfg, &img, Some(&depth)).unwrap();
        let b =
            ipose::nets::seg::predict::predict(&tr.net, &cfg, &mirrored, Some(&depth_m)).unwrap();
        (a, b)
    };
    let (a, b) = run(&tr, true);
    assert!(a.len() >= 3, "{} detections", a.len());
    assert_eq!(a.len(), b.len());
    let (mut inter, mut union) = (0usize, 0usize);
    for (x, y) in a.iter().zip(&b) {
        assert_eq!(x.class, y.class);
        assert!(
            (x.score - y.score).abs() < 1e-5,
            "{} against {}",
            x.score,
            y.score
        );
        let mb = [
            w as f32 - y.bbox[2],
            y.bbox[1],
            w as f32 - y.bbox[0],
            y.bbox[3],
        ];
        for k in 0..4 {
            assert!(
                (x.bbox[k] - mb[k]).abs() < 1e-3,
                "{:?} against {:?}",
                x.bbox,
                mb
            );
        }
        // The mask mirrored back (pasting looks up pixel corners, not centres: a pixel's
        // column may differ).
        for i in 0..w * h {
            let (p, q) = (x.mask[i], y.mask[i / w * w + (w - 1 - i % w)]);
            inter += (p && q) as usize;
            union += (p || q) as usize;
        }
    }
    assert!(
        union > 0 && inter as f64 >= 0.8 * union as f64,
        "mask IoU {inter}/{union}"
    );
    // The mask logits themselves, for boxes anywhere: the mean of a box's logits in both
    // views is the mirror of the mirrored box's mean on the mirror image.
    let input = |im: &image::RgbImage, d: &[f32]| {
        let v =
            ipose::nets::seg::config::net_input(&tr.meta.config.net, im, Some(d), w, h).unwrap();
        let c = tr.meta.config.net.in_channels();
        tr.net
            .dense(&Tensor::from_vec(v, (1, c, h, w), &Device::Cpu).unwrap())
            .unwrap()
    };
    let (o, om) = (input(&img, &depth), input(&mirrored, &depth_m));
    let wf = (w / ipose::nets::seg::net::STRIDE) as f32;
    let boxes = [
        [0.5f32, 0.5, 3.0, 4.0],
        [2.25, 1.0, 7.5, 5.5],
        [4.0, 0.0, 8.0, 6.0],
    ];
    let mboxes: Vec<[f32; 4]> = boxes
        .iter()
        .map(|b| [wf - b[2], b[1], wf - b[0], b[3]])
        .collect();
    let mean = |a: &Tensor, b: &Tensor| ((a + b).unwrap() * 0.5).unwrap();
    let l = mean(
        &tr.net.masks(&o, 0, &boxes).unwrap(),
        &tr.net.masks_mirrored(&om, 0, &boxes).unwrap(),
    );
    let lm = mean(
        &tr.net.masks(&om, 0, &mboxes).unwrap(),
        &tr.net.masks_mirrored(&o, 0, &mboxes).unwrap(),
    );
    let diff = (l - ipose::nets::seg::net::mirror_w(&lm).unwrap())
        .unwrap()
        .abs()
        .unwrap()
        .flatten_all()
        .unwrap()
        .max(0)
        .unwrap()
        .to_scalar::<f32>()
        .unwrap();
    assert!(diff < 1e-4, "mask logits differ by {diff}");
    // Without flipping the network alone is not mirror-equivariant: the scores differ.
    let (a0, b0) = run(&tr, false);
    let gap = a0
        .iter()
        .zip(&b0)
        .map(|(x, y)| (x.score - y.score).abs())
        .fold(0f32, f32::max);
    assert!(gap > 1e-3, "unflipped scores agree to {gap}");
    // And flipping changes what the network finds.
    assert!(a
        .iter()
        .zip(&a0)
        .any(|(x, y)| (x.score - y.score).abs() > 1e-3));
}

/// The tiny network trained 30 steps on the stream, and a 64×48 test image for it: what the
/// inference-setting tests (decoding, mask refinement) run.
fn tiny_trained(models: &[ipose::base::object::ObjectModel]) -> (SegTrainer, image::RgbImage) {
    let mut tr = stream_trainer_with(models, tiny_net());
    tr.meta.total_steps = 30;
    for _ in 0..30 {
        tr.step().unwrap();
    }
    let img = image::imageops::resize(&ramp_image(), 64, 48, image::imageops::Nearest);
    (tr, img)
}

/// What `tr`'s network detects on `img` (every score kept) with one inference switch on and off
/// (`set` turns it): the pair the inference-setting tests compare.
fn predict_on_and_off(
    tr: &SegTrainer,
    img: &image::RgbImage,
    set: fn(&mut SegTrainConfig, bool),
) -> (
    Vec<ipose::base::detection::Instance>,
    Vec<ipose::base::detection::Instance>,
) {
    use ipose::nets::seg::predict::predict;
    let at = |on: bool| {
        let mut c = tr.meta.config.clone();
        c.train.score_threshold = 0.0;
        set(&mut c.train, on);
        predict(&tr.net, &c, img, None).unwrap()
    };
    (at(true), at(false))
}

/// The inference settings of the RGB segmentation network in `dir` as a pipeline loads it after
/// `set` changed the pipeline's overrides (what `eval --seg-gamma`, `--seg-refine` set).
fn loaded_train_config(
    models: &[ipose::base::object::ObjectModel],
    dir: &std::path::Path,
    set: &dyn Fn(&mut ipose::pipeline::Pipeline),
) -> anyhow::Result<SegTrainConfig> {
    let mut pipe = ipose::pipeline::Pipeline::new(models, dir);
    set(&mut pipe);
    Ok(pipe.segnet(Modality::Rgb)?.meta.config.train.clone())
}

/// An inference switch that is off in `tr`'s config: the network saved from `tr` loads with
/// it off, the pipeline override `set` (what an `eval`/`predict` flag sets) turns it on for
/// the loaded network, and an older sidecar without the key reads as off.
fn an_override_reaches_the_saved_network(
    models: &[ipose::base::object::ObjectModel],
    tr: &SegTrainer,
    tag: &str,
    set: &dyn Fn(&mut ipose::pipeline::Pipeline),
    get: fn(&SegTrainConfig) -> bool,
) {
    let dir = std::env::temp_dir().join(format!("ipose-seg-{tag}-{}", std::process::id()));
    tr.save(&dir).unwrap();
    assert!(
        !get(&loaded_train_config(models, &dir, &|_| {}).unwrap()),
        "{tag} on as saved"
    );
    assert!(
        get(&loaded_train_config(models, &dir, set).unwrap()),
        "{tag} not overridden"
    );
    std::fs::remove_dir_all(&dir).ok();
    let old: SegTrainConfig = serde_json::from_str("{}").unwrap();
    assert!(!get(&old), "{tag} on in an older sidecar");
}

/// The input decoding (`infer_gamma`): the network run with it on an image detects exactly
/// what it detects, without it, on that image decoded beforehand, and not what it detects on
/// the image as it is (so the decoding is applied, once); the levels follow `v^γ`; an older
/// sidecar without the key reads as 1 (as it is); a power out of range is refused, naming the
/// key.
#[test]
fn the_input_decoding_is_what_the_network_sees_and_older_sidecars_leave_images_as_they_are() {
    use ipose::nets::seg::predict::{decode_image, predict};
    let models = builtin_models();
    let (tr, img) = tiny_trained(&models);
    let cfg_at = |g: f32| {
        let mut c = tr.meta.config.clone();
        (c.train.score_threshold, c.train.infer_gamma) = (0.0, g);
        c
    };
    let decoded = decode_image(&img, 2.2);
    let with = predict(&tr.net, &cfg_at(2.2), &img, None).unwrap();
    let before = predict(&tr.net, &cfg_at(1.0), &decoded, None).unwrap();
    let plain = predict(&tr.net, &cfg_at(1.0), &img, None).unwrap();
    assert!(with.len() >= 3, "{} detections", with.len());
    assert_eq!(with.len(), before.len());
    for (x, y) in with.iter().zip(&before) {
        assert_eq!((x.class, x.score, x.bbox), (y.class, y.score, y.bbox));
        assert_eq!(x.mask, y.mask);
    }
    let moved = with
        .iter()
        .zip(&plain)
        .filter(|(x, y)| (x.score - y.score).abs() > 1e-4)
        .count();
    assert!(moved > 0, "decoding changed no detection's score");
    // Levels: black and white stay, mid grey darkens to (128/255)^2.2.
    let g = image::RgbImage::from_fn(3, 1, |x, _| image::Rgb([[0u8, 128, 255][x as usize]; 3]));
    let d = decode_image(&g, 2.2);
    let want = ((128.0f32 / 255.0).powf(2.2) * 255.0).round() as u8;
    assert_eq!(
        [
            d.get_pixel(0, 0).0[0],
            d.get_pixel(1, 0).0[0],
            d.get_pixel(2, 0).0[0]
        ],
        [0, want, 255]
    );
    // What `eval --seg-gamma` sets reaches the loaded network; the checkpoint's otherwise.
    let dir = std::env::temp_dir().join(format!("ipose-seg-gamma-{}", std::process::id()));
    tr.save(&dir).unwrap();
    let loaded =
        |set: &dyn Fn(&mut ipose::pipeline::Pipeline)| loaded_train_config(&models, &dir, set);
    assert_eq!(loaded(&|_| {}).unwrap().infer_gamma, 1.0);
    assert_eq!(
        loaded(&|p| p.seg.gamma = Some(2.2)).unwrap().infer_gamma,
        2.2
    );
    let e = loaded(&|p| p.seg.gamma = Some(9.0))
        .unwrap_err()
        .to_string();
    assert!(e.contains("infer_gamma"), "{e}");
    std::fs::remove_dir_all(&dir).ok();
    let old: SegTrainConfig = serde_json::from_str("{}").unwrap();
    assert_eq!(old.infer_gamma, 1.0);
    let bad = SegTrainConfig {
        infer_gamma: 0.0,
        ..Default::default()
    };
    assert!(bad.validate().unwrap_err().contains("infer_gamma"));
}

/// A disc of one colour family on a background of another, and a detector's mask of it that
/// is 4 px too large and off-centre: the refinement by colour re-draws it on the disc's edge
/// (IoU with the disc computed before and after), leaves everything farther than the band
/// from the mask's outline as it was, and leaves masks too small for a colour model, or of
/// another size than the image, unchanged.
#[test]
fn a_mask_too_large_is_redrawn_on_the_objects_edges_by_the_image_colours() {
    use ipose::base::mask::Mask;
    use ipose::nets::seg::refine::{refine_mask, RefineParams};
    let (w, h) = (160u32, 120u32);
    let mut rng = StdRng::seed_from_u64(7);
    let disc = |cx: f64, cy: f64, r: f64| {
        let mut m = Mask::new(w, h);
        for y in 0..h {
            for x in 0..w {
                let (dx, dy) = (x as f64 - cx, y as f64 - cy);
                m.data[(y * w + x) as usize] = dx * dx + dy * dy <= r * r;
            }
        }
        m
    };
    let truth = disc(80.0, 60.0, 25.0);
    let img = image::RgbImage::from_fn(w, h, |x, y| {
        let n = rng.random_range(0..40u8);
        if truth.get(x, y) {
            image::Rgb([190 + n, 70 + n, 30 + n / 2])
        } else {
            image::Rgb([30 + n, 100 + n, 140 + n])
        }
    });
    let mask = disc(81.5, 60.5, 29.0);
    let p = RefineParams::default();
    let refined = refine_mask(&img, &mask, &p);
    let (before, after) = (mask.iou(&truth), refined.iou(&truth));
    assert!(
        before < 0.8,
        "the test mask is already close: IoU {before:.3}"
    );
    assert!(
        after > 0.95 && after > before + 0.1,
        "IoU with the disc {before:.3} → {after:.3}"
    );
    // Nothing changes beyond the widest band around the mask's outline.
    let far = |x: u32, y: u32, inside: bool| {
        let d = ((x as f64 - 81.5).powi(2) + (y as f64 - 60.5).powi(2)).sqrt();
        if inside {
            d < 29.0 - p.band_max_px - 2.0
        } else {
            d > 29.0 + p.band_max_px + 2.0
        }
    };
    for y in 0..h {
        for x in 0..w {
            if far(x, y, true) {
                assert!(refined.get(x, y), "interior pixel ({x}, {y}) cleared");
            }
            if far(x, y, false) {
                assert!(!refined.get(x, y), "far pixel ({x}, {y}) set");
            }
        }
    }
    let mut two = Mask::new(w, h);
    two.data[(60 * w + 80) as usize] = true;
    two.data[(60 * w + 81) as usize] = true;
    assert_eq!(refine_mask(&img, &two, &p), two);
    let other = Mask::new(w / 2, h / 2);
    assert_eq!(refine_mask(&img, &other, &p), other);
}

/// With `infer_refine` the network's detections are its detections without it, each mask
/// re-drawn by `refine_instances` (boxes, classes, scores as they were), and at least one
/// mask changes; `Pipeline::seg_refine` (what `eval --seg-refine` sets) reaches the loaded
/// network, and an older sidecar without the key reads as off.
#[test]
fn mask_refinement_at_inference_redraws_the_networks_masks_and_nothing_else() {
    use ipose::nets::seg::refine::{refine_instances, RefineParams};
    let models = builtin_models();
    let (tr, img) = tiny_trained(&models);
    let (with, mut want) = predict_on_and_off(&tr, &img, |t, on| t.infer_refine = on);
    let plain = want.clone();
    refine_instances(&img, &mut want, &RefineParams::default());
    assert!(with.len() >= 3, "{} detections", with.len());
    assert_eq!(with.len(), want.len());
    for (x, y) in with.iter().zip(&want) {
        assert_eq!((x.class, x.score, x.bbox), (y.class, y.score, y.bbox));
        assert_eq!(x.mask, y.mask);
        assert_eq!(x.mask_pixels, x.mask.iter().filter(|&&b| b).count());
    }
    let changed = with
        .iter()
        .zip(&plain)
        .filter(|(x, y)| x.mask != y.mask)
        .count();
    assert!(changed > 0, "the refinement changed no mask");
    an_override_reaches_the_saved_network(
        &models,
        &tr,
        "refine",
        &|p| p.seg.refine = Some(true),
        |c| c.infer_refine,
    );
}

/// The saved weights of the RGB set in `dir`, by name.
fn saved_weights(path: &std::path::Path) -> std::collections::HashMap<String, Tensor> {
    candle_core::safetensors::load(path, &Device::Cpu).unwrap()
}

/// The largest difference between two weight maps of the same tensors.
fn weights_gap(
    a: &std::collections::HashMap<String, Tensor>,
    b: &std::collections::HashMap<String, Tensor>,
) -> f32 {
    assert_eq!(a.len(), b.len());
    a.iter()
        .map(|(k, x)| {
            (x - &b[k])
                .unwrap()
                .abs()
                .unwrap()
                .flatten_all()
                .unwrap()
                .max(0)
                .unwrap()
                .to_scalar::<f32>()
                .unwrap()
        })
        .fold(0f32, f32::max)
}

/// Weight averaging (`average_from`): a run writes its late snapshots, its saved network is
/// their mean (computed here from the files), its training is that of a run without it (the
/// last snapshot is the plain run's network, byte for byte), a resume continues from the raw
/// weights (and says so when they are missing), any window can be averaged after the run,
/// and a fraction out of range is refused naming the key.
#[test]
fn weight_averaging_makes_the_network_the_mean_of_its_late_snapshots_and_trains_as_without() {
    use ipose::nets::common::average::{list_snapshots, snapshot_path};
    use ipose::nets::common::budget::Budget;
    use ipose::nets::seg::run::run;
    let models = builtin_models();
    let dir = std::env::temp_dir().join(format!("ipose-seg-average-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&dir);
    let (avg, plain) = (dir.join("avg"), dir.join("plain"));
    let mut a = stream_trainer(&models, false);
    (
        a.meta.config.train.average_from,
        a.meta.config.train.average_every,
    ) = (0.5, 2);
    // A stale snapshot of an earlier run in the folder must not be averaged in.
    std::fs::create_dir_all(a.snapshot_dir(&avg)).unwrap();
    std::fs::write(snapshot_path(&a.snapshot_dir(&avg), 5), b"stale").unwrap();
    let ra = run(&mut a, Budget::Steps(8), &avg, &mut |_| {}).unwrap();
    let mut b = stream_trainer(&models, false);
    let rb = run(&mut b, Budget::Steps(8), &plain, &mut |_| {}).unwrap();
    assert_eq!(rb.averaged, None);
    let info = ra.averaged.expect("an averaged network");
    assert_eq!((info.from_step, info.to_step, info.snapshots), (4, 8, 3));
    let snaps = list_snapshots(&a.snapshot_dir(&avg)).unwrap();
    assert_eq!(
        snaps.iter().map(|(s, _)| *s).collect::<Vec<_>>(),
        vec![4, 6, 8]
    );
    assert_eq!(
        std::fs::read(&snaps[2].1).unwrap(),
        std::fs::read(plain.join("segnet_rgb.safetensors")).unwrap(),
        "averaging changed the training"
    );
    // The saved network is the mean of the three snapshots.
    let loaded: Vec<_> = snaps.iter().map(|(_, p)| saved_weights(p)).collect();
    let mean: std::collections::HashMap<String, Tensor> = loaded[0]
        .keys()
        .map(|k| {
            let s = ((&loaded[0][k] + &loaded[1][k]).unwrap() + &loaded[2][k]).unwrap();
            (k.clone(), (s / 3.0).unwrap())
        })
        .collect();
    let saved = saved_weights(&avg.join("segnet_rgb.safetensors"));
    assert!(weights_gap(&saved, &mean) < 1e-6);
    let moved = weights_gap(&saved, &loaded[2]);
    assert!(moved > 1e-4, "the mean is the last weights ({moved})");
    // The predictor loads the averaged network; the sidecar says what it is.
    let p = ipose::nets::seg::predict::SegPredictor::load(&avg, Modality::Rgb).unwrap();
    assert_eq!(p.meta.averaged, Some(info));
    // A resume continues from the raw weights …
    let mut c = stream_trainer(&models, false);
    c.meta.config.train.average_from = 0.5;
    c.resume(&avg).unwrap();
    let raw = ipose::nets::common::checkpoint::varmap_bytes(&c.varmap).unwrap();
    assert_eq!(raw, std::fs::read(&snaps[2].1).unwrap());
    // … and is refused, naming the file, without them.
    let kept = dir.join("kept.safetensors");
    std::fs::rename(&snaps[2].1, &kept).unwrap();
    let e = format!(
        "{:#}",
        stream_trainer(&models, false).resume(&avg).unwrap_err()
    );
    assert!(e.contains("step_00000008"), "{e}");
    std::fs::rename(&kept, &snaps[2].1).unwrap();
    // Any window after the run: one step is its raw weights, the run's window its network.
    use ipose::nets::seg::train::write_averaged_set;
    let one = dir.join("one");
    let w = write_averaged_set(&avg, false, 8, 8, &one).unwrap();
    assert_eq!((w.from_step, w.to_step, w.snapshots), (8, 8, 1));
    let one_w = saved_weights(&one.join("segnet_rgb.safetensors"));
    assert!(weights_gap(&one_w, &loaded[2]) == 0.0);
    let again = dir.join("again");
    write_averaged_set(&avg, false, 0, 100, &again).unwrap();
    assert!(
        weights_gap(
            &saved_weights(&again.join("segnet_rgb.safetensors")),
            &saved
        ) < 1e-6
    );
    let e = write_averaged_set(&avg, false, 9, 100, &dir.join("none")).unwrap_err();
    assert!(e.to_string().contains("no snapshots"), "{e}");
    // A fraction out of range is refused.
    let bad = SegTrainConfig {
        average_from: 1.0,
        ..Default::default()
    };
    assert!(bad.validate().unwrap_err().contains("average_from"));
    let _ = std::fs::remove_dir_all(&dir);
}

/// With `infer_mask_box` each detection's box is its mask's tight box, and everything else
/// is what the network gives without it; `Pipeline::seg_mask_box` (what `eval --seg-mask-box`
/// sets) reaches the loaded network, and an older sidecar without the key reads as off.
#[test]
fn the_mask_box_is_each_detections_box_and_nothing_else_changes() {
    use ipose::base::detection::mask_box;
    // The tight box on a hand-made mask: pixels (2..=4, 1..=2) of a 6 × 4 mask.
    let mut m = vec![false; 24];
    for (x, y) in [(2, 1), (4, 2), (3, 2)] {
        m[y * 6 + x] = true;
    }
    assert_eq!(mask_box(&m, 6), Some([2.0, 1.0, 5.0, 3.0]));
    assert_eq!(mask_box(&[false; 24], 6), None);
    let models = builtin_models();
    let (tr, img) = tiny_trained(&models);
    let (with, without) = predict_on_and_off(&tr, &img, |t, on| t.infer_mask_box = on);
    assert!(with.len() >= 3, "{} detections", with.len());
    assert_eq!(with.len(), without.len());
    let mut moved = 0;
    for (x, y) in with.iter().zip(&without) {
        assert_eq!((x.class, x.score), (y.class, y.score));
        assert_eq!(x.mask, y.mask);
        let tight = mask_box(&x.mask, img.width() as usize).unwrap_or(y.bbox);
        assert_eq!(x.bbox, tight);
        moved += (x.bbox != y.bbox) as usize;
    }
    assert!(moved > 0, "no box changed");
    an_override_reaches_the_saved_network(
        &models,
        &tr,
        "maskbox",
        &|p| p.seg.mask_box = Some(true),
        |c| c.infer_mask_box,
    );
}

/// The soft suppression across classes (`infer_cross_class`): on hand-made detections of a
/// 10×10 image, a detection whose mask overlaps a better one of another class by more than
/// 0.5 is scored × (1 − IoU), while one of the same class and ones of other classes that
/// overlap by 0.5 or less keep their scores; once lowered, it ranks below a detection it
/// outscored before, which lowers it again and keeps its own score (soft-NMS's greedy order);
/// nothing is dropped, best first afterwards. On
/// a trained network the key changes scores only, never raises one; `eval
/// --seg-cross-class` reaches the saved network, and an older sidecar reads as off.
#[test]
fn detections_of_one_object_as_two_classes_rank_the_weaker_class_lower_and_nothing_is_dropped() {
    use ipose::base::detection::Instance;
    use ipose::nets::seg::predict::{suppress_across_classes, CROSS_CLASS_IOU};
    let w = 10usize;
    // A filled rectangle [x0, x1) × [y0, y1) as a detection.
    let det = |class: usize, score: f32, (x0, y0, x1, y1): (usize, usize, usize, usize)| {
        let mut mask = vec![false; w * w];
        for y in y0..y1 {
            for x in x0..x1 {
                mask[y * w + x] = true;
            }
        }
        let bbox = [x0 as f32, y0 as f32, x1 as f32, y1 as f32];
        Instance::from_mask(class, score, bbox, mask)
    };
    let mut found = vec![
        // The best: 16 pixels.
        det(0, 0.9, (0, 0, 4, 4)),
        // Another class on it: IoU 12/16 = 0.75.
        det(1, 0.8, (0, 0, 4, 3)),
        // Its own class on it (0.75; per-class NMS's business), 0.5 or less with the others.
        det(0, 0.7, (0, 1, 4, 4)),
        // Another class beside it: IoU 8/24 = 0.33.
        det(2, 0.6, (2, 0, 6, 4)),
        // 0.5 with the best, 8/12 = 0.67 with the second once that is lowered.
        det(2, 0.5, (0, 0, 4, 2)),
        // Alone.
        det(3, 0.4, (6, 6, 10, 10)),
    ];
    suppress_across_classes(&mut found, w, CROSS_CLASS_IOU);
    let scores: Vec<(usize, f32)> = found.iter().map(|d| (d.class, d.score)).collect();
    let lowered = 0.8 * (1.0 - 0.75) * (1.0 - 8.0 / 12.0);
    let want = [
        (0, 0.9),
        (0, 0.7),
        (2, 0.6),
        (2, 0.5),
        (3, 0.4),
        (1, lowered),
    ];
    assert_eq!(scores.len(), want.len(), "{scores:?}");
    for ((c, s), (wc, ws)) in scores.iter().zip(want) {
        assert!(*c == wc && (s - ws).abs() < 1e-6, "{scores:?} ≠ {want:?}");
    }
    let models = builtin_models();
    let (tr, img) = tiny_trained(&models);
    let (with, without) = predict_on_and_off(&tr, &img, |t, on| t.infer_cross_class = on);
    assert!(without.len() >= 3, "{} detections", without.len());
    assert_eq!(with.len(), without.len());
    assert!(with.windows(2).all(|p| p[0].score >= p[1].score));
    for x in &with {
        let y = without
            .iter()
            .find(|y| (y.class, y.bbox) == (x.class, x.bbox))
            .expect("a detection of its own");
        assert_eq!(x.mask, y.mask);
        assert!(x.score <= y.score, "{} > {}", x.score, y.score);
    }
    an_override_reaches_the_saved_network(
        &models,
        &tr,
        "crossclass",
        &|p| p.seg.cross_class = Some(true),
        |c| c.infer_cross_class,
    );
}

/// With `infer_refine_score` each refined detection's score is its score without the key
/// times its mask's agreement with the image (the IoU of the mask before and after the
/// refinement), the detections re-sorted by it, everything else unchanged; at least one score
/// falls; without the refinement the key does nothing; `Pipeline::seg`'s `refine_score` (what
/// `eval --seg-refine-score` sets) reaches the loaded network, and an older sidecar without
/// the key reads as off.
#[test]
fn the_refinement_score_is_each_masks_agreement_with_the_image_and_nothing_else_changes() {
    use ipose::nets::seg::predict::predict;
    use ipose::nets::seg::refine::mask_agreement;
    // The IoU of two hand-made masks: 2 pixels shared of 4 set in either.
    let a = [true, true, true, false, false];
    let b = [false, true, true, true, false];
    assert!((mask_agreement(&a, &b) - 0.5).abs() < 1e-6);
    assert_eq!(mask_agreement(&a, &a), 1.0);
    assert_eq!(mask_agreement(&[false; 5], &[false; 5]), 1.0);
    let models = builtin_models();
    let (tr, img) = tiny_trained(&models);
    let cfg_at = |refine: bool, score: bool| {
        let mut c = tr.meta.config.clone();
        c.train.score_threshold = 0.0;
        (c.train.infer_refine, c.train.infer_refine_score) = (refine, score);
        c
    };
    let with = predict(&tr.net, &cfg_at(true, true), &img, None).unwrap();
    let refined = predict(&tr.net, &cfg_at(true, false), &img, None).unwrap();
    let raw = predict(&tr.net, &cfg_at(false, false), &img, None).unwrap();
    assert!(with.len() >= 3, "{} detections", with.len());
    assert_eq!(with.len(), refined.len());
    assert!(with.windows(2).all(|p| p[0].score >= p[1].score));
    let mut lowered = 0;
    for x in &with {
        // The same detection without the key: its class and box (unique per detection).
        let i = refined
            .iter()
            .position(|y| (y.class, y.bbox) == (x.class, x.bbox))
            .expect("a detection of its own");
        let (y, r) = (&refined[i], &raw[i]);
        assert_eq!(x.mask, y.mask);
        let want = y.score * mask_agreement(&r.mask, &y.mask);
        assert!(
            (x.score - want).abs() <= 1e-6 * y.score,
            "{} ≠ {want}",
            x.score
        );
        lowered += (x.score < y.score) as usize;
    }
    assert!(lowered > 0, "no score changed");
    let off = predict(&tr.net, &cfg_at(false, true), &img, None).unwrap();
    assert_eq!(off.len(), raw.len());
    for (x, y) in off.iter().zip(&raw) {
        assert_eq!((x.class, x.score, x.bbox), (y.class, y.score, y.bbox));
    }
    an_override_reaches_the_saved_network(
        &models,
        &tr,
        "refinescore",
        &|p| p.seg.refine_score = Some(true),
        |c| c.infer_refine_score,
    );
}
