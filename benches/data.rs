//! Data benchmarks: synthetic images per second at 640×480. Run with `cargo bench --bench data`.

mod common;

use common::{median, time_ms};
use ipose::data::builtin::builtin_models;
use ipose::data::synth::{
    generate, place_objects, random_camera, render_image, Backgrounds, SynthConfig,
};
use ipose::geometry::camera::Intrinsics;
use rand::rngs::StdRng;
use rand::SeedableRng;

fn main() {
    let models = builtin_models();
    let cfg = SynthConfig::default();
    let k = Intrinsics::linemod();
    let bgs = Backgrounds::load(None).unwrap();
    let mut rng = StdRng::seed_from_u64(0);
    let placements = place_objects(&models, 4, &cfg, &mut rng);
    let t = time_ms(3, 30, || {
        let w2c = random_camera(&cfg, &mut rng);
        let _ = render_image(&models, &placements, &w2c, &k, &bgs, &cfg, &mut rng);
    });
    println!(
        "synth render (4 objects, masks, depth, GT), 1 thread: median {:.2} ms = {:.1} images/s",
        median(&t),
        1e3 / median(&t)
    );
    let shared = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("../shared/backgrounds");
    let photo = if shared.exists() {
        Some(Backgrounds::load(Some(&shared)).unwrap())
    } else {
        None
    };
    for (name, b) in [("procedural", Some(&bgs)), ("photos", photo.as_ref())] {
        let Some(b) = b else { continue };
        let root = std::env::temp_dir().join(format!("ipose-bench-synth-{}", std::process::id()));
        let cfg = SynthConfig {
            scenes: 2,
            images_per_scene: 20,
            ..Default::default()
        };
        let s = std::time::Instant::now();
        let n = generate(&root, "train", &models, b, &cfg, &|_, _| {}).unwrap();
        let secs = s.elapsed().as_secs_f64();
        println!(
            "ipose synth end to end ({name} backgrounds, PNG writing, all cores): {n} images in {secs:.2} s = {:.1} images/s",
            n as f64 / secs
        );
        let _ = std::fs::remove_dir_all(&root);
    }
}
