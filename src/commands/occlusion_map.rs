//! `ipose occlusion-map`: the on-object occlusion histogram of one object in a BOP dataset,
//! with and without the object-centric occlusion augmentation.

use std::path::PathBuf;

use anyhow::{anyhow, Result};
use image::{Rgb, RgbImage};
use nalgebra::{Point3, Vector3};
use rand::rngs::StdRng;
use rand::SeedableRng;

use crate::base::camera::Intrinsics;
use crate::base::mesh::Mesh;
use crate::base::pose::look_at;
use crate::data::augment::{index_instances, load_instance, occlude, OcclusionParams};
use crate::data::model_info::find_model;
use crate::data::ply::write_ply;
use crate::eval::occlusion_map::OcclusionHistogram;
use crate::render::{RenderItem, RenderOptions, Renderer, Shading};
use crate::util::save_png_atomic;

/// The arguments of `ipose occlusion-map`.
#[derive(Debug, Clone, clap::Args)]
pub struct OcclusionMapArgs {
    /// BOP dataset root.
    #[arg(long)]
    pub dataset: PathBuf,
    #[arg(long, default_value = "train")]
    pub split: String,
    /// Object name or id.
    #[arg(long)]
    pub object: String,
    #[arg(long, default_value = "out/occlusion")]
    pub out: PathBuf,
    /// Skip the augmented histogram.
    #[arg(long)]
    pub no_augment: bool,
    #[arg(long, default_value_t = 0)]
    pub seed: u64,
    #[arg(skip)]
    pub quiet: bool,
}

/// Renders a mesh from the front and the back, side by side (640×240).
pub fn two_views(mesh: &Mesh, diameter: f64) -> RgbImage {
    let k = Intrinsics {
        fx: 300.0,
        fy: 300.0,
        cx: 159.5,
        cy: 119.5,
        width: 320,
        height: 240,
    };
    let mut img = RgbImage::from_pixel(640, 240, Rgb([255, 255, 255]));
    let d = diameter * 1.6;
    for (vi, az) in [-90f64, 90.0].iter().enumerate() {
        let a = az.to_radians();
        let eye = Point3::new(a.cos() * d * 0.9, a.sin() * d * 0.9, d * 0.45);
        let pose = look_at(&eye, &Point3::origin(), &Vector3::z());
        let item = [RenderItem {
            mesh,
            pose,
            label: 1,
        }];
        let mut r = Renderer::new();
        r.render(&item, &k, &RenderOptions::default());
        let sh = Shading {
            ambient: 0.55,
            ..Default::default()
        };
        let out = r.output(&item, &k, &sh);
        for y in 0..240 {
            for x in 0..320 {
                let i = out.index(x, y);
                if out.label[i] > 0 {
                    img.put_pixel(
                        x + 320 * vi as u32,
                        y,
                        Rgb(out.color[i].map(|v| (v * 255.0) as u8)),
                    );
                }
            }
        }
    }
    img
}

pub fn run(args: &OcclusionMapArgs) -> Result<serde_json::Value> {
    let ds = super::open_dataset(&args.dataset, &args.split, args.quiet)?;
    let models = ds.models()?;
    let target = find_model(&models, &args.object).ok_or_else(|| {
        anyhow!(
            "object '{}' is not in {} (known: {})",
            args.object,
            args.dataset.join("models").display(),
            models
                .iter()
                .map(|m| m.name.as_str())
                .collect::<Vec<_>>()
                .join(", ")
        )
    })?;
    let index = index_instances(&ds, &models);
    let mine: Vec<_> = index
        .iter()
        .filter(|i| i.obj_id == target.id)
        .cloned()
        .collect();
    if mine.is_empty() {
        return Err(anyhow!(
            "no instances of '{}' in {}",
            target.name,
            args.dataset.display()
        ));
    }
    let mut r = Renderer::new();
    let mut base = OcclusionHistogram::new(target);
    let mut aug = OcclusionHistogram::new(target);
    let params = OcclusionParams::default();
    let mut rng = StdRng::seed_from_u64(args.seed);
    let pb = super::synth::progress_bar(mine.len(), "occlusion", args.quiet);
    let mut pasted = 0usize;
    for inst in &mine {
        let scene = &ds.scenes[inst.scene];
        let mask = scene.load_mask(inst.im_id, inst.gt_id, true)?;
        let cam = &scene.camera[&inst.im_id];
        let k = Intrinsics::from_k(&cam.cam_k, mask.width, mask.height);
        base.add(target, &inst.pose, &mask, &k, &mut r);
        if !args.no_augment {
            let mut sample = load_instance(&ds, inst)?;
            let occ = occlude(
                &mut sample,
                inst,
                &ds,
                &index,
                &models,
                &params,
                &mut r,
                &mut rng,
            )?;
            pasted += occ.len();
            aug.add(target, &inst.pose, &sample.mask_visib, &k, &mut r);
        }
        pb.inc(1);
    }
    pb.finish_and_clear();
    std::fs::create_dir_all(&args.out)?;
    let sb = base.stats();
    let sa = aug.stats();
    let max_rate = sb
        .max_rate
        .max(if !args.no_augment { sa.max_rate } else { 0.0 });
    let mut files = Vec::new();
    let mut write = |name: &str, h: &OcclusionHistogram| -> Result<()> {
        let m = h.colored_mesh(&target.mesh, max_rate);
        let ply = args.out.join(format!("occlusion_{name}.ply"));
        write_ply(&ply, &m)?;
        let png = args.out.join(format!("occlusion_{name}.png"));
        save_png_atomic(&png, &two_views(&m, target.diameter()))?;
        files.push(ply.display().to_string());
        files.push(png.display().to_string());
        Ok(())
    };
    write("base", &base)?;
    if !args.no_augment {
        write("augmented", &aug)?;
    }
    let v = serde_json::json!({
        "object": target.name,
        "instances": mine.len(),
        "base": sb,
        "augmented": if !args.no_augment { serde_json::to_value(&sa)? } else { serde_json::Value::Null },
        "occluders_pasted": pasted,
        "color_scale_max_rate": max_rate,
        "files": files,
    });
    let jpath = args.out.join("occlusion.json");
    crate::util::write_atomic(&jpath, serde_json::to_string_pretty(&v)?.as_bytes())?;
    Ok(v)
}
