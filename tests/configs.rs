//! The shipped configs are the defaults: each file under `configs/` parses to its type's
//! `Default`, so the two cannot drift.

use std::path::Path;

use serde::de::DeserializeOwned;
use serde::Serialize;

fn same_as_default<T: DeserializeOwned + Serialize + Default>(file: &str) {
    let path = Path::new(env!("CARGO_MANIFEST_DIR"))
        .join("configs")
        .join(file);
    let text = std::fs::read_to_string(&path).unwrap();
    let parsed: T = toml::from_str(&text).unwrap_or_else(|e| panic!("{}: {e}", path.display()));
    let a = serde_json::to_value(&parsed).unwrap();
    let b = serde_json::to_value(T::default()).unwrap();
    assert_eq!(a, b, "{} differs from the defaults", path.display());
}

#[test]
fn shipped_configs_equal_the_defaults() {
    same_as_default::<ipose::nets::coord::train::CoordConfig>("coordnet.toml");
    same_as_default::<ipose::data::synth::SynthConfig>("synth.toml");
    same_as_default::<ipose::nets::seg::config::SegConfig>("segnet.toml");
    same_as_default::<ipose::commands::ablate::AblateConfig>("ablate.toml");
    same_as_default::<ipose::nets::cls::ClsConfig>("clsnet.toml");
}

/// A segmentation recipe of `configs/recipes/`, parsed.
fn seg_recipe(name: &str) -> ipose::nets::seg::config::SegConfig {
    let path = Path::new(env!("CARGO_MANIFEST_DIR"))
        .join("configs/recipes")
        .join(name);
    let text = std::fs::read_to_string(&path).unwrap();
    toml::from_str(&text).unwrap_or_else(|e| panic!("{}: {e}", path.display()))
}

/// The recipe of the README's 30-minute RGB-D stage-1 figures parses and is what it says.
#[test]
fn the_rgbd_stage1_recipe_parses_to_a_valid_depth_network_with_fine_masks_run_at_1_5() {
    let cfg = seg_recipe("segnet_rgbd_30min.toml");
    assert!(cfg.net.depth && cfg.net.depth_relief && cfg.net.mask_fine);
    assert!(cfg.net.validate().is_ok());
    assert_eq!(cfg.net.in_channels(), 6);
    assert!(cfg.train.validate().is_ok());
    assert_eq!(cfg.train.infer_scales, vec![1.5]);
}

/// The RGB stage-1 recipe parses to a colour-only network with fine masks run at 1.25, 1.5 and
/// 1.75 with their detections averaged, trained on a cluttered stream.
#[test]
fn the_rgb_stage1_recipe_parses_to_a_colour_network_with_fine_masks_run_at_three_scales_averaged() {
    let cfg = seg_recipe("segnet_rgb_30min.toml");
    assert!(!cfg.net.depth && cfg.net.mask_fine);
    assert!(cfg.net.validate().is_ok());
    assert_eq!(cfg.net.in_channels(), 3);
    assert!(cfg.train.validate().is_ok());
    assert_eq!(cfg.train.infer_scales, vec![1.25, 1.5, 1.75]);
    assert_eq!(
        cfg.train.infer_scale_merge,
        ipose::nets::seg::config::ScaleMerge::Mean
    );
    assert_eq!(cfg.train.max_detections, 40);
    assert!(cfg.train.infer_refine && cfg.train.infer_refine_score && cfg.train.infer_mask_box);
    assert!(cfg.train.infer_cross_class);
    assert!(cfg.stream.validate().is_ok());
    assert_eq!(cfg.stream.distractors, [2, 8]);
    assert!(cfg.stream.distractor_photo_prob > 0.5);
}

/// A value that would panic or silently produce garbage is an error naming the key.
#[test]
fn zero_and_reversed_config_values_are_errors_naming_the_key() {
    use ipose::data::synth::SynthConfig;
    use ipose::nets::coord::train::{CoordConfig, TrainConfig};
    use ipose::nets::seg::config::SegTrainConfig;
    for (cfg, key) in [
        (
            TrainConfig {
                val_every: 0,
                ..Default::default()
            },
            "val_every",
        ),
        (
            TrainConfig {
                save_every: 0,
                ..Default::default()
            },
            "save_every",
        ),
        (
            TrainConfig {
                pool_size: 0,
                ..Default::default()
            },
            "pool_size",
        ),
        (
            TrainConfig {
                lr: -1.0,
                ..Default::default()
            },
            "lr",
        ),
    ] {
        let c = CoordConfig {
            train: cfg,
            ..Default::default()
        };
        let e = c.validate().unwrap_err();
        assert!(e.contains(key), "{key}: {e}");
    }
    let mut c = CoordConfig::default();
    c.stream.distance_mm = [900.0, 500.0];
    assert!(c.validate().unwrap_err().contains("distance_mm"));
    let e = SegTrainConfig {
        val_every: 0,
        ..Default::default()
    }
    .validate()
    .unwrap_err();
    assert!(e.contains("val_every"), "{e}");
    let e = SynthConfig {
        elevation_deg: [60.0, 20.0],
        ..Default::default()
    }
    .validate()
    .unwrap_err()
    .to_string();
    assert!(e.contains("elevation_deg"), "{e}");
    assert!(CoordConfig::default().validate().is_ok());
    assert!(SegTrainConfig::default().validate().is_ok());
    assert!(SynthConfig::default().validate().is_ok());
}

/// The RGB stage-2 recipe: its coordinate config mixes dataset crops (taking a detector's
/// masks where detections are given) for 12000 steps, its scenes are a valid synthetic set of
/// crowded tabletops.
#[test]
fn the_rgb_stage2_scene_recipes_parse_to_valid_configs() {
    let dir = Path::new(env!("CARGO_MANIFEST_DIR")).join("configs/recipes");
    let read = |name: &str| std::fs::read_to_string(dir.join(name)).unwrap();
    let coord: ipose::nets::coord::train::CoordConfig =
        toml::from_str(&read("coordnet_rgb_scenes.toml")).unwrap();
    assert!(coord.validate().is_ok());
    assert!(coord.stream.dataset_ratio > 0.0 && coord.stream.detector_mask_prob > 0.0);
    assert!(coord.stream.dataset_cache >= 600);
    // The recipe trains each network for the 12000 steps docs/stage2.md measured, not the
    // default's 1000.
    assert_eq!(coord.train.steps, 12000);
    let synth: ipose::data::synth::SynthConfig =
        toml::from_str(&read("synth_rgb_stage2_scenes.toml")).unwrap();
    assert!(synth.validate().is_ok());
    assert_eq!(synth.scenes * synth.images_per_scene, 600);
    assert!(synth.objects_per_scene[1] >= 8);
}

/// The two selection splits of configs/splits/ parse and validate; `lamps` uses the second
/// image formation and `ood` the default one.
#[test]
fn the_selection_split_configs_parse_to_two_looks() {
    use ipose::data::synth::SynthConfig;
    use ipose::data::synth_look::SynthLighting;
    let read = |name: &str| -> SynthConfig {
        let path = Path::new(env!("CARGO_MANIFEST_DIR"))
            .join("configs/splits")
            .join(name);
        let text = std::fs::read_to_string(&path).unwrap();
        toml::from_str(&text).unwrap_or_else(|e| panic!("{}: {e}", path.display()))
    };
    let ood = read("ood.toml");
    let lamps = read("lamps.toml");
    assert!(ood.validate().is_ok() && lamps.validate().is_ok());
    assert_eq!(ood.lighting, SynthLighting::Lambert);
    assert_eq!(lamps.lighting, SynthLighting::Lamps);
    assert!(lamps.jpeg_quality.is_some() && lamps.blur_sigma[1] > 0.0);
    assert_eq!(ood.objects_per_scene, [8, 8]);
    assert_eq!(lamps.objects_per_scene, [8, 8]);
    assert_ne!(ood.seed, lamps.seed);
}
