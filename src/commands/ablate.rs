//! `ipose ablate`: the ablation grid (segmentation source × coordinate source × pose stages)
//! as one table — rows are variants, columns the objects and their average.

use std::path::PathBuf;

use anyhow::Result;
use serde::{Deserialize, Serialize};

use crate::data::bop::BopDataset;
use crate::eval::runner::{evaluate_variant, summarize, EvalOptions, Summary};
use crate::nets::coordnet::Modality;
use crate::pipeline::{CoordSource, Pipeline, SegSource, Stages, Variant};

#[derive(Debug, Clone, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct AblateConfig {
    pub seg: Vec<SegSource>,
    pub coords: Vec<CoordSource>,
    pub rgbd_stages: Vec<Stages>,
    pub rgb: bool,
    pub split: String,
    pub max_images: Option<usize>,
}

impl Default for AblateConfig {
    fn default() -> Self {
        Self {
            seg: vec![SegSource::Gt, SegSource::Box, SegSource::Net],
            coords: vec![CoordSource::Gt, CoordSource::Net],
            rgbd_stages: vec![Stages::Ransac, Stages::Icp, Stages::Refine],
            rgb: true,
            split: "test".into(),
            max_images: None,
        }
    }
}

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
    #[arg(long)]
    pub max_images: Option<usize>,
    #[arg(long, default_value_t = 0)]
    pub seed: u64,
    #[arg(skip)]
    pub quiet: bool,
}

/// One row of the table.
#[derive(Debug, Clone, Serialize)]
pub struct AblationRow {
    pub variant: String,
    pub metric: String,
    /// Per object (in column order) and the average, in %; `None` = not available.
    pub values: Vec<Option<f64>>,
    pub note: Option<String>,
    pub summary: Option<Summary>,
}

#[derive(Debug, Clone, Serialize)]
pub struct AblationTable {
    pub columns: Vec<String>,
    pub rows: Vec<AblationRow>,
}

impl AblationTable {
    pub fn markdown(&self) -> String {
        let mut s = format!(
            "| variant | metric | {} |\n|---|---|{}\n",
            self.columns.join(" | "),
            "---|".repeat(self.columns.len())
        );
        for r in &self.rows {
            let vals: Vec<String> = r
                .values
                .iter()
                .map(|v| v.map(|x| format!("{x:.1}")).unwrap_or_else(|| "n/a".into()))
                .collect();
            s.push_str(&format!(
                "| {} | {} | {} |\n",
                r.variant,
                r.metric,
                vals.join(" | ")
            ));
        }
        for r in self.rows.iter().filter(|r| r.note.is_some()) {
            s.push_str(&format!(
                "\n* {}: {}",
                r.variant,
                r.note.as_deref().unwrap_or("")
            ));
        }
        s
    }
}

pub fn run(args: &AblateArgs) -> Result<AblationTable> {
    let mut cfg: AblateConfig = super::synth::load_config(args.config.as_deref())?;
    if args.max_images.is_some() {
        cfg.max_images = args.max_images;
    }
    let ds = BopDataset::open(&args.dataset, &cfg.split)?;
    let models = ds.models()?;
    let (objects, selection) = super::eval::scored_objects(&ds, &models, &args.objects)?;
    let mut columns: Vec<String> = objects.iter().map(|m| m.name.clone()).collect();
    columns.push("average".into());
    let mut variants = Vec::new();
    for &seg in &cfg.seg {
        for &coords in &cfg.coords {
            for &st in &cfg.rgbd_stages {
                variants.push(Variant {
                    seg,
                    coords,
                    modality: Modality::Rgbd,
                    stages: st,
                });
            }
            if cfg.rgb {
                variants.push(Variant {
                    seg,
                    coords,
                    modality: Modality::Rgb,
                    stages: Stages::Refine,
                });
            }
        }
    }
    let mut pipe = Pipeline::new(&models, &args.checkpoints);
    let opts = EvalOptions {
        max_images: cfg.max_images,
        seed: args.seed,
        objects: selection,
        ..Default::default()
    };
    let n_img = cfg.max_images.unwrap_or(usize::MAX).min(ds.images().len());
    let mut rows = Vec::new();
    let pb = super::synth::progress_bar(variants.len() * n_img, "ablate", args.quiet);
    for (vi, v) in variants.iter().enumerate() {
        let metric = match v.modality {
            Modality::Rgbd => "ADD(-S) 10%",
            Modality::Rgb => "2D proj 5px",
        };
        let unavailable = super::eval::missing_sources(v, &objects, &args.checkpoints);
        if let Some(note) = unavailable {
            rows.push(AblationRow {
                variant: v.label(),
                metric: metric.into(),
                values: vec![None; columns.len()],
                note: Some(note),
                summary: None,
            });
            pb.set_position(((vi + 1) * n_img) as u64);
            continue;
        }
        let base = vi * n_img;
        let recs = evaluate_variant(
            &ds,
            &mut pipe,
            v,
            &opts,
            &mut |d, _| pb.set_position((base + d) as u64),
            &mut |_, _| {},
        )?;
        let s = summarize(v, &recs, &models);
        let pick = |a: &crate::eval::metrics::Accuracy| {
            100.0
                * if v.modality == Modality::Rgbd {
                    a.add
                } else {
                    a.proj5
                }
        };
        let mut values: Vec<Option<f64>> = objects
            .iter()
            .map(|m| s.per_object.get(&m.name).map(pick))
            .collect();
        values.push(Some(pick(&s.average)));
        rows.push(AblationRow {
            variant: v.label(),
            metric: metric.into(),
            values,
            note: None,
            summary: Some(s),
        });
    }
    pb.finish_and_clear();
    let table = AblationTable { columns, rows };
    std::fs::create_dir_all(&args.out)?;
    crate::util::write_atomic(&args.out.join("ablation.md"), table.markdown().as_bytes())?;
    crate::util::write_atomic(
        &args.out.join("ablation.json"),
        serde_json::to_string_pretty(&table)?.as_bytes(),
    )?;
    Ok(table)
}
