//! `ipose predict`: poses for your own images — one image, a folder of them, or a list (a
//! video's frames) — with a trained model folder, no ground truth. Writes `poses.json`, the
//! BOP19 results CSV (`--bop-csv`) and an overlay per image (3D box, model outline, axes).

use std::path::{Path, PathBuf};

use anyhow::{anyhow, bail, Context, Result};
use image::Rgb;
use serde::{Deserialize, Serialize};

use crate::base::camera::Intrinsics;
use crate::base::modality::Modality;
use crate::base::pose::pose_to_rt;
use crate::base::rle::RleJson;
use crate::data::bop::{load_depth, load_image};
use crate::data::model_info::find_model;
use crate::data::models::load_models;
use crate::eval::bop_results::BopResult;
use crate::nets::common::model_set::ModelSet;
use crate::nets::seg::config::ScaleMerge;
use crate::pipeline::estimator::{
    Estimator, EstimatorOptions, ImagePoses, Stage1, DEFAULT_MIN_SCORE,
};
use crate::pipeline::{SegOverrides, Stages};
use crate::util::save_png_atomic;

/// The arguments of `ipose predict`.
#[derive(Debug, Clone, clap::Args)]
pub struct PredictArgs {
    /// A colour image, a folder of them (PNG/JPEG, in name order), or a text file listing
    /// them one per line (`RGB` or `RGB DEPTH`, paths relative to the list).
    #[arg(long)]
    pub image: PathBuf,
    /// A 16-bit depth PNG for `--image`, or a folder with a depth PNG of each image's name.
    /// Depth makes the run RGB-D.
    #[arg(long)]
    pub depth: Option<PathBuf>,
    /// Depth PNG value × this = mm (never assumed; also read from a camera file's
    /// `depth_scale`).
    #[arg(long)]
    pub depth_scale: Option<f64>,
    /// The camera: a BOP `camera.json` (`fx, fy, cx, cy, width, height`, optional
    /// `depth_scale`), or `fx,fy,cx,cy` (px; the image size is then each image's).
    #[arg(long)]
    pub camera: String,
    /// BOP models folder, or `lmo` for the bundled LM-O models; default: the model folder's
    /// `model.json`, else the built-in objects.
    #[arg(long)]
    pub models: Option<PathBuf>,
    #[arg(long, default_value = "checkpoints")]
    pub checkpoints: PathBuf,
    /// Objects to pose (names or ids); default: all that the segmentation network detects.
    #[arg(long, value_delimiter = ',')]
    pub objects: Vec<String>,
    #[arg(long, default_value = "out/predict")]
    pub out: PathBuf,
    /// Also write the poses as BOP19 results (`poses_bop19.csv`).
    #[arg(long)]
    pub bop_csv: bool,
    /// Leave out poses whose verified score is below this (0 keeps all).
    #[arg(long, default_value_t = DEFAULT_MIN_SCORE)]
    pub min_score: f64,
    /// Stage 1 from a BOP detections file instead of the segmentation network (images are
    /// looked up by `--scene-id` and the number in their file name).
    #[arg(long)]
    pub detections: Option<PathBuf>,
    /// Scene id of the images (BOP CSV, detections file).
    #[arg(long, default_value_t = 0)]
    pub scene_id: u32,
    /// RGB-D pose stages.
    #[arg(long, value_enum, default_value = "refine")]
    pub stages: Stages,
    /// Write no overlays.
    #[arg(long)]
    pub no_overlays: bool,
    /// The verified stage 1: each detection posed as this many candidate classes (its own,
    /// then the detector's next guesses) and relabelled and rescored by the best-verified
    /// pose; 0 = the detector's own classes. Default 0 (off): experimental, out of domain
    /// it lowers the detection AP (docs/stage1.md).
    #[arg(long)]
    pub verify_classes: Option<usize>,
    /// The second look (`true` or `false`): each detection's class decided again by the crop
    /// classifier of `ipose train-cls` (`clsnet_rgb.*` in `--checkpoints`) from its mask-cut
    /// pixels at full resolution. Default: on for colour photos when `--checkpoints` holds
    /// one. Needs the network's masks: `true` with `--detections` is an error.
    #[arg(long)]
    pub second_look: Option<bool>,
    /// Decoding of the photos before the segmentation network: each colour value v (0–1)
    /// becomes v^G (2.2: a camera's display-encoded photo turned back into linear light, as
    /// ipose renders it; 1: as it is); default: the checkpoint's `infer_gamma`.
    #[arg(long)]
    pub seg_gamma: Option<f32>,
    /// Inference scales of the segmentation network (comma-separated, e.g. `1.25,1.5,1.75`);
    /// default: the checkpoint's `infer_scales`. Not applied to `--detections`.
    #[arg(long, value_delimiter = ',')]
    pub seg_scales: Vec<f32>,
    /// With several scales, how their detections are merged: `nms` (the best-scored kept) or
    /// `mean` (each scale run on its own, each detection scored by the mean over the scales
    /// of their best detection of it); default: the checkpoint's `infer_scale_merge`. Not
    /// applied to `--detections`.
    #[arg(long, value_enum)]
    pub seg_scale_merge: Option<ScaleMerge>,
    /// Refine the segmentation network's masks by the photo's colours (`true` or `false`:
    /// each mask re-drawn within a band around its outline, so that it follows the photo's
    /// edges); default: the checkpoint's `infer_refine`. Not applied to `--detections`.
    #[arg(long)]
    pub seg_refine: Option<bool>,
    /// Give each detection its mask's tight box (`true`) or the box the network regressed
    /// (`false`); default: the checkpoint's `infer_mask_box`. Not applied to `--detections`.
    #[arg(long)]
    pub seg_mask_box: Option<bool>,
    /// Multiply each detection's score by its mask's agreement with the photo's colours
    /// (`true`; the IoU of the mask before and after the refinement) or not (`false`);
    /// default: the checkpoint's `infer_refine_score`. Needs the refinement; not applied to
    /// `--detections`.
    #[arg(long)]
    pub seg_refine_score: Option<bool>,
    /// Score down each detection whose mask overlaps a better-scored one of another class
    /// (`true`; by `1 − IoU` above an IoU of 0.5) or not (`false`); default: the
    /// checkpoint's `infer_cross_class`. Not applied to `--detections`.
    #[arg(long)]
    pub seg_cross_class: Option<bool>,
    /// Detections kept per image at most, best first (after the per-class NMS); default: the
    /// checkpoint's `max_detections` (20; 40 in the RGB recipe).
    #[arg(long)]
    pub seg_max_detections: Option<usize>,
    /// Checkpoint folders of further segmentation networks of the same objects (comma-
    /// separated: runs of other seeds or recipes) whose detections are merged with those of
    /// `--checkpoints`' network: per-class NMS, each kept detection scored by the networks'
    /// mean score (an ensemble; one network's segmentation time each). With the second
    /// look, each member folder that holds one adds its classifier (their probabilities
    /// averaged). Not applied to `--detections`.
    #[arg(long, value_delimiter = ',')]
    pub seg_ensemble: Vec<PathBuf>,
    /// Stage 3 turns the pose of an object with discrete symmetries (`models_info.json`) to
    /// the symmetric variant whose rendered colours agree best with the photo (`true` or
    /// `false`): the variants share silhouette and depth, only the colours tell them apart.
    #[arg(long, default_value_t = true, action = clap::ArgAction::Set)]
    pub symmetry_colours: bool,
    #[arg(long, default_value_t = 0)]
    pub seed: u64,
    #[arg(skip)]
    pub quiet: bool,
}

/// A BOP `camera.json`.
#[derive(Debug, Clone, Deserialize)]
struct CameraFile {
    fx: f64,
    fy: f64,
    cx: f64,
    cy: f64,
    width: u32,
    height: u32,
    #[serde(default)]
    depth_scale: Option<f64>,
}

/// The camera of a run: intrinsics, and whether the image size is known.
#[derive(Debug, Clone, Copy)]
struct Camera {
    k: Intrinsics,
    sized: bool,
    depth_scale: Option<f64>,
}

fn parse_camera(s: &str) -> Result<Camera> {
    let parts: Vec<&str> = s.split(',').collect();
    if parts.len() == 4 {
        let v: Vec<f64> = parts
            .iter()
            .map(|p| p.trim().parse::<f64>())
            .collect::<Result<_, _>>()
            .map_err(|_| {
                anyhow!("--camera {s}: expected fx,fy,cx,cy (numbers) or a camera.json")
            })?;
        if !(v.iter().all(|x| x.is_finite()) && v[0] > 0.0 && v[1] > 0.0) {
            bail!("--camera {s}: focal lengths must be positive and all values finite");
        }
        return Ok(Camera {
            k: Intrinsics {
                fx: v[0],
                fy: v[1],
                cx: v[2],
                cy: v[3],
                width: 0,
                height: 0,
            },
            sized: false,
            depth_scale: None,
        });
    }
    let p = Path::new(s);
    let text = std::fs::read_to_string(p).with_context(|| format!("--camera {s}: reading it"))?;
    let c: CameraFile = serde_json::from_str(&text)
        .map_err(|e| anyhow!("{}: not a BOP camera.json: {e}", p.display()))?;
    if !([c.fx, c.fy, c.cx, c.cy].iter().all(|x| x.is_finite()) && c.fx > 0.0 && c.fy > 0.0)
        || c.width == 0
        || c.height == 0
    {
        bail!(
            "{}: focal lengths and the image size must be positive",
            p.display()
        );
    }
    if let Some(d) = c.depth_scale {
        if !(d.is_finite() && d > 0.0) {
            bail!("{}: depth_scale {d} is not positive", p.display());
        }
    }
    Ok(Camera {
        k: Intrinsics {
            fx: c.fx,
            fy: c.fy,
            cx: c.cx,
            cy: c.cy,
            width: c.width,
            height: c.height,
        },
        sized: true,
        depth_scale: c.depth_scale,
    })
}

/// One frame to pose: colour and optional depth paths.
#[derive(Debug, Clone)]
struct Input {
    rgb: PathBuf,
    depth: Option<PathBuf>,
}

fn is_image(p: &Path) -> bool {
    matches!(
        p.extension()
            .and_then(|e| e.to_str())
            .map(|e| e.to_ascii_lowercase())
            .as_deref(),
        Some("png" | "jpg" | "jpeg")
    )
}

fn inputs(args: &PredictArgs) -> Result<Vec<Input>> {
    let img = &args.image;
    let list: Vec<Input> = if img.is_dir() {
        let mut v: Vec<PathBuf> = std::fs::read_dir(img)
            .with_context(|| format!("reading {}", img.display()))?
            .filter_map(|e| e.ok().map(|e| e.path()))
            .filter(|p| p.is_file() && is_image(p))
            .collect();
        v.sort();
        if v.is_empty() {
            bail!("{}: no PNG or JPEG images", img.display());
        }
        v.into_iter()
            .map(|rgb| Input { rgb, depth: None })
            .collect()
    } else if img.extension().and_then(|e| e.to_str()) == Some("txt") {
        let text =
            std::fs::read_to_string(img).with_context(|| format!("reading {}", img.display()))?;
        let base = img.parent().unwrap_or(Path::new("."));
        let mut v = Vec::new();
        for (i, line) in text.lines().enumerate() {
            let line = line.trim();
            if line.is_empty() || line.starts_with('#') {
                continue;
            }
            let mut parts = line.split_whitespace();
            let rgb = base.join(parts.next().expect("non-empty"));
            let depth = parts.next().map(|d| base.join(d));
            if parts.next().is_some() {
                bail!(
                    "{} line {}: expected `RGB` or `RGB DEPTH`",
                    img.display(),
                    i + 1
                );
            }
            v.push(Input { rgb, depth });
        }
        if v.is_empty() {
            bail!("{}: lists no images", img.display());
        }
        v
    } else {
        vec![Input {
            rgb: img.clone(),
            depth: None,
        }]
    };
    let Some(d) = &args.depth else {
        return Ok(list);
    };
    if list.iter().any(|i| i.depth.is_some()) {
        bail!("--depth and depth paths in {} both given", img.display());
    }
    Ok(list
        .into_iter()
        .map(|i| {
            let depth = if d.is_dir() {
                let stem = i
                    .rgb
                    .file_stem()
                    .unwrap_or_default()
                    .to_string_lossy()
                    .into_owned();
                d.join(format!("{stem}.png"))
            } else {
                d.clone()
            };
            Input {
                depth: Some(depth),
                ..i
            }
        })
        .collect())
}

/// One posed object as written to `poses.json`.
#[derive(Debug, Clone, Serialize, Deserialize, PartialEq)]
pub struct PoseRecord {
    pub obj_id: u32,
    pub name: String,
    /// Verified confidence in [0, 1].
    pub score: f64,
    pub detection_score: f64,
    /// Row-major rotation and translation (mm), model to camera (`x_cam = R·x + t`).
    #[serde(rename = "R")]
    pub r: [f64; 9],
    pub t: [f64; 3],
    pub bbox_xyxy: [f32; 4],
    /// The instance mask, COCO RLE.
    pub mask: RleJson,
    pub silhouette: f64,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub reprojection: Option<f64>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub depth_agreement: Option<f64>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub coordinate_agreement: Option<f64>,
    /// Seconds: stage 2 (coordinates), stage 3 (pose), verification.
    pub time: crate::pipeline::InstanceTimes,
}

/// One image as written to `poses.json`.
#[derive(Debug, Clone, Serialize, Deserialize, PartialEq)]
pub struct ImageRecord {
    pub image: String,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub depth: Option<String>,
    pub scene_id: u32,
    pub im_id: u32,
    pub width: u32,
    pub height: u32,
    pub objects: Vec<PoseRecord>,
    /// Detections whose pose scored below `--min-score`.
    pub rejected: usize,
    /// Detections whose pose could not be estimated: (object id, why).
    pub failed: Vec<(u32, String)>,
    /// Seconds: stage 1 of the image, and the whole image.
    pub segmentation_seconds: f64,
    pub seconds: f64,
}

/// `poses.json`.
#[derive(Debug, Clone, Serialize, Deserialize, PartialEq)]
pub struct PosesFile {
    pub modality: Modality,
    pub checkpoints: String,
    pub min_score: f64,
    pub images: Vec<ImageRecord>,
}

fn image_record(input: &Input, ids: (u32, u32), k: &Intrinsics, p: &ImagePoses) -> ImageRecord {
    ImageRecord {
        image: input.rgb.display().to_string(),
        depth: input.depth.as_ref().map(|d| d.display().to_string()),
        scene_id: ids.0,
        im_id: ids.1,
        width: k.width,
        height: k.height,
        objects: p
            .objects
            .iter()
            .map(|o| {
                let (r, t) = pose_to_rt(&o.pose);
                PoseRecord {
                    obj_id: o.obj_id,
                    name: o.name.clone(),
                    score: o.score,
                    detection_score: o.detection_score,
                    r,
                    t,
                    bbox_xyxy: o.bbox,
                    mask: RleJson::from_mask(&o.mask),
                    silhouette: o.verification.silhouette,
                    reprojection: o.verification.reprojection,
                    depth_agreement: o.verification.depth,
                    coordinate_agreement: o.verification.coordinates,
                    time: o.times,
                }
            })
            .collect(),
        rejected: p.rejected,
        failed: p.failed.clone(),
        segmentation_seconds: p.segmentation_seconds,
        seconds: p.seconds,
    }
}

/// Runs `ipose predict`; returns `poses.json`'s content.
pub fn run(args: &PredictArgs) -> Result<PosesFile> {
    crate::util::tune_allocator();
    let cam = parse_camera(&args.camera)?;
    let list = inputs(args)?;
    let modality = if list.iter().any(|i| i.depth.is_some()) {
        Modality::Rgbd
    } else {
        Modality::Rgb
    };
    let depth_scale = match (args.depth_scale, cam.depth_scale) {
        (Some(s), _) | (None, Some(s)) => Some(s),
        (None, None) => None,
    };
    if modality == Modality::Rgbd {
        match depth_scale {
            Some(s) if s.is_finite() && s > 0.0 => {}
            Some(s) => bail!("--depth-scale {s}: needs a positive number"),
            None => bail!("depth given without a depth scale: --depth-scale S (depth PNG × S = mm) or a camera.json with depth_scale"),
        }
    }
    let manifest = ModelSet::load(&args.checkpoints)?;
    let models_arg: Option<PathBuf> = match (&args.models, &manifest) {
        (Some(m), _) => Some(m.clone()),
        (None, Some(s)) if s.models != "builtin" => Some(PathBuf::from(&s.models)),
        _ => None,
    };
    let models = load_models(models_arg.as_deref())?;
    let objects = if args.objects.is_empty() {
        None
    } else {
        Some(
            args.objects
                .iter()
                .map(|o| {
                    find_model(&models, o).map(|m| m.id).ok_or_else(|| {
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
                .collect::<Result<Vec<_>>>()?,
        )
    };
    let opts = EstimatorOptions {
        objects,
        min_score: args.min_score,
        stages: args.stages,
        seed: args.seed,
        verify_classes: args.verify_classes,
        seg: SegOverrides {
            scales: (!args.seg_scales.is_empty()).then(|| args.seg_scales.clone()),
            scale_merge: args.seg_scale_merge,
            gamma: args.seg_gamma,
            refine: args.seg_refine,
            refine_score: args.seg_refine_score,
            mask_box: args.seg_mask_box,
            cross_class: args.seg_cross_class,
            max_detections: args.seg_max_detections,
            ensemble: args.seg_ensemble.clone(),
            ..Default::default()
        },
        symmetry_colours: args.symmetry_colours,
        second_look: args.second_look,
    };
    let stage1 = match &args.detections {
        Some(p) => Stage1::Detections(crate::data::detections::DetectionSet::load(p)?),
        None => Stage1::Network,
    };
    let mut est = Estimator::with_stage1(&models, &args.checkpoints, modality, opts, stage1)
        .with_context(|| format!("loading the networks from {}", args.checkpoints.display()))?;
    std::fs::create_dir_all(&args.out)
        .with_context(|| format!("creating {}", args.out.display()))?;
    let pb = super::synth::progress_bar(list.len(), "predict", args.quiet || list.len() < 2);
    let mut renderer = crate::render::Renderer::new();
    let mut images = Vec::new();
    let mut bop = Vec::new();
    for (n, input) in list.iter().enumerate() {
        let rgb = load_image(&input.rgb)?.to_rgb8();
        let (w, h) = rgb.dimensions();
        let k = if cam.sized {
            if (w, h) != (cam.k.width, cam.k.height) {
                bail!(
                    "{}: the image is {w}×{h}, the camera ({}) {}×{}",
                    input.rgb.display(),
                    args.camera,
                    cam.k.width,
                    cam.k.height
                );
            }
            cam.k
        } else {
            Intrinsics {
                width: w,
                height: h,
                ..cam.k
            }
        };
        let depth = match &input.depth {
            Some(d) => Some(load_depth(d, depth_scale.expect("checked"), (w, h))?),
            None => None,
        };
        let im_id = input
            .rgb
            .file_stem()
            .and_then(|s| s.to_str())
            .and_then(|s| s.parse::<u32>().ok())
            .unwrap_or(n as u32);
        let ids = (args.scene_id, im_id);
        let seed = crate::eval::runner::image_seed(args.seed, 0, im_id);
        let poses = est
            .estimate_seeded(&rgb, depth.as_deref(), &k, ids, seed)
            .with_context(|| format!("{}", input.rgb.display()))?;
        for o in &poses.objects {
            bop.push(BopResult {
                scene_id: ids.0,
                im_id: ids.1,
                obj_id: o.obj_id,
                score: o.score,
                pose: o.pose,
                time: poses.seconds,
            });
        }
        if !args.no_overlays {
            let mut img = rgb.clone();
            for o in &poses.objects {
                let m = models
                    .iter()
                    .find(|m| m.id == o.obj_id)
                    .expect("posed models exist");
                let c = Rgb([40, 230, 60]);
                crate::eval::draw::box3d(&mut img, m, &o.pose, &k, c);
                crate::eval::draw::outline(
                    &mut img,
                    m,
                    &o.pose,
                    &k,
                    Rgb([255, 220, 40]),
                    &mut renderer,
                );
                crate::eval::draw::axes(&mut img, &o.pose, &k, 0.5 * m.diameter());
                let b = o.bbox;
                crate::eval::draw::text(
                    &mut img,
                    &format!("{}", o.obj_id),
                    b[0].max(0.0) as u32,
                    (b[1] - 12.0).max(0.0) as u32,
                    2,
                    c,
                );
            }
            let stem = input
                .rgb
                .file_stem()
                .unwrap_or_default()
                .to_string_lossy()
                .into_owned();
            save_png_atomic(&args.out.join(format!("overlay_{n:04}_{stem}.png")), &img)?;
        }
        images.push(image_record(input, ids, &k, &poses));
        pb.set_position(n as u64 + 1);
    }
    pb.finish_and_clear();
    let file = PosesFile {
        modality,
        checkpoints: args.checkpoints.display().to_string(),
        min_score: args.min_score,
        images,
    };
    crate::util::write_atomic(
        &args.out.join("poses.json"),
        serde_json::to_string_pretty(&file)?.as_bytes(),
    )?;
    if args.bop_csv {
        crate::eval::bop_results::write_csv(&args.out.join("poses_bop19.csv"), &bop)?;
    }
    Ok(file)
}

/// A short summary of a run for the terminal (the full record is `poses.json`).
pub fn summary(file: &PosesFile, out: &Path) -> serde_json::Value {
    serde_json::json!({
        "poses": out.join("poses.json").display().to_string(),
        "modality": file.modality,
        "images": file.images.iter().map(|i| serde_json::json!({
            "image": i.image,
            "seconds": i.seconds,
            "objects": i.objects.iter().map(|o| serde_json::json!({
                "name": o.name,
                "score": (o.score * 1000.0).round() / 1000.0,
                "t_mm": o.t.map(|v| (v * 10.0).round() / 10.0),
            })).collect::<Vec<_>>(),
        })).collect::<Vec<_>>(),
    })
}
