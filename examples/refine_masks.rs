//! A detector's masks refined by the image's colours (`nets::seg::refine`, what
//! `infer_refine` / `--seg-refine` does to the segmentation network's masks), written as a
//! detections file to evaluate with `ipose eval --seg detections --detections OUT.json`, and
//! the matched masks measured against the ground truth (mean IoU, precision, recall, before and
//! after), for choosing the refinement's parameters on a split of one's own.
//!
//! ```text
//! cargo run --release --example refine_masks -- DATASET DETECTIONS.json OUT.json [BAND_FRACTION] [SMOOTH_RADIUS] [ITERATIONS] [BINS]
//! ```
//!
//! `DETECTIONS.json`: e.g. the `detections.json` of `ipose eval --seg net` (with
//! `--seg-refine false`). Unset parameters take `RefineParams::default()`.

use std::path::Path;

use anyhow::{bail, Result};
use ipose::base::mask::Mask;
use ipose::data::bop::BopDataset;
use ipose::data::detections::{write_detections, DetectionRecord, DetectionSet};
use ipose::nets::seg::refine::{refine_mask, RefineParams};

fn stats(m: &Mask, gt: &Mask) -> (f64, f64, f64) {
    let (mut i, mut a, mut b) = (0usize, 0usize, 0usize);
    for (x, y) in m.data.iter().zip(&gt.data) {
        i += (*x && *y) as usize;
        a += *x as usize;
        b += *y as usize;
    }
    let u = a + b - i;
    (
        i as f64 / u.max(1) as f64,
        i as f64 / a.max(1) as f64,
        i as f64 / b.max(1) as f64,
    )
}

fn main() -> Result<()> {
    let a: Vec<String> = std::env::args().collect();
    if a.len() < 4 {
        bail!("usage: refine_masks DATASET DETECTIONS.json OUT.json [BAND_FRACTION] [SMOOTH_RADIUS] [ITERATIONS] [BINS]");
    }
    let ds = BopDataset::open(Path::new(&a[1]), "test")?;
    let set = DetectionSet::load(Path::new(&a[2]))?;
    let mut p = RefineParams::default();
    if let Some(v) = a.get(4) {
        p.band_fraction = v.parse()?;
    }
    if let Some(v) = a.get(5) {
        p.smooth_radius = v.parse()?;
    }
    if let Some(v) = a.get(6) {
        p.iterations = v.parse()?;
    }
    if let Some(v) = a.get(7) {
        p.bins = v.parse()?;
    }
    let mut recs = Vec::new();
    let (mut before, mut after, mut n) = ([0.0; 3], [0.0; 3], 0usize);
    let mut t = 0.0;
    for s in &ds.scenes {
        for im in s.image_ids() {
            let frame = s.load_frame(im)?;
            let (w, h) = (frame.k.width, frame.k.height);
            let dets = set.image(s.scene_id, im, w, h)?;
            let gts = s.gt.get(&im).map(|v| v.as_slice()).unwrap_or(&[]);
            let vis: Vec<Mask> = (0..gts.len())
                .map(|g| s.load_mask(im, g, true))
                .collect::<Result<_, _>>()?;
            for d in &dets {
                let t0 = std::time::Instant::now();
                let r = refine_mask(&frame.rgb, &d.mask, &p);
                t += t0.elapsed().as_secs_f64();
                // The GT instance of its object it overlaps best.
                let best = gts
                    .iter()
                    .zip(&vis)
                    .filter(|(g, _)| g.obj_id == d.obj_id)
                    .map(|(_, v)| (d.mask.iou(v), v))
                    .max_by(|x, y| x.0.total_cmp(&y.0));
                if let Some((iou, v)) = best {
                    if iou >= 0.5 {
                        let (b, q) = (stats(&d.mask, v), stats(&r, v));
                        for k in 0..3 {
                            before[k] += [b.0, b.1, b.2][k];
                            after[k] += [q.0, q.1, q.2][k];
                        }
                        n += 1;
                    }
                }
                recs.push(DetectionRecord::new(
                    s.scene_id, im, d.obj_id, d.score, &r, 0.0,
                ));
            }
        }
    }
    write_detections(Path::new(&a[3]), &recs)?;
    let nf = n.max(1) as f64;
    println!(
        "{n} matched: IoU / precision / recall {:.3} / {:.3} / {:.3} -> {:.3} / {:.3} / {:.3}; {:.2} ms per mask",
        before[0] / nf,
        before[1] / nf,
        before[2] / nf,
        after[0] / nf,
        after[1] / nf,
        after[2] / nf,
        1e3 * t / recs.len().max(1) as f64
    );
    Ok(())
}
