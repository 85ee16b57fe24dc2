//! `ipose train-cls`: trains the second look ([`crate::nets::cls`]). Parsing and printing
//! only.

use std::path::{Path, PathBuf};

use anyhow::{anyhow, Context, Result};

use crate::base::camera::Intrinsics;
use crate::base::mask::Mask;
use crate::data::bop::BopDataset;
use crate::data::detections::{write_detections, DetectionRecord, DetectionSet};
use crate::data::model_info::find_model;
use crate::data::models::load_models;
use crate::data::synth::Backgrounds;
use crate::nets::cls::mined::{mine_detections, MinedCrops};
use crate::nets::cls::train::{run as cls_run, ClsReport, ClsTrainer, MinedInfo, MODALITY};
use crate::nets::cls::ClsConfig;
use crate::nets::common::budget::Budget;
use crate::nets::seg::predict::SegPredictor;

/// The arguments of `ipose train-cls`.
#[derive(Debug, Clone, clap::Args)]
pub struct TrainClsArgs {
    /// BOP models folder, or `lmo` for the bundled LM-O models (default: the built-in
    /// objects).
    #[arg(long)]
    pub models: Option<PathBuf>,
    /// Objects (names or ids, comma-separated); default: every model. A detection of an
    /// object the segmentation network knows but the second look does not is relabelled
    /// among the others only.
    #[arg(long, value_delimiter = ',')]
    pub objects: Vec<String>,
    /// Config (TOML); default: the built-in defaults (configs/clsnet.toml shows them).
    #[arg(long)]
    pub config: Option<PathBuf>,
    /// Total steps (overrides the config's `steps`); beside --minutes, a cap on the steps.
    #[arg(long)]
    pub steps: Option<u64>,
    /// Train for this many minutes (the config's `steps` does not cap it; --steps does).
    #[arg(long)]
    pub minutes: Option<f64>,
    /// Photos for the crops' backgrounds and the background class (default: procedural
    /// textures).
    #[arg(long)]
    pub backgrounds: Option<PathBuf>,
    /// Training images (BOP dataset, never a validation set, e.g. the crowded scenes of
    /// `configs/recipes/synth_rgb_stage2_scenes.toml`) that the colour segmentation network in
    /// --checkpoints detects: the detections (almost) off every annotated object become
    /// background crops (`[train] mined_share` of them), those that match an instance become
    /// crops of its object cut by the detector's mask (`[train] mined_positive_share` of the
    /// object crops). The detections are written to `clsnet_rgb.mined_detections.json`.
    #[arg(long)]
    pub dataset: Option<PathBuf>,
    #[arg(long, default_value = "train")]
    pub split: String,
    /// With --dataset: its detections read from this file (BOP detections JSON, e.g. the
    /// `detections.json` of `ipose eval --dataset D --split S --seg net --second-look false`)
    /// instead of detected by the network in --checkpoints.
    #[arg(long, requires = "dataset")]
    pub dataset_detections: Option<PathBuf>,
    #[arg(long, default_value_t = 0)]
    pub seed: u64,
    /// Folder the checkpoint set (`clsnet_rgb.*`) is written to: the segmentation
    /// network's, so that `--second-look` finds it beside it.
    #[arg(long, default_value = "checkpoints")]
    pub checkpoints: PathBuf,
    #[arg(skip)]
    pub quiet: bool,
}

impl Default for TrainClsArgs {
    fn default() -> Self {
        Self {
            models: None,
            objects: Vec::new(),
            config: None,
            steps: None,
            minutes: None,
            backgrounds: None,
            dataset: None,
            split: "train".into(),
            dataset_detections: None,
            seed: 0,
            checkpoints: PathBuf::from("checkpoints"),
            quiet: false,
        }
    }
}

/// Trains the second look of `args`' objects.
pub fn train(args: &TrainClsArgs) -> Result<ClsReport> {
    crate::util::tune_allocator();
    let mut cfg: ClsConfig = super::synth::load_config(args.config.as_deref())?;
    if let Some(s) = args.steps {
        cfg.train.steps = s;
    }
    cfg.validate().map_err(|e| anyhow!("config: {e}"))?;
    let all = load_models(args.models.as_deref())?;
    let models = if args.objects.is_empty() {
        all
    } else {
        args.objects
            .iter()
            .map(|o| {
                find_model(&all, o)
                    .cloned()
                    .ok_or_else(|| anyhow!("object '{o}' is not among the models"))
            })
            .collect::<Result<Vec<_>>>()?
    };
    let backgrounds = Backgrounds::load(args.backgrounds.as_deref())?;
    let mined = match &args.dataset {
        Some(root) => Some(mine(args, &cfg, &models, root)?),
        None => None,
    };
    let mut tr = ClsTrainer::with_mined(
        &cfg,
        &models,
        Intrinsics::default(),
        backgrounds,
        args.seed,
        mined,
    )?;
    let budget =
        Budget::from_args(args.steps, args.minutes, cfg.train.steps).map_err(|e| anyhow!(e))?;
    let pb =
        super::synth::progress_bar(budget.cap().unwrap_or(0) as usize, "train-cls", args.quiet);
    let report = cls_run(&mut tr, budget, &args.checkpoints, &mut |p| {
        pb.set_length(p.total);
        pb.set_eta(p.seconds_left);
        pb.set_message(format!(
            "loss {:.3}{}",
            p.loss,
            p.val
                .map(|v| format!(" val {:.1}%", v * 100.0))
                .unwrap_or_default()
        ));
        pb.set_position(p.step);
    })?;
    pb.finish_and_clear();
    if let (Some(n), false) = (&report.note, args.quiet) {
        eprintln!("note: {n}");
    }
    Ok(report)
}

/// The crops mined from `--dataset` (its detections by the folder's segmentation network,
/// or `--dataset-detections`), said on stderr unless quiet; no positives where none are drawn
/// (`mined_positive_share = 0`).
fn mine(
    args: &TrainClsArgs,
    cfg: &ClsConfig,
    models: &[crate::base::object::ObjectModel],
    root: &Path,
) -> Result<(MinedCrops, MinedInfo)> {
    let ds = super::open_dataset(root, &args.split, args.quiet)?;
    let file = match &args.dataset_detections {
        Some(f) => f.clone(),
        None => detect_dataset(&ds, &args.checkpoints, args.quiet)?,
    };
    let file = file.as_path();
    let dets = DetectionSet::load(file)?;
    let ids: Vec<u32> = if cfg.train.mined_positive_share > 0.0 {
        models.iter().map(|m| m.id).collect()
    } else {
        Vec::new()
    };
    let m = mine_detections(&ds, &dets, &ids, cfg.net.input_size, cfg.train.crop_padding)?;
    if m.negatives.is_empty() && !args.quiet {
        eprintln!(
            "note: none of the {} detections in {} lies off the annotated objects of {}: the background class keeps its photo patches alone",
            m.detections,
            file.display(),
            root.display()
        );
    }
    if !args.quiet {
        eprintln!(
            "hard negatives: {} of {} detections in {} lie on the background; {} kept; {} positives (detections matching an instance) drawn",
            m.on_background,
            m.detections,
            file.display(),
            m.negatives.len(),
            m.positives.len()
        );
    }
    let info = MinedInfo {
        dataset: format!("{} ({})", root.display(), args.split),
        detections: file.display().to_string(),
        detections_seen: m.detections,
        on_background: m.on_background,
        negatives: m.negatives.len(),
        positives: m.positives.len(),
    };
    Ok((m, info))
}

/// Where `train-cls --dataset` writes the colour segmentation network's detections of it.
pub fn mined_detections_path(checkpoints: &Path) -> PathBuf {
    checkpoints.join(format!("clsnet_{}.mined_detections.json", MODALITY.name()))
}

/// Every image of `ds` detected by the colour segmentation network in `checkpoints` (its own
/// inference settings, as `eval --seg net` and `predict` run it), written as a BOP detections
/// file ([`mined_detections_path`]); an error names what is missing.
fn detect_dataset(ds: &BopDataset, checkpoints: &Path, quiet: bool) -> Result<PathBuf> {
    let seg = SegPredictor::load(checkpoints, MODALITY).with_context(|| {
        format!(
            "train-cls --dataset {}: its images are detected by the colour segmentation network of {} (train it first, or give --dataset-detections)",
            ds.root.display(),
            checkpoints.display()
        )
    })?;
    let images = ds.images();
    let pb = super::synth::progress_bar(images.len(), "detecting", quiet);
    let mut recs = Vec::new();
    for &(si, im_id) in &images {
        let s = &ds.scenes[si];
        let frame = s.load_frame(im_id).with_context(|| {
            format!(
                "scene {} image {im_id} of {}",
                s.scene_id,
                ds.root.display()
            )
        })?;
        let t0 = std::time::Instant::now();
        let found = seg.predict(&frame.rgb, None)?;
        let secs = t0.elapsed().as_secs_f64();
        let (w, h) = frame.rgb.dimensions();
        for d in found {
            let m = Mask {
                width: w,
                height: h,
                data: d.mask,
            };
            recs.push(DetectionRecord::new(
                s.scene_id,
                im_id,
                seg.meta.obj_ids[d.class],
                d.score as f64,
                &m,
                secs,
            ));
        }
        pb.inc(1);
    }
    pb.finish_and_clear();
    std::fs::create_dir_all(checkpoints)
        .with_context(|| format!("creating {}", checkpoints.display()))?;
    let path = mined_detections_path(checkpoints);
    write_detections(&path, &recs)?;
    Ok(path)
}
