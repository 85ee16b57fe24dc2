//! The coordinate-training sample stream: samples per second one generator thread produces,
//! and training images per second with the stream feeding the engine against the same engine
//! on a prepared pool (the cost the stream adds to training). Run with
//! `cargo bench --bench stream` (`-- quick` for fewer steps). Uses the LM-O models and the
//! background photos from `../shared` when present, else the built-in objects and procedural
//! backgrounds.

mod common;

use std::path::Path;
use std::sync::Arc;
use std::time::Instant;

use ipose::base::modality::Modality;
use ipose::data::model_info::find_model;
use ipose::data::models::load_models;
use ipose::data::synth::Backgrounds;
use ipose::nets::coord::stream::{worker_count, Generator, GeneratorSpec};
use ipose::nets::coord::train::{loss_symmetries, CoordConfig, CoordPools, CoordTrainer};

fn generator(modality: Modality, cfg: &CoordConfig, name: &str) -> Option<(Generator, String)> {
    let shared = Path::new("../shared");
    let lmo = shared.join("lmo/models");
    let (models, bgs, what) = if lmo.exists() {
        (
            load_models(Some(&lmo)).unwrap(),
            Backgrounds::load(Some(&shared.join("backgrounds"))).unwrap(),
            "LM-O models, photo backgrounds",
        )
    } else {
        (
            load_models(None).unwrap(),
            Backgrounds::load(None).unwrap(),
            "built-in objects, procedural backgrounds",
        )
    };
    let target = find_model(&models, name)?.clone();
    let g = Generator::new(GeneratorSpec {
        cfg: cfg.stream.clone(),
        modality,
        size: cfg.net.input_size,
        padding: cfg.train.crop_padding,
        mask_plane: cfg.net.mask_plane,
        occlusion_prob: cfg.train.augment_prob,
        seed: 1,
        k: Default::default(),
        models: &models,
        target: &target,
        syms: loss_symmetries(&target).unwrap(),
        backgrounds: bgs,
        dataset: None,
        detections: None,
    })
    .unwrap();
    Some((g, format!("{} ({what})", target.name)))
}

fn steps_per_s(tr: &mut CoordTrainer, steps: usize) -> f64 {
    let t = Instant::now();
    for _ in 0..steps {
        tr.step().unwrap();
    }
    steps as f64 / t.elapsed().as_secs_f64()
}

fn main() {
    ipose::util::tune_allocator();
    let quick = std::env::args().any(|a| a == "quick");
    let cfg = CoordConfig::default();
    for modality in [Modality::Rgb, Modality::Rgbd] {
        for name in ["ape", "can", "pebble", "block"] {
            let Some((g, what)) = generator(modality, &cfg, name) else {
                continue;
            };
            let n = if quick { 100 } else { 400 };
            let _ = g.sample(0).unwrap();
            let t = Instant::now();
            for i in 1..=n {
                let _ = g.sample(i).unwrap();
            }
            let per = t.elapsed().as_secs_f64() / n as f64;
            println!(
                "stream {} {what}, {}×{}: {:.0} samples/s on one thread ({:.2} ms/sample)",
                modality.name(),
                cfg.net.input_size,
                cfg.net.input_size,
                1.0 / per,
                per * 1e3
            );
        }
    }
    // Training with the stream feeding the engine vs the same engine on a prepared pool.
    let (g, what) = generator(Modality::Rgb, &cfg, "can")
        .or_else(|| generator(Modality::Rgb, &cfg, "block"))
        .unwrap();
    let g = Arc::new(g);
    let bs = cfg.train.batch_size;
    let pool: Vec<_> = (0..(bs * 16) as u64)
        .map(|i| g.sample(1_000_000 + i).unwrap())
        .collect();
    let k = pool[0].targets.len() / pool[0].mask.len() / 3;
    let model = {
        let shared = Path::new("../shared/lmo/models");
        let models = load_models(shared.exists().then_some(shared)).unwrap();
        find_model(&models, "can")
            .or(models.first())
            .unwrap()
            .clone()
    };
    let mk = |stream: bool| {
        let pools = CoordPools {
            train: if stream { Vec::new() } else { pool.clone() },
            stream: stream.then(|| g.clone()),
            val: Vec::new(),
            val_occluded: Vec::new(),
            ood: Vec::new(),
            ood_occluded: Vec::new(),
            k,
        };
        CoordTrainer::new(cfg.clone(), &model, Modality::Rgb, pools, 3).unwrap()
    };
    let steps = if quick { 15 } else { 40 };
    let (mut a, mut b) = (mk(false), mk(true));
    // Warm up both (allocations, the stream's queue), then alternate to share the machine's drift.
    steps_per_s(&mut a, 3);
    steps_per_s(&mut b, 3);
    let (mut pa, mut pb) = (Vec::new(), Vec::new());
    for _ in 0..3 {
        pa.push(steps_per_s(&mut a, steps));
        pb.push(steps_per_s(&mut b, steps));
    }
    let (ma, mb) = (common::median(&pa), common::median(&pb));
    println!(
        "training 64×64 batch {bs} on {what}: prepared pool {:.1} images/s, stream ({} worker{}) {:.1} images/s: the stream costs {:.1}% (goal ≤ 10%); trainer waited {:.2} s for samples",
        ma * bs as f64,
        worker_count(cfg.stream.workers),
        if worker_count(cfg.stream.workers) == 1 { "" } else { "s" },
        mb * bs as f64,
        100.0 * (1.0 - mb / ma),
        b.stream_wait_s
    );
}
