//! `ipose train`: trains the object-coordinate network of one object and modality. Parsing
//! and printing only; the run itself is [`crate::nets::coord_run::run`].

use std::path::PathBuf;
use std::sync::Arc;

use anyhow::{anyhow, bail, Context, Result};

use crate::base::object::ObjectModel;
use crate::data::bop::BopDataset;
use crate::data::model_info::{find_model, load_models, models_for};
use crate::data::synth::{generate, Backgrounds, SynthConfig};
use crate::nets::coord_run::{self, Budget, TrainReport};
use crate::nets::coordnet::Modality;
use crate::nets::stream::{Generator, GeneratorSpec};
use crate::nets::train_coord::{
    checkpoint_paths, loss_symmetries, ood_crops, prepare_pools, stream_pools, CoordConfig,
    CoordTrainer,
};

/// The arguments of `ipose train` (also what `ipose demo` passes).
#[derive(Debug, Clone, clap::Args)]
pub struct TrainArgs {
    /// Object name or id.
    #[arg(long)]
    pub object: String,
    #[arg(long, value_enum, default_value = "rgb")]
    pub modality: Modality,
    /// Config (TOML); default: the built-in defaults (configs/coordnet.toml shows them).
    #[arg(long)]
    pub config: Option<PathBuf>,
    /// BOP dataset whose crops are mixed into the stream (`stream.dataset_ratio`), or the only
    /// training data when `stream.enabled = false`. Its models are then the models.
    #[arg(long)]
    pub dataset: Option<PathBuf>,
    #[arg(long, default_value = "train")]
    pub split: String,
    /// BOP models folder, or `lmo` for the bundled LM-O models (default: the built-in objects,
    /// or the bundled LM-O models for an LM-O name); ignored with --dataset.
    #[arg(long)]
    pub models: Option<PathBuf>,
    /// Photos for the stream's backgrounds (default: procedural textures).
    #[arg(long)]
    pub backgrounds: Option<PathBuf>,
    /// Out-of-domain validation: a BOP dataset that training never sees (e.g. ../shared/lmo_val).
    #[arg(long)]
    pub val_dataset: Option<PathBuf>,
    #[arg(long, default_value = "test")]
    pub val_split: String,
    /// Total steps (overrides the config).
    #[arg(long, conflicts_with = "minutes")]
    pub steps: Option<u64>,
    /// Train for about this many minutes instead (the step count is fixed after 20 timed steps).
    #[arg(long)]
    pub minutes: Option<f64>,
    #[arg(long, default_value_t = 0)]
    pub seed: u64,
    /// Continue from the checkpoint in --checkpoints.
    #[arg(long)]
    pub resume: bool,
    /// Turn off the object-centric occlusion augmentation.
    #[arg(long)]
    pub no_augment: bool,
    #[arg(long, default_value = "checkpoints")]
    pub checkpoints: PathBuf,
    /// Where to synthesise a dataset when `stream.enabled = false` and no dataset is given.
    #[arg(skip = PathBuf::from("out/data/train"))]
    pub synth_dir: PathBuf,
    #[arg(skip = 60usize)]
    pub synth_images: usize,
    #[arg(skip)]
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
            backgrounds: None,
            val_dataset: None,
            val_split: "test".into(),
            steps: None,
            minutes: None,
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

fn pick<'a>(models: &'a [ObjectModel], key: &str, from: &str) -> Result<&'a ObjectModel> {
    find_model(models, key).ok_or_else(|| {
        anyhow!(
            "object '{key}' is not in {from} (known: {})",
            models
                .iter()
                .map(|m| m.name.as_str())
                .collect::<Vec<_>>()
                .join(", ")
        )
    })
}

/// The configuration a run uses: the file (or defaults) with the command line's overrides.
pub fn resolve_config(args: &TrainArgs) -> Result<CoordConfig> {
    let mut cfg: CoordConfig = super::synth::load_config(args.config.as_deref())?;
    if let Some(s) = args.steps {
        cfg.train.steps = s;
    }
    if args.no_augment {
        cfg.train.augment = false;
    }
    cfg.validate().map_err(|e| anyhow!("config: {e}"))?;
    Ok(cfg)
}

/// Builds the trainer: the stream (with the dataset mixed in, if any) or the fixed pool, and
/// the validation sets.
pub fn build_trainer(args: &TrainArgs, cfg: &CoordConfig) -> Result<CoordTrainer> {
    let occlusion_prob = cfg.train.occlusion_prob();
    let mut pools;
    let model;
    if cfg.stream.enabled {
        let ds = args
            .dataset
            .as_ref()
            .map(|d| BopDataset::open(d, &args.split))
            .transpose()?;
        let models = match &ds {
            Some(d) => d.models()?,
            None => models_for(args.models.as_deref(), &args.object)?,
        };
        let from = match &ds {
            Some(d) => d.root.join("models").display().to_string(),
            None => args
                .models
                .as_ref()
                .map(|m| m.display().to_string())
                .unwrap_or("the built-in objects or the bundled LM-O models".into()),
        };
        model = pick(&models, &args.object, &from)?.clone();
        let k = match &ds {
            Some(d) => {
                let (si, im) = *d
                    .images()
                    .first()
                    .ok_or_else(|| anyhow!("{}: no images", d.root.display()))?;
                d.scenes[si].load_frame(im)?.k
            }
            None => Default::default(),
        };
        let gen = Generator::new(GeneratorSpec {
            cfg: cfg.stream.clone(),
            modality: args.modality,
            size: cfg.net.input_size,
            padding: cfg.train.crop_padding,
            occlusion_prob,
            seed: args.seed,
            k,
            models: &models,
            target: &model,
            syms: loss_symmetries(&model)?,
            backgrounds: Backgrounds::load(args.backgrounds.as_deref())?,
            dataset: ds.as_ref(),
        })?;
        pools = stream_pools(Arc::new(gen), cfg.train.val_size)?;
    } else {
        let (root, split) = ensure_dataset(args)?;
        let ds = BopDataset::open(&root, &split)?;
        let models = ds.models()?;
        model = pick(
            &models,
            &args.object,
            &root.join("models").display().to_string(),
        )?
        .clone();
        pools = prepare_pools(&ds, &models, &model, args.modality, cfg, args.seed)?;
    }
    if let Some(v) = &args.val_dataset {
        let vds = BopDataset::open(v, &args.val_split)
            .with_context(|| format!("--val-dataset {}", v.display()))?;
        let (ood, occ) = ood_crops(&vds, &model, args.modality, cfg)?;
        pools.ood = ood;
        pools.ood_occluded = occ;
    }
    CoordTrainer::new(cfg.clone(), &model, args.modality, pools, args.seed)
}

pub fn run(args: &TrainArgs) -> Result<TrainReport> {
    crate::util::tune_allocator();
    let cfg = resolve_config(args)?;
    let mut tr = build_trainer(args, &cfg)?;
    if args.resume {
        let (w, _, _) = checkpoint_paths(&args.checkpoints, &tr.meta.object, args.modality);
        if !w.exists() {
            bail!("--resume: no checkpoint at {}", w.display());
        }
        tr.resume(&args.checkpoints)
            .with_context(|| format!("resuming from {}", args.checkpoints.display()))?;
    }
    let budget = match args.minutes {
        Some(m) if m > 0.0 && m.is_finite() => Budget::Minutes(m),
        Some(m) => bail!("--minutes {m}: needs a positive number"),
        None => Budget::Steps(cfg.train.steps),
    };
    let total = match budget {
        Budget::Steps(s) => s,
        Budget::Minutes(_) => 0,
    };
    let pb = super::synth::progress_bar(total as usize, "train", args.quiet);
    pb.set_position(tr.meta.step);
    let pct = |v: Option<f64>, what: &str| {
        v.map(|v| format!(" {what} {:.1}%", v * 100.0))
            .unwrap_or_default()
    };
    let report = coord_run::run(&mut tr, budget, &args.checkpoints, &mut |p| {
        pb.set_length(p.total);
        pb.set_message(format!(
            "loss {:.4} {:.0} ms/step{}{}{}{}",
            p.loss,
            p.ms_per_step,
            pct(p.val, "val"),
            pct(p.val_occluded, "occluded"),
            pct(p.ood, "ood"),
            pct(p.ood_occluded, "ood-occluded"),
        ));
        pb.set_position(p.step);
    })?;
    pb.finish_and_clear();
    if std::env::var("IPOSE_PROFILE").is_ok() {
        eprint!(
            "where the time went:\n{}",
            crate::nets::ops::profile_report(report.steps)
        );
    }
    Ok(report)
}
