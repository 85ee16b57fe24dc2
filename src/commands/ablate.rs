//! `ipose ablate`: loads the config and the dataset, runs [`crate::eval::ablation`], writes
//! the table (markdown and JSON).

use std::path::PathBuf;

use anyhow::Result;

pub use crate::eval::ablation::{AblateConfig, AblationRow, AblationTable};

/// The arguments of `ipose ablate`.
#[derive(Debug, Clone, clap::Args)]
pub struct AblateArgs {
    #[arg(long)]
    pub dataset: PathBuf,
    /// Config (TOML); default: the built-in defaults (configs/ablate.toml shows them).
    #[arg(long)]
    pub config: Option<PathBuf>,
    /// Score only these objects (names or ids, comma-separated); default: all.
    #[arg(long, value_delimiter = ',')]
    pub objects: Vec<String>,
    #[arg(long, default_value = "checkpoints")]
    pub checkpoints: PathBuf,
    #[arg(long, default_value = "out/ablate")]
    pub out: PathBuf,
    /// BOP detections file (JSON with COCO RLE masks): adds the `seg=detections` rows.
    #[arg(long)]
    pub detections: Option<PathBuf>,
    #[arg(long)]
    pub max_images: Option<usize>,
    #[arg(long, default_value_t = 0)]
    pub seed: u64,
    #[arg(skip)]
    pub quiet: bool,
}

pub fn run(args: &AblateArgs) -> Result<AblationTable> {
    let mut cfg: AblateConfig = super::synth::load_config(args.config.as_deref())?;
    if args.max_images.is_some() {
        cfg.max_images = args.max_images;
    }
    if let Some(d) = &args.detections {
        if !d.exists() {
            anyhow::bail!("--detections {}: no such file", d.display());
        }
        cfg.detections = Some(d.clone());
        if !cfg.seg.contains(&crate::pipeline::SegSource::Detections) {
            cfg.seg.push(crate::pipeline::SegSource::Detections);
        }
    }
    let ds = super::open_dataset(&args.dataset, &cfg.split, args.quiet)?;
    let models = ds.models()?;
    let (objects, selection) = super::eval::scored_objects(&ds, &models, &args.objects)?;
    let pb = super::synth::progress_bar(0, "ablate", args.quiet);
    let table = crate::eval::ablation::ablation(
        &ds,
        &models,
        &objects,
        selection,
        &cfg,
        &args.checkpoints,
        args.seed,
        &mut |d, n| {
            pb.set_length(n as u64);
            pb.set_position(d as u64);
        },
    )?;
    pb.finish_and_clear();
    std::fs::create_dir_all(&args.out)?;
    crate::util::write_atomic(&args.out.join("ablation.md"), table.markdown().as_bytes())?;
    crate::util::write_atomic(
        &args.out.join("ablation.json"),
        serde_json::to_string_pretty(&table)?.as_bytes(),
    )?;
    Ok(table)
}
