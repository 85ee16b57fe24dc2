//! `ipose synth`: writes a synthetic BOP dataset of cluttered tabletop scenes.

use std::path::{Path, PathBuf};

use anyhow::{bail, Context, Result};

use crate::data::models::load_models;
use crate::data::synth::{generate, Backgrounds, SynthConfig};

/// The arguments of `ipose synth`.
#[derive(Debug, Clone, Default, clap::Args)]
pub struct SynthArgs {
    /// Dataset root to write (models/, camera.json, SPLIT/).
    #[arg(long)]
    pub out: PathBuf,
    /// Split folder name.
    #[arg(long, default_value = "train")]
    pub split: String,
    /// BOP models folder (obj_XXXXXX.ply + models_info.json), or `lmo` for the bundled LM-O
    /// models; default: the built-in objects.
    #[arg(long)]
    pub models: Option<PathBuf>,
    /// Folder of background photos; default: procedural textures.
    #[arg(long)]
    pub backgrounds: Option<PathBuf>,
    /// Config (TOML); default: the built-in defaults (configs/synth.toml shows them).
    #[arg(long)]
    pub config: Option<PathBuf>,
    #[arg(long)]
    pub scenes: Option<usize>,
    /// Images per scene.
    #[arg(long)]
    pub images: Option<usize>,
    #[arg(long)]
    pub seed: Option<u64>,
    /// Replace an existing split (and models) in --out instead of refusing to mix datasets.
    #[arg(long)]
    pub overwrite: bool,
    #[arg(skip)]
    pub quiet: bool,
}

/// A config from an explicit `--config` file, or the built-in defaults.
pub fn load_config<T: Default + serde::de::DeserializeOwned>(explicit: Option<&Path>) -> Result<T> {
    // Without --config the built-in defaults apply (the files under configs/ equal them, as a
    // test checks), so a command behaves the same from any working directory.
    match explicit {
        Some(p) => {
            let text = std::fs::read_to_string(p)
                .map_err(|e| anyhow::anyhow!("reading {}: {e}", p.display()))?;
            toml::from_str(&text).map_err(|e| anyhow::anyhow!("parsing {}: {e}", p.display()))
        }
        None => Ok(T::default()),
    }
}

/// A progress report (a bar on a terminal, plain lines in a log, nothing when `quiet`).
pub fn progress_bar(total: usize, what: &str, quiet: bool) -> super::progress::Progress {
    super::progress::Progress::new(total, what, quiet)
}

/// Refuses to mix a new dataset into an old one: a non-empty `out/split`, or a `models/`
/// folder with other objects, is an error unless `overwrite`, which removes them first.
fn prepare_output(
    out: &Path,
    split: &str,
    models: &[crate::base::object::ObjectModel],
    overwrite: bool,
) -> Result<()> {
    let split_dir = out.join(split);
    let used = std::fs::read_dir(&split_dir)
        .map(|mut d| d.next().is_some())
        .unwrap_or(false);
    let model_files = |dir: &Path| -> std::collections::BTreeSet<String> {
        std::fs::read_dir(dir)
            .map(|d| {
                d.filter_map(|e| e.ok())
                    .map(|e| e.file_name().to_string_lossy().into_owned())
                    .filter(|n| n.starts_with("obj_") && n.ends_with(".ply"))
                    .collect()
            })
            .unwrap_or_default()
    };
    let have = model_files(&out.join("models"));
    let want: std::collections::BTreeSet<String> = models
        .iter()
        .map(|m| format!("obj_{:06}.ply", m.id))
        .collect();
    let other_models = !have.is_empty() && have != want;
    if !overwrite && (used || other_models) {
        bail!(
            "{} already holds {}; use another --out or pass --overwrite to replace it",
            out.display(),
            if used {
                format!("a '{split}' split")
            } else {
                "other models".to_string()
            }
        );
    }
    if overwrite {
        for d in [split_dir, out.join("models")] {
            if d.exists() {
                std::fs::remove_dir_all(&d).with_context(|| format!("removing {}", d.display()))?;
            }
        }
    }
    Ok(())
}

pub fn run(args: &SynthArgs) -> Result<serde_json::Value> {
    let mut cfg: SynthConfig = load_config(args.config.as_deref())?;
    if let Some(s) = args.scenes {
        cfg.scenes = s;
    }
    if let Some(i) = args.images {
        cfg.images_per_scene = i;
    }
    if let Some(s) = args.seed {
        cfg.seed = s;
    }
    cfg.validate()?;
    let models = load_models(args.models.as_deref())?;
    let bgs = Backgrounds::load(args.backgrounds.as_deref())?;
    prepare_output(&args.out, &args.split, &models, args.overwrite)?;
    let pb = progress_bar(cfg.scenes * cfg.images_per_scene, "synth", args.quiet);
    let t = std::time::Instant::now();
    let n = generate(&args.out, &args.split, &models, &bgs, &cfg, &|d, _| {
        pb.set_position(d as u64)
    })?;
    pb.finish_and_clear();
    let secs = t.elapsed().as_secs_f64();
    Ok(serde_json::json!({
        "out": args.out.display().to_string(),
        "split": args.split,
        "images": n,
        "objects": models.iter().map(|m| &m.name).collect::<Vec<_>>(),
        "backgrounds": if bgs.is_procedural() { "procedural".to_string() } else { "photos".to_string() },
        "seconds": secs,
        "images_per_second": n as f64 / secs.max(1e-9),
    }))
}
