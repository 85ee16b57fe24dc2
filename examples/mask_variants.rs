//! How stage 2 reacts to the masks it is given: writes a BOP detections file whose masks are
//! variants of each ground-truth visible mask (or of a detector's matched mask), to evaluate
//! with `ipose eval --seg detections --detections FILE --coords net`.
//!
//! ```text
//! cargo run --release --example mask_variants -- DATASET MODE RADIUS OUT.json [DETECTIONS.json]
//! ```
//!
//! `MODE`: `gt` (the visible mask), `dilate` / `erode` (by `RADIUS` pixels, a disc), or, with
//! a detector's detections file (e.g. `eval --seg net`'s `detections.json`), the detection of
//! each instance's object that overlaps its visible mask best (mask IoU ≥ 0.5, as the
//! evaluation matches them) as it is (`det`), cut to the visible mask (`det_and_gt`: no pixel
//! off the object), joined with it (`det_or_gt`: no pixel of the object missing), or dilated
//! / eroded by `RADIUS` pixels (`det_dilate` / `det_erode`). Instances without such a detection, or whose variant has under 10 pixels, get no entry.

use std::path::Path;

use anyhow::{bail, Context, Result};
use ipose::base::mask::Mask;
use ipose::data::bop::BopDataset;
use ipose::data::detections::{write_detections, DetectionRecord, DetectionSet};

/// A variant with fewer pixels is left out.
const MIN_PIXELS: usize = 10;
/// A detection is an instance's when their masks overlap by this IoU (the evaluation's).
const MATCH_IOU: f64 = 0.5;

/// Dilation (`grow`) or erosion of `m` by a disc of radius `r` pixels.
fn morph(m: &Mask, r: i64, grow: bool) -> Mask {
    let (w, h) = (m.width as i64, m.height as i64);
    let mut out = m.clone();
    for y in 0..h {
        for x in 0..w {
            let mut v = !grow;
            'disc: for dy in -r..=r {
                for dx in -r..=r {
                    let (xx, yy) = (x + dx, y + dy);
                    if dx * dx + dy * dy > r * r || xx < 0 || yy < 0 || xx >= w || yy >= h {
                        continue;
                    }
                    if m.data[(yy * w + xx) as usize] == grow {
                        v = grow;
                        break 'disc;
                    }
                }
            }
            out.data[(y * w + x) as usize] = v;
        }
    }
    out
}

fn main() -> Result<()> {
    let a: Vec<String> = std::env::args().collect();
    if a.len() < 5 {
        bail!("usage: mask_variants DATASET MODE RADIUS OUT.json [DETECTIONS.json]");
    }
    let ds = BopDataset::open(Path::new(&a[1]), "test")?;
    let mode = a[2].as_str();
    let r: i64 = a[3]
        .parse()
        .with_context(|| format!("RADIUS '{}' is not a whole number", a[3]))?;
    let dets = match a.get(5) {
        Some(p) => Some(DetectionSet::load(Path::new(p))?),
        None => None,
    };
    let needs_dets = matches!(
        mode,
        "det" | "det_and_gt" | "det_or_gt" | "det_dilate" | "det_erode"
    );
    if !matches!(mode, "gt" | "dilate" | "erode") && !needs_dets {
        bail!(
            "MODE '{mode}': one of gt, dilate, erode, det, det_and_gt, det_or_gt, det_dilate, \
             det_erode"
        );
    }
    if needs_dets && dets.is_none() {
        bail!("MODE '{mode}' needs a detections file");
    }
    let mut recs = Vec::new();
    for s in &ds.scenes {
        for im in s.image_ids() {
            let gts = s.gt.get(&im).map(|v| v.as_slice()).unwrap_or(&[]);
            for (g, inst) in gts.iter().enumerate() {
                let vis = s.load_mask(im, g, true)?;
                if vis.count() < MIN_PIXELS {
                    continue;
                }
                let m = match (mode, &dets) {
                    ("gt", _) => vis.clone(),
                    ("dilate", _) => morph(&vis, r, true),
                    ("erode", _) => morph(&vis, r, false),
                    (_, Some(set)) => {
                        let found = set.image(s.scene_id, im, vis.width, vis.height)?;
                        let best = found
                            .iter()
                            .filter(|d| d.obj_id == inst.obj_id)
                            .map(|d| (d.mask.iou(&vis), d))
                            .max_by(|x, y| x.0.total_cmp(&y.0));
                        let Some((iou, d)) = best else { continue };
                        if iou < MATCH_IOU {
                            continue;
                        }
                        let mut m = d.mask.clone();
                        for (p, t) in m.data.iter_mut().zip(&vis.data) {
                            *p = match mode {
                                "det_and_gt" => *p && *t,
                                "det_or_gt" => *p || *t,
                                _ => *p,
                            };
                        }
                        match mode {
                            "det_dilate" => morph(&m, r, true),
                            "det_erode" => morph(&m, r, false),
                            _ => m,
                        }
                    }
                    _ => unreachable!("checked above"),
                };
                if m.count() >= MIN_PIXELS {
                    recs.push(DetectionRecord::new(
                        s.scene_id,
                        im,
                        inst.obj_id,
                        1.0,
                        &m,
                        0.0,
                    ));
                }
            }
        }
    }
    write_detections(Path::new(&a[4]), &recs)?;
    eprintln!("{}: {} masks", a[4], recs.len());
    Ok(())
}
