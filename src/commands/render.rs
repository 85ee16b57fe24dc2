//! `ipose render`: a mesh under a pose → PNGs of colour, depth, mask and object coordinates.

use std::path::{Path, PathBuf};

use anyhow::{bail, Context, Result};
use image::{ImageBuffer, Luma, Rgb};
use nalgebra::{Isometry3, Translation3, UnitQuaternion, Vector3};
use rand::rngs::StdRng;
use rand::SeedableRng;

use crate::base::camera::Intrinsics;
use crate::base::pose::{pose_from_rt, pose_to_rt, random_pose, Pose};
use crate::data::{builtin, Mesh, ObjectModel};
use crate::render::{render, RenderItem, RenderOptions, RenderOutput, Shading};
use crate::util::save_png_atomic;

/// Arguments of `ipose render`.
#[derive(Debug, Clone, clap::Args)]
pub struct RenderArgs {
    /// Built-in object (pebble, block, bottle, horn) or a mesh file.
    #[arg(long, default_value = "pebble")]
    pub object: String,
    /// Row-major rotation, 9 comma-separated values (random pose when absent).
    #[arg(long, value_delimiter = ',', allow_hyphen_values = true)]
    pub rotation: Option<Vec<f64>>,
    /// Translation in mm, 3 comma-separated values.
    #[arg(long, value_delimiter = ',', allow_hyphen_values = true)]
    pub translation: Option<Vec<f64>>,
    /// Seed of the random pose used when no pose is given.
    #[arg(long, default_value_t = 0)]
    pub seed: u64,
    /// Distance range for random poses (mm).
    #[arg(skip = (500.0, 900.0))]
    pub distance: (f64, f64),
    /// Output folder.
    #[arg(long, default_value = "out/render")]
    pub out: PathBuf,
}

/// Resolves an object argument: a built-in name or a mesh file.
pub fn resolve_object(object: &str) -> Result<ObjectModel> {
    if let Some(m) = builtin::builtin_model(object) {
        return Ok(m);
    }
    let p = Path::new(object);
    if !p.exists() {
        bail!(
            "'{object}' is neither a built-in object ({}) nor an existing file",
            builtin::builtin_names().join(", ")
        );
    }
    let mesh = Mesh::load(p)?;
    let name = p
        .file_stem()
        .map(|s| s.to_string_lossy().into_owned())
        .unwrap_or_else(|| "object".into());
    Ok(ObjectModel::new(1, name, mesh, None))
}

/// Runs `ipose render`; returns a JSON summary.
pub fn run(args: &RenderArgs) -> Result<serde_json::Value> {
    let model = resolve_object(&args.object)?;
    let k = Intrinsics::linemod();
    let pose: Pose = match (&args.rotation, &args.translation) {
        (Some(r), Some(t)) => {
            if r.len() != 9 || t.len() != 3 {
                bail!(
                    "--rotation needs 9 values and --translation 3 (got {} and {})",
                    r.len(),
                    t.len()
                );
            }
            pose_from_rt(&r[..].try_into().unwrap(), &t[..].try_into().unwrap())
        }
        (None, Some(t)) if t.len() == 3 => Isometry3::from_parts(
            Translation3::new(t[0], t[1], t[2]),
            UnitQuaternion::identity(),
        ),
        (None, None) => {
            let mut rng = StdRng::seed_from_u64(args.seed);
            random_pose(&mut rng, args.distance, 0.05)
        }
        _ => bail!("give --rotation together with --translation (9 and 3 values)"),
    };
    let item = [RenderItem {
        mesh: &model.mesh,
        pose,
        label: 1,
    }];
    let out = render(&item, &k, &RenderOptions::default(), &Shading::default());
    let px = out.label.iter().filter(|&&l| l > 0).count();
    if px == 0 {
        bail!(
            "the object is not visible under this pose (t = {:?})",
            pose.translation.vector
        );
    }
    std::fs::create_dir_all(&args.out)
        .with_context(|| format!("creating {}", args.out.display()))?;
    let files = write_render_pngs(&out, &model, &args.out)?;
    let (r, t) = pose_to_rt(&pose);
    Ok(serde_json::json!({
        "object": model.name,
        "diameter_mm": model.diameter(),
        "triangles": model.mesh.faces.len(),
        "cam_R_m2c": r,
        "cam_t_m2c": t,
        "visible_pixels": px,
        "files": files,
    }))
}

/// Writes colour, 16-bit depth (mm), a depth preview, the mask and the object-coordinate
/// image (normalised by the model's box) as PNGs.
pub fn write_render_pngs(
    out: &RenderOutput,
    model: &ObjectModel,
    dir: &Path,
) -> Result<Vec<String>> {
    let (w, h) = (out.width, out.height);
    let color = ImageBuffer::from_fn(w, h, |x, y| {
        let c = out.color[out.index(x, y)];
        Rgb(c.map(|v| (v * 255.0).round() as u8))
    });
    let depth16 = ImageBuffer::from_fn(w, h, |x, y| {
        Luma([out.depth[out.index(x, y)].round() as u16])
    });
    let (dmin, dmax) = out
        .depth
        .iter()
        .filter(|&&d| d > 0.0)
        .fold((f32::INFINITY, 0.0f32), |(a, b), &d| (a.min(d), b.max(d)));
    let depth_vis = ImageBuffer::from_fn(w, h, |x, y| {
        let d = out.depth[out.index(x, y)];
        if d <= 0.0 {
            Luma([0u8])
        } else {
            Luma([(255.0 - 205.0 * (d - dmin) / (dmax - dmin).max(1e-3)) as u8])
        }
    });
    let mask = ImageBuffer::from_fn(w, h, |x, y| {
        Luma([if out.label[out.index(x, y)] > 0 {
            255u8
        } else {
            0
        }])
    });
    let (mn, sz) = (model.info.min(), model.info.size());
    let xyz = ImageBuffer::from_fn(w, h, |x, y| {
        let i = out.index(x, y);
        if out.label[i] == 0 {
            return Rgb([0u8; 3]);
        }
        let p = Vector3::new(
            out.xyz[i][0] as f64,
            out.xyz[i][1] as f64,
            out.xyz[i][2] as f64,
        );
        let n = (p - mn).component_div(&sz);
        Rgb([n.x, n.y, n.z].map(|v| (v.clamp(0.0, 1.0) * 255.0).round() as u8))
    });
    let mut files = Vec::new();
    for (name, res) in [
        ("color.png", save_png_atomic(&dir.join("color.png"), &color)),
        (
            "depth.png",
            save_png_atomic(&dir.join("depth.png"), &depth16),
        ),
        (
            "depth_vis.png",
            save_png_atomic(&dir.join("depth_vis.png"), &depth_vis),
        ),
        ("mask.png", save_png_atomic(&dir.join("mask.png"), &mask)),
        ("xyz.png", save_png_atomic(&dir.join("xyz.png"), &xyz)),
    ] {
        res?;
        files.push(dir.join(name).display().to_string());
    }
    Ok(files)
}
