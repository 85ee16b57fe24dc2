//! `ipose train-seg` (stage 1 training) and `ipose segment` (inference on one image).

use std::path::PathBuf;

use anyhow::{anyhow, bail, Context, Result};
use image::{Rgb, RgbImage};

use crate::base::modality::Modality;
use crate::data::bop::{load_image, Mask};
use crate::data::model_info::find_model;
use crate::nets::seg::config::{ScaleMerge, SegConfig};
use crate::nets::seg::predict::{SegOverrides, SegPredictor};
use crate::nets::seg::run::SegTrainReport;
use crate::nets::seg::train::{prepare, SegTrainer};
use crate::util::save_png_atomic;

/// The arguments of `ipose train-seg`.
#[derive(Debug, Clone, clap::Args)]
pub struct TrainSegArgs {
    /// Objects (names or ids, comma-separated); default: all models of the dataset.
    #[arg(long, value_delimiter = ',')]
    pub objects: Vec<String>,
    /// BOP dataset; default: one synthesised from --models into `--checkpoints`/synth/<key>
    /// (the key names the models and settings; reused only by a run with the same).
    #[arg(long)]
    pub dataset: Option<PathBuf>,
    #[arg(long)]
    pub models: Option<PathBuf>,
    #[arg(long, default_value = "train")]
    pub split: String,
    /// Config (TOML); default: the built-in defaults (configs/segnet.toml shows them).
    #[arg(long)]
    pub config: Option<PathBuf>,
    /// Total steps (overrides the config's `steps`); beside --minutes, a cap on the steps.
    #[arg(long)]
    pub steps: Option<u64>,
    /// Train for this many minutes (the config's `steps` does not cap it; --steps does). The
    /// learning-rate schedule spans the steps the time is estimated to allow.
    #[arg(long)]
    pub minutes: Option<f64>,
    /// Folder of background photos for the training stream; default: procedural textures.
    #[arg(long)]
    pub backgrounds: Option<PathBuf>,
    /// Another BOP dataset (e.g. `../shared/lmo_val`) whose images are a held-out validation
    /// set: box and mask AP@0.5 and the recall of ≥50%-visible instances.
    #[arg(long)]
    pub val_dataset: Option<PathBuf>,
    /// Split of `--val-dataset`.
    #[arg(long, default_value = "test")]
    pub val_split: String,
    /// Images of `--val-dataset` used.
    #[arg(long, default_value_t = 40)]
    pub val_images: usize,
    /// Train without the image stream (dataset images and fixed composites only).
    #[arg(long)]
    pub no_stream: bool,
    #[arg(long, default_value_t = 0)]
    pub seed: u64,
    #[arg(long)]
    pub resume: bool,
    #[arg(long, default_value = "checkpoints")]
    pub checkpoints: PathBuf,
    /// Overrides the config's `[net] depth` (the set trainer's RGB-D network).
    #[arg(skip)]
    pub depth: Option<bool>,
    #[arg(skip)]
    pub quiet: bool,
}

/// The arguments of `ipose segment`.
#[derive(Debug, Clone, clap::Args)]
pub struct SegmentArgs {
    #[arg(long)]
    pub image: PathBuf,
    #[arg(long, default_value = "checkpoints")]
    pub checkpoints: PathBuf,
    #[arg(long, default_value = "out/segment")]
    pub out: PathBuf,
    /// Scene id written to `detections.json` (BOP detections format).
    #[arg(long, default_value_t = 0)]
    pub scene_id: u32,
    /// Image id written to `detections.json`.
    #[arg(long, default_value_t = 0)]
    pub image_id: u32,
    /// Inference scales (comma-separated, e.g. `1,1.5`; scales above 1 help with small,
    /// distant objects); default: the checkpoint's `infer_scales`.
    #[arg(long, value_delimiter = ',')]
    pub scales: Vec<f32>,
    /// With several scales, take each object from one scale only: the largest at which its
    /// box spans at most this many network pixels (0: all merged by NMS); default: the
    /// checkpoint's `infer_split_px`.
    #[arg(long)]
    pub split_px: Option<f32>,
    /// With several scales, how their detections are merged: `nms` (the best-scored kept) or
    /// `mean` (each scale run on its own, each detection scored by the mean over the scales
    /// of their best detection of it); default: the checkpoint's `infer_scale_merge`.
    #[arg(long, value_enum)]
    pub scale_merge: Option<ScaleMerge>,
    /// Test-time flipping (`true` or `false`: also run on the mirrored image and average the
    /// two views); default: the checkpoint's `infer_flip`.
    #[arg(long)]
    pub flip: Option<bool>,
    /// Decoding of the image before the network: each colour value v (0–1) becomes v^G (1:
    /// as it is; 2.2: a camera's display-encoded photo turned back into linear light, as
    /// ipose renders it); default: the checkpoint's `infer_gamma`.
    #[arg(long)]
    pub gamma: Option<f32>,
    /// Refine the masks by the image's colours (`true` or `false`: each re-drawn within a
    /// band around its outline); default: the checkpoint's `infer_refine`.
    #[arg(long)]
    pub refine: Option<bool>,
    /// Give each detection its mask's tight box (`true`) or the box the network regressed
    /// (`false`); default: the checkpoint's `infer_mask_box`.
    #[arg(long)]
    pub mask_box: Option<bool>,
    /// Multiply each detection's score by its mask's agreement with the image's colours
    /// (`true`; the IoU of the mask before and after the refinement) or not (`false`);
    /// default: the checkpoint's `infer_refine_score`. Needs the refinement.
    #[arg(long)]
    pub refine_score: Option<bool>,
    /// Score down each detection whose mask overlaps a better-scored one of another class
    /// (`true`; by `1 − IoU` above an IoU of 0.5) or not (`false`); default: the
    /// checkpoint's `infer_cross_class`.
    #[arg(long)]
    pub cross_class: Option<bool>,
    /// Detections kept per image at most, best first (after the per-class NMS); default: the
    /// checkpoint's `max_detections` (20; 40 in the RGB recipe).
    #[arg(long)]
    pub max_detections: Option<usize>,
    /// Checkpoint folders of further segmentation networks of the same objects
    /// (comma-separated) whose detections are merged with those of `--checkpoints`' network
    /// (an ensemble: per-class NMS, each kept detection scored by the networks' mean score).
    #[arg(long, value_delimiter = ',')]
    pub ensemble: Vec<PathBuf>,
    /// Depth image (16-bit PNG, the size of `--image`) for a network trained with depth
    /// (`[net] depth = true`).
    #[arg(long, requires = "depth_scale")]
    pub depth: Option<PathBuf>,
    /// Depth PNG value × this = mm (BOP's `depth_scale`; never assumed).
    #[arg(long, requires = "depth")]
    pub depth_scale: Option<f64>,
}

impl Default for TrainSegArgs {
    fn default() -> Self {
        Self {
            objects: Vec::new(),
            dataset: None,
            models: None,
            split: "train".into(),
            config: None,
            steps: None,
            minutes: None,
            backgrounds: None,
            val_dataset: None,
            val_split: "test".into(),
            val_images: 40,
            no_stream: false,
            seed: 0,
            resume: false,
            checkpoints: PathBuf::from("checkpoints"),
            depth: None,
            quiet: false,
        }
    }
}

pub fn train(args: &TrainSegArgs) -> Result<SegTrainReport> {
    crate::util::tune_allocator();
    let mut cfg: SegConfig = super::synth::load_config(args.config.as_deref())?;
    if let Some(s) = args.steps {
        cfg.train.steps = s;
    }
    if args.no_stream {
        cfg.stream.enabled = false;
    }
    if let Some(d) = args.depth {
        cfg.net.depth = d;
    }
    cfg.net.validate().map_err(|e| anyhow!("config: {e}"))?;
    cfg.train.validate().map_err(|e| anyhow!("config: {e}"))?;
    cfg.stream.validate().map_err(|e| anyhow!("config: {e}"))?;
    let targs = super::train::TrainArgs {
        dataset: args.dataset.clone(),
        models: args.models.clone(),
        split: args.split.clone(),
        seed: args.seed,
        quiet: args.quiet,
        checkpoints: args.checkpoints.clone(),
        ..Default::default()
    };
    let (root, split) = super::train::ensure_dataset(&targs)?;
    let ds = super::open_dataset(&root, &split, args.quiet)?;
    let models = ds.models()?;
    let chosen: Vec<&crate::base::object::ObjectModel> = if args.objects.is_empty() {
        models.iter().collect()
    } else {
        args.objects
            .iter()
            .map(|o| {
                find_model(&models, o).ok_or_else(|| {
                    anyhow!("object '{o}' is not in {}", root.join("models").display())
                })
            })
            .collect::<Result<_>>()?
    };
    let ids: Vec<u32> = chosen.iter().map(|m| m.id).collect();
    let names: Vec<String> = chosen.iter().map(|m| m.name.clone()).collect();
    let (pool, val) = prepare(&ds, &ids, &cfg, args.seed)?;
    let mut tr = SegTrainer::new(cfg.clone(), ids, names.clone(), pool, val, args.seed)?;
    if cfg.stream.enabled {
        let targets: Vec<crate::base::object::ObjectModel> =
            chosen.iter().map(|m| (*m).clone()).collect();
        // Distractors: the built-in shapes that are not among the targets.
        let distractors = crate::data::builtin::builtin_models()
            .into_iter()
            .filter(|b| !names.contains(&b.name))
            .collect();
        let s0 = &ds.scenes[0];
        let k = s0.load_frame(s0.image_ids()[0])?.k;
        let gen = crate::nets::seg::stream::SegGenerator::new(
            crate::nets::seg::stream::SegGeneratorSpec {
                cfg: cfg.stream.clone(),
                width: cfg.net.input_width,
                height: cfg.net.input_height,
                k,
                models: &targets,
                distractors,
                backgrounds: crate::data::synth::Backgrounds::load(args.backgrounds.as_deref())?,
                seed: args.seed,
                depth: cfg.net.depth,
                reliefs: cfg.net.reliefs(),
                colour: cfg.net.colour_planes(),
            },
        )?;
        tr = tr.with_stream(gen);
    }
    if let Some(vd) = &args.val_dataset {
        let vds = super::open_dataset(vd, &args.val_split, args.quiet)?;
        tr.ood = crate::nets::seg::train::val_images(&vds, &chosen, args.val_images)?;
    }
    if args.resume {
        if !tr.can_resume(&args.checkpoints) {
            bail!(
                "--resume: no segmentation checkpoint in {} ({})",
                args.checkpoints.display(),
                tr.paths(&args.checkpoints).0.display()
            );
        }
        tr.resume(&args.checkpoints)?;
    }
    let budget =
        crate::nets::common::budget::Budget::from_args(args.steps, args.minutes, cfg.train.steps)
            .map_err(|e| anyhow!(e))?;
    let pb =
        super::synth::progress_bar(budget.cap().unwrap_or(0) as usize, "train-seg", args.quiet);
    pb.set_position(tr.meta.step);
    let has_cls = tr.meta.config.net.roi_classifier;
    let report = crate::nets::seg::run::run(&mut tr, budget, &args.checkpoints, &mut |p| {
        let fmt = |m: &crate::eval::detection::SegMetrics| {
            format!(
                "box AP50 {:.2} mask AP50 {:.2} recall {:.2}",
                m.mean_box_ap50, m.mean_mask_ap50, m.recall50_visible
            )
        };
        let cls = if has_cls {
            format!(" class {:.3}", p.loss.cls)
        } else {
            String::new()
        };
        pb.set_length(p.total);
        pb.set_eta(p.seconds_left);
        pb.set_message(format!(
            "loss {:.3} (heat {:.3} box {:.3} mask {:.3}{cls}) {:.0} ms/step{}{}{}",
            p.loss.total,
            p.loss.heat,
            p.loss.reg,
            p.loss.mask,
            p.ms_per_step,
            p.seconds_left
                .map(|s| format!(" {s:.0} s left"))
                .unwrap_or_default(),
            p.validation
                .as_ref()
                .map(|m| format!(" | {}", fmt(m)))
                .unwrap_or_default(),
            p.validation_ood
                .as_ref()
                .map(|m| format!(" | ood {}", fmt(m)))
                .unwrap_or_default()
        ));
        pb.set_position(p.step);
    })?;
    pb.finish_and_clear();
    if let (Some(n), false) = (&report.note, args.quiet) {
        eprintln!("note: {n}");
    }
    if std::env::var("IPOSE_PROFILE").is_ok() {
        eprint!(
            "where the time went:\n{}",
            crate::nets::common::ops::profile_report(report.steps)
        );
    }
    Ok(report)
}

const PALETTE: [[u8; 3]; 8] = [
    [230, 25, 75],
    [60, 180, 75],
    [255, 225, 25],
    [0, 130, 200],
    [245, 130, 48],
    [145, 30, 180],
    [70, 240, 240],
    [240, 50, 230],
];

pub fn segment(args: &SegmentArgs) -> Result<serde_json::Value> {
    let (image, checkpoints, out) = (&args.image, &args.checkpoints, &args.out);
    let rgb: RgbImage = load_image(image)?.to_rgb8();
    let modality = if args.depth.is_some() {
        Modality::Rgbd
    } else {
        Modality::Rgb
    };
    let o = SegOverrides {
        scales: (!args.scales.is_empty()).then(|| args.scales.clone()),
        split_px: args.split_px,
        scale_merge: args.scale_merge,
        roi_rescore: None,
        flip: args.flip,
        gamma: args.gamma,
        refine: args.refine,
        refine_score: args.refine_score,
        mask_box: args.mask_box,
        cross_class: args.cross_class,
        max_detections: args.max_detections,
        ensemble: args.ensemble.clone(),
    };
    let p = SegPredictor::load_with(checkpoints, modality, &o)?;
    let depth = match (&args.depth, args.depth_scale) {
        (Some(d), Some(scale)) => {
            if !(scale.is_finite() && scale > 0.0) {
                bail!("--depth-scale {scale}: needs a positive number");
            }
            Some(crate::data::bop::load_depth(d, scale, rgb.dimensions())?)
        }
        _ => None,
    };
    let t0 = std::time::Instant::now();
    let dets = p
        .predict(&rgb, depth.as_deref())
        .with_context(|| format!("segmenting {}", image.display()))?;
    let secs = t0.elapsed().as_secs_f64();
    std::fs::create_dir_all(out).with_context(|| format!("creating {}", out.display()))?;
    // Masks of an earlier run in this folder would mix with this run's: remove them.
    for e in std::fs::read_dir(out).with_context(|| format!("reading {}", out.display()))? {
        let p = e?.path();
        let name = p.file_name().and_then(|n| n.to_str()).unwrap_or("");
        if name.starts_with("mask_") && name.ends_with(".png") {
            std::fs::remove_file(&p).with_context(|| format!("removing {}", p.display()))?;
        }
    }
    let (w, h) = rgb.dimensions();
    let mut overlay = rgb.clone();
    let mut list = Vec::new();
    let mut records = Vec::new();
    for (i, d) in dets.iter().enumerate() {
        let c = PALETTE[i % PALETTE.len()];
        let m = Mask {
            width: w,
            height: h,
            data: d.mask.clone(),
        };
        records.push(crate::data::detections::DetectionRecord::new(
            args.scene_id,
            args.image_id,
            p.meta.obj_ids[d.class],
            d.score as f64,
            &m,
            secs,
        ));
        let mp = out.join(format!("mask_{i:03}.png"));
        save_png_atomic(&mp, &m.to_image())?;
        for y in 0..h {
            for x in 0..w {
                if m.get(x, y) {
                    let px = overlay.get_pixel_mut(x, y);
                    for (p, &ck) in px.0.iter_mut().zip(c.iter()) {
                        *p = ((*p as u16 + ck as u16) / 2) as u8;
                    }
                }
            }
        }
        let b = d.bbox;
        for (a, bb) in [
            ((b[0], b[1]), (b[2], b[1])),
            ((b[2], b[1]), (b[2], b[3])),
            ((b[2], b[3]), (b[0], b[3])),
            ((b[0], b[3]), (b[0], b[1])),
        ] {
            crate::eval::draw::line(
                &mut overlay,
                (a.0 as f64, a.1 as f64),
                (bb.0 as f64, bb.1 as f64),
                Rgb(c),
            );
        }
        crate::eval::draw::text(
            &mut overlay,
            &format!("{}", p.meta.obj_ids[d.class]),
            b[0].max(0.0) as u32,
            (b[1] - 12.0).max(0.0) as u32,
            2,
            Rgb(c),
        );
        list.push(serde_json::json!({
            "object": p.meta.names[d.class],
            "obj_id": p.meta.obj_ids[d.class],
            "score": d.score,
            "bbox_xyxy": d.bbox,
            "mask_pixels": d.mask_pixels,
            "mask": mp.display().to_string(),
        }));
    }
    let ov = out.join("overlay.png");
    save_png_atomic(&ov, &overlay)?;
    let dp = out.join("detections.json");
    crate::data::detections::write_detections(&dp, &records)?;
    Ok(serde_json::json!({
        "image": image.display().to_string(),
        "instances": list,
        "overlay": ov.display().to_string(),
        "detections": dp.display().to_string(),
    }))
}
