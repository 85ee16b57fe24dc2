//! The ablation grid (segmentation source × coordinate source × pose stages) as one table:
//! rows are variants, columns the objects and their average. A variant whose source is not
//! available is a row marked "n/a" with the reason, never a row of zeros.

use std::path::Path;

use anyhow::Result;
use serde::{Deserialize, Serialize};

use super::runner::{evaluate_variant, summarize, EvalOptions, Summary};
use crate::base::modality::Modality;
use crate::base::object::ObjectModel;
use crate::data::bop::BopDataset;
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
    /// BOP detections file for the `detections` segmentation rows.
    pub detections: Option<std::path::PathBuf>,
    /// Candidate classes of the verified stage 1 in the `net` segmentation rows
    /// ([`crate::pipeline::verified`]; 0 = off); default: its modality's.
    pub verify_classes: Option<usize>,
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
            detections: None,
            verify_classes: None,
        }
    }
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

/// The networks a variant needs for `objects` that are not in `checkpoints`, as one message.
pub fn missing_sources(
    v: &Variant,
    objects: &[&ObjectModel],
    checkpoints: &Path,
    detections: Option<&Path>,
    verified_stage1: bool,
) -> Option<String> {
    let mut why = Vec::new();
    if v.seg == SegSource::Detections {
        match detections {
            None => why.push("no detections file (--detections FILE)".to_string()),
            Some(p) if !p.exists() => why.push(format!("no detections file {}", p.display())),
            _ => {}
        }
    }
    why.extend(super::runner::seg_net_refusal(v, checkpoints));
    let stage1_needs_coords = verified_stage1 && v.seg == SegSource::Net;
    if v.coords == CoordSource::Net || stage1_needs_coords {
        let missing: Vec<&str> = objects
            .iter()
            .filter(|m| {
                !crate::nets::coord::config::checkpoint_paths(checkpoints, &m.name, v.modality)
                    .0
                    .exists()
            })
            .map(|m| m.name.as_str())
            .collect();
        if !missing.is_empty() {
            why.push(format!(
                "no {} coordinate network for {} in {} (ipose train --object NAME --modality {}, or restrict with --objects{})",
                v.modality.name(),
                missing.join(", "),
                checkpoints.display(),
                v.modality.name(),
                if stage1_needs_coords {
                    "; the verified stage 1 poses each detection with them, off with verify_classes = 0"
                } else {
                    ""
                }
            ));
        }
    }
    (!why.is_empty()).then(|| why.join("; "))
}

/// Runs the grid of `cfg` over `ds` for `objects` (the columns; `selection` restricts the
/// scored instances to them). `on_progress(done, total)` counts images over all variants.
#[allow(clippy::too_many_arguments)]
pub fn ablation(
    ds: &BopDataset,
    models: &[ObjectModel],
    objects: &[&ObjectModel],
    selection: Option<std::collections::BTreeSet<u32>>,
    cfg: &AblateConfig,
    checkpoints: &Path,
    seed: u64,
    on_progress: &mut dyn FnMut(usize, usize),
) -> Result<AblationTable> {
    let mut columns: Vec<String> = objects.iter().map(|m| m.name.clone()).collect();
    columns.push("average".into());
    let opts = EvalOptions {
        max_images: cfg.max_images,
        seed,
        objects: selection,
        ..Default::default()
    };
    let n_img = cfg.max_images.unwrap_or(usize::MAX).min(ds.images().len());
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
    let mut pipe = Pipeline::new(models, checkpoints);
    if let Some(p) = cfg.detections.as_deref().filter(|p| p.exists()) {
        if cfg.seg.contains(&SegSource::Detections) {
            pipe.use_detections(crate::data::detections::DetectionSet::load(p)?);
        }
    }
    // Loaded once for every `net` row of a colour pipeline.
    let look = crate::nets::cls::predict::second_look_wanted(
        None,
        variants
            .iter()
            .any(|v| v.seg == SegSource::Net && v.modality == Modality::Rgb),
        Modality::Rgb,
        checkpoints,
        &[],
        true,
    )?
    .map(std::sync::Arc::new);
    let mut rows = Vec::new();
    let n_total = variants.len() * n_img;
    for (vi, v) in variants.iter().enumerate() {
        let metric = match v.modality {
            Modality::Rgbd => "ADD(-S) 10%",
            Modality::Rgb => "2D proj 5px",
        };
        // The `net` rows of a colour pipeline as `eval` runs them: with the second look when
        // the folder holds one.
        pipe.second_look = (v.seg == SegSource::Net && v.modality == Modality::Rgb)
            .then(|| look.clone())
            .flatten();
        pipe.class_verification = if v.seg == SegSource::Net {
            crate::pipeline::verified::ClassVerification::from_flag(
                cfg.verify_classes,
                opts.objects.as_ref().map(|s| s.iter().copied().collect()),
            )
        } else {
            None
        };
        let unavailable = missing_sources(
            v,
            objects,
            checkpoints,
            cfg.detections.as_deref(),
            pipe.class_verification.is_some(),
        );
        if let Some(note) = unavailable {
            rows.push(AblationRow {
                variant: v.label(),
                metric: metric.into(),
                values: vec![None; columns.len()],
                note: Some(note),
                summary: None,
            });
            on_progress((vi + 1) * n_img, variants.len() * n_img);
            continue;
        }
        let base = vi * n_img;
        let recs = evaluate_variant(
            ds,
            &mut pipe,
            v,
            &opts,
            &mut |d, _| on_progress(base + d, n_total),
            &mut |_, _| {},
        )?;
        let s = summarize(v, &recs, models);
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
    Ok(AblationTable { columns, rows })
}
