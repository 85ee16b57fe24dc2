//! `ipose train-seg` (stage 1 training) and `ipose segment` (inference on one image).

use std::path::{Path, PathBuf};

use anyhow::{anyhow, bail, Context, Result};
use image::{Rgb, RgbImage};

use crate::data::bop::{load_image, BopDataset, Mask};
use crate::data::model_info::find_model;
use crate::nets::train_seg::{prepare, seg_paths, SegConfig, SegPredictor, SegTrainer};
use crate::util::save_png_atomic;

#[derive(Debug, Clone)]
pub struct TrainSegArgs {
    /// Object names or ids; empty = all models of the dataset.
    pub objects: Vec<String>,
    pub dataset: Option<PathBuf>,
    pub models: Option<PathBuf>,
    pub split: String,
    pub config: Option<PathBuf>,
    pub steps: Option<u64>,
    pub seed: u64,
    pub resume: bool,
    pub checkpoints: PathBuf,
    pub quiet: bool,
}

impl Default for TrainSegArgs {
    fn default() -> Self {
        Self {
            objects: Vec::new(),
            dataset: None,
            models: None,
            split: "train".into(),
            config: None,
            steps: None,
            seed: 0,
            resume: false,
            checkpoints: PathBuf::from("checkpoints"),
            quiet: false,
        }
    }
}

pub fn train(args: &TrainSegArgs) -> Result<serde_json::Value> {
    crate::util::tune_allocator();
    let mut cfg: SegConfig = super::synth::load_config(args.config.as_deref())?;
    if let Some(s) = args.steps {
        cfg.train.steps = s;
    }
    cfg.net.validate().map_err(|e| anyhow!("config: {e}"))?;
    let targs = super::train::TrainArgs {
        dataset: args.dataset.clone(),
        models: args.models.clone(),
        split: args.split.clone(),
        seed: args.seed,
        quiet: args.quiet,
        ..Default::default()
    };
    let (root, split) = super::train::ensure_dataset(&targs)?;
    let ds = BopDataset::open(&root, &split)?;
    let models = ds.models()?;
    let chosen: Vec<&crate::base::object::ObjectModel> = if args.objects.is_empty() {
        models.iter().collect()
    } else {
        args.objects
            .iter()
            .map(|o| {
                find_model(&models, o).ok_or_else(|| {
                    anyhow!("object '{o}' is not in {}", root.join("models").display())
                })
            })
            .collect::<Result<_>>()?
    };
    let ids: Vec<u32> = chosen.iter().map(|m| m.id).collect();
    let names: Vec<String> = chosen.iter().map(|m| m.name.clone()).collect();
    let (pool, val) = prepare(&ds, &ids, &cfg, args.seed)?;
    let mut tr = SegTrainer::new(cfg.clone(), ids, names.clone(), pool, val, args.seed)?;
    if args.resume {
        if !seg_paths(&args.checkpoints).0.exists() {
            bail!(
                "--resume: no segmentation checkpoint in {}",
                args.checkpoints.display()
            );
        }
        tr.resume(&args.checkpoints)?;
    }
    let total = cfg.train.steps;
    let pb = super::synth::progress_bar(total as usize, "train-seg", args.quiet);
    pb.set_position(tr.meta.step);
    let t = std::time::Instant::now();
    let start = tr.meta.step;
    let mut last = (f64::NAN, f64::NAN, f64::NAN, f64::NAN);
    let mut last_m = None;
    while tr.meta.step < total {
        let ts = std::time::Instant::now();
        last = tr.step()?;
        let ms = ts.elapsed().as_secs_f64() * 1e3;
        let s = tr.meta.step;
        let m = if s % cfg.train.val_every == 0 || s == total {
            tr.validate()?
        } else {
            None
        };
        if let Some(m) = &m {
            last_m = Some(m.clone());
        }
        tr.meta.history.push((
            s,
            last.0,
            m.as_ref().map(|m| m.mean_box_ap50),
            m.as_ref().map(|m| m.mean_mask_ap50),
        ));
        pb.set_position(s);
        pb.set_message(format!(
            "loss {:.3} (heat {:.3} box {:.3} mask {:.3}) {ms:.0} ms/step{}",
            last.0,
            last.1,
            last.2,
            last.3,
            last_m
                .as_ref()
                .map(|m| format!(
                    " box AP50 {:.2} mask AP50 {:.2}",
                    m.mean_box_ap50, m.mean_mask_ap50
                ))
                .unwrap_or_default()
        ));
        if s % cfg.train.save_every == 0 || s == total {
            tr.save(&args.checkpoints)?;
        }
    }
    pb.finish_and_clear();
    if tr.meta.step == start {
        tr.save(&args.checkpoints)?;
    }
    let secs = t.elapsed().as_secs_f64();
    Ok(serde_json::json!({
        "objects": names,
        "steps": tr.meta.step,
        "final_loss": last.0,
        "validation": last_m,
        "train_seconds": secs,
        "images_per_second": ((tr.meta.step - start) as f64 * cfg.train.batch_size as f64) / secs.max(1e-9),
        "checkpoint": seg_paths(&args.checkpoints).0.display().to_string(),
    }))
}

const PALETTE: [[u8; 3]; 8] = [
    [230, 25, 75],
    [60, 180, 75],
    [255, 225, 25],
    [0, 130, 200],
    [245, 130, 48],
    [145, 30, 180],
    [70, 240, 240],
    [240, 50, 230],
];

pub fn segment(image: &Path, checkpoints: &Path, out: &Path) -> Result<serde_json::Value> {
    let rgb: RgbImage = load_image(image)?.to_rgb8();
    let p = SegPredictor::load(checkpoints)?;
    let dets = p.predict(&rgb)?;
    std::fs::create_dir_all(out).with_context(|| format!("creating {}", out.display()))?;
    let (w, h) = rgb.dimensions();
    let mut overlay = rgb.clone();
    let mut list = Vec::new();
    for (i, d) in dets.iter().enumerate() {
        let c = PALETTE[i % PALETTE.len()];
        let m = Mask {
            width: w,
            height: h,
            data: d.mask.clone(),
        };
        let mp = out.join(format!("mask_{i:03}.png"));
        save_png_atomic(&mp, &m.to_image())?;
        for y in 0..h {
            for x in 0..w {
                if m.get(x, y) {
                    let px = overlay.get_pixel_mut(x, y);
                    for k in 0..3 {
                        px.0[k] = ((px.0[k] as u16 + c[k] as u16) / 2) as u8;
                    }
                }
            }
        }
        let b = d.bbox;
        for (a, bb) in [
            ((b[0], b[1]), (b[2], b[1])),
            ((b[2], b[1]), (b[2], b[3])),
            ((b[2], b[3]), (b[0], b[3])),
            ((b[0], b[3]), (b[0], b[1])),
        ] {
            crate::eval::draw::line(
                &mut overlay,
                (a.0 as f64, a.1 as f64),
                (bb.0 as f64, bb.1 as f64),
                Rgb(c),
            );
        }
        crate::eval::draw::text(
            &mut overlay,
            &format!("{}", p.meta.obj_ids[d.class]),
            b[0].max(0.0) as u32,
            (b[1] - 12.0).max(0.0) as u32,
            2,
            Rgb(c),
        );
        list.push(serde_json::json!({
            "object": p.meta.names[d.class],
            "obj_id": p.meta.obj_ids[d.class],
            "score": d.score,
            "bbox_xyxy": d.bbox,
            "mask_pixels": d.mask_pixels,
            "mask": mp.display().to_string(),
        }));
    }
    let ov = out.join("overlay.png");
    save_png_atomic(&ov, &overlay)?;
    Ok(
        serde_json::json!({ "image": image.display().to_string(), "instances": list, "overlay": ov.display().to_string() }),
    )
}
