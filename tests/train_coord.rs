//! Training the coordinate network: the loss drops and the inlier rate rises on a tiny run,
//! checkpoints round-trip bit-identically, and a resumed run repeats an uninterrupted one.

use std::path::{Path, PathBuf};

use candle_core::Module;
use ipose::data::bop::BopDataset;
use ipose::data::builtin::builtin_models;
use ipose::data::model_info::find_model;
use ipose::data::synth::{generate, Backgrounds, SynthConfig};
use ipose::nets::coord::net::{CoordNetConfig, Modality};
use ipose::nets::coord::predict::CoordPredictor;
use ipose::nets::coord::stream::StreamConfig;
use ipose::nets::coord::train::{
    batch_tensors, prepare_pools, CoordConfig, CoordTrainer, TrainConfig,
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
            ..Default::default()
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

fn trainer(root: &Path, modality: Modality, cfg: &CoordConfig, seed: u64) -> CoordTrainer {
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
        eprintln!(
            "{modality:?}: loss {first:.4} → {last:.4} ({:.2}×), inlier rate {v0:.3} → {v1:.3}",
            last / first
        );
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

/// The checkpoint files of `ck` (weights, optimiser, sidecar) as bytes.
fn set_bytes(ck: &std::path::Path) -> [Vec<u8>; 3] {
    [
        "block_rgb.safetensors",
        "block_rgb.optim.safetensors",
        "block_rgb.json",
    ]
    .map(|f| std::fs::read(ck.join(f)).unwrap())
}

fn leftovers(ck: &std::path::Path) -> Vec<String> {
    std::fs::read_dir(ck)
        .unwrap()
        .map(|e| e.unwrap().file_name().to_string_lossy().into_owned())
        .filter(|n| n.contains("partial") || n.contains("commit") || n.contains("tmp"))
        .collect()
}

#[test]
fn a_checkpoint_set_survives_an_interrupted_save_and_a_mixed_set_is_refused() {
    use ipose::nets::common::checkpoint::{write_set, CheckpointSet, StopAfter};
    use ipose::nets::coord::train::checkpoint_paths;
    ipose::util::tune_allocator();
    let root = dataset("sets");
    let mut cfg = tiny_config();
    cfg.train.steps = 6;
    // Sets of step 3 and step 6 of the same run.
    let (old, new) = (root.join("old"), root.join("new"));
    let mut a = trainer(&root, Modality::Rgb, &cfg, 3);
    for _ in 0..3 {
        a.step().unwrap();
    }
    a.save(&old).unwrap();
    for _ in 0..3 {
        a.step().unwrap();
    }
    a.save(&new).unwrap();
    let new_files = set_bytes(&new);
    let resumed_step = |ck: &std::path::Path| -> Result<u64, String> {
        let mut t = trainer(&root, Modality::Rgb, &cfg, 3);
        t.resume(ck).map_err(|e| format!("{e:#}"))?;
        Ok(t.meta.step)
    };
    // A kill at each point of a save of step 6 over the set of step 3: the reader sees one
    // complete set, never a mix, and no partial file is left once it has been opened.
    for (stop, want) in [
        (StopAfter::Partials, 3),
        (StopAfter::Commit, 6),
        (StopAfter::FirstRename, 6),
        (StopAfter::Never, 6),
    ] {
        let ck = root.join(format!("kill-{stop:?}"));
        std::fs::create_dir_all(&ck).unwrap();
        for f in std::fs::read_dir(&old).unwrap() {
            let f = f.unwrap();
            std::fs::copy(f.path(), ck.join(f.file_name())).unwrap();
        }
        let set = CheckpointSet::new(&checkpoint_paths(&ck, "block", Modality::Rgb));
        write_set(&set, &new_files, 6, stop).unwrap();
        assert_eq!(resumed_step(&ck), Ok(want), "kill after {stop:?}");
        assert!(
            leftovers(&ck).is_empty(),
            "{stop:?} left {:?}",
            leftovers(&ck)
        );
        if want == 6 {
            assert_eq!(set_bytes(&ck), new_files, "{stop:?}: not the new set");
        }
    }
    // Files of different steps (what a kill mid-save left before sets existed): refused,
    // with the file and what to do.
    let mixed = root.join("mixed");
    std::fs::create_dir_all(&mixed).unwrap();
    for f in std::fs::read_dir(&old).unwrap() {
        let f = f.unwrap();
        std::fs::copy(f.path(), mixed.join(f.file_name())).unwrap();
    }
    std::fs::copy(
        new.join("block_rgb.safetensors"),
        mixed.join("block_rgb.safetensors"),
    )
    .unwrap();
    let e = resumed_step(&mixed).unwrap_err();
    assert!(
        e.contains("inconsistent checkpoint set") && e.contains("block_rgb.safetensors"),
        "{e}"
    );
    assert!(e.contains("delete the block_rgb.*"), "{e}");
    assert!(CoordPredictor::load(&mixed, "block", Modality::Rgb).is_err());
    // Checkpoints get the same permissions as any other output.
    #[cfg(unix)]
    {
        use std::os::unix::fs::PermissionsExt;
        let other = new.join("other.txt");
        ipose::util::write_atomic(&other, b"x").unwrap();
        let mode = |p: &std::path::Path| std::fs::metadata(p).unwrap().permissions().mode();
        for f in [
            "block_rgb.safetensors",
            "block_rgb.optim.safetensors",
            "block_rgb.json",
        ] {
            assert_eq!(mode(&new.join(f)), mode(&other), "{f}");
        }
        assert_eq!(mode(&new.join("block_rgb.manifest.json")), mode(&other));
    }
}
