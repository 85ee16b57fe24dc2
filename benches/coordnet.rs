//! Coordinate-network training and inference speed. Run with `cargo bench --bench coordnet`
//! (`-- quick` for fewer steps; `IPOSE_PROFILE=1` prints where the engine's time goes,
//! `IPOSE_PROFILE_GRAPH=1` the candle-graph path's). Widths 32-64-128-256-256, FC 256
//! (5.1M parameters, RGB). Three training paths: the engine (what `ipose train` runs), the
//! candle graph with our conv ops (what inference runs), and candle's own ops (the "before").

mod common;

use candle_core::{Device, Module, Tensor};
use common::{median, time_ms};
use ipose::nets::common::adam::{Adam, AdamParams};
use ipose::nets::coord::engine::{Batch, CoordEngine};
use ipose::nets::coord::net::{build, init_varmap, masked_huber, CoordNetConfig};
use rand::rngs::StdRng;
use rand::{Rng, SeedableRng};

fn rand_t(rng: &mut StdRng, shape: &[usize], lo: f32, hi: f32) -> Tensor {
    let n: usize = shape.iter().product();
    Tensor::from_vec(
        (0..n)
            .map(|_| rng.random_range(lo..hi))
            .collect::<Vec<f32>>(),
        shape,
        &Device::Cpu,
    )
    .unwrap()
}

fn train_speed(size: usize, batch: usize, fast: bool, reps: usize) -> f64 {
    let cfg = CoordNetConfig {
        input_size: size,
        ..Default::default()
    };
    let vm = init_varmap(&cfg, 3, 0).unwrap();
    let mut net = build(&cfg, 3, &vm).unwrap();
    net.fast = fast;
    let vars = ipose::nets::common::adam::named_vars(&vm);
    let mut adam = Adam::new(vars, AdamParams::default());
    let mut rng = StdRng::seed_from_u64(1);
    let x = rand_t(&mut rng, &[batch, 3, size, size], -1.0, 1.0);
    let t = rand_t(&mut rng, &[batch, 1, 3, size, size], 0.0, 1.0);
    let m = rand_t(&mut rng, &[batch, 1, size, size], 0.0, 1.0)
        .ge(0.5)
        .unwrap()
        .to_dtype(candle_core::DType::F32)
        .unwrap();
    ipose::nets::common::ops::PROFILE.lock().unwrap().clear();
    let times = time_ms(1, reps, || {
        let y = ipose::nets::common::ops::timed("forward", || net.forward(&x).unwrap());
        let l = ipose::nets::common::ops::timed("loss", || masked_huber(&y, &t, &m, 0.05).unwrap());
        let g = ipose::nets::common::ops::timed("backward", || l.backward().unwrap());
        adam.step(&g).unwrap();
    });
    if fast && std::env::var("IPOSE_PROFILE_GRAPH").is_ok() {
        print!(
            "{}",
            ipose::nets::common::ops::profile_report(reps as u64 + 1)
        );
    }
    batch as f64 * 1e3 / median(&times)
}

/// The training engine (explicit NHWC forward/backward, in-place Adam): images/s.
fn engine_speed(size: usize, batch: usize, reps: usize) -> f64 {
    let cfg = CoordNetConfig {
        input_size: size,
        ..Default::default()
    };
    let vm = init_varmap(&cfg, 3, 0).unwrap();
    let mut engine = CoordEngine::new(&cfg, 3, &vm, AdamParams::default()).unwrap();
    let mut rng = StdRng::seed_from_u64(1);
    let s2 = size * size;
    let x: Vec<f32> = (0..batch * 3 * s2)
        .map(|_| rng.random_range(-1.0..1.0))
        .collect();
    let t: Vec<f32> = (0..batch * 3 * s2)
        .map(|_| rng.random_range(0.0..1.0))
        .collect();
    let m: Vec<f32> = (0..batch * s2)
        .map(|_| (rng.random::<f32>() < 0.5) as u8 as f32)
        .collect();
    let b = Batch {
        input: &x,
        targets: &t,
        mask: &m,
        fg: &m,
        n: batch,
        k: 1,
    };
    ipose::nets::common::ops::PROFILE.lock().unwrap().clear();
    let times = time_ms(1, reps, || {
        engine.step(&b, 0.05).unwrap();
    });
    println!(
        "  engine memory at {size}×{size} batch {batch}: {:.0} MiB (weights, gradients, Adam moments, activations)",
        engine.memory_bytes() as f64 / (1 << 20) as f64
    );
    if std::env::var("IPOSE_PROFILE").is_ok() {
        print!(
            "{}",
            ipose::nets::common::ops::profile_report(reps as u64 + 1)
        );
    }
    batch as f64 * 1e3 / median(&times)
}

fn infer_speed(size: usize, batch: usize) -> f64 {
    let cfg = CoordNetConfig {
        input_size: size,
        ..Default::default()
    };
    let vm = init_varmap(&cfg, 3, 0).unwrap();
    let net = build(&cfg, 3, &vm).unwrap();
    let mut rng = StdRng::seed_from_u64(1);
    let x = rand_t(&mut rng, &[batch, 3, size, size], -1.0, 1.0);
    let times = time_ms(2, 10, || {
        let _ = net
            .forward(&x)
            .unwrap()
            .flatten_all()
            .unwrap()
            .to_vec1::<f32>()
            .unwrap();
    });
    batch as f64 * 1e3 / median(&times)
}

fn main() {
    if std::env::var("IPOSE_NO_MALLOPT").is_err() {
        ipose::util::tune_allocator();
    }
    let quick = std::env::args().any(|a| a == "quick");
    let reps = if quick { 4 } else { 12 };
    let cfg = CoordNetConfig::default();
    println!(
        "coordinate net: {} parameters, {} threads (rayon)",
        cfg.num_params(3),
        rayon::current_num_threads()
    );
    for (size, batch) in [(64usize, 16usize), (128, 8)] {
        let eng = engine_speed(size, batch, reps);
        println!("train fwd+bwd+Adam {size}×{size} batch {batch}: engine {eng:.1} images/s");
        if !quick {
            let graph = train_speed(size, batch, true, reps);
            println!(
                "train fwd+bwd+Adam {size}×{size} batch {batch}: candle graph + ipose conv ops {graph:.1} images/s"
            );
            let slow = train_speed(size, batch, false, 3);
            println!(
                "train fwd+bwd+Adam {size}×{size} batch {batch}: candle graph + candle ops {slow:.1} images/s (engine speed-up {:.1}×)",
                eng / slow
            );
        }
    }
    println!(
        "inference 64×64 batch 32: {:.1} crops/s",
        infer_speed(64, 32)
    );
}
