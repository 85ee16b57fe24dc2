//! Results do not depend on the number of threads: training (coordinate and segmentation
//! networks) writes bit-identical weights and optimiser state, and evaluation the same poses,
//! with 1 and with 3 rayon threads.

use std::path::{Path, PathBuf};
use std::process::Command;

use ipose::data::builtin::builtin_models;
use ipose::data::synth::{generate, Backgrounds, SynthConfig};

fn temp(name: &str) -> PathBuf {
    let d = std::env::temp_dir().join(format!("ipose-det-{}-{name}", std::process::id()));
    let _ = std::fs::remove_dir_all(&d);
    std::fs::create_dir_all(&d).unwrap();
    d
}

fn run(dir: &Path, threads: usize, args: &[&str]) {
    let out = Command::new(env!("CARGO_BIN_EXE_ipose"))
        .current_dir(dir)
        .env("RAYON_NUM_THREADS", threads.to_string())
        .args(args)
        .output()
        .unwrap();
    assert!(
        out.status.success(),
        "ipose {args:?} with {threads} threads: {}",
        String::from_utf8_lossy(&out.stderr)
    );
}

fn read(p: PathBuf) -> Vec<u8> {
    std::fs::read(&p).unwrap_or_else(|e| panic!("{}: {e}", p.display()))
}

/// The pose columns (scene, image, object, score, R, t) of a BOP results CSV, not the time.
fn poses(p: PathBuf) -> Vec<String> {
    String::from_utf8(read(p))
        .unwrap()
        .lines()
        .map(|l| l.rsplit_once(',').map(|(a, _)| a).unwrap_or(l).to_string())
        .collect()
}

// Sizes large enough that the gemms are split over threads (including along the inner
// dimension, where partial sums meet).
const COORD: &str = r#"
[net]
input_size = 64
[train]
batch_size = 8
val_size = 4
warmup_steps = 1
val_every = 100
save_every = 100
[stream]
workers = 2
"#;

const SEG: &str = r#"
[net]
input_width = 128
input_height = 96
[train]
pool_size = 6
val_images = 2
val_every = 100
save_every = 100
"#;

#[test]
fn one_and_three_threads_give_identical_results() {
    let dir = temp("threads");
    std::fs::write(dir.join("coord.toml"), COORD).unwrap();
    std::fs::write(dir.join("seg.toml"), SEG).unwrap();
    for (split, images, seed) in [("train", 6, 1), ("test", 3, 2)] {
        let cfg = SynthConfig {
            scenes: 1,
            images_per_scene: images,
            objects_per_scene: [3, 3],
            seed,
            ..Default::default()
        };
        generate(
            &dir.join("ds"),
            split,
            &builtin_models(),
            &Backgrounds::load(None).unwrap(),
            &cfg,
            &|_, _| {},
        )
        .unwrap();
    }
    for t in [1, 3] {
        let ck = format!("ck{t}");
        for modality in ["rgb", "rgbd"] {
            run(
                &dir,
                t,
                &[
                    "train",
                    "--object",
                    "pebble",
                    "--modality",
                    modality,
                    "--steps",
                    "4",
                    "--config",
                    "coord.toml",
                    "--checkpoints",
                    &ck,
                ],
            );
        }
        run(
            &dir,
            t,
            &[
                "train-seg",
                "--dataset",
                "ds",
                "--steps",
                "3",
                "--config",
                "seg.toml",
                "--checkpoints",
                &ck,
            ],
        );
        for modality in ["rgb", "rgbd"] {
            run(
                &dir,
                t,
                &[
                    "eval",
                    "--dataset",
                    "ds",
                    "--modality",
                    modality,
                    "--coords",
                    "net",
                    "--objects",
                    "pebble",
                    "--checkpoints",
                    &ck,
                    "--overlays",
                    "0",
                    "--out",
                    &format!("eval-{modality}-{t}"),
                ],
            );
        }
    }
    for f in [
        "pebble_rgb.safetensors",
        "pebble_rgb.optim.safetensors",
        "pebble_rgbd.safetensors",
        "pebble_rgbd.optim.safetensors",
        "segnet_rgb.safetensors",
        "segnet_rgb.optim.safetensors",
    ] {
        assert!(
            read(dir.join("ck1").join(f)) == read(dir.join("ck3").join(f)),
            "{f} differs between 1 and 3 threads"
        );
    }
    for modality in ["rgb", "rgbd"] {
        let p1 = poses(dir.join(format!("eval-{modality}-1/ipose_ds-test.csv")));
        let p3 = poses(dir.join(format!("eval-{modality}-3/ipose_ds-test.csv")));
        assert!(p1.len() > 1, "{modality}: no poses");
        assert_eq!(p1, p3, "{modality} poses differ between 1 and 3 threads");
    }
    let _ = std::fs::remove_dir_all(&dir);
}
