//! Can the image's colours tell a symmetric object's two poses apart? For every ground-truth
//! instance of an object with exactly one symmetry besides the identity, renders the model's
//! vertex colours at the ground-truth pose and at the pose turned by the symmetry (the same
//! silhouette), and scores each against the image on the visible mask with the colour
//! agreement stage 3 uses (`ipose::pipeline::colour_agreement`). Prints, per object, the share
//! of instances whose true pose scores higher, and the median margin.
//!
//! ```text
//! cargo run --release --example symmetric_colours -- DATASET [SPLIT]
//! ```

use std::collections::BTreeMap;
use std::path::Path;

use anyhow::{Context, Result};

use ipose::data::bop::BopDataset;
use ipose::nets::coord::data::loss_symmetries;
use ipose::pipeline::colour_agreement;
use ipose::render::Renderer;

fn main() -> Result<()> {
    let a: Vec<String> = std::env::args().collect();
    let root = a
        .get(1)
        .context("usage: symmetric_colours DATASET [SPLIT]")?;
    let split = a.get(2).map(String::as_str).unwrap_or("test");
    let ds = BopDataset::open(Path::new(root), split)?;
    let models = ds.models()?;
    let mut r = Renderer::new();
    // Per object: (true pose wins, instances, margins).
    let mut stats: BTreeMap<String, (usize, usize, Vec<f64>)> = BTreeMap::new();
    for s in &ds.scenes {
        for im in s.image_ids() {
            let frame = s.load_frame(im)?;
            let gts = s.gt.get(&im).map(|v| v.as_slice()).unwrap_or(&[]);
            for (gi, g) in gts.iter().enumerate() {
                let Some(m) = models.iter().find(|m| m.id == g.obj_id) else {
                    continue;
                };
                let syms = loss_symmetries(m)?;
                if syms.len() != 2 {
                    continue;
                }
                let pixels = s.load_mask(im, gi, true)?.pixels();
                let pose = g.pose();
                let truth = colour_agreement(&mut r, m, &pose, &frame, &pixels);
                let turned = colour_agreement(&mut r, m, &(pose * syms[1]), &frame, &pixels);
                let (Some(t), Some(u)) = (truth, turned) else {
                    continue;
                };
                let e = stats.entry(m.name.clone()).or_default();
                e.0 += (t > u) as usize;
                e.1 += 1;
                e.2.push(t - u);
            }
        }
    }
    for (name, (wins, n, mut margins)) in stats {
        margins.sort_by(f64::total_cmp);
        println!(
            "{name}: the true pose agrees better on {wins} of {n} ({:.1}%), median margin {:.3}",
            100.0 * wins as f64 / n.max(1) as f64,
            margins.get(margins.len() / 2).copied().unwrap_or(f64::NAN)
        );
    }
    Ok(())
}
