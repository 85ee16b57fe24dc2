//! The coordinate-training sample stream: fresh samples, correct targets, occluded pixels out
//! of the loss, augmentation that keeps targets and masks aligned, a stream that is a function
//! of its seed (whatever the number of workers), and training on it that learns and resumes
//! exactly.

use std::collections::HashSet;
use std::sync::Arc;

use ipose::data::appearance::AppearanceConfig;
use ipose::data::builtin::builtin_models;
use ipose::data::model_info::find_model;
use ipose::data::synth::Backgrounds;
use ipose::data::ObjectModel;
use ipose::nets::common::schedule::LrSchedule;
use ipose::nets::coord::crops::CoordNorm;
use ipose::nets::coord::net::{CoordNetConfig, Modality};
use ipose::nets::coord::stream::{CoordStream, Generator, GeneratorSpec, SampleKind, StreamConfig};
use ipose::nets::coord::train::{
    loss_symmetries, stream_pools, CoordConfig, CoordTrainer, TrainConfig,
};
use ipose::render::{RenderItem, RenderOptions, Renderer};

const SIZE: usize = 32;

fn generator(
    models: &[ObjectModel],
    name: &str,
    modality: Modality,
    cfg: StreamConfig,
    seed: u64,
) -> Generator {
    generator_with(models, name, modality, cfg, seed, false)
}

/// [`generator`], with the mask as an input plane or not (`[net] mask_plane`).
fn generator_with(
    models: &[ObjectModel],
    name: &str,
    modality: Modality,
    cfg: StreamConfig,
    seed: u64,
    mask_plane: bool,
) -> Generator {
    let target = find_model(models, name).unwrap();
    Generator::new(GeneratorSpec {
        cfg,
        modality,
        size: SIZE,
        padding: 0.15,
        mask_plane,
        occlusion_prob: 0.6,
        seed,
        k: Default::default(),
        models,
        target,
        syms: loss_symmetries(target).unwrap(),
        backgrounds: Backgrounds::load(None).unwrap(),
        dataset: None,
        detections: None,
    })
    .unwrap()
}

fn bits(v: &[f32]) -> Vec<u32> {
    v.iter().map(|f| f.to_bits()).collect()
}

#[test]
fn the_stream_never_repeats_a_sample() {
    let models = builtin_models();
    let g = generator(&models, "block", Modality::Rgb, StreamConfig::default(), 3);
    let mut seen = HashSet::new();
    for i in 0..300 {
        let s = g.sample(i).unwrap();
        assert!(
            seen.insert(bits(&s.input)),
            "sample {i} repeats an earlier one"
        );
    }
    // Validation samples come from another seed domain: none equals a training sample.
    for i in 0..50 {
        let v = g.validation_sample(i, false).unwrap();
        assert!(
            !seen.contains(&bits(&v.input)),
            "validation sample {i} is a training sample"
        );
    }
}

/// Target coordinates, moved by the sample's pose and projected with its crop intrinsics, land
/// on the pixel that carries them; loss pixels are visible pixels; in occluded samples the
/// pixels that an occluder hides are out of the loss.
#[test]
fn targets_reproject_onto_their_pixels_and_occluded_pixels_are_out_of_the_loss() {
    let models = builtin_models();
    for name in ["horn", "bottle"] {
        let g = generator(&models, name, Modality::Rgbd, StreamConfig::default(), 7);
        let model = find_model(&models, name).unwrap();
        let norm = CoordNorm::of(model);
        let plane = SIZE * SIZE;
        let (mut checked, mut hidden_total, mut worst) = (0usize, 0usize, 0f64);
        let mut r = Renderer::new();
        for i in 0..40 {
            let x = g.inspect(i, SampleKind::ValOccluded).unwrap();
            let (pose, k) = (x.pose.unwrap(), x.k.unwrap());
            let s = &x.sample;
            for o in 0..plane {
                if s.mask[o] < 0.5 {
                    continue;
                }
                assert!(
                    x.visible[o],
                    "sample {i}: loss pixel {o} is not a visible pixel"
                );
                let n = [0, 1, 2].map(|a| s.targets[a * plane + o]);
                let p = norm.denormalize(&n);
                let pc = pose * nalgebra::Point3::new(p[0] as f64, p[1] as f64, p[2] as f64);
                let uv = k.project(&pc).unwrap();
                let (u, v) = ((o % SIZE) as f64, (o / SIZE) as f64);
                let e = ((uv.x - u).powi(2) + (uv.y - v).powi(2)).sqrt();
                worst = worst.max(e);
                checked += 1;
            }
            // Pixels of the target alone that the scene does not show are occluded: none of
            // them may be in the loss.
            let item = [RenderItem {
                mesh: &model.mesh,
                pose,
                label: 1,
            }];
            r.render(&item, &k, &RenderOptions::default());
            for o in 0..plane {
                let (u, v) = ((o % SIZE) as u32, (o / SIZE) as u32);
                if r.label(u, v) == 1 && !x.visible[o] {
                    hidden_total += 1;
                    assert!(
                        s.mask[o] < 0.5,
                        "sample {i}: occluded pixel {o} is in the loss"
                    );
                }
            }
        }
        assert!(checked > 2000, "{name}: only {checked} loss pixels checked");
        // Crops rendered below network size are upsampled (nearest): up to a pixel of it.
        assert!(
            worst < 2.0,
            "{name}: a target reprojects {worst:.2} px from its pixel"
        );
        assert!(
            hidden_total > 100,
            "{name}: occluded samples hid only {hidden_total} pixels"
        );
    }
}

#[test]
fn appearance_augmentation_keeps_targets_and_masks_aligned() {
    let models = builtin_models();
    let plain = StreamConfig {
        appearance: AppearanceConfig::none(),
        ..Default::default()
    };
    let a = generator(&models, "pebble", Modality::Rgb, StreamConfig::default(), 9);
    let b = generator(&models, "pebble", Modality::Rgb, plain, 9);
    let mut differ = 0;
    for i in 0..30 {
        let (sa, sb) = (a.sample(i).unwrap(), b.sample(i).unwrap());
        assert_eq!(
            bits(&sa.targets),
            bits(&sb.targets),
            "sample {i}: targets moved"
        );
        assert_eq!(
            bits(&sa.mask),
            bits(&sb.mask),
            "sample {i}: loss mask moved"
        );
        // The input is zero exactly outside the same input mask.
        let plane = SIZE * SIZE;
        for o in 0..plane {
            let za = (0..3).all(|c| sa.input[c * plane + o] == 0.0);
            let zb = (0..3).all(|c| sb.input[c * plane + o] == 0.0);
            if sa.mask[o] > 0.5 {
                assert!(!(za && zb), "sample {i}: a loss pixel has no input");
            }
        }
        differ += (sa.input != sb.input) as usize;
    }
    assert!(
        differ >= 25,
        "appearance changed only {differ} of 30 inputs"
    );
}

#[test]
fn the_same_seed_gives_the_same_stream_for_any_number_of_workers() {
    let models = builtin_models();
    let g = Arc::new(generator(
        &models,
        "block",
        Modality::Rgbd,
        StreamConfig::default(),
        5,
    ));
    let direct: Vec<_> = (100..140).map(|i| g.sample(i).unwrap()).collect();
    for workers in [0, 1, 3] {
        let mut st = CoordStream::start(g.clone(), 100, workers);
        for (j, d) in direct.iter().enumerate() {
            let s = st.take().unwrap();
            assert_eq!(
                bits(&s.input),
                bits(&d.input),
                "{workers} workers: sample {j} differs"
            );
            assert_eq!(bits(&s.targets), bits(&d.targets));
        }
    }
    let other = generator(&models, "block", Modality::Rgbd, StreamConfig::default(), 6);
    assert_ne!(
        bits(&other.sample(100).unwrap().input),
        bits(&direct[0].input)
    );
}

fn tiny() -> CoordConfig {
    CoordConfig {
        net: CoordNetConfig {
            input_size: SIZE,
            channels: vec![8, 16, 16, 32, 32],
            fc: 32,
            ..Default::default()
        },
        train: TrainConfig {
            batch_size: 8,
            steps: 400,
            lr: 3e-3,
            val_size: 24,
            warmup_steps: 10,
            ..Default::default()
        },
        stream: StreamConfig {
            workers: 1,
            ..Default::default()
        },
    }
}

fn trainer(cfg: &CoordConfig, models: &[ObjectModel], seed: u64) -> CoordTrainer {
    let mut g = generator(models, "block", Modality::Rgb, cfg.stream.clone(), seed);
    g.mask_plane = cfg.net.mask_plane;
    let pools = stream_pools(Arc::new(g), cfg.train.val_size).unwrap();
    let model = find_model(models, "block").unwrap();
    CoordTrainer::new(cfg.clone(), model, Modality::Rgb, pools, seed).unwrap()
}

/// Trains `tr` for `steps`: the mean loss of its first and last 10 steps and the held-out
/// inlier rate before and after.
fn learn(tr: &mut CoordTrainer, steps: u64) -> (f64, f64, f64, f64) {
    let v0 = tr.validate().unwrap().unwrap();
    let losses: Vec<f64> = (0..steps).map(|_| tr.step().unwrap()).collect();
    let v1 = tr.validate().unwrap().unwrap();
    let first = losses[..10].iter().sum::<f64>() / 10.0;
    let last = losses[losses.len() - 10..].iter().sum::<f64>() / 10.0;
    (first, last, v0, v1)
}

#[test]
fn training_on_the_stream_learns_and_resumes_exactly() {
    ipose::util::tune_allocator();
    let models = builtin_models();
    let cfg = tiny();
    let mut tr = trainer(&cfg, &models, 1);
    let (first, last, v0, v1) = learn(&mut tr, cfg.train.steps);
    eprintln!(
        "stream training: loss {first:.4} → {last:.4} ({:.2}×), inlier rate {v0:.3} → {v1:.3}",
        last / first
    );
    assert!(last < 0.6 * first, "loss {first:.4} → {last:.4}");
    assert!(v1 > v0 + 0.1, "held-out inlier rate {v0:.3} → {v1:.3}");

    // Interrupted after 5 steps and resumed: the same losses as 10 uninterrupted steps.
    let mut c = tiny();
    c.train.steps = 10;
    let dir = std::env::temp_dir().join(format!("ipose-stream-resume-{}", std::process::id()));
    let mut a = trainer(&c, &models, 4);
    let la: Vec<f64> = (0..10).map(|_| a.step().unwrap()).collect();
    let mut b = trainer(&c, &models, 4);
    let mut lb: Vec<f64> = (0..5).map(|_| b.step().unwrap()).collect();
    b.save(&dir).unwrap();
    drop(b);
    let mut d = trainer(&c, &models, 4);
    d.resume(&dir).unwrap();
    lb.extend((0..5).map(|_| d.step().unwrap()));
    assert_eq!(la, lb, "resumed stream training differs");
    let _ = std::fs::remove_dir_all(&dir);
}

#[test]
fn learning_rate_warms_up_then_decays() {
    let t = TrainConfig {
        lr: 1e-3,
        warmup_steps: 10,
        min_lr_factor: 0.1,
        lr_schedule: LrSchedule::Cosine,
        ..Default::default()
    };
    assert!((t.lr_at(0, 110) - 1e-4).abs() < 1e-12);
    assert!((t.lr_at(9, 110) - 1e-3).abs() < 1e-12);
    assert!((t.lr_at(10, 110) - 1e-3).abs() < 1e-12);
    assert!((t.lr_at(60, 110) - 0.55e-3).abs() < 1e-9);
    assert!((t.lr_at(110, 110) - 1e-4).abs() < 1e-12);
    let c = TrainConfig {
        lr_schedule: LrSchedule::Constant,
        ..t
    };
    assert_eq!(c.lr_at(100, 110), 1e-3);
}

/// The visible-mask targets: 1 exactly on the loss pixels (the object inside the input mask),
/// 0 on the input mask's other pixels (where a leaking mask took in a neighbour or the
/// background), −1 outside the input mask, where the input is blank; leaking masks give
/// such pixels.
#[test]
fn visible_mask_targets_mark_the_input_masks_pixels_that_are_not_the_object() {
    let models = builtin_models();
    let cfg = StreamConfig {
        mask_neighbour_prob: 1.0,
        ..Default::default()
    };
    let g = generator(&models, "block", Modality::Rgb, cfg, 5);
    let plane = SIZE * SIZE;
    let (mut not_object, mut object) = (0usize, 0usize);
    for i in 0..40 {
        let s = g.sample(i).unwrap();
        assert_eq!(s.fg.len(), plane);
        for p in 0..plane {
            let f = s.fg[p];
            assert!([-1.0, 0.0, 1.0].contains(&f), "sample {i}: target {f}");
            assert_eq!(f == 1.0, s.mask[p] > 0.5, "sample {i}, pixel {p}");
            if f < 0.0 {
                assert!(
                    (0..3).all(|c| s.input[c * plane + p] == 0.0),
                    "sample {i}: pixel {p} outside the input mask is not blank"
                );
            }
            not_object += (f == 0.0) as usize;
            object += (f == 1.0) as usize;
        }
    }
    assert!(
        not_object * 20 > object,
        "{not_object} input-mask pixels off the object against {object} on it"
    );
}

/// A network with the visible-mask head learns it on the stream: on held-out samples its
/// balanced accuracy on the input masks' pixels rises from chance (the head starts near
/// zero) well above it, while the coordinate loss still drops.
#[test]
fn the_visible_mask_head_learns_to_tell_the_object_from_a_leaking_mask() {
    use candle_core::{Device, Module, Tensor};
    ipose::util::tune_allocator();
    let models = builtin_models();
    let mut cfg = tiny();
    cfg.net.visible_mask = true;
    cfg.train.steps = 800;
    cfg.stream.mask_neighbour_prob = 0.5;
    cfg.stream.mask_box_prob = 0.2;
    // A stronger weight than the default, so that the tiny network learns the head in
    // seconds.
    cfg.train.visible_weight = 1.0;
    let mut tr = trainer(&cfg, &models, 2);
    let g = generator(&models, "block", Modality::Rgb, cfg.stream.clone(), 2);
    let held: Vec<_> = (0..48)
        .map(|i| g.validation_sample(i, true).unwrap())
        .collect();
    let accuracy = |tr: &CoordTrainer| {
        tr.sync().unwrap();
        let plane = SIZE * SIZE;
        let (mut tp, mut pos, mut tn, mut neg) = (0usize, 0usize, 0usize, 0usize);
        for s in &held {
            let x = Tensor::from_vec(s.input.clone(), (1, 3, SIZE, SIZE), &Device::Cpu).unwrap();
            let y = tr.net.forward(&x).unwrap().flatten_all().unwrap();
            let y = y.to_vec1::<f32>().unwrap();
            assert_eq!(y.len(), 4 * plane);
            for p in 0..plane {
                let seen = y[3 * plane + p] >= 0.0;
                if s.fg[p] == 1.0 {
                    (pos, tp) = (pos + 1, tp + seen as usize);
                } else if s.fg[p] == 0.0 {
                    (neg, tn) = (neg + 1, tn + !seen as usize);
                }
            }
        }
        assert!(pos > 0 && neg > 0, "{pos} object and {neg} other pixels");
        0.5 * (tp as f64 / pos as f64 + tn as f64 / neg as f64)
    };
    let a0 = accuracy(&tr);
    let losses: Vec<f64> = (0..cfg.train.steps).map(|_| tr.step().unwrap()).collect();
    let a1 = accuracy(&tr);
    let first = losses[..10].iter().sum::<f64>() / 10.0;
    let last = losses[losses.len() - 10..].iter().sum::<f64>() / 10.0;
    eprintln!(
        "visible-mask head: balanced accuracy {a0:.3} → {a1:.3}, loss {first:.4} → {last:.4}"
    );
    assert!(
        a1 > 0.75 && a1 > a0 + 0.15,
        "balanced accuracy {a0:.3} → {a1:.3}"
    );
    assert!(last < 0.7 * first, "loss {first:.4} → {last:.4}");
}

/// A 96×80 frame of a fixed pixel pattern and a 30×36 rectangular mask on it.
fn patterned_frame() -> (ipose::data::bop::Frame, ipose::base::mask::Mask) {
    let (w, h) = (96u32, 80u32);
    let mut rgb = image::RgbImage::new(w, h);
    for (i, p) in rgb.pixels_mut().enumerate() {
        *p = image::Rgb([
            (i * 37 % 251) as u8,
            (i * 11 % 241) as u8,
            (i * 5 % 233) as u8,
        ]);
    }
    let frame = ipose::data::bop::Frame {
        k: ipose::base::camera::Intrinsics {
            fx: 100.0,
            fy: 100.0,
            cx: 48.0,
            cy: 40.0,
            width: w,
            height: h,
        },
        rgb,
        depth: None,
    };
    let mut mask = ipose::base::mask::Mask::new(w, h);
    mask.fill_rect(30, 20, 60, 56);
    (frame, mask)
}

/// Makes the logit of output channel `ch` its bias alone (`bias` at every pixel), leaving the
/// other channels as they are.
fn set_head_bias(tr: &CoordTrainer, ch: usize, bias: f32) {
    use candle_core::{Device, Tensor};
    let data = tr.varmap.data().lock().unwrap();
    let (wt, b) = (data["out.weight"].clone(), data["out.bias"].clone());
    let oc = b.dims()[0];
    let mut wv = wt
        .as_tensor()
        .flatten_all()
        .unwrap()
        .to_vec1::<f32>()
        .unwrap();
    let per = wv.len() / oc;
    wv[ch * per..(ch + 1) * per].fill(0.0);
    wt.set(&Tensor::from_vec(wv, wt.dims(), &Device::Cpu).unwrap())
        .unwrap();
    let mut bv = b.as_tensor().to_vec1::<f32>().unwrap();
    bv[ch] = bias;
    b.set(&Tensor::from_vec(bv, oc, &Device::Cpu).unwrap())
        .unwrap();
}

/// Stage 2 keeps only the mask pixels whose visible-mask logit is ≥ 0: a head that sees the
/// object everywhere keeps every pixel of the mask (as a network without the head does), one
/// that sees it nowhere leaves too few pixels, and the error says so.
#[test]
fn stage_two_drops_the_pixels_the_visible_mask_head_rejects() {
    use ipose::pipeline::Pipeline;
    let models = builtin_models();
    let block = find_model(&models, "block").unwrap();
    let (frame, mask) = patterned_frame();
    let pixels = mask.count();
    let kept = |visible: Option<f32>| {
        let mut cfg = tiny();
        cfg.net.visible_mask = visible.is_some();
        let tr = trainer(&cfg, &models, 3);
        if let Some(bias) = visible {
            // The head's logit is its bias alone; the coordinates are left as they are.
            set_head_bias(&tr, 3, bias);
        }
        let dir = std::env::temp_dir().join(format!(
            "ipose-visible-{}-{:?}",
            std::process::id(),
            visible
        ));
        tr.save(&dir).unwrap();
        let mut pipe = Pipeline::new(&models, &dir);
        let r = pipe
            .correspondences(&frame, block.id, &mask, Modality::Rgb, true)
            .map(|c| c.pixels.len())
            .map_err(|e| format!("{e:#}"));
        let _ = std::fs::remove_dir_all(&dir);
        r
    };
    assert_eq!(kept(None), Ok(pixels));
    assert_eq!(kept(Some(4.0)), Ok(pixels));
    let e = kept(Some(-4.0)).unwrap_err();
    assert!(e.contains("visible"), "{e}");
}

/// `[net] mask_plane`: the crop is kept whole and the mask is one more plane after the image's
/// (after the depth in RGB-D), nothing else changes; a network with it learns on the stream,
/// and stage 2 runs it from its checkpoint on every pixel of the mask.
#[test]
fn a_mask_plane_network_sees_the_whole_crop_beside_its_mask_and_learns() {
    use ipose::nets::coord::crops::{make_input, CropWindow};
    use ipose::pipeline::Pipeline;
    let (mut frame, mask) = patterned_frame();
    let (w, h) = (frame.rgb.width() as usize, frame.rgb.height() as usize);
    frame.depth = Some((0..w * h).map(|i| 600.0 + (i % 97) as f32).collect());
    let win = CropWindow::from_mask(&mask, 0.15).unwrap();
    let (s, plane) = (SIZE, SIZE * SIZE);
    for modality in [Modality::Rgb, Modality::Rgbd] {
        let c = modality.channels();
        let depth = frame.depth.as_deref();
        let input = |m: Option<&ipose::base::mask::Mask>, p: bool| {
            make_input(&frame.rgb, depth, m, &win, s, modality, 100.0, p)
        };
        let (cut, whole, window) = (
            input(Some(&mask), false),
            input(Some(&mask), true),
            input(None, false),
        );
        assert_eq!((cut.len(), whole.len()), (c * plane, (c + 1) * plane));
        let (mut inside, mut outside_seen) = (0, 0);
        for o in 0..plane {
            let v = whole[c * plane + o];
            if v == 1.0 {
                inside += 1;
                // Inside the mask: the cut input's values, depth included.
                for k in 0..c {
                    assert_eq!(whole[k * plane + o], cut[k * plane + o]);
                }
            } else {
                assert_eq!(v, 0.0, "mask plane value");
                assert!((0..c).all(|k| cut[k * plane + o] == 0.0));
                // Outside it: the image as the whole window shows it, not zeroed.
                for k in 0..3 {
                    assert_eq!(whole[k * plane + o], window[k * plane + o]);
                }
                outside_seen += (0..3).any(|k| whole[k * plane + o] != 0.0) as usize;
            }
        }
        assert!(
            inside > plane / 3 && outside_seen > 20,
            "{inside} inside, {outside_seen} outside"
        );
        // Without a mask (the box ablation) the plane says the whole window.
        let none = input(None, true);
        assert!(none[c * plane..].iter().all(|&v| v == 1.0));
    }

    let models = builtin_models();
    let block = find_model(&models, "block").unwrap();
    let mut cfg = tiny();
    cfg.net.mask_plane = true;
    cfg.train.steps = 300;
    let mut tr = trainer(&cfg, &models, 2);
    let (first, last, v0, v1) = learn(&mut tr, cfg.train.steps);
    eprintln!("mask plane: loss {first:.4} → {last:.4}, inlier rate {v0:.3} → {v1:.3}");
    assert!(last < 0.6 * first, "loss {first:.4} → {last:.4}");
    assert!(v1 > v0 + 0.1, "held-out inlier rate {v0:.3} → {v1:.3}");
    let dir = std::env::temp_dir().join(format!("ipose-mask-plane-{}", std::process::id()));
    tr.save(&dir).unwrap();
    let mut pipe = Pipeline::new(&models, &dir);
    let n = pipe
        .correspondences(&frame, block.id, &mask, Modality::Rgb, true)
        .map(|c| c.pixels.len());
    let _ = std::fs::remove_dir_all(&dir);
    assert_eq!(n.unwrap(), mask.count());
}

/// `[stream] loss_whole_object` (with `[net] mask_plane`): the same samples (inputs bit for
/// bit, the stream's draws unchanged), with the loss on every visible pixel of the target in
/// the crop: the input mask's pixels on the object as before, and the object's pixels the input
/// mask misses (a cut mask), whose targets are the object's coordinates; the key without the
/// plane is refused, naming both.
#[test]
fn the_whole_object_loss_adds_the_objects_pixels_the_input_mask_misses_and_nothing_else() {
    let models = builtin_models();
    let plane_generator = |whole: bool| {
        let cfg = StreamConfig {
            mask_cut_prob: 1.0,
            loss_whole_object: whole,
            ..Default::default()
        };
        generator_with(&models, "block", Modality::Rgb, cfg, 11, true)
    };
    let (cut, whole) = (plane_generator(false), plane_generator(true));
    let plane = SIZE * SIZE;
    let (mut kept, mut added) = (0usize, 0usize);
    for i in 0..30 {
        let (a, b) = (cut.sample(i).unwrap(), whole.sample(i).unwrap());
        assert_eq!(bits(&a.input), bits(&b.input), "sample {i}: inputs differ");
        for p in 0..plane {
            let in_mask = a.input[3 * plane + p] == 1.0;
            let (la, lb) = (a.mask[p] > 0.5, b.mask[p] > 0.5);
            // Without the key the loss stays inside the input mask.
            assert!(
                !la || in_mask,
                "sample {i}, pixel {p}: loss outside the input mask"
            );
            if la {
                assert!(lb, "sample {i}, pixel {p}: a loss pixel lost");
                kept += 1;
                for c in 0..3 {
                    assert_eq!(a.targets[c * plane + p], b.targets[c * plane + p]);
                }
            } else if lb {
                // Added: the object outside the input mask, with a target on the model's box.
                assert!(
                    !in_mask,
                    "sample {i}, pixel {p}: added inside the input mask"
                );
                assert!((0..3).all(|c| (-0.01..=1.01).contains(&b.targets[c * plane + p])));
                added += 1;
            }
        }
    }
    assert!(
        added * 20 > kept,
        "{added} object pixels added outside the input masks against {kept} kept"
    );
    let mut cfg = tiny();
    cfg.stream.loss_whole_object = true;
    let e = cfg.validate().unwrap_err();
    assert!(
        e.contains("loss_whole_object") && e.contains("mask_plane"),
        "{e}"
    );
    cfg.net.mask_plane = true;
    assert!(cfg.validate().is_ok());
}

/// The built-in block declared symmetric under a turn of `degrees` about its z axis (its bumps
/// and colours still tell the two poses apart, as the eggbox's and the glue's colours do).
/// BOP's fitted symmetries are not exact half turns (LM-O's glue turns by 178.5°: twice it is
/// not the identity).
fn turned_block_models(degrees: f64) -> Vec<ObjectModel> {
    let mut models = builtin_models();
    let block = models.iter_mut().find(|m| m.name == "block").unwrap();
    let (c, s) = (degrees.to_radians().cos(), degrees.to_radians().sin());
    block.info.symmetries_discrete = vec![vec![
        c, -s, 0.0, 0.0, s, c, 0.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 0.0, 1.0,
    ]];
    models
}

/// Stage 2 turns a crop's coordinates by the object's symmetry where the symmetry head's mean
/// logit is positive, and leaves them where it is negative; an object without exactly one
/// symmetry gets no head even when the config asks for one, and a sidecar without the key
/// reads as a network without the head.
#[test]
fn stage_two_turns_the_coordinates_where_the_symmetry_head_says_so() {
    use ipose::nets::coord::train::CoordCheckpointMeta;
    use ipose::pipeline::Pipeline;
    let models = turned_block_models(178.5);
    let block = find_model(&models, "block").unwrap();
    let turn = loss_symmetries(block).unwrap()[1];
    let (frame, mask) = patterned_frame();
    let mut cfg = tiny();
    cfg.net.symmetry_head = true;
    let coords = |bias: f32| {
        let tr = trainer(&cfg, &models, 3);
        assert!(tr.meta.config.net.symmetry_head);
        let ch = tr.meta.config.net.symmetry_channel().unwrap();
        assert_eq!(ch, 3);
        set_head_bias(&tr, ch, bias);
        let dir =
            std::env::temp_dir().join(format!("ipose-symmetry-head-{}-{bias}", std::process::id()));
        tr.save(&dir).unwrap();
        let mut pipe = Pipeline::new(&models, &dir);
        let c = pipe
            .correspondences(&frame, block.id, &mask, Modality::Rgb, true)
            .unwrap();
        let _ = std::fs::remove_dir_all(&dir);
        c
    };
    let (kept, turned) = (coords(-4.0), coords(4.0));
    assert_eq!(kept.pixels, turned.pixels);
    assert_eq!(kept.pixels.len(), mask.count());
    let mut moved = 0f64;
    for (a, b) in kept.coords.iter().zip(&turned.coords) {
        assert!((turn * *a - *b).norm() < 1e-4, "{a} turned is not {b}");
        moved = moved.max((a - b).norm());
    }
    assert!(moved > 1.0, "the turn moved no coordinate: {moved} mm");

    let plain = trainer(&cfg, &builtin_models(), 3);
    assert!(!plain.meta.config.net.symmetry_head);
    assert_eq!(plain.meta.config.net.out_channels(), 3);

    let tr = trainer(&cfg, &models, 3);
    let mut v = serde_json::to_value(&tr.meta).unwrap();
    v["config"]["net"]
        .as_object_mut()
        .unwrap()
        .remove("symmetry_head")
        .unwrap();
    let legacy: CoordCheckpointMeta = serde_json::from_value(v).unwrap();
    assert!(!legacy.config.net.symmetry_head);
}

/// A network with the symmetry head learns on the stream which of the half-turned block's two
/// variants a crop shows: its coordinates alone (the minimum over the symmetric targets lets
/// them take either) name the ground truth's variant on held-out crops about as often as a
/// coin would, turned where the head says so they name it on most.
#[test]
fn the_symmetry_head_learns_which_variant_a_crop_shows() {
    use candle_core::{Device, Module, Tensor};
    use ipose::nets::coord::data::variant_hits;
    ipose::util::tune_allocator();
    let models = turned_block_models(180.0);
    let mut cfg = tiny();
    cfg.net.symmetry_head = true;
    cfg.train.steps = 800;
    // A stronger weight than the default, so that the tiny network learns the head in
    // seconds.
    cfg.train.symmetry_weight = 1.0;
    let mut tr = trainer(&cfg, &models, 2);
    assert_eq!(tr.k, 2);
    let g = generator(&models, "block", Modality::Rgb, cfg.stream.clone(), 2);
    let held: Vec<_> = (0..64)
        .map(|i| g.validation_sample(i, false).unwrap())
        .collect();
    let accuracy = |tr: &CoordTrainer, head: bool| {
        tr.sync().unwrap();
        let ch = tr.meta.config.net.symmetry_channel().filter(|_| head);
        let (mut hits, mut tot) = (0, 0);
        for s in &held {
            let x = Tensor::from_vec(s.input.clone(), (1, 3, SIZE, SIZE), &Device::Cpu).unwrap();
            let y = tr.net.forward(&x).unwrap();
            let (h, t) = variant_hits(&y, &[s], 2, SIZE, ch).unwrap().unwrap();
            hits += h;
            tot += t;
        }
        hits as f64 / tot.max(1) as f64
    };
    let a0 = accuracy(&tr, true);
    let losses: Vec<f64> = (0..cfg.train.steps).map(|_| tr.step().unwrap()).collect();
    let (alone, with_head) = (accuracy(&tr, false), accuracy(&tr, true));
    let first = losses[..10].iter().sum::<f64>() / 10.0;
    let last = losses[losses.len() - 10..].iter().sum::<f64>() / 10.0;
    eprintln!(
        "symmetry head: variant named {a0:.3} → coordinates alone {alone:.3}, with the head \
         {with_head:.3}; loss {first:.4} → {last:.4}"
    );
    assert!(tr.validate_variant().unwrap().0.is_some());
    assert!(
        with_head > 0.8 && with_head > alone + 0.15,
        "variant named: coordinates alone {alone:.3}, with the head {with_head:.3}"
    );
    assert!(last < 0.7 * first, "loss {first:.4} → {last:.4}");
}

/// A checkpoint sidecar written before `[net] visible_mask` existed has no such key: it reads
/// as a network without the head (its weights have 3 output channels); a sidecar that has
/// the key keeps it.
#[test]
fn a_sidecar_without_the_visible_mask_key_reads_as_a_network_without_the_head() {
    use ipose::nets::coord::train::CoordCheckpointMeta;
    let models = builtin_models();
    let mut cfg = tiny();
    cfg.net.visible_mask = true;
    let tr = trainer(&cfg, &models, 3);
    let mut v = serde_json::to_value(&tr.meta).unwrap();
    let kept: CoordCheckpointMeta = serde_json::from_value(v.clone()).unwrap();
    assert!(kept.config.net.visible_mask);
    v["config"]["net"]
        .as_object_mut()
        .unwrap()
        .remove("visible_mask")
        .unwrap();
    let legacy: CoordCheckpointMeta = serde_json::from_value(v).unwrap();
    assert!(!legacy.config.net.visible_mask);
    assert_eq!(legacy.config.net.out_channels(), 3);
}

/// A tiny BOP dataset of the built-in objects and, for every instance of `block`, a detection
/// whose mask is its visible mask with a strip of a third of its width added on the right (a
/// detector's mask that leaks to one side), plus two that must not be taken: the exact visible
/// mask under another object's id (the best overlap, were the class not checked), and a
/// `block` detection far away with the highest score.
fn dataset_with_detections(name: &str) -> (std::path::PathBuf, std::path::PathBuf) {
    use ipose::base::mask::Mask;
    use ipose::data::augment::{index_instances, load_instance};
    use ipose::data::bop::BopDataset;
    use ipose::data::detections::{write_detections, DetectionRecord};
    use ipose::data::synth::{generate, SynthConfig};
    let root = std::env::temp_dir().join(format!("ipose-stream-{}-{name}", std::process::id()));
    let _ = std::fs::remove_dir_all(&root);
    let cfg = SynthConfig {
        scenes: 1,
        images_per_scene: 6,
        objects_per_scene: [3, 3],
        seed: 4,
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
    let models = ds.models().unwrap();
    let block = find_model(&models, "block").unwrap().id;
    let other = models.iter().find(|m| m.id != block).unwrap().id;
    let mut recs = Vec::new();
    for inst in index_instances(&ds, &models)
        .iter()
        .filter(|i| i.obj_id == block)
    {
        let s = load_instance(&ds, inst).unwrap();
        let [x, y, w, h] = s.mask_visib.bbox();
        if x < 0 {
            continue;
        }
        let mut m = s.mask_visib.clone();
        m.fill_rect(x + w, y, x + w + w / 3, y + h);
        let scene_id = ds.scenes[inst.scene].scene_id;
        recs.push(DetectionRecord::new(
            scene_id, inst.im_id, block, 0.9, &m, -1.0,
        ));
        recs.push(DetectionRecord::new(
            scene_id,
            inst.im_id,
            other,
            0.95,
            &s.mask_visib,
            -1.0,
        ));
        let mut far = Mask::new(m.width, m.height);
        far.fill_rect(0, 0, 6, 6);
        recs.push(DetectionRecord::new(
            scene_id, inst.im_id, block, 0.99, &far, -1.0,
        ));
    }
    assert!(!recs.is_empty());
    let dets = root.join("detections.json");
    write_detections(&dets, &recs).unwrap();
    (root, dets)
}

/// Dataset crops with detections take the matched detection's mask as their input mask and
/// centre on its box, as a test-time crop of that detection would: the leaking strip shows as
/// input-mask pixels off the object (none without detections, every other mask error being
/// off), and the object sits left of the crop's centre. A detections file that matches no
/// instance is an error naming it.
#[test]
fn dataset_crops_take_the_matched_detections_mask_and_box() {
    use ipose::data::bop::BopDataset;
    use ipose::data::detections::DetectionSet;
    let (root, dets_path) = dataset_with_detections("detmask");
    let ds = BopDataset::open(&root, "train").unwrap();
    let models = ds.models().unwrap();
    let target = find_model(&models, "block").unwrap();
    let dets = DetectionSet::load(&dets_path).unwrap();
    let cfg = StreamConfig {
        dataset_ratio: 1.0,
        detector_mask_prob: 1.0,
        crop_shift: 0.0,
        crop_scale: [1.0, 1.0],
        mask_jitter_prob: 0.0,
        mask_blob_prob: 0.0,
        mask_neighbour_prob: 0.0,
        mask_cut_prob: 0.0,
        mask_box_prob: 0.0,
        ..Default::default()
    };
    let make = |d: Option<&DetectionSet>| {
        Generator::new(GeneratorSpec {
            cfg: cfg.clone(),
            modality: Modality::Rgb,
            size: SIZE,
            padding: 0.15,
            mask_plane: false,
            occlusion_prob: 0.0,
            seed: 8,
            k: Default::default(),
            models: &models,
            target,
            syms: loss_symmetries(target).unwrap(),
            backgrounds: Backgrounds::load(None).unwrap(),
            dataset: Some(&ds),
            detections: d,
        })
    };
    let with = make(Some(&dets)).unwrap();
    let without = make(None).unwrap();
    assert!(with.detector_masked_instances() > 0);
    assert!(with.detector_masked_instances() <= with.dataset_instances());
    assert_eq!(without.detector_masked_instances(), 0);
    // Off-object input-mask pixels and the object's mean horizontal offset from the crop's
    // centre, as a fraction of the crop.
    let measure = |g: &Generator| {
        let (mut off, mut on, mut dx, mut n) = (0usize, 0usize, 0f64, 0usize);
        for i in 0..40 {
            let s = g.sample(i).unwrap();
            let (mut sx, mut c) = (0f64, 0usize);
            for (p, &f) in s.fg.iter().enumerate() {
                off += (f == 0.0) as usize;
                if f == 1.0 {
                    on += 1;
                    sx += (p % SIZE) as f64 + 0.5;
                    c += 1;
                }
            }
            if c > 0 {
                dx += sx / c as f64 / SIZE as f64 - 0.5;
                n += 1;
            }
        }
        (off, on, dx / n as f64)
    };
    let (off_w, on_w, dx_w) = measure(&with);
    let (off_o, on_o, dx_o) = measure(&without);
    eprintln!("with: off {off_w} on {on_w} dx {dx_w:.3}; without: off {off_o} on {on_o} dx {dx_o:.3}; {} of {} matched", with.detector_masked_instances(), with.dataset_instances());
    assert_eq!(
        off_o, 0,
        "without detections and mask errors the input mask is the object"
    );
    assert!(on_o > 0 && on_w > 0);
    assert!(
        off_w * 20 > on_w,
        "the detection's strip: {off_w} input-mask pixels off the object against {on_w} on it"
    );
    assert!(
        dx_w < dx_o - 0.04,
        "the crop centres on the detection's box: object offset {dx_w:.3} vs {dx_o:.3} without"
    );
    // Detections of another dataset's images match nothing: an error that names the file.
    let empty = root.join("other_detections.json");
    ipose::data::detections::write_detections(&empty, &[]).unwrap();
    let err = make(Some(&DetectionSet::load(&empty).unwrap()))
        .err()
        .expect("detections that match nothing are refused")
        .to_string();
    assert!(
        err.contains("other_detections.json") && err.contains("block"),
        "{err}"
    );
    let _ = std::fs::remove_dir_all(&root);
}

#[test]
fn a_display_tone_lifts_the_objects_pixels_and_moves_no_target() {
    let models = builtin_models();
    let cfg = |g: f32| StreamConfig {
        shade_gamma: [g, g],
        appearance: AppearanceConfig::none(),
        ..Default::default()
    };
    let a = generator(&models, "pebble", Modality::Rgb, cfg(1.0), 5);
    let b = generator(&models, "pebble", Modality::Rgb, cfg(1.0 / 2.2), 5);
    let plane = SIZE * SIZE;
    let (mut lift, mut n) = (0.0f64, 0usize);
    for i in 0..20 {
        let (sa, sb) = (a.sample(i).unwrap(), b.sample(i).unwrap());
        assert_eq!(bits(&sa.targets), bits(&sb.targets), "sample {i}");
        assert_eq!(bits(&sa.mask), bits(&sb.mask), "sample {i}");
        for o in (0..plane).filter(|&o| sa.mask[o] > 0.5) {
            for c in 0..3 {
                lift += (sb.input[c * plane + o] - sa.input[c * plane + o]) as f64;
            }
            n += 1;
        }
    }
    // Inputs are (v − 0.5) / 0.25: a lift of 0.2 in the input is 0.05 of the range (13 levels).
    let lift = lift / (3 * n) as f64;
    eprintln!("{n} object pixels, input lifted by {lift:.3} on average");
    assert!(n > 2000 && lift > 0.2, "{n} pixels, lift {lift:.3}");
    let bad = StreamConfig {
        shade_gamma: [0.0, 1.0],
        ..Default::default()
    };
    assert!(bad.validate().unwrap_err().contains("shade_gamma"));
}

/// Stage 3's turn by colour: the block turned by 178.5° as its symmetry, rendered at a pose with the renderer's
/// shading, its image then given another gain and offset per channel (as a camera and its
/// light would); the pose turned by the symmetry is turned back, the true pose is kept, an
/// object declared asymmetric is never turned. Through the pipeline, coordinates of the
/// turned variant (what a coordinate network trained with the minimum over the symmetries may
/// give) pose the turned variant without the step and the true pose with it.
#[test]
fn stage_three_turns_a_symmetric_pose_to_the_variant_the_colours_show() {
    use ipose::base::mask::Mask;
    use ipose::base::pose::Pose;
    use ipose::data::bop::Frame;
    use ipose::pipeline::symmetry::turn_by_colour;
    use ipose::pipeline::{Pipeline, Stages};
    use ipose::render::Shading;
    use nalgebra::{Translation3, UnitQuaternion};
    let models = turned_block_models(178.5);
    let block = find_model(&models, "block").unwrap();
    let turn = loss_symmetries(block).unwrap()[1];
    let k = ipose::base::camera::Intrinsics {
        fx: 300.0,
        fy: 300.0,
        cx: 80.0,
        cy: 60.0,
        width: 160,
        height: 120,
    };
    let pose = Pose::from_parts(
        Translation3::new(5.0, -3.0, 450.0),
        UnitQuaternion::from_euler_angles(2.2, 0.3, 0.8),
    );
    let mut r = Renderer::new();
    let items = r.render_model(block, &pose, &k);
    let mut rgb = image::RgbImage::from_pixel(k.width, k.height, image::Rgb([90, 100, 110]));
    let mut mask = Mask::new(k.width, k.height);
    for y in 0..k.height {
        for x in 0..k.width {
            if let Some(c) = r.color(&items, x, y, &Shading::default()) {
                let (gain, offset) = ([0.7, 0.9, 1.1], [20.0, 5.0, -10.0]);
                let v = |i: usize| (c[i] * 255.0 * gain[i] + offset[i]).clamp(0.0, 255.0) as u8;
                rgb.put_pixel(x, y, image::Rgb([v(0), v(1), v(2)]));
                mask.data[(y * k.width + x) as usize] = true;
            }
        }
    }
    assert!(mask.count() > 1000, "{} pixels", mask.count());
    let frame = Frame {
        k,
        rgb,
        depth: None,
    };
    let pixels = mask.pixels();
    let angle = |a: &Pose, b: &Pose| (a.rotation.inverse() * b.rotation).angle().to_degrees();
    let (back, turned) = turn_by_colour(&mut r, block, &(pose * turn), &frame, &pixels, 0.0);
    assert!(
        turned && angle(&back, &pose) < 1e-6,
        "{}°",
        angle(&back, &pose)
    );
    let (kept, turned) = turn_by_colour(&mut r, block, &pose, &frame, &pixels, 0.0);
    assert!(!turned && angle(&kept, &pose) < 1e-9);
    let plain = find_model(&builtin_models(), "block").unwrap().clone();
    let (kept, turned) = turn_by_colour(&mut r, &plain, &(pose * turn), &frame, &pixels, 0.0);
    assert!(!turned && angle(&kept, &(pose * turn)) < 1e-9);

    let dir = std::env::temp_dir().join(format!("ipose-colour-turn-{}", std::process::id()));
    let posed = |on: bool| {
        let mut pipe = Pipeline::new(&models, &dir);
        pipe.colour_turns = on;
        let renderer = std::cell::RefCell::new(Renderer::new());
        pipe.coordinate_override = Some(Box::new(move |m, f, px| {
            let mut r = renderer.borrow_mut();
            let item = r.render_model(m, &pose, &f.k);
            let inv = turn.inverse();
            px.iter()
                .map(|&(x, y)| r.xyz(&item, x, y).map(|p| inv * p))
                .collect()
        }));
        pipe.pose_instance(
            &frame,
            block.id,
            &mask,
            Modality::Rgb,
            Stages::Refine,
            true,
            3,
        )
        .unwrap()
        .pose
    };
    let (off, on) = (posed(false), posed(true));
    assert!(
        angle(&off, &(pose * turn)) < 0.5,
        "{}°",
        angle(&off, &(pose * turn))
    );
    assert!(angle(&on, &pose) < 0.5, "{}°", angle(&on, &pose));
    assert!((on.translation.vector - pose.translation.vector).norm() < 2.0);
}
