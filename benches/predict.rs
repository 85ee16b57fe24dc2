//! `ipose predict` end to end per 640×480 image with the 8 LM-O objects, RGB and RGB-D, and
//! where the time goes: stage 1 (the segmentation network of the default config, with
//! test-time flipping), stage 2 (8 crops through the default coordinate network), stage 3
//! (PnP + RANSAC, or Kabsch + ICP + refinement) and the verification. The networks are the
//! default layouts after one training step (the cost of a forward pass does not depend on the
//! weights); stage 3 runs on the true coordinates with 30% of them replaced by outliers, as a
//! trained network gives them (its RANSAC time depends on the inlier share, not on who made
//! the coordinates). Run with `cargo bench --bench predict`.

mod common;

use std::path::PathBuf;

use common::{median, time_ms};
use ipose::base::mask::Mask;
use ipose::base::modality::Modality;
use ipose::data::bop::BopDataset;
use ipose::data::detections::{write_detections, DetectionRecord, DetectionSet};
use ipose::data::synth::{generate, Backgrounds, SynthConfig};
use ipose::pipeline::estimator::{Estimator, EstimatorOptions, Stage1};
use ipose::pipeline::Stages;
use ipose::render::Renderer;
use nalgebra::Point3;

fn main() {
    ipose::util::tune_allocator();
    let root = PathBuf::from("target/bench-predict");
    let ck = root.join("ck");
    let complete = ipose::nets::common::model_set::ModelSet::load(&ck)
        .ok()
        .flatten()
        .is_some_and(|s| s.networks.len() == 18 && s.networks.iter().all(|e| e.complete));
    if !complete {
        eprintln!(
            "building the default networks (one step each) in {}",
            ck.display()
        );
        let args = ipose::commands::train::TrainArgs {
            objects: vec!["all".into()],
            models: Some(PathBuf::from("lmo")),
            modalities: vec![Modality::Rgb, Modality::Rgbd],
            steps: Some(1),
            seg: true,
            checkpoints: ck.clone(),
            quiet: true,
            ..Default::default()
        };
        ipose::commands::train_set::run(&args).unwrap();
    }
    // A scene where all 8 objects show at least 100 pixels (the first such seed of 3–60, else
    // the seed that shows most).
    let data = root.join("scene");
    if !data.join("test").exists() {
        let models = ipose::data::models::load_models(Some("lmo".as_ref())).unwrap();
        let mut best = (0, 3);
        for seed in (3..60).chain(std::iter::once(u64::MAX)) {
            let seed = if seed == u64::MAX { best.1 } else { seed };
            let _ = std::fs::remove_dir_all(&data);
            let cfg = SynthConfig {
                scenes: 1,
                images_per_scene: 1,
                objects_per_scene: [8, 8],
                seed,
                ..Default::default()
            };
            generate(
                &data,
                "test",
                &models,
                &Backgrounds::load(None).unwrap(),
                &cfg,
                &|_, _| {},
            )
            .unwrap();
            let ds = BopDataset::open(&data, "test").unwrap();
            let s = &ds.scenes[0];
            let im = s.image_ids()[0];
            let shown = (0..s.gt[&im].len())
                .filter(|&gi| s.load_mask(im, gi, true).unwrap().count() >= 100)
                .count();
            if shown == 8 || seed == best.1 && shown == best.0 {
                break;
            }
            best = best.max((shown, seed));
        }
    }
    let ds = BopDataset::open(&data, "test").unwrap();
    let models = ds.models().unwrap();
    let scene = &ds.scenes[0];
    let im = scene.image_ids()[0];
    let frame = scene.load_frame(im).unwrap();
    // The 8 visible masks as stage 1's detections, for the per-object stages.
    let mut recs = Vec::new();
    let mut masks: Vec<(u32, Mask)> = Vec::new();
    for (gi, g) in scene.gt[&im].iter().enumerate() {
        let m = scene.load_mask(im, gi, true).unwrap();
        if m.count() >= 100 {
            recs.push(DetectionRecord::new(
                scene.scene_id,
                im,
                g.obj_id,
                0.9,
                &m,
                0.0,
            ));
            masks.push((g.obj_id, m));
        }
    }
    let det_path = root.join("detections.json");
    write_detections(&det_path, &recs).unwrap();
    let truth: Vec<(u32, ipose::base::pose::Pose)> =
        scene.gt[&im].iter().map(|g| (g.obj_id, g.pose())).collect();
    println!(
        "predict, one 640×480 LM-O image, {} objects visible (default networks, 2 cores)",
        masks.len()
    );
    for modality in [Modality::Rgb, Modality::Rgbd] {
        let depth = match modality {
            Modality::Rgbd => frame.depth.as_deref(),
            Modality::Rgb => None,
        };
        // Stage 1.
        let mut est = Estimator::load(&models, &ck, modality, EstimatorOptions::default()).unwrap();
        let seg = time_ms(1, 5, || {
            let p = est.pipeline().segnet(modality).unwrap();
            let d = if p.takes_depth() { depth } else { None };
            p.predict(&frame.rgb, d).unwrap();
        });
        // Stage 2: the 8 crops through their networks.
        let coords = time_ms(1, 5, || {
            for (id, m) in &masks {
                let model = models.iter().find(|x| x.id == *id).unwrap();
                est.pipeline()
                    .net_coords(model, modality, &frame, m, true)
                    .unwrap();
            }
        });
        // Stage 3 and the verification, on true coordinates with 30% outliers.
        let mut est = Estimator::with_stage1(
            &models,
            &ck,
            modality,
            EstimatorOptions {
                min_score: 0.0,
                stages: Stages::Refine,
                ..Default::default()
            },
            Stage1::Detections(DetectionSet::load(&det_path).unwrap()),
        )
        .unwrap();
        let renderer = std::cell::RefCell::new(Renderer::new());
        let t2 = truth.clone();
        est.pipeline().coordinate_override = Some(Box::new(
            move |m: &ipose::base::object::ObjectModel,
                  f: &ipose::data::bop::Frame,
                  px: &[(u32, u32)]| {
                let gt = t2.iter().find(|(i, _)| *i == m.id).unwrap().1;
                let mut r = renderer.borrow_mut();
                let item = r.render_model(m, &gt, &f.k);
                px.iter()
                    .enumerate()
                    .map(|(i, &(x, y))| {
                        if i % 10 < 3 {
                            let v = m.mesh.vertices[(i * 7919) % m.mesh.vertices.len()];
                            Some(Point3::from(v.coords))
                        } else {
                            r.xyz(&item, x, y)
                        }
                    })
                    .collect::<Vec<_>>()
            },
        ));
        let mut stage3 = Vec::new();
        let mut verify = Vec::new();
        let mut wall = Vec::new();
        let mut posed = 0;
        let _ = est
            .estimate_seeded(&frame.rgb, depth, &frame.k, (0, im), 1)
            .unwrap();
        for rep in 0..5 {
            let p = est
                .estimate_seeded(&frame.rgb, depth, &frame.k, (0, im), rep)
                .unwrap();
            posed = p.objects.len();
            stage3.push(p.objects.iter().map(|o| o.times.pose * 1e3).sum::<f64>());
            verify.push(p.objects.iter().map(|o| o.times.verify * 1e3).sum::<f64>());
            // Stages 3 and verification run in parallel over the objects: their wall time is
            // the image's time less stage 1 and the (sequential) coordinates.
            let coords: f64 = p.objects.iter().map(|o| o.times.coordinates).sum();
            wall.push((p.seconds - p.segmentation_seconds - coords) * 1e3);
        }
        let (s, c, p, v, pw) = (
            median(&seg),
            median(&coords),
            median(&stage3),
            median(&verify),
            median(&wall),
        );
        let goal = match modality {
            Modality::Rgb => "≤ 150 ms",
            Modality::Rgbd => "≤ 250 ms",
        };
        println!(
            "{:<5} total {:>7.1} ms = segmentation {:>6.1} + coordinates ({} crops) {:>6.1} + pose and verification {:>6.1} (on 2 cores; one core: pose {:.1} + verification {:.1})   ({posed} posed; goal {goal})",
            modality.name(),
            s + c + pw,
            s,
            masks.len(),
            c,
            pw,
            p,
            v
        );
    }
    // The verified stage 1 (RGB): every detection posed as its 3 candidate classes by the
    // networks themselves (stage 2 on each crop, PnP, verification).
    let mut pipe = ipose::pipeline::Pipeline::new(&models, &ck);
    let class_ids: Vec<u32> = pipe.segnet(Modality::Rgb).unwrap().meta.obj_ids.clone();
    let dets: Vec<(u32, ipose::nets::seg::decode::Instance)> = masks
        .iter()
        .map(|(id, m)| {
            let [x, y, w, h] = m.bbox();
            let c = class_ids.iter().position(|c| c == id).unwrap();
            let mut d = ipose::nets::seg::decode::Instance::from_mask(
                c,
                0.9,
                [x as f32, y as f32, (x + w) as f32, (y + h) as f32],
                m.data.clone(),
            );
            // The next guesses: the two following classes.
            d.class_scores = (0..class_ids.len())
                .map(|k| match (k + class_ids.len() - c) % class_ids.len() {
                    0 => 0.9,
                    1 => 0.3,
                    2 => 0.2,
                    _ => 0.01,
                })
                .collect();
            (*id, d)
        })
        .collect();
    let cv = ipose::pipeline::verified::ClassVerification::default();
    let mut candidates = 0;
    let verified = time_ms(1, 5, || {
        let (_, c) = pipe
            .verify_detections(&frame, dets.clone(), &class_ids, Modality::Rgb, &cv, 3)
            .unwrap();
        candidates = c.candidates;
    });
    let v = median(&verified);
    println!(
        "rgb   verified stage 1: {v:>6.1} ms for {} detections ({candidates} candidate poses, {:.1} ms each; on top of the detector)",
        dets.len(),
        v / candidates.max(1) as f64
    );
}
