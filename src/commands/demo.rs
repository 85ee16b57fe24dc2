//! `ipose demo`: the whole pipeline on a fresh machine with no files — synthesise train and
//! test sets of the built-in objects (or `--models`), train small coordinate networks (RGB and
//! RGB-D) for every object and the segmentation network, then run the ablation and print its
//! table.

use std::path::PathBuf;

use anyhow::Result;

use crate::base::modality::Modality;
use crate::data::models::load_models;
use crate::data::synth::{generate, Backgrounds, SynthConfig};
use crate::nets::coord::train::CoordConfig;

/// The arguments of `ipose demo`.
#[derive(Debug, Clone, clap::Args)]
pub struct DemoArgs {
    /// BOP models folder, or `lmo` for the bundled LM-O models; default: the built-in objects.
    #[arg(long)]
    pub models: Option<PathBuf>,
    /// Background photos; default: procedural textures.
    #[arg(long)]
    pub backgrounds: Option<PathBuf>,
    #[arg(long, default_value = "out/demo")]
    pub out: PathBuf,
    /// Training steps per coordinate network.
    #[arg(long, default_value_t = DemoArgs::default().steps)]
    pub steps: u64,
    /// Training steps of the segmentation network.
    #[arg(long, default_value_t = DemoArgs::default().seg_steps)]
    pub seg_steps: u64,
    #[arg(skip = DemoArgs::default().train_images)]
    pub train_images: usize,
    #[arg(skip = DemoArgs::default().test_images)]
    pub test_images: usize,
    #[arg(long, default_value_t = 0)]
    pub seed: u64,
    #[arg(skip)]
    pub quiet: bool,
}

impl Default for DemoArgs {
    fn default() -> Self {
        Self {
            models: None,
            backgrounds: None,
            out: PathBuf::from("out/demo"),
            steps: 400,
            seg_steps: 900,
            train_images: 48,
            test_images: 12,
            seed: 0,
            quiet: false,
        }
    }
}

pub fn run(args: &DemoArgs) -> Result<String> {
    let t0 = std::time::Instant::now();
    crate::util::tune_allocator();
    let models = load_models(args.models.as_deref())?;
    let bgs = Backgrounds::load(args.backgrounds.as_deref())?;
    let data = args.out.join("data");
    let n_obj = models.len();
    let per_scene = n_obj.clamp(3, 8);
    let say = |m: String| {
        if !args.quiet {
            eprintln!("[{:>6.1}s] {m}", t0.elapsed().as_secs_f64());
        }
    };
    for (split, images, seed) in [
        ("train", args.train_images, args.seed),
        ("test", args.test_images, args.seed + 1000),
    ] {
        let scenes = 2usize;
        let cfg = SynthConfig {
            scenes,
            images_per_scene: images.div_ceil(scenes).max(1),
            objects_per_scene: [per_scene, per_scene],
            placement_radius_mm: 150.0 + 15.0 * n_obj as f64,
            seed,
            ..Default::default()
        };
        say(format!(
            "synthesising {} {split} images of {n_obj} objects",
            cfg.scenes * cfg.images_per_scene
        ));
        let pb = super::synth::progress_bar(cfg.scenes * cfg.images_per_scene, split, args.quiet);
        generate(&data, split, &models, &bgs, &cfg, &|d, _| {
            pb.set_position(d as u64)
        })?;
        pb.finish_and_clear();
    }
    let ck = args.out.join("checkpoints");
    let mut coord_cfg = CoordConfig::default();
    coord_cfg.train.val_size = 32;
    coord_cfg.train.val_every = args.steps.max(1);
    coord_cfg.train.save_every = args.steps.max(1);
    coord_cfg.train.steps = args.steps;
    coord_cfg.train.warmup_steps = (args.steps / 10).min(100);
    std::fs::create_dir_all(&args.out)?;
    for m in &models {
        for modality in [Modality::Rgb, Modality::Rgbd] {
            say(format!(
                "training the {} coordinate network of {} ({} steps on the sample stream)",
                modality.name(),
                m.name,
                args.steps
            ));
            let targs = super::train::TrainArgs {
                object: m.name.clone(),
                modality,
                models: args.models.clone(),
                backgrounds: args.backgrounds.clone(),
                steps: Some(args.steps),
                seed: args.seed,
                checkpoints: ck.clone(),
                quiet: args.quiet,
                ..Default::default()
            };
            let mut tr = super::train::build_trainer(&targs, &coord_cfg)?;
            let r = crate::nets::coord::run::run(
                &mut tr,
                crate::nets::coord::run::Budget::Steps(args.steps),
                &ck,
                &mut |_| {},
            )?;
            let pct = |v: Option<f64>| {
                v.map(|v| format!("{:.1}%", 100.0 * v))
                    .unwrap_or("-".into())
            };
            say(format!(
                "  {}: loss {:.4}, held-out inlier rate {} (occluded {}), {:.0} images/s",
                m.name,
                r.final_loss,
                pct(r.val_inlier_rate),
                pct(r.val_occluded_inlier_rate),
                r.images_per_second
            ));
        }
    }
    say(format!(
        "training the segmentation network on all {n_obj} objects ({} steps)",
        args.seg_steps
    ));
    let sr = super::seg::train(&super::seg::TrainSegArgs {
        dataset: Some(data.clone()),
        backgrounds: args.backgrounds.clone(),
        steps: Some(args.seg_steps),
        seed: args.seed,
        checkpoints: ck.clone(),
        quiet: args.quiet,
        ..Default::default()
    })?;
    let pct = |v: Option<f64>| {
        v.map(|v| format!("{:.1}%", 100.0 * v))
            .unwrap_or("-".into())
    };
    say(format!(
        "  segmentation: held-out box AP50 {}, mask AP50 {}",
        pct(sr.validation.as_ref().map(|m| m.mean_box_ap50)),
        pct(sr.validation.as_ref().map(|m| m.mean_mask_ap50)),
    ));
    let test = super::open_dataset(&data, "test", args.quiet)?;
    let test_models = test.models()?;
    let mut pipe = crate::pipeline::Pipeline::new(&test_models, &ck);
    let det = crate::eval::runner::detection_ap(
        &test,
        &mut pipe,
        crate::pipeline::SegSource::Net,
        crate::base::modality::Modality::Rgb,
        &Default::default(),
    )?;
    say(format!(
        "  segmentation on the test set: box mAP@0.5 {:.1}%, mask mAP@0.5 {:.1}%",
        100.0 * det.mean_box_ap50,
        100.0 * det.mean_mask_ap50
    ));
    say("running the ablation on the test set".into());
    let table = super::ablate::run(&super::ablate::AblateArgs {
        dataset: data,
        objects: Vec::new(),
        config: None,
        checkpoints: ck,
        out: args.out.join("ablate"),
        detections: None,
        max_images: None,
        seed: args.seed,
        quiet: args.quiet,
    })?;
    say(format!(
        "done in {:.0} s; table saved to {}",
        t0.elapsed().as_secs_f64(),
        args.out.join("ablate/ablation.md").display()
    ));
    Ok(format!(
        "segmentation (test set): box mAP@0.5 {:.1}%, mask mAP@0.5 {:.1}%\n\n{}",
        100.0 * det.mean_box_ap50,
        100.0 * det.mean_mask_ap50,
        table.markdown()
    ))
}
