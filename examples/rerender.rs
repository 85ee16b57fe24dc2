//! Where a colour detector's domain gap lies: re-renders every ground-truth object of a BOP
//! dataset with ipose's own renderer at its ground-truth pose and pastes it over the
//! dataset's image, so that the layout, the camera and the background are the dataset's and
//! only the objects' look is ipose's. Evaluating a detector on the original and on the copy
//! tells whether it fails on the objects' appearance or on the rest.
//!
//! ```text
//! cargo run --release --example rerender -- DATASET OUT_DIR AMBIENT INTENSITY [GAMMA [PHOTO_GAMMA]]
//! ```
//!
//! `GAMMA` (default 1): the shaded colours are raised to this power before they are written
//! (1/2.2 ≈ 0.4545 is a display encoding of linear radiance). `PHOTO_GAMMA` (default 1): the
//! dataset's image is first raised to this power (2.2 decodes the photo as the decoding at
//! inference would, while the objects stay as written). Writes
//! `OUT_DIR/test/SCENE/rgb/IMAGE.png` (the rest of the BOP tree is the dataset's: link it
//! beside) and prints, per object, the mean colour (0–255) of its visible pixels in the
//! dataset's images and in the re-rendered ones.

use std::collections::BTreeMap;
use std::path::Path;

use anyhow::{bail, Context, Result};
use image::Rgb;
use nalgebra::Vector3;

use ipose::data::bop::BopDataset;
use ipose::render::{RenderItem, RenderOptions, Renderer, Shading};
use ipose::util::save_png_atomic;

fn main() -> Result<()> {
    let a: Vec<String> = std::env::args().collect();
    if a.len() < 5 {
        bail!("usage: rerender DATASET OUT_DIR AMBIENT INTENSITY [GAMMA [PHOTO_GAMMA]]");
    }
    let ds = BopDataset::open(Path::new(&a[1]), "test")?;
    let out = Path::new(&a[2]);
    let ambient: f32 = a[3].parse().context("AMBIENT")?;
    let intensity: f32 = a[4].parse().context("INTENSITY")?;
    let gamma: f32 = match a.get(5) {
        Some(g) => g.parse().context("GAMMA")?,
        None => 1.0,
    };
    let photo_gamma: f32 = match a.get(6) {
        Some(g) => g.parse().context("PHOTO_GAMMA")?,
        None => 1.0,
    };
    let models = ds.models()?;
    // Per object: sums of the original and re-rendered colours, and the pixel count.
    let mut stats: BTreeMap<u32, ([f64; 3], [f64; 3], u64)> = BTreeMap::new();
    let mut r = Renderer::new();
    for s in &ds.scenes {
        for im in s.image_ids() {
            let frame = s.load_frame(im)?;
            let gts = s.gt.get(&im).map(|v| v.as_slice()).unwrap_or(&[]);
            let poses: Vec<_> = gts.iter().map(|g| g.pose()).collect();
            let mut items = Vec::new();
            for (i, (g, p)) in gts.iter().zip(&poses).enumerate() {
                let m = models
                    .iter()
                    .find(|m| m.id == g.obj_id)
                    .with_context(|| format!("no model for object {}", g.obj_id))?;
                items.push(RenderItem {
                    mesh: &m.mesh,
                    pose: *p,
                    label: i as u16 + 1,
                });
            }
            let shading = Shading {
                light_dir: Vector3::new(-0.2, -0.6, -1.0).normalize(),
                ambient,
                intensity,
            };
            r.render(&items, &frame.k, &RenderOptions::default());
            let o = r.output(&items, &frame.k, &shading);
            let mut rgb = if photo_gamma != 1.0 {
                ipose::nets::seg::predict::decode_image(&frame.rgb, photo_gamma)
            } else {
                frame.rgb.clone()
            };
            for y in 0..o.height {
                for x in 0..o.width {
                    let i = (y * o.width + x) as usize;
                    let l = o.label[i] as usize;
                    if l == 0 {
                        continue;
                    }
                    let c = o.color[i].map(|v| (v.clamp(0.0, 1.0).powf(gamma) * 255.0) as u8);
                    let e = stats
                        .entry(gts[l - 1].obj_id)
                        .or_insert(([0.0; 3], [0.0; 3], 0));
                    let orig = frame.rgb.get_pixel(x, y).0;
                    for k in 0..3 {
                        e.0[k] += orig[k] as f64;
                        e.1[k] += c[k] as f64;
                    }
                    e.2 += 1;
                    rgb.put_pixel(x, y, Rgb(c));
                }
            }
            let dir = out
                .join("test")
                .join(format!("{:06}", s.scene_id))
                .join("rgb");
            std::fs::create_dir_all(&dir)?;
            save_png_atomic(&dir.join(format!("{im:06}.png")), &rgb)?;
        }
    }
    for (id, (o, n, c)) in stats {
        let m = |v: [f64; 3]| v.map(|x| (x / c as f64).round() as i64);
        println!("obj {id}: dataset {:?}  ipose {:?}  ({c} px)", m(o), m(n));
    }
    Ok(())
}
