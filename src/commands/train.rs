//! `ipose train`: trains the object-coordinate network of one object and modality.

use std::path::{Path, PathBuf};

use anyhow::{anyhow, bail, Context, Result};

use crate::data::bop::BopDataset;
use crate::data::model_info::{find_model, load_models};
use crate::data::synth::{generate, Backgrounds, SynthConfig};
use crate::nets::coordnet::Modality;
use crate::nets::train_coord::{checkpoint_paths, prepare_pools, CoordConfig, CoordTrainer};

pub const DEFAULT_COORD_CONFIG: &str = "configs/coordnet.toml";

#[derive(Debug, Clone)]
pub struct TrainArgs {
    pub object: String,
    pub modality: Modality,
    pub config: Option<PathBuf>,
    pub dataset: Option<PathBuf>,
    pub split: String,
    pub models: Option<PathBuf>,
    pub steps: Option<u64>,
    pub seed: u64,
    pub resume: bool,
    pub no_augment: bool,
    pub checkpoints: PathBuf,
    /// Where to synthesise training data when no dataset is given.
    pub synth_dir: PathBuf,
    pub synth_images: usize,
    pub quiet: bool,
}

impl Default for TrainArgs {
    fn default() -> Self {
        Self {
            object: String::new(),
            modality: Modality::Rgb,
            config: None,
            dataset: None,
            split: "train".into(),
            models: None,
            steps: None,
            seed: 0,
            resume: false,
            no_augment: false,
            checkpoints: PathBuf::from("checkpoints"),
            synth_dir: PathBuf::from("out/data/train"),
            synth_images: 60,
            quiet: false,
        }
    }
}

/// The dataset to train on: the given one, or one synthesised (once) from the models.
pub fn ensure_dataset(args: &TrainArgs) -> Result<(PathBuf, String)> {
    if let Some(d) = &args.dataset {
        return Ok((d.clone(), args.split.clone()));
    }
    let root = &args.synth_dir;
    if root.join("train").exists() && root.join("models").exists() {
        return Ok((root.clone(), "train".into()));
    }
    let models = load_models(args.models.as_deref())?;
    let cfg = SynthConfig {
        scenes: 3,
        images_per_scene: args.synth_images.div_ceil(3).max(2),
        seed: args.seed,
        ..Default::default()
    };
    if !args.quiet {
        eprintln!(
            "no --dataset: synthesising {} images into {}",
            cfg.scenes * cfg.images_per_scene,
            root.display()
        );
    }
    let pb = super::synth::progress_bar(cfg.scenes * cfg.images_per_scene, "synth", args.quiet);
    generate(
        root,
        "train",
        &models,
        &Backgrounds::load(None)?,
        &cfg,
        &|d, _| pb.set_position(d as u64),
    )?;
    pb.finish_and_clear();
    Ok((root.clone(), "train".into()))
}

pub fn run(args: &TrainArgs) -> Result<serde_json::Value> {
    crate::util::tune_allocator();
    let mut cfg: CoordConfig =
        super::synth::load_config(args.config.as_deref(), DEFAULT_COORD_CONFIG)?;
    if let Some(s) = args.steps {
        cfg.train.steps = s;
    }
    if args.no_augment {
        cfg.train.augment = false;
    }
    cfg.net.validate().map_err(|e| anyhow!("config: {e}"))?;
    let (root, split) = ensure_dataset(args)?;
    let ds = BopDataset::open(&root, &split)?;
    let models = ds.models()?;
    let model = find_model(&models, &args.object).ok_or_else(|| {
        anyhow!(
            "object '{}' is not in {} (known: {})",
            args.object,
            root.join("models").display(),
            models
                .iter()
                .map(|m| m.name.as_str())
                .collect::<Vec<_>>()
                .join(", ")
        )
    })?;
    let t0 = std::time::Instant::now();
    let pools = prepare_pools(&ds, &models, model, args.modality, &cfg, args.seed)?;
    let prep_s = t0.elapsed().as_secs_f64();
    let mut tr = CoordTrainer::new(cfg.clone(), model, args.modality, pools, args.seed)?;
    if args.resume {
        let (w, _, _) = checkpoint_paths(&args.checkpoints, &model.name, args.modality);
        if !w.exists() {
            bail!("--resume: no checkpoint at {}", w.display());
        }
        tr.resume(&args.checkpoints)
            .with_context(|| format!("resuming from {}", args.checkpoints.display()))?;
    }
    let total = cfg.train.steps;
    let pb = super::synth::progress_bar(total as usize, "train", args.quiet);
    pb.set_position(tr.meta.step);
    let t1 = std::time::Instant::now();
    let start_step = tr.meta.step;
    let mut last_loss = f64::NAN;
    let mut last_val = None;
    let mut last_val_occ = None;
    while tr.meta.step < total {
        let ts = std::time::Instant::now();
        last_loss = tr.step()?;
        let ms = ts.elapsed().as_secs_f64() * 1e3;
        let s = tr.meta.step;
        let (val, val_occ) = if s % cfg.train.val_every == 0 || s == total {
            (tr.validate()?, tr.validate_occluded()?)
        } else {
            (None, None)
        };
        if val.is_some() {
            last_val = val;
        }
        if let Some(v) = val_occ {
            last_val_occ = Some(v);
            tr.meta.history_occluded.push((s, v));
        }
        tr.meta.history.push((s, last_loss, val));
        pb.set_position(s);
        pb.set_message(format!(
            "loss {last_loss:.4} {ms:.0} ms/step{}{}",
            last_val
                .map(|v| format!(" val {:.1}%", v * 100.0))
                .unwrap_or_default(),
            last_val_occ
                .map(|v| format!(" occluded {:.1}%", v * 100.0))
                .unwrap_or_default()
        ));
        if s % cfg.train.save_every == 0 || s == total {
            tr.save(&args.checkpoints)?;
        }
    }
    pb.finish_and_clear();
    if std::env::var("IPOSE_PROFILE").is_ok() {
        eprint!(
            "where the time went:\n{}",
            crate::nets::ops::profile_report(tr.meta.step - start_step)
        );
    }
    if tr.meta.step == start_step {
        tr.save(&args.checkpoints)?;
    }
    let secs = t1.elapsed().as_secs_f64();
    let steps_run = tr.meta.step - start_step;
    let (w, j, _) = checkpoint_paths(&args.checkpoints, &model.name, args.modality);
    Ok(serde_json::json!({
        "object": model.name,
        "modality": args.modality.name(),
        "dataset": root.display().to_string(),
        "augment": cfg.train.augment,
        "steps": tr.meta.step,
        "final_loss": last_loss,
        "val_inlier_rate": last_val,
        "val_occluded_inlier_rate": last_val_occ,
        "train_seconds": secs,
        "prepare_seconds": prep_s,
        "images_per_second": (steps_run as f64 * cfg.train.batch_size as f64) / secs.max(1e-9),
        "checkpoint": w.display().to_string(),
        "sidecar": j.display().to_string(),
    }))
}

/// Whether a checkpoint for this object and modality exists in `dir`.
pub fn has_checkpoint(dir: &Path, object: &str, modality: Modality) -> bool {
    checkpoint_paths(dir, object, modality).0.exists()
}
