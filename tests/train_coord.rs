//! Training the coordinate network: the loss drops and the inlier rate rises on a tiny run,
//! checkpoints round-trip bit-identically, and a resumed run repeats an uninterrupted one.

use std::path::PathBuf;

use candle_core::Module;
use ipose::data::bop::BopDataset;
use ipose::data::builtin::builtin_models;
use ipose::data::model_info::find_model;
use ipose::data::synth::{generate, Backgrounds, SynthConfig};
use ipose::nets::coordnet::{CoordNetConfig, Modality};
use ipose::nets::stream::StreamConfig;
use ipose::nets::train_coord::{
    batch_tensors, prepare_pools, CoordConfig, CoordPredictor, CoordTrainer, TrainConfig,
};

fn dataset(name: &str) -> PathBuf {
    let root = std::env::temp_dir().join(format!("ipose-train-{}-{name}", std::process::id()));
    let _ = std::fs::remove_dir_all(&root);
    let cfg = SynthConfig {
        scenes: 2,
        images_per_scene: 6,
        objects_per_scene: [4, 4],
        seed: 11,
        ..Default::default()
    };
    generate(
        &root,
        "train",
        &builtin_models(),
        &Backgrounds::load(None).unwrap(),
        &cfg,
        &|_, _| {},
    )
    .unwrap();
    root
}

fn tiny_config() -> CoordConfig {
    CoordConfig {
        net: CoordNetConfig {
            input_size: 32,
            channels: vec![8, 16, 16, 32, 32],
            fc: 32,
        },
        train: TrainConfig {
            batch_size: 8,
            steps: 120,
            lr: 2e-3,
            pool_size: 48,
            val_size: 16,
            augment_prob: 0.5,
            val_fraction: 0.35,
            warmup_steps: 10,
            ..Default::default()
        },
        stream: StreamConfig {
            enabled: false,
            ..Default::default()
        },
    }
}

fn trainer(root: &PathBuf, modality: Modality, cfg: &CoordConfig, seed: u64) -> CoordTrainer {
    let ds = BopDataset::open(root, "train").unwrap();
    let models = ds.models().unwrap();
    let model = find_model(&models, "block").unwrap();
    let pools = prepare_pools(&ds, &models, model, modality, cfg, seed).unwrap();
    assert!(!pools.val.is_empty());
    assert_eq!(pools.val_occluded.len(), pools.val.len());
    CoordTrainer::new(cfg.clone(), model, modality, pools, seed).unwrap()
}

#[test]
fn tiny_training_run_learns() {
    ipose::util::tune_allocator();
    let root = dataset("learn");
    for modality in [Modality::Rgb, Modality::Rgbd] {
        let cfg = tiny_config();
        let mut tr = trainer(&root, modality, &cfg, 1);
        let v0 = tr.validate().unwrap().unwrap();
        let mut losses = Vec::new();
        for _ in 0..cfg.train.steps {
            losses.push(tr.step().unwrap());
        }
        let v1 = tr.validate().unwrap().unwrap();
        let first = losses[..10].iter().sum::<f64>() / 10.0;
        let last = losses[losses.len() - 10..].iter().sum::<f64>() / 10.0;
        assert!(
            last < 0.5 * first,
            "{modality:?}: loss {first:.4} → {last:.4} did not halve"
        );
        assert!(
            v1 > v0 + 0.1,
            "{modality:?}: inlier rate {v0:.3} → {v1:.3} did not rise"
        );
    }
}

#[test]
fn checkpoint_round_trip_and_exact_resume() {
    ipose::util::tune_allocator();
    let root = dataset("resume");
    let mut cfg = tiny_config();
    cfg.train.steps = 12;
    let ck = root.join("ck");
    // Uninterrupted: 12 steps.
    let mut a = trainer(&root, Modality::Rgb, &cfg, 5);
    let la: Vec<f64> = (0..12).map(|_| a.step().unwrap()).collect();
    // Interrupted after 6 steps, resumed in a fresh trainer.
    let mut b = trainer(&root, Modality::Rgb, &cfg, 5);
    let mut lb: Vec<f64> = (0..6).map(|_| b.step().unwrap()).collect();
    b.save(&ck).unwrap();
    drop(b);
    let mut c = trainer(&root, Modality::Rgb, &cfg, 5);
    c.resume(&ck).unwrap();
    assert_eq!(c.meta.step, 6);
    lb.extend((0..6).map(|_| c.step().unwrap()));
    assert_eq!(la, lb, "resumed losses differ from the uninterrupted run");
    // Save → load: bit-identical predictions.
    c.save(&ck).unwrap();
    let p = CoordPredictor::load(&ck, "block", Modality::Rgb).unwrap();
    let samples: Vec<_> = c.val.iter().take(4).collect();
    let (x, _, _) = batch_tensors(&samples, 3, c.k, 32).unwrap();
    let y1 = c
        .net
        .forward(&x)
        .unwrap()
        .flatten_all()
        .unwrap()
        .to_vec1::<f32>()
        .unwrap();
    let y2 = p.predict(&x).unwrap();
    assert_eq!(y1, y2, "loaded network predicts differently");
    // A corrupt checkpoint is an error naming the file.
    std::fs::write(ck.join("block_rgb.safetensors"), b"garbage").unwrap();
    let e = CoordPredictor::load(&ck, "block", Modality::Rgb)
        .err()
        .unwrap();
    assert!(format!("{e:#}").contains("block_rgb.safetensors"), "{e:#}");
}
