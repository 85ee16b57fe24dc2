//! `ipose train-cls`: trains the second look ([`crate::nets::cls`]). Parsing and printing
//! only.

use std::path::PathBuf;

use anyhow::{anyhow, Result};

use crate::base::camera::Intrinsics;
use crate::data::model_info::find_model;
use crate::data::models::load_models;
use crate::data::synth::Backgrounds;
use crate::nets::cls::train::{run as cls_run, ClsReport, ClsTrainer};
use crate::nets::cls::ClsConfig;
use crate::nets::common::budget::Budget;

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
    let mut tr = ClsTrainer::new(&cfg, &models, Intrinsics::default(), backgrounds, args.seed)?;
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
