//! How the second look sees a detector's detections of a BOP dataset: for the detections on
//! the background (at most `MAX_ON_OBJECT` of the mask on an annotated object) and those that
//! match an instance (mask IoU ≥ 0.5), the quartiles of the classifier's background
//! probability and of the detector's score.
//!
//! cargo run --release --example background_scores -- CLS_DIR DATASET SPLIT DETECTIONS.json
//!
//! With `ROWS=1` in the environment it also prints one row per detection: `row` score,
//! share of its mask on an object, p(background), the likeliest object's probability, and
//! whether it matches an instance of its class (1) or not (0).

use std::path::PathBuf;

use anyhow::Result;
use ipose::base::mask::Mask;
use ipose::data::bop::BopDataset;
use ipose::data::detections::DetectionSet;
use ipose::nets::cls::mined::{on_object_share, MAX_ON_OBJECT};
use ipose::nets::cls::ClsPredictor;

fn quartiles(mut v: Vec<f32>) -> String {
    if v.is_empty() {
        return "-".into();
    }
    v.sort_by(f32::total_cmp);
    let q = |f: f64| v[((v.len() - 1) as f64 * f).round() as usize];
    format!(
        "{:.3} / {:.3} / {:.3} (n {})",
        q(0.25),
        q(0.5),
        q(0.75),
        v.len()
    )
}

fn main() -> Result<()> {
    let a: Vec<String> = std::env::args().collect();
    let pred = ClsPredictor::load(&PathBuf::from(&a[1]))?;
    let ds = BopDataset::open(&PathBuf::from(&a[2]), &a[3])?;
    let dets = DetectionSet::load(&PathBuf::from(&a[4]))?;
    let bg = pred.meta.obj_ids.len();
    let (mut off_p, mut off_s, mut on_p, mut on_s) = (vec![], vec![], vec![], vec![]);
    for s in &ds.scenes {
        for (&im, gts) in &s.gt {
            let frame = s.load_frame(im)?;
            let (w, h) = frame.rgb.dimensions();
            let objects: Vec<Mask> = (0..gts.len())
                .map(|g| s.load_mask(im, g, true))
                .collect::<Result<_, _>>()?;
            let found = dets.image(s.scene_id, im, w, h)?;
            let masks: Vec<Mask> = found.iter().map(|d| d.mask.clone()).collect();
            let probs = pred.probabilities(&frame.rgb, &masks)?;
            for (d, p) in found.iter().zip(probs) {
                let Some(p) = p else { continue };
                let best = p[..bg].iter().cloned().fold(0f32, f32::max);
                let share = on_object_share(&d.mask, &objects);
                if std::env::var("ROWS").is_ok() {
                    println!(
                        "row {:.4} {:.4} {:.4} {:.4} {}",
                        d.score,
                        share,
                        p[bg],
                        best,
                        gts.iter()
                            .zip(&objects)
                            .any(|(g, o)| g.obj_id == d.obj_id && o.iou(&d.mask) >= 0.5)
                            as u8
                    );
                }
                if share <= MAX_ON_OBJECT {
                    off_p.push(p[bg]);
                    off_s.push(d.score as f32);
                } else if gts
                    .iter()
                    .zip(&objects)
                    .any(|(g, o)| g.obj_id == d.obj_id && o.iou(&d.mask) >= 0.5)
                {
                    on_p.push(p[bg]);
                    on_s.push(d.score as f32);
                }
            }
        }
    }
    println!(
        "on the background: p(background) {}, detector score {}",
        quartiles(off_p),
        quartiles(off_s)
    );
    println!(
        "matching an instance: p(background) {}, detector score {}",
        quartiles(on_p),
        quartiles(on_s)
    );
    Ok(())
}
