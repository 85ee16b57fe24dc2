//! `ipose train`: trains the object-coordinate network of one object and modality. Parsing
//! and printing only; the run itself is [`crate::nets::coord::run::run`].

use std::path::PathBuf;
use std::sync::Arc;

use anyhow::{anyhow, bail, Context, Result};

use crate::base::modality::Modality;
use crate::base::object::ObjectModel;
use crate::data::detections::DetectionSet;
use crate::data::model_info::find_model;
use crate::data::models::{load_models, models_for};
use crate::data::synth::{generate, Backgrounds, SynthConfig};
use crate::nets::coord::run::{self as coord_run, Budget, TrainReport};
use crate::nets::coord::stream::{Generator, GeneratorSpec};
use crate::nets::coord::train::{
    checkpoint_paths, loss_symmetries, ood_crops, prepare_pools, stream_pools, CoordConfig,
    CoordTrainer,
};

/// The arguments of `ipose train` (also what `ipose demo` passes).
#[derive(Debug, Clone, clap::Args)]
pub struct TrainArgs {
    /// Object name or id (one network); or see --objects.
    #[arg(long, default_value = "", conflicts_with = "objects")]
    pub object: String,
    /// A whole model set into one folder: `all` (every model) or names/ids, comma-separated;
    /// trains a network per object and modality in sequence (and with --seg the
    /// segmentation networks and the second look), skips complete ones, resumes an interrupted one, and keeps
    /// `model.json` in the folder.
    #[arg(long, value_delimiter = ',')]
    pub objects: Vec<String>,
    /// Modality (`rgb` or `rgbd`); with --objects a list (`rgb,rgbd`).
    #[arg(
        long = "modality",
        value_enum,
        value_delimiter = ',',
        default_value = "rgb"
    )]
    pub modalities: Vec<Modality>,
    /// The modality of this network (set from --modality).
    #[arg(skip = Modality::Rgb)]
    pub modality: Modality,
    /// With --objects: the time budget of each network (--steps beside it caps each).
    #[arg(long, requires = "objects")]
    pub minutes_per_net: Option<f64>,
    /// With --objects: also the segmentation network of each modality (RGB-D: `[net] depth
    /// = true` on top of --seg-config) and, with rgb, the second look (`ipose train-cls`).
    #[arg(long, requires = "objects")]
    pub seg: bool,
    /// With --seg: the segmentation networks' config (default: the built-in defaults).
    #[arg(long, requires = "seg")]
    pub seg_config: Option<PathBuf>,
    /// Config (TOML); default: the built-in defaults (configs/coordnet.toml shows them).
    #[arg(long)]
    pub config: Option<PathBuf>,
    /// BOP dataset whose crops are mixed into the stream (`stream.dataset_ratio`), or the only
    /// training data when `stream.enabled = false`. Its models are then the models.
    #[arg(long)]
    pub dataset: Option<PathBuf>,
    #[arg(long, default_value = "train")]
    pub split: String,
    /// A detector's detections of --dataset's images (BOP detections JSON, e.g. the
    /// `detections.json` of `ipose eval --seg net` on it): a crop of an instance that one of
    /// them matches takes the detection's mask and box (`stream.detector_mask_prob`), so
    /// that the network learns the masks it will be given.
    #[arg(long, requires = "dataset")]
    pub dataset_detections: Option<PathBuf>,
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
    /// Total steps (overrides the config's `steps`); beside --minutes, a cap on the steps.
    #[arg(long)]
    pub steps: Option<u64>,
    /// Train for this many minutes (the config's `steps` does not cap it; --steps does). The
    /// learning-rate schedule spans the steps the time is estimated to allow.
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
    /// Where to synthesise a dataset when one is needed and none is given; default: a folder
    /// under `--checkpoints` keyed by the models and settings ([`synth_cache_dir`]).
    #[arg(skip)]
    pub synth_dir: Option<PathBuf>,
    #[arg(skip = 60usize)]
    pub synth_images: usize,
    #[arg(skip)]
    pub quiet: bool,
}

impl Default for TrainArgs {
    fn default() -> Self {
        Self {
            object: String::new(),
            objects: Vec::new(),
            modalities: vec![Modality::Rgb],
            modality: Modality::Rgb,
            minutes_per_net: None,
            seg: false,
            seg_config: None,
            config: None,
            dataset: None,
            split: "train".into(),
            dataset_detections: None,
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
            synth_dir: None,
            synth_images: 60,
            quiet: false,
        }
    }
}

/// The folder a synthesised training set of `models` goes to: `checkpoints/synth/<key>`,
/// the key a hash of the models (ids, names, geometry and colours), the image count and the
/// seed, so that a run never reuses a set made for other models or settings.
pub fn synth_cache_dir(
    checkpoints: &std::path::Path,
    models: &[ObjectModel],
    images: usize,
    seed: u64,
) -> PathBuf {
    let mut bytes: Vec<u8> = b"ipose-synth-v1".to_vec();
    for m in models {
        bytes.extend(m.id.to_le_bytes());
        bytes.extend(m.name.as_bytes());
        bytes.push(0);
        bytes.extend((m.mesh.vertices.len() as u64).to_le_bytes());
        bytes.extend((m.mesh.faces.len() as u64).to_le_bytes());
        for v in &m.mesh.vertices {
            for c in v.coords.iter() {
                bytes.extend(c.to_le_bytes());
            }
        }
        for f in &m.mesh.faces {
            for i in f {
                bytes.extend(i.to_le_bytes());
            }
        }
        for c in &m.mesh.colors {
            for x in c {
                bytes.extend(x.to_le_bytes());
            }
        }
    }
    bytes.extend((images as u64).to_le_bytes());
    bytes.extend(seed.to_le_bytes());
    let key = crate::nets::common::checkpoint::fnv1a64(&bytes);
    checkpoints.join("synth").join(format!("{key:016x}"))
}

/// The dataset to train on: the given one, or one synthesised from the models into
/// `synth_dir` (default [`synth_cache_dir`]), said on stderr, and reused only by a run with
/// the same models and settings.
pub fn ensure_dataset(args: &TrainArgs) -> Result<(PathBuf, String)> {
    if let Some(d) = &args.dataset {
        return Ok((d.clone(), args.split.clone()));
    }
    let models = load_models(args.models.as_deref())?;
    let root = args.synth_dir.clone().unwrap_or_else(|| {
        synth_cache_dir(&args.checkpoints, &models, args.synth_images, args.seed)
    });
    if root.join("train").exists() && root.join("models").exists() {
        if !args.quiet {
            eprintln!(
                "no --dataset: using the synthetic set of these models in {}",
                root.display()
            );
        }
        return Ok((root, "train".into()));
    }
    let cfg = SynthConfig {
        scenes: 3,
        images_per_scene: args.synth_images.div_ceil(3).max(2),
        seed: args.seed,
        ..Default::default()
    };
    if !args.quiet {
        eprintln!(
            "no --dataset: synthesising {} images of the models into {}",
            cfg.scenes * cfg.images_per_scene,
            root.display()
        );
    }
    // Written beside the final folder and renamed into place, so an interrupted run leaves
    // no half-written set to be reused.
    let tmp = root.with_extension("partial");
    let _ = std::fs::remove_dir_all(&tmp);
    let pb = super::synth::progress_bar(cfg.scenes * cfg.images_per_scene, "synth", args.quiet);
    generate(
        &tmp,
        "train",
        &models,
        &Backgrounds::load(None)?,
        &cfg,
        &|d, _| pb.set_position(d as u64),
    )?;
    pb.finish_and_clear();
    let _ = std::fs::remove_dir_all(&root);
    std::fs::rename(&tmp, &root)
        .with_context(|| format!("moving {} to {}", tmp.display(), root.display()))?;
    Ok((root, "train".into()))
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
            .map(|d| super::open_dataset(d, &args.split, args.quiet))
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
        let dets = args
            .dataset_detections
            .as_deref()
            .map(DetectionSet::load)
            .transpose()?;
        let gen = Generator::new(GeneratorSpec {
            cfg: cfg.stream.clone(),
            modality: args.modality,
            size: cfg.net.input_size,
            padding: cfg.train.crop_padding,
            mask_plane: cfg.net.mask_plane,
            occlusion_prob,
            seed: args.seed,
            k,
            models: &models,
            target: &model,
            syms: loss_symmetries(&model)?,
            backgrounds: Backgrounds::load(args.backgrounds.as_deref())?,
            dataset: ds.as_ref(),
            detections: dets.as_ref(),
        })?;
        if ds.is_some() && !args.quiet {
            eprintln!(
                "dataset crops of '{}': {} ({} with a detector's mask)",
                model.name,
                gen.dataset_instances(),
                gen.detector_masked_instances()
            );
        }
        pools = stream_pools(Arc::new(gen), cfg.train.val_size)?;
    } else {
        let (root, split) = ensure_dataset(args)?;
        let ds = super::open_dataset(&root, &split, args.quiet)?;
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
        let vds = super::open_dataset(v, &args.val_split, args.quiet)
            .with_context(|| format!("--val-dataset {}", v.display()))?;
        let (ood, occ) = ood_crops(&vds, &model, args.modality, cfg)?;
        pools.ood = ood;
        pools.ood_occluded = occ;
    }
    CoordTrainer::new(cfg.clone(), &model, args.modality, pools, args.seed)
}

/// `ipose train --object NAME`: one network, its report as JSON (`--objects` is
/// [`super::train_set::run`], dispatched by the CLI).
pub fn run_cli(args: &TrainArgs) -> Result<serde_json::Value> {
    if args.object.is_empty() {
        bail!("give --object NAME (one network) or --objects all|a,b,… (a model set)");
    }
    let [modality] = args.modalities[..] else {
        bail!("--modality takes one modality for one network (a list with --objects)");
    };
    Ok(serde_json::to_value(run(&TrainArgs {
        modality,
        ..args.clone()
    })?)?)
}

/// Trains the network of `args.object` and `args.modality`.
pub fn run(args: &TrainArgs) -> Result<TrainReport> {
    crate::util::tune_allocator();
    let cfg = resolve_config(args)?;
    let mut tr = build_trainer(args, &cfg)?;
    if cfg.net.symmetry_head && !tr.meta.config.net.symmetry_head && !args.quiet {
        eprintln!(
            "note: '{}' has not exactly one symmetry besides the identity: trained without the \
             symmetry head",
            tr.meta.object
        );
    }
    if args.resume {
        let (w, _, _) = checkpoint_paths(&args.checkpoints, &tr.meta.object, args.modality);
        if !w.exists() {
            bail!("--resume: no checkpoint at {}", w.display());
        }
        tr.resume(&args.checkpoints)
            .with_context(|| format!("resuming from {}", args.checkpoints.display()))?;
    }
    let budget =
        Budget::from_args(args.steps, args.minutes, cfg.train.steps).map_err(|e| anyhow!(e))?;
    let pb = super::synth::progress_bar(budget.cap().unwrap_or(0) as usize, "train", args.quiet);
    pb.set_position(tr.meta.step);
    let pct = |v: Option<f64>, what: &str| {
        v.map(|v| format!(" {what} {:.1}%", v * 100.0))
            .unwrap_or_default()
    };
    let report = coord_run::run(&mut tr, budget, &args.checkpoints, &mut |p| {
        pb.set_length(p.total);
        pb.set_eta(p.seconds_left);
        pb.set_message(format!(
            "loss {:.4} {:.0} ms/step{}{}{}{}{}",
            p.loss,
            p.ms_per_step,
            p.seconds_left
                .map(|s| format!(" {s:.0} s left"))
                .unwrap_or_default(),
            pct(p.val, "val"),
            pct(p.val_occluded, "occluded"),
            pct(p.ood, "ood"),
            pct(p.ood_occluded, "ood-occluded"),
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
