//! Dataset samples: crops of a BOP dataset's instances of the target, mixed into the stream,
//! with the true mask jittered or, where detections of the dataset are given, the mask of the
//! detection that matches the instance.

use anyhow::{Context, Result};
use image::RgbImage;
use rand::rngs::StdRng;
use rand::Rng;

use super::{Generator, View};
use crate::base::detection::MATCH_IOU;
use crate::base::mask::Mask;
use crate::base::object::ObjectModel;
use crate::data::augment::{index_instances, load_instance};
use crate::data::bop::BopDataset;
use crate::data::detections::DetectionSet;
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
    /// The matched detection's mask (patch pixels) and its box, when detections are given
    /// and one matches.
    detection: Option<(Mask, [i64; 4])>,
}

impl Patch {
    pub(super) fn has_detection(&self) -> bool {
        self.detection.is_some()
    }
}

impl Generator {
    /// A jittered crop of a dataset instance, resampled to the network size.
    pub(super) fn dataset_view(&self, rng: &mut StdRng) -> Option<View> {
        let p = &self.patches[rng.random_range(0..self.patches.len())];
        // The detector's mask, when there is one and this sample takes it: the crop is then
        // the one a test-time crop of that mask takes.
        let det = p
            .detection
            .as_ref()
            .filter(|_| rng.random::<f64>() < self.cfg.detector_mask_prob);
        let [bx, by, bw, bh] = det.map(|d| d.1).unwrap_or(p.bbox);
        let (win, n) = self.crop_window((bx as f64, by as f64, bw as f64, bh as f64), rng);
        let (pw, ph) = p.rgb.dimensions();
        let mut view = View::blank(n, win.side / n as f64, false, None);
        let mut input = det.map(|_| vec![false; n * n]);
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
                if let (Some(m), Some((d, _))) = (input.as_mut(), det) {
                    m[o] = d.data[pi];
                }
            }
        }
        view.input_mask = input;
        Some(view)
    }
}

/// Square patches (twice the visible box, or the box of the visible and the matched
/// detection's mask together) around the usable instances of `target`; with `detections`, each
/// keeps the mask of the detection of its object that best overlaps its visible mask (mask
/// IoU ≥ [`MATCH_IOU`], as the evaluation assigns detections).
pub(super) fn load_patches(
    ds: &BopDataset,
    models: &[ObjectModel],
    target: &ObjectModel,
    cap: usize,
    detections: Option<&DetectionSet>,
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
        let (iw, ih) = s.frame.rgb.dimensions();
        let det = match detections {
            Some(set) => {
                let scene_id = ds.scenes[inst.scene].scene_id;
                let dets = set.image(scene_id, inst.im_id, iw, ih).with_context(|| {
                    format!("detections of scene {scene_id} image {}", inst.im_id)
                })?;
                let visib = &s.mask_visib;
                dets.into_iter()
                    .filter(|d| d.obj_id == target.id)
                    .map(|d| (visib.iou(&d.mask), d.mask))
                    .filter(|(iou, _)| *iou >= MATCH_IOU)
                    .max_by(|a, b| a.0.total_cmp(&b.0))
                    .map(|(_, m)| m)
            }
            None => None,
        };
        let [x, y, w, h] = s.mask_visib.bbox();
        // The patch centres on the visible box, twice its side, wide enough for the
        // detection's box too.
        let (cx, cy) = (x + w / 2, y + h / 2);
        let mut side = w.max(h) * 2;
        if let Some(d) = &det {
            let [dx, dy, dw, dh] = d.bbox();
            let reach = [cx - dx, dx + dw - cx, cy - dy, dy + dh - cy];
            side = side.max(2 * reach.iter().copied().max().unwrap_or(0) + 2);
        }
        let (x0, y0) = ((cx - side / 2).max(0), (cy - side / 2).max(0));
        let (x1, y1) = (
            (cx + side / 2).min(iw as i64),
            (cy + side / 2).min(ih as i64),
        );
        let (pw, ph) = ((x1 - x0) as u32, (y1 - y0) as u32);
        let (x0u, y0u) = (x0 as u32, y0 as u32);
        let rgb = image::imageops::crop_imm(&s.frame.rgb, x0u, y0u, pw, ph).to_image();
        let detection = det.map(|d| {
            let mut m = Mask::new(pw, ph);
            for yy in 0..ph {
                for xx in 0..pw {
                    m.data[(yy * pw + xx) as usize] = d.get(x0u + xx, y0u + yy);
                }
            }
            let b = m.bbox();
            (m, b)
        });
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
            detection,
        });
    }
    Ok(out)
}
