//! Dataset samples: crops of a BOP dataset's instances of the target, mixed into the stream.

use anyhow::Result;
use image::RgbImage;
use rand::rngs::StdRng;
use rand::Rng;

use super::{Generator, View};
use crate::base::mask::Mask;
use crate::base::object::ObjectModel;
use crate::data::augment::{index_instances, load_instance};
use crate::data::bop::BopDataset;
use crate::nets::coord::crops::MIN_VISIBLE_PIXELS;
use crate::render::Renderer;

/// A dataset instance kept for the mix: a square patch around it at image resolution.
pub(super) struct Patch {
    rgb: RgbImage,
    depth: Option<Vec<f32>>,
    visib: Mask,
    /// Object coordinates (mm) per patch pixel where visible.
    coords: Vec<[f32; 3]>,
    /// The visible box in patch pixels.
    bbox: [i64; 4],
}

impl Generator {
    /// A jittered crop of a dataset instance, resampled to the network size.
    pub(super) fn dataset_view(&self, rng: &mut StdRng) -> Option<View> {
        let p = &self.patches[rng.random_range(0..self.patches.len())];
        let [bx, by, bw, bh] = p.bbox;
        let (win, n) = self.crop_window((bx as f64, by as f64, bw as f64, bh as f64), rng);
        let (pw, ph) = p.rgb.dimensions();
        let mut view = View::blank(n, win.side / n as f64, false, None);
        for j in 0..n {
            for i in 0..n {
                let (x, y) = win.to_image(i, j, n);
                let (xi, yi) = (x.round(), y.round());
                if xi < 0.0 || yi < 0.0 || xi >= pw as f64 || yi >= ph as f64 {
                    continue;
                }
                let (xu, yu) = (xi as u32, yi as u32);
                let o = j * n + i;
                let px = p.rgb.get_pixel(xu, yu).0;
                view.rgb[o] = px.map(|v| v as f32 / 255.0);
                let pi = (yu * pw + xu) as usize;
                if let Some(d) = &p.depth {
                    view.depth[o] = d[pi];
                }
                if p.visib.data[pi] {
                    view.visib[o] = true;
                    view.coords[o] = p.coords[pi];
                }
            }
        }
        Some(view)
    }
}

/// Square patches (twice the visible box) around the usable instances of `target`.
pub(super) fn load_patches(
    ds: &BopDataset,
    models: &[ObjectModel],
    target: &ObjectModel,
    cap: usize,
) -> Result<Vec<Patch>> {
    let mut r = Renderer::new();
    let mut out = Vec::new();
    for inst in index_instances(ds, models)
        .iter()
        .filter(|i| i.obj_id == target.id)
    {
        if out.len() >= cap {
            break;
        }
        let s = load_instance(ds, inst)?;
        if s.mask_visib.count() < MIN_VISIBLE_PIXELS {
            continue;
        }
        let [x, y, w, h] = s.mask_visib.bbox();
        let (iw, ih) = s.frame.rgb.dimensions();
        let side = w.max(h) * 2;
        let (cx, cy) = (x + w / 2, y + h / 2);
        let (x0, y0) = ((cx - side / 2).max(0), (cy - side / 2).max(0));
        let (x1, y1) = (
            (cx + side / 2).min(iw as i64),
            (cy + side / 2).min(ih as i64),
        );
        let (pw, ph) = ((x1 - x0) as u32, (y1 - y0) as u32);
        let (x0u, y0u) = (x0 as u32, y0 as u32);
        let rgb = image::imageops::crop_imm(&s.frame.rgb, x0u, y0u, pw, ph).to_image();
        let depth = s.frame.depth.as_ref().map(|d| {
            let mut o = Vec::with_capacity((pw * ph) as usize);
            for yy in 0..ph {
                for xx in 0..pw {
                    o.push(d[((y0u + yy) * iw + x0u + xx) as usize]);
                }
            }
            o
        });
        let item = r.render_model(target, &inst.pose, &s.frame.k);
        let mut visib = Mask::new(pw, ph);
        let mut coords = vec![[0f32; 3]; (pw * ph) as usize];
        for yy in 0..ph {
            for xx in 0..pw {
                let (gx, gy) = (x0u + xx, y0u + yy);
                if !s.mask_visib.get(gx, gy) {
                    continue;
                }
                if let Some(p) = r.xyz(&item, gx, gy) {
                    let o = (yy * pw + xx) as usize;
                    visib.data[o] = true;
                    coords[o] = [p.x as f32, p.y as f32, p.z as f32];
                }
            }
        }
        out.push(Patch {
            rgb,
            depth,
            visib,
            coords,
            bbox: [x - x0, y - y0, w, h],
        });
    }
    Ok(out)
}
