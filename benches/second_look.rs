//! The second look's speed (`ipose::nets::cls`): its crop stream's samples/s on one thread,
//! training steps/s (batch 32, 64×64, fed by prepared crops) and the relabelling of ten
//! detections of a 640×480 image (crops, the network, masks and NMS). LM-O models, photo
//! backgrounds when `../shared/backgrounds` exists. Run with `cargo bench --bench second_look`.

mod common;

use common::{median, time_ms};
use ipose::base::camera::Intrinsics;
use ipose::data::synth::Backgrounds;
use ipose::nets::cls::train::{run, ClsSource, ClsTrainer};
use ipose::nets::cls::{relabel, ClsConfig, ClsPredictor};
use ipose::nets::common::budget::Budget;

fn main() {
    ipose::util::tune_allocator();
    let models = ipose::data::lmo::models().expect("the bundled LM-O models");
    let bg = || {
        ipose::util::shared_or_skip("backgrounds")
            .map(|p| Backgrounds::load(Some(&p)).unwrap())
            .unwrap_or_else(|| Backgrounds::load(None).unwrap())
    };
    let cfg = ClsConfig::default();
    let src = ClsSource::new(&cfg, &models, Intrinsics::linemod(), bg(), 0).unwrap();
    let n = 400;
    let t0 = std::time::Instant::now();
    for i in 0..n {
        src.sample(i).unwrap();
    }
    println!(
        "second-look stream, 64×64 crops of the 8 LM-O objects and background (one thread): {:.0} samples/s",
        n as f64 / t0.elapsed().as_secs_f64()
    );
    let dir = std::env::temp_dir().join(format!("ipose-bench-cls-{}", std::process::id()));
    let mut tr = ClsTrainer::new(&cfg, &models, Intrinsics::linemod(), bg(), 0).unwrap();
    run(&mut tr, Budget::Steps(10), &dir, &mut |_| {}).unwrap();
    let steps = 100;
    let t0 = std::time::Instant::now();
    for _ in 0..steps {
        tr.step(1000).unwrap();
    }
    let s = t0.elapsed().as_secs_f64();
    println!(
        "second-look training, batch 32 of 64×64 (fwd + bwd + Adam, the stream on a worker): {:.1} steps/s, {:.0} images/s",
        steps as f64 / s,
        (steps * cfg.train.batch_size) as f64 / s
    );
    let pred = ClsPredictor::load(&dir).unwrap();
    let ids = pred.meta.obj_ids.clone();
    let photo = image::RgbImage::from_fn(640, 480, |x, y| {
        image::Rgb([(x % 256) as u8, (y % 256) as u8, ((x + y) % 256) as u8])
    });
    // Ten 60-px discs on a row of two, each detected as one of the objects.
    let dets: Vec<(u32, ipose::base::detection::Instance)> = (0..10)
        .map(|i| {
            let (cx, cy) = (
                60.0 + (i % 5) as f64 * 120.0,
                120.0 + (i / 5) as f64 * 200.0,
            );
            let mask: Vec<bool> = (0..640 * 480)
                .map(|p| {
                    let (x, y) = ((p % 640) as f64, (p / 640) as f64);
                    (x - cx).powi(2) + (y - cy).powi(2) <= 900.0
                })
                .collect();
            let bbox = ipose::base::detection::mask_box(&mask, 640).unwrap();
            let c = i % ids.len();
            (
                ids[c],
                ipose::base::detection::Instance::from_mask(c, 0.9, bbox, mask),
            )
        })
        .collect();
    let masks: Vec<ipose::base::mask::Mask> = dets
        .iter()
        .map(|(_, d)| ipose::base::mask::Mask {
            width: 640,
            height: 480,
            data: d.mask.clone(),
        })
        .collect();
    let t = time_ms(2, 20, || {
        let _ = pred.probabilities(&photo, &masks).unwrap();
    });
    println!(
        "second-look crops and network of 10 detections (60 px) in a 640×480 image: median {:.2} ms",
        median(&t)
    );
    let t = time_ms(2, 20, || {
        let _ = relabel(&pred, &photo, dets.clone(), &ids).unwrap();
    });
    println!(
        "second-look relabelling of 10 detections (60 px) in a 640×480 image (with their copy): median {:.2} ms",
        median(&t)
    );
    let _ = std::fs::remove_dir_all(&dir);
}
