//! `ipose eval`: runs one pipeline variant over a BOP split and writes the BOP19 results
//! CSV, metrics (JSON and markdown), pose overlays and the accuracy-versus-occlusion plot.

use std::path::PathBuf;

use anyhow::{anyhow, bail, Context, Result};
use image::Rgb;

use crate::base::modality::Modality;
use crate::data::bop::BopDataset;
use crate::data::detections::{write_detections, DetectionSet};
use crate::eval::bop_results::{write_csv, BopResult};
use crate::eval::draw::{bar_chart, box3d, outline};
use crate::eval::runner::{summarize, EvalOptions, Record, Summary};
use crate::nets::seg::config::ScaleMerge;
use crate::pipeline::verified::ClassVerification;
use crate::pipeline::{CoordSource, Pipeline, SegOverrides, SegSource, Stages, Variant};
use crate::render::Renderer;
use crate::util::save_png_atomic;

/// The arguments of `ipose eval`.
#[derive(Debug, Clone, clap::Args)]
pub struct EvalArgs {
    #[arg(long)]
    pub dataset: PathBuf,
    #[arg(long, default_value = "test")]
    pub split: String,
    #[arg(long, value_enum, default_value = "rgbd")]
    pub modality: Modality,
    /// Segmentation source.
    #[arg(long, value_enum, default_value = "gt")]
    pub seg: SegSource,
    /// BOP detections file (JSON list with COCO RLE masks) for `--seg detections`.
    #[arg(long)]
    pub detections: Option<PathBuf>,
    /// Inference scales of the segmentation network (comma-separated, e.g. `1,1.5`; scales
    /// above 1 help with small, distant objects); default: the checkpoint's `infer_scales`.
    #[arg(long, value_delimiter = ',')]
    pub seg_scales: Vec<f32>,
    /// With several `--seg-scales`, take each object from one scale only: the largest at
    /// which its box spans at most this many network pixels (the smallest for larger ones;
    /// 0: every scale's detections merged by NMS); default: the checkpoint's `infer_split_px`.
    #[arg(long)]
    pub seg_split_px: Option<f32>,
    /// With several `--seg-scales`, how their detections are merged: `nms` (the best-scored
    /// kept) or `mean` (each scale run on its own, each detection scored by the mean over the
    /// scales of their best detection of it, as an ensemble's networks); default: the
    /// checkpoint's `infer_scale_merge`.
    #[arg(long, value_enum)]
    pub seg_scale_merge: Option<ScaleMerge>,
    /// Checkpoint folders of further segmentation networks (comma-separated: runs of other
    /// seeds or recipes, of the same objects) whose detections are merged with those of
    /// `--checkpoints`' network: per-class NMS, each kept detection scored by the networks'
    /// mean score (an ensemble; one network's inference time each). With the second look,
    /// each member folder that holds one adds its classifier (their probabilities averaged).
    #[arg(long, value_delimiter = ',')]
    pub seg_ensemble: Vec<PathBuf>,
    /// Re-label the detections with the segmentation network's RoI classifier (`true` or
    /// `false`); default: the checkpoint's `roi_rescore`. Networks without one ignore it.
    #[arg(long)]
    pub seg_rescore: Option<bool>,
    /// Test-time flipping of the segmentation network (`true` or `false`: also run on the
    /// mirrored image and average the two views); default: the checkpoint's `infer_flip`.
    #[arg(long)]
    pub seg_flip: Option<bool>,
    /// Decoding of the images before the segmentation network: each colour value v (0–1)
    /// becomes v^G (1: as they are, right for `ipose synth`'s renders; 2.2: a camera's
    /// display-encoded image, and a renderer's that writes sRGB, turned back into linear
    /// light as ipose renders it); default: the checkpoint's `infer_gamma`.
    #[arg(long)]
    pub seg_gamma: Option<f32>,
    /// Refine the segmentation network's masks by the image's colours (`true` or `false`:
    /// each mask re-drawn within a band around its outline, so that it follows the image's
    /// edges); default: the checkpoint's `infer_refine`. Not applied to `--seg detections`.
    #[arg(long)]
    pub seg_refine: Option<bool>,
    /// Give each of the segmentation network's detections its mask's tight box (`true`, as
    /// the detections files give it) or the box the network regressed (`false`); default:
    /// the checkpoint's `infer_mask_box`. Not applied to `--seg detections`.
    #[arg(long)]
    pub seg_mask_box: Option<bool>,
    /// Multiply each of the segmentation network's scores by its mask's agreement with the
    /// image's colours (`true`; the IoU of the mask before and after the refinement) or not
    /// (`false`); default: the checkpoint's `infer_refine_score`. Needs the refinement; not
    /// applied to `--seg detections`.
    #[arg(long)]
    pub seg_refine_score: Option<bool>,
    /// Score down each of the segmentation network's detections whose mask overlaps a
    /// better-scored one of another class (`true`; by `1 − IoU` above an IoU of 0.5) or not
    /// (`false`); default: the checkpoint's `infer_cross_class`. Not applied to `--seg
    /// detections`.
    #[arg(long)]
    pub seg_cross_class: Option<bool>,
    /// Detections kept per image at most, best first (after the per-class NMS); default: the
    /// checkpoint's `max_detections` (20; 40 in the RGB recipe).
    #[arg(long)]
    pub seg_max_detections: Option<usize>,
    /// Stage 3 turns the pose of an object with discrete symmetries (`models_info.json`) to
    /// the symmetric variant whose rendered colours agree best with the image (`true` or
    /// `false`): the variants share silhouette and depth, only the colours tell them apart.
    #[arg(long, default_value_t = true, action = clap::ArgAction::Set)]
    pub symmetry_colours: bool,
    /// The verified stage 1 (`--seg net`): each detection posed as this many candidate
    /// classes (its own, then the heatmap's next ones) and relabelled, rescored and re-masked
    /// by the best-verified pose; 0 = the detector's own classes and scores. Needs the
    /// coordinate network of every object the segmentation network detects. Default 0 (off):
    /// experimental, out of domain it lowers the detection AP (docs/stage1.md).
    #[arg(long)]
    pub verify_classes: Option<usize>,
    /// The second look (`--seg net`, `true` or `false`): each detection's class decided again
    /// by the crop classifier of `ipose train-cls` (`clsnet_rgb.*` in `--checkpoints`) from
    /// its mask-cut pixels at full resolution, before the verified stage 1. Default: on with
    /// `--modality rgb` when `--checkpoints` holds one (said on stderr), else off.
    #[arg(long)]
    pub second_look: Option<bool>,
    /// The second look's weight `a` in a detection's score `detector^(1-a) · classifier^a`
    /// (0–1); default: its checkpoint's `[infer] weight`.
    #[arg(long)]
    pub second_look_weight: Option<f32>,
    /// With `--verify-classes`: the detector's weight `a` in a candidate's score
    /// `verification^(1-a) · detector^a` (0 = the verification alone).
    #[arg(long, default_value_t = 0.0)]
    pub verify_detector_weight: f64,
    /// Coordinate source.
    #[arg(long, value_enum, default_value = "gt")]
    pub coords: CoordSource,
    /// RGB-D pose stages.
    #[arg(long, value_enum, default_value = "refine")]
    pub stages: Stages,
    /// Score only these objects (names or ids, comma-separated); default: all.
    #[arg(long, value_delimiter = ',')]
    pub objects: Vec<String>,
    #[arg(long, default_value = "checkpoints")]
    pub checkpoints: PathBuf,
    #[arg(long, default_value = "out/eval")]
    pub out: PathBuf,
    /// Images to draw pose overlays for.
    #[arg(long, default_value_t = 8)]
    pub overlays: usize,
    #[arg(long)]
    pub max_images: Option<usize>,
    #[arg(long, default_value_t = 0)]
    pub seed: u64,
    #[arg(skip)]
    pub quiet: bool,
}

pub use crate::eval::ablation::missing_sources;

/// The dataset's annotated objects, restricted to `keys` (names or ids) when given.
pub fn scored_objects<'m>(
    ds: &BopDataset,
    models: &'m [crate::base::object::ObjectModel],
    keys: &[String],
) -> Result<(
    Vec<&'m crate::base::object::ObjectModel>,
    Option<std::collections::BTreeSet<u32>>,
)> {
    let sel = crate::data::model_info::select_models(models, keys)
        .map_err(|e| anyhow!("--objects: {e}"))?;
    let present: std::collections::BTreeSet<u32> = ds
        .scenes
        .iter()
        .flat_map(|s| s.gt.values().flatten().map(|g| g.obj_id))
        .collect();
    let objects: Vec<_> = models
        .iter()
        .filter(|m| present.contains(&m.id) && sel.as_ref().is_none_or(|s| s.contains(&m.id)))
        .collect();
    if objects.is_empty() {
        return Err(anyhow!(
            "{}: no annotated instances of the selected objects",
            ds.root.display()
        ));
    }
    Ok((objects, sel))
}

/// Markdown table of a summary.
pub fn summary_markdown(s: &Summary) -> String {
    let mut md = format!("## {}\n\n| object | instances | ADD(-S) | 2D proj 5px | 2D proj 10px | AR MSSD | AR MSPD | coord inliers |\n|---|---|---|---|---|---|---|---|\n", s.variant);
    let row = |name: &str, a: &crate::eval::metrics::Accuracy| {
        format!(
            "| {name} | {} | {:.1} | {:.1} | {:.1} | {:.1} | {:.1} | {} |\n",
            a.instances,
            100.0 * a.add,
            100.0 * a.proj5,
            100.0 * a.proj10,
            100.0 * a.ar_mssd,
            100.0 * a.ar_mspd,
            a.coord_inlier_rate
                .map(|v| format!("{:.1}", 100.0 * v))
                .unwrap_or("-".into())
        )
    };
    for (n, a) in &s.per_object {
        md.push_str(&row(n, a));
    }
    md.push_str(&row("**average**", &s.average));
    md.push_str("\n| visib_fract | instances | ADD(-S) | 2D proj 5px |\n|---|---|---|---|\n");
    for (lo, hi, a) in &s.by_visibility {
        md.push_str(&format!(
            "| {lo:.1}–{hi:.1} | {} | {:.1} | {:.1} |\n",
            a.instances,
            100.0 * a.add,
            100.0 * a.proj5
        ));
    }
    md
}

/// What `ipose eval` returns (and prints as JSON).
#[derive(Debug, Clone, serde::Serialize)]
pub struct EvalReport {
    pub variant: String,
    pub average: crate::eval::metrics::Accuracy,
    pub failures: usize,
    pub results_csv: String,
    /// The detections used (`net` or `detections` source), BOP detections format.
    pub detections: Option<String>,
    /// Box and mask AP@0.5 of the detector source.
    pub detection_ap50: Option<crate::eval::detection::SegMetrics>,
    /// What the verified stage 1 did (with `--verify-classes` above 0).
    pub verified_stage1: Option<crate::pipeline::verified::VerifiedCounts>,
    pub metrics: String,
    pub plot: String,
}

pub fn run(args: &EvalArgs) -> Result<EvalReport> {
    if !(0.0..=1.0).contains(&args.verify_detector_weight) {
        bail!(
            "--verify-detector-weight {} is outside 0–1",
            args.verify_detector_weight
        );
    }
    let ds = super::open_dataset(&args.dataset, &args.split, args.quiet)?;
    let models = ds.models()?;
    let (objects, selection) = scored_objects(&ds, &models, &args.objects)?;
    let mut pipe = Pipeline::new(&models, &args.checkpoints);
    pipe.seg = SegOverrides {
        scales: (!args.seg_scales.is_empty()).then(|| args.seg_scales.clone()),
        split_px: args.seg_split_px,
        scale_merge: args.seg_scale_merge,
        roi_rescore: args.seg_rescore,
        flip: args.seg_flip,
        gamma: args.seg_gamma,
        refine: args.seg_refine,
        refine_score: args.seg_refine_score,
        mask_box: args.seg_mask_box,
        cross_class: args.seg_cross_class,
        max_detections: args.seg_max_detections,
        ensemble: args.seg_ensemble.clone(),
    };
    pipe.colour_turns = args.symmetry_colours;
    let mut look = crate::nets::cls::predict::second_look_wanted(
        args.second_look,
        args.seg == SegSource::Net,
        args.modality,
        &args.checkpoints,
        &args.seg_ensemble,
        args.quiet,
    )?;
    if let Some(w) = args.second_look_weight {
        match &mut look {
            Some(p) => p.set_weight(w),
            None => crate::nets::cls::predict::check_weight(w),
        }
        .with_context(|| format!("--second-look-weight {w}"))?;
    }
    pipe.second_look = look.map(std::sync::Arc::new);
    if args.seg == SegSource::Net {
        pipe.class_verification = ClassVerification::from_flag(
            args.verify_classes,
            selection.as_ref().map(|s| s.iter().copied().collect()),
        )
        .map(|c| ClassVerification {
            detector_weight: args.verify_detector_weight,
            ..c
        });
    }
    let v = Variant {
        seg: args.seg,
        coords: args.coords,
        modality: args.modality,
        stages: args.stages,
    };
    if let Some(why) = missing_sources(
        &v,
        &objects,
        &args.checkpoints,
        args.detections.as_deref(),
        pipe.class_verification.is_some(),
    ) {
        return Err(anyhow!("{}: {why}", v.label()));
    }
    if args.detections.is_some() && args.seg != SegSource::Detections {
        return Err(anyhow!("--detections is read only with --seg detections"));
    }
    if let Some(p) = &args.detections {
        pipe.use_detections(DetectionSet::load(p)?);
    }
    if args.seg.is_detector() {
        pipe.detection_log = Some(Vec::new());
        pipe.detection_cache = Some(Default::default());
    }
    let opts = EvalOptions {
        max_images: args.max_images,
        seed: args.seed,
        objects: selection,
        pose_unmatched: args.seg.is_detector() && args.coords == crate::pipeline::CoordSource::Net,
        ..Default::default()
    };
    std::fs::create_dir_all(args.out.join("overlays"))?;
    let n_img = args.max_images.unwrap_or(usize::MAX).min(ds.images().len());
    let pb = super::synth::progress_bar(n_img, "eval", args.quiet);
    let mut r = Renderer::new();
    let mut drawn = 0usize;
    let mut overlay_err: Option<anyhow::Error> = None;
    let (records, returned) = crate::eval::runner::evaluate_variant_all(
        &ds,
        &mut pipe,
        &v,
        &opts,
        &mut |d, _| pb.set_position(d as u64),
        &mut |frame, recs: &[Record]| {
            if drawn >= args.overlays || recs.is_empty() {
                return;
            }
            let mut img = frame.rgb.clone();
            for rec in recs {
                let Some(m) = models.iter().find(|m| m.id == rec.obj_id) else {
                    continue;
                };
                box3d(&mut img, m, &rec.gt, &frame.k, Rgb([40, 120, 255]));
                outline(&mut img, m, &rec.gt, &frame.k, Rgb([40, 120, 255]), &mut r);
                if let Some(p) = &rec.est {
                    box3d(&mut img, m, p, &frame.k, Rgb([40, 230, 60]));
                    outline(&mut img, m, p, &frame.k, Rgb([40, 230, 60]), &mut r);
                }
            }
            let p = args
                .out
                .join("overlays")
                .join(format!("{:06}_{:06}.png", recs[0].scene_id, recs[0].im_id));
            if let Err(e) = save_png_atomic(&p, &img) {
                overlay_err = Some(e);
            }
            drawn += 1;
        },
    )?;
    pb.finish_and_clear();
    if let Some(e) = overlay_err {
        return Err(e);
    }
    if records.is_empty() {
        return Err(anyhow!(
            "no target instances (visib_fract ≥ {}) in {}",
            opts.min_visib,
            args.dataset.display()
        ));
    }
    // BOP19 CSV: per-image time is the sum over its estimates.
    let mut img_time = std::collections::HashMap::new();
    for rec in &records {
        *img_time.entry((rec.scene_id, rec.im_id)).or_insert(0.0) += rec.seconds;
    }
    let results: Vec<BopResult> = records
        .iter()
        .filter_map(|rec| {
            rec.est.map(|pose| BopResult {
                scene_id: rec.scene_id,
                im_id: rec.im_id,
                obj_id: rec.obj_id,
                score: rec.score,
                pose,
                time: img_time[&(rec.scene_id, rec.im_id)],
            })
        })
        .collect();
    let ds_name = args
        .dataset
        .file_name()
        .map(|s| s.to_string_lossy().into_owned())
        .unwrap_or_else(|| "dataset".into());
    let csv = args.out.join(format!("ipose_{ds_name}-{}.csv", args.split));
    write_csv(&csv, &results)?;
    let s = summarize(&v, &records, &models);
    // The detector's output in the BOP detections format, and its box and mask AP@0.5.
    let (detections, detection_ap) = if args.seg.is_detector() {
        let log = pipe.detection_log.take().unwrap_or_default();
        let p = args.out.join("detections.json");
        write_detections(&p, &log)?;
        // The same pipeline: its network (with its scales) or its detections file.
        let ap = crate::eval::runner::detection_ap(&ds, &mut pipe, args.seg, args.modality, &opts)?;
        (Some(p.display().to_string()), Some(ap))
    } else {
        (None, None)
    };
    // How well the verified score separates correct poses from wrong ones (all detections).
    let score = opts.pose_unmatched.then(|| {
        crate::eval::runner::score_curve_of(
            &records,
            &returned,
            crate::pipeline::estimator::DEFAULT_MIN_SCORE,
        )
    });
    let json = serde_json::json!({
        "summary": s,
        "detection_ap50": detection_ap,
        "verified_stage1": pipe.class_verification.is_some().then_some(pipe.verified_counts),
        "second_look": pipe.second_look.is_some(),
        "pose_score": score,
        "instances": records,
        "returned_poses": returned,
    });
    crate::util::write_atomic(
        &args.out.join("metrics.json"),
        serde_json::to_string_pretty(&json)?.as_bytes(),
    )?;
    let mut md = summary_markdown(&s);
    if let Some(c) = &score {
        md.push_str(&format!(
            "\nPose score: AP of correct poses (ADD(-S) 10%) ranked by score {:.1}% over {} GT instances ({} poses, {} correct); at the default threshold {:.2}: {} kept, {:.1}% of them wrong, recall {:.1}%\n",
            100.0 * c.ap,
            c.gt_instances,
            c.poses,
            c.correct,
            c.threshold,
            c.kept,
            100.0 * c.false_share_kept,
            100.0 * c.recall_kept
        ));
    }
    if let Some(ap) = &detection_ap {
        let names: Vec<String> = pipe.models.iter().map(|m| m.name.clone()).collect();
        md.push_str(&crate::eval::detection::detection_markdown(ap, &names));
    }
    crate::util::write_atomic(&args.out.join("metrics.md"), md.as_bytes())?;
    let labels: Vec<String> = s
        .by_visibility
        .iter()
        .map(|(lo, _, _)| format!("{:.0}", lo * 100.0))
        .collect();
    let add: Vec<Option<f64>> = s
        .by_visibility
        .iter()
        .map(|(_, _, a)| (a.instances > 0).then_some(a.add))
        .collect();
    let p5: Vec<Option<f64>> = s
        .by_visibility
        .iter()
        .map(|(_, _, a)| (a.instances > 0).then_some(a.proj5))
        .collect();
    save_png_atomic(
        &args.out.join("accuracy_vs_occlusion.png"),
        &bar_chart(&[add, p5], &labels),
    )?;
    if !args.quiet {
        println!("{md}");
    }
    Ok(EvalReport {
        variant: v.label(),
        average: s.average.clone(),
        failures: s.failures,
        results_csv: csv.display().to_string(),
        detections,
        detection_ap50: detection_ap,
        verified_stage1: pipe
            .class_verification
            .is_some()
            .then_some(pipe.verified_counts),
        metrics: args.out.join("metrics.json").display().to_string(),
        plot: args
            .out
            .join("accuracy_vs_occlusion.png")
            .display()
            .to_string(),
    })
}
