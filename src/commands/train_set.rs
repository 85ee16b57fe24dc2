//! `ipose train --objects all|a,b,… --modality rgb,rgbd [--seg]`: trains a whole model set into
//! one folder, in sequence — a coordinate network per object and modality, then (with `--seg`)
//! a segmentation network per modality and, for colour, the second look — and keeps its manifest (`model.json`) current after
//! every network. A network the manifest marks complete is skipped; one that was interrupted
//! (a checkpoint on disk, not complete) is resumed to the step count its run had planned.

use std::path::Path;

use anyhow::{anyhow, bail, Result};

use super::train::{build_trainer, resolve_config, TrainArgs};
use crate::base::modality::Modality;
use crate::data::model_info::find_model;
use crate::data::models::load_models;
use crate::nets::common::budget::Budget;
use crate::nets::common::model_set::{ModelSet, NetEntry, NetKind};
use crate::nets::coord::config::{checkpoint_paths, CoordCheckpointMeta};
use crate::nets::seg::config::{seg_paths, SegCheckpointMeta};

/// Reads a checkpoint sidecar's step and planned total (`None` without a readable one).
fn planned<T: serde::de::DeserializeOwned>(
    json: &Path,
    f: impl Fn(&T) -> (u64, u64),
) -> Option<(u64, u64)> {
    let text = std::fs::read_to_string(json).ok()?;
    serde_json::from_str::<T>(&text).ok().map(|m| f(&m))
}

/// One network of the set: its manifest key and weights file.
struct Net<'a> {
    kind: NetKind,
    object: Option<&'a str>,
    modality: Modality,
    file: String,
    /// How the messages name it.
    label: String,
}

impl Net<'_> {
    /// What to train: `None` when the manifest marks it complete (skipped) or its checkpoint
    /// shows a finished run the manifest missed (a kill in between: recorded now); else the
    /// budget — `fresh`, or the interrupted run's planned total step — and whether to resume.
    /// `sidecar` is the checkpoint's (step, planned total).
    fn next_run(
        &self,
        set: &mut ModelSet,
        dir: &Path,
        fresh: Budget,
        sidecar: Option<(u64, u64)>,
        say: &dyn Fn(String),
    ) -> Result<Option<(Budget, bool)>> {
        if set
            .entry(self.kind, self.object, self.modality)
            .is_some_and(|e| e.complete)
        {
            say(format!("{}: complete, skipped", self.label));
            return Ok(None);
        }
        match sidecar {
            Some((step, total)) if step >= total && total > 0 => {
                say(format!("{}: trained to step {step}, recorded", self.label));
                self.record(set, dir, step, 0.0, serde_json::Value::Null)?;
                Ok(None)
            }
            Some((step, total)) if step > 0 && total > step => {
                say(format!(
                    "{}: interrupted, resuming to step {total}",
                    self.label
                ));
                Ok(Some((Budget::Steps(total), true)))
            }
            _ => {
                say(format!("{}: training", self.label));
                Ok(Some((fresh, false)))
            }
        }
    }

    /// Marks the network complete at `steps` in the manifest, adding `seconds` to the training
    /// time of its earlier runs, and writes the manifest.
    fn record(
        &self,
        set: &mut ModelSet,
        dir: &Path,
        steps: u64,
        seconds: f64,
        validation: serde_json::Value,
    ) -> Result<()> {
        let before = set
            .entry(self.kind, self.object, self.modality)
            .map(|e| e.train_seconds)
            .unwrap_or(0.0);
        set.upsert(NetEntry {
            kind: self.kind,
            object: self.object.map(str::to_string),
            modality: self.modality,
            file: self.file.clone(),
            steps,
            complete: true,
            train_seconds: before + seconds,
            validation,
        });
        set.save(dir)
    }
}

/// The names of `--objects`: `all` (every model) or a list of names or ids.
fn chosen_objects(
    args: &TrainArgs,
    models: &[crate::base::object::ObjectModel],
) -> Result<Vec<(u32, String)>> {
    if args.objects.len() == 1 && args.objects[0] == "all" {
        return Ok(models.iter().map(|m| (m.id, m.name.clone())).collect());
    }
    args.objects
        .iter()
        .map(|o| {
            find_model(models, o)
                .map(|m| (m.id, m.name.clone()))
                .ok_or_else(|| {
                    anyhow!(
                        "unknown object '{o}' (known: {})",
                        models
                            .iter()
                            .map(|m| m.name.as_str())
                            .collect::<Vec<_>>()
                            .join(", ")
                    )
                })
        })
        .collect()
}

/// Trains the set; returns the manifest written.
pub fn run(args: &TrainArgs) -> Result<ModelSet> {
    crate::util::tune_allocator();
    if args.dataset.is_some() {
        bail!("--objects trains on the stream of the models; give --models (not --dataset)");
    }
    if args.resume {
        bail!("--objects resumes by itself: an interrupted network is continued, a complete one skipped (no --resume)");
    }
    // Without --models: the built-in objects, or the bundled LM-O models for LM-O names.
    let models_arg = match &args.models {
        Some(m) => Some(m.clone()),
        None => {
            let builtin = load_models(None)?;
            let all = args.objects.len() == 1 && args.objects[0] == "all";
            if all
                || args
                    .objects
                    .iter()
                    .all(|o| find_model(&builtin, o).is_some())
            {
                None
            } else {
                Some(std::path::PathBuf::from(crate::data::models::BUNDLED_LMO))
            }
        }
    };
    let args = &TrainArgs {
        models: models_arg,
        ..args.clone()
    };
    let models = load_models(args.models.as_deref())?;
    let objects = chosen_objects(args, &models)?;
    let modalities = args.modalities.clone();
    let per_net = match (args.minutes_per_net, args.steps) {
        (Some(m), _) => Budget::from_args(args.steps, Some(m), 0)
            .map_err(|e| anyhow!(e.replace("--minutes", "--minutes-per-net")))?,
        (None, Some(s)) => Budget::Steps(s),
        (None, None) => {
            bail!("--objects needs a budget per network: --minutes-per-net M or --steps N")
        }
    };
    // A models folder is recorded by its absolute path, so that `predict` finds it from
    // anywhere; `lmo` and the built-in objects by name.
    let models_name = match &args.models {
        None => "builtin".to_string(),
        Some(p) if p.exists() => std::fs::canonicalize(p)
            .unwrap_or_else(|_| p.clone())
            .display()
            .to_string(),
        Some(p) => p.display().to_string(),
    };
    std::fs::create_dir_all(&args.checkpoints)?;
    let mut set = match ModelSet::load(&args.checkpoints)? {
        Some(s) if s.models == models_name => s,
        Some(s) => bail!(
            "{}: the folder holds networks of the models '{}', not '{models_name}' (use another --checkpoints)",
            ModelSet::path(&args.checkpoints).display(),
            s.models
        ),
        None => ModelSet::new(&models_name, Vec::new(), Vec::new()),
    };
    for o in &objects {
        if !set.objects.contains(o) {
            set.objects.push(o.clone());
        }
    }
    for m in &modalities {
        if !set.modalities.contains(m) {
            set.modalities.push(*m);
        }
    }
    set.save(&args.checkpoints)?;
    let say = |s: String| {
        if !args.quiet {
            eprintln!("{s}");
        }
    };
    let cfg = resolve_config(args)?;
    for &modality in &modalities {
        for (_, name) in &objects {
            let (w, json, _) = checkpoint_paths(&args.checkpoints, name, modality);
            let net = Net {
                kind: NetKind::Coordinates,
                object: Some(name),
                modality,
                file: file_name(&w),
                label: format!("{name} {}", modality.name()),
            };
            let sidecar = planned(&json, |m: &CoordCheckpointMeta| (m.step, m.total_steps));
            let Some((budget, resume)) =
                net.next_run(&mut set, &args.checkpoints, per_net, sidecar, &say)?
            else {
                continue;
            };
            let one = TrainArgs {
                object: name.clone(),
                modality,
                objects: Vec::new(),
                resume,
                quiet: true,
                ..args.clone()
            };
            let mut tr = build_trainer(&one, &cfg)?;
            if one.resume {
                tr.resume(&args.checkpoints)?;
            }
            let r = crate::nets::coord::run::run(&mut tr, budget, &args.checkpoints, &mut |_| {})?;
            say(format!(
                "  {} steps in {:.0} s, held-out inlier rate {}{}",
                r.steps,
                r.train_seconds,
                pct(r.val_inlier_rate),
                r.ood_inlier_rate
                    .map(|v| format!(", out of domain {:.1}%", 100.0 * v))
                    .unwrap_or_default()
            ));
            net.record(
                &mut set,
                &args.checkpoints,
                r.steps,
                r.train_seconds,
                serde_json::json!({
                    "inlier_rate": r.val_inlier_rate,
                    "occluded_inlier_rate": r.val_occluded_inlier_rate,
                    "ood_inlier_rate": r.ood_inlier_rate,
                    "ood_occluded_inlier_rate": r.ood_occluded_inlier_rate,
                    "variant_accuracy": r.val_variant_accuracy,
                    "ood_variant_accuracy": r.ood_variant_accuracy,
                }),
            )?;
        }
    }
    if args.seg {
        for &modality in &modalities {
            let depth = modality == Modality::Rgbd;
            let (w, json, _) = seg_paths(&args.checkpoints, depth);
            let net = Net {
                kind: NetKind::Segmentation,
                object: None,
                modality,
                file: file_name(&w),
                label: format!("segmentation {}", modality.name()),
            };
            let sidecar = planned(&json, |m: &SegCheckpointMeta| (m.step, m.total_steps));
            let Some((budget, resume)) =
                net.next_run(&mut set, &args.checkpoints, per_net, sidecar, &say)?
            else {
                continue;
            };
            let r = super::seg::train(&super::seg::TrainSegArgs {
                objects: objects.iter().map(|(_, n)| n.clone()).collect(),
                models: args.models.clone(),
                config: args.seg_config.clone(),
                steps: budget.cap(),
                minutes: budget.minutes(),
                backgrounds: args.backgrounds.clone(),
                val_dataset: args.val_dataset.clone(),
                val_split: args.val_split.clone(),
                seed: args.seed,
                resume,
                checkpoints: args.checkpoints.clone(),
                depth: Some(depth),
                quiet: true,
                ..Default::default()
            })?;
            let fmt = |m: &Option<crate::eval::detection::SegMetrics>| {
                m.as_ref().map(|m| {
                    serde_json::json!({
                        "box_ap50": m.mean_box_ap50,
                        "mask_ap50": m.mean_mask_ap50,
                        "recall50_visible": m.recall50_visible,
                    })
                })
            };
            say(format!(
                "  {} steps in {:.0} s, held-out box AP50 {}",
                r.steps,
                r.train_seconds,
                pct(r.validation.as_ref().map(|m| m.mean_box_ap50))
            ));
            net.record(
                &mut set,
                &args.checkpoints,
                r.steps,
                r.train_seconds,
                serde_json::json!({
                    "held_out": fmt(&r.validation),
                    "ood": fmt(&r.validation_ood),
                }),
            )?;
        }
    }
    if args.seg && modalities.contains(&Modality::Rgb) && objects.len() >= 2 {
        let (w, json, _) = crate::nets::cls::checkpoint_paths(&args.checkpoints);
        let net = Net {
            kind: NetKind::SecondLook,
            object: None,
            modality: Modality::Rgb,
            file: file_name(&w),
            label: "second look rgb".into(),
        };
        let sidecar = planned(&json, |m: &crate::nets::cls::ClsMeta| {
            (m.step, m.total_steps)
        });
        if let Some((budget, resume)) =
            net.next_run(&mut set, &args.checkpoints, per_net, sidecar, &say)?
        {
            if resume {
                say("  the second look does not resume: trained again from the start".into());
            }
            let r = super::cls::train(&super::cls::TrainClsArgs {
                models: args.models.clone(),
                objects: objects.iter().map(|(_, n)| n.clone()).collect(),
                steps: budget.cap(),
                minutes: budget.minutes(),
                backgrounds: args.backgrounds.clone(),
                seed: args.seed,
                checkpoints: args.checkpoints.clone(),
                quiet: true,
                ..Default::default()
            })?;
            say(format!(
                "  {} steps in {:.0} s, held-out accuracy {:.1}%",
                r.steps,
                r.seconds,
                100.0 * r.val_accuracy
            ));
            net.record(
                &mut set,
                &args.checkpoints,
                r.steps,
                r.seconds,
                serde_json::json!({
                    "accuracy": r.val_accuracy,
                    "class_accuracy": r.val_class_accuracy,
                }),
            )?;
        }
    }
    Ok(set)
}

fn pct(v: Option<f64>) -> String {
    v.map(|v| format!("{:.1}%", 100.0 * v))
        .unwrap_or("-".into())
}

fn file_name(p: &Path) -> String {
    p.file_name()
        .map(|n| n.to_string_lossy().into_owned())
        .unwrap_or_default()
}
