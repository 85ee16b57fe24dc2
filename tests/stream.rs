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
    let target = find_model(models, name).unwrap();
    Generator::new(GeneratorSpec {
        cfg,
        modality,
        size: SIZE,
        padding: 0.15,
        occlusion_prob: 0.6,
        seed,
        k: Default::default(),
        models,
        target,
        syms: loss_symmetries(target).unwrap(),
        backgrounds: Backgrounds::load(None).unwrap(),
        dataset: None,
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
    let g = generator(models, "block", Modality::Rgb, cfg.stream.clone(), seed);
    let pools = stream_pools(Arc::new(g), cfg.train.val_size).unwrap();
    let model = find_model(models, "block").unwrap();
    CoordTrainer::new(cfg.clone(), model, Modality::Rgb, pools, seed).unwrap()
}

#[test]
fn training_on_the_stream_learns_and_resumes_exactly() {
    ipose::util::tune_allocator();
    let models = builtin_models();
    let cfg = tiny();
    let mut tr = trainer(&cfg, &models, 1);
    let v0 = tr.validate().unwrap().unwrap();
    let losses: Vec<f64> = (0..cfg.train.steps).map(|_| tr.step().unwrap()).collect();
    let v1 = tr.validate().unwrap().unwrap();
    let first = losses[..10].iter().sum::<f64>() / 10.0;
    let last = losses[losses.len() - 10..].iter().sum::<f64>() / 10.0;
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
