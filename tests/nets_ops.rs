//! The custom conv ops against candle's reference ops and finite differences, and the
//! coordinate network's fast path against its reference path.

use candle_core::{DType, Device, Module, Tensor, Var};
use ipose::nets::common::ops::{bias_act, conv2d, conv_transpose2d, group_norm};
use ipose::nets::coord::net::{
    build, init_varmap, masked_bce, masked_huber, symmetry_bce, CoordNetConfig,
};
use rand::rngs::StdRng;
use rand::{Rng, SeedableRng};

fn rand_t(rng: &mut StdRng, shape: &[usize]) -> Tensor {
    let n: usize = shape.iter().product();
    let v: Vec<f32> = (0..n).map(|_| rng.random_range(-1.0f32..1.0)).collect();
    Tensor::from_vec(v, shape, &Device::Cpu).unwrap()
}

fn max_rel(a: &Tensor, b: &Tensor) -> f32 {
    let a = a.flatten_all().unwrap().to_vec1::<f32>().unwrap();
    let b = b.flatten_all().unwrap().to_vec1::<f32>().unwrap();
    assert_eq!(a.len(), b.len());
    let scale = b.iter().fold(0f32, |m, v| m.max(v.abs())).max(1e-6);
    a.iter()
        .zip(&b)
        .map(|(x, y)| (x - y).abs())
        .fold(0.0, f32::max)
        / scale
}

/// Forward and both gradients of `fast` and `reference` on the same inputs agree.
fn compare(
    x_shape: &[usize],
    w_shape: &[usize],
    fast: impl Fn(&Tensor, &Tensor) -> Tensor,
    reference: impl Fn(&Tensor, &Tensor) -> Tensor,
) {
    let mut rng = StdRng::seed_from_u64(1);
    let x = Var::from_tensor(&rand_t(&mut rng, x_shape)).unwrap();
    let w = Var::from_tensor(&rand_t(&mut rng, w_shape)).unwrap();
    let yf = fast(x.as_tensor(), w.as_tensor());
    let yr = reference(x.as_tensor(), w.as_tensor());
    assert_eq!(yf.dims(), yr.dims());
    assert!(
        max_rel(&yf, &yr) < 1e-5,
        "forward differs: {}",
        max_rel(&yf, &yr)
    );
    let r = rand_t(&mut rng, yf.dims());
    let gf = (yf * &r).unwrap().sum_all().unwrap().backward().unwrap();
    let gr = (yr * &r).unwrap().sum_all().unwrap().backward().unwrap();
    for (name, v) in [("input", &x), ("weight", &w)] {
        let e = max_rel(
            gf.get(v.as_tensor()).unwrap(),
            gr.get(v.as_tensor()).unwrap(),
        );
        assert!(e < 1e-4, "{name} gradient differs from candle's: {e}");
    }
}

#[test]
fn conv2d_matches_candle() {
    for (x, w, s, p) in [
        ([2, 3, 16, 16], [8, 3, 3, 3], 2, 1),
        ([3, 5, 9, 7], [4, 5, 3, 3], 1, 1),
        ([1, 4, 8, 8], [3, 4, 1, 1], 1, 0),
        ([2, 2, 10, 10], [3, 2, 4, 4], 2, 1),
    ] {
        compare(
            &x,
            &w,
            |x, w| conv2d(x, w, s, p).unwrap(),
            |x, w| x.conv2d(w, p, s, 1, 1).unwrap(),
        );
    }
}

#[test]
fn conv_transpose2d_matches_candle() {
    for (x, w, s, p) in [
        ([2, 6, 4, 4], [6, 3, 4, 4], 2, 1),
        ([3, 4, 5, 3], [4, 5, 4, 4], 2, 1),
        ([1, 3, 6, 6], [3, 2, 3, 3], 1, 1),
    ] {
        compare(
            &x,
            &w,
            |x, w| conv_transpose2d(x, w, s, p).unwrap(),
            |x, w| x.conv_transpose2d(w, p, 0, s, 1).unwrap(),
        );
    }
}

#[test]
fn group_norm_matches_candle_ops() {
    // gamma and beta: the "weight" is [2, C] (scale row, shift row).
    for (shape, groups) in [([2, 8, 5, 4], 4), ([3, 6, 3, 3], 2), ([1, 4, 6, 2], 4)] {
        let c = shape[1];
        let reference = move |x: &Tensor, gb: &Tensor| {
            let (n, _, h, w) = x.dims4().unwrap();
            let xg = x.reshape((n, groups, (c / groups) * h * w)).unwrap();
            let mean = xg.mean_keepdim(2).unwrap();
            let xc = xg.broadcast_sub(&mean).unwrap();
            let var = xc.sqr().unwrap().mean_keepdim(2).unwrap();
            let xn = xc
                .broadcast_div(&(var + 1e-5).unwrap().sqrt().unwrap())
                .unwrap()
                .reshape((n, c, h, w))
                .unwrap();
            let gamma = gb.get(0).unwrap().reshape((1, c, 1, 1)).unwrap();
            let beta = gb.get(1).unwrap().reshape((1, c, 1, 1)).unwrap();
            xn.broadcast_mul(&gamma)
                .unwrap()
                .broadcast_add(&beta)
                .unwrap()
        };
        compare(
            &shape,
            &[2, c],
            |x, gb| group_norm(x, &gb.get(0).unwrap(), &gb.get(1).unwrap(), groups, 1e-5).unwrap(),
            reference,
        );
    }
}

#[test]
fn bias_act_matches_candle() {
    for relu in [true, false] {
        compare(
            &[3, 5, 4, 6],
            &[5],
            |x, b| bias_act(x, b, relu).unwrap(),
            |x, b| {
                let y = x.broadcast_add(&b.reshape((1, 5, 1, 1)).unwrap()).unwrap();
                if relu {
                    y.relu().unwrap()
                } else {
                    y
                }
            },
        );
    }
}

#[test]
fn conv_gradients_match_finite_differences() {
    let mut rng = StdRng::seed_from_u64(2);
    let x0 = rand_t(&mut rng, &[1, 2, 6, 6]);
    let w0 = rand_t(&mut rng, &[2, 3, 4, 4]);
    let r = rand_t(&mut rng, &[1, 3, 12, 12]);
    let f = |x: &Tensor, w: &Tensor| -> f64 {
        (conv_transpose2d(x, w, 2, 1).unwrap() * &r)
            .unwrap()
            .sum_all()
            .unwrap()
            .to_scalar::<f32>()
            .unwrap() as f64
    };
    let w = Var::from_tensor(&w0).unwrap();
    let g = (conv_transpose2d(&x0, w.as_tensor(), 2, 1).unwrap() * &r)
        .unwrap()
        .sum_all()
        .unwrap()
        .backward()
        .unwrap();
    let gw = g
        .get(w.as_tensor())
        .unwrap()
        .flatten_all()
        .unwrap()
        .to_vec1::<f32>()
        .unwrap();
    let wv = w0.flatten_all().unwrap().to_vec1::<f32>().unwrap();
    let eps = 1e-2f32;
    for idx in [0usize, 7, 19, 40, 77, 95] {
        let mut plus = wv.clone();
        plus[idx] += eps;
        let mut minus = wv.clone();
        minus[idx] -= eps;
        let fp = f(
            &x0,
            &Tensor::from_vec(plus, (2, 3, 4, 4), &Device::Cpu).unwrap(),
        );
        let fm = f(
            &x0,
            &Tensor::from_vec(minus, (2, 3, 4, 4), &Device::Cpu).unwrap(),
        );
        let fd = (fp - fm) / (2.0 * eps as f64);
        assert!(
            (fd - gw[idx] as f64).abs() < 1e-2 * (1.0 + fd.abs()),
            "weight {idx}: fd {fd} vs {}",
            gw[idx]
        );
    }
}

#[test]
fn network_fast_path_matches_reference_path() {
    let cfg = CoordNetConfig {
        input_size: 32,
        channels: vec![4, 6, 8, 8, 8],
        fc: 16,
        ..Default::default()
    };
    let vm = init_varmap(&cfg, 4, 3).unwrap();
    let mut net = build(&cfg, 4, &vm).unwrap();
    let mut rng = StdRng::seed_from_u64(4);
    let x = rand_t(&mut rng, &[2, 4, 32, 32]);
    let tg = rand_t(&mut rng, &[2, 2, 3, 32, 32]).abs().unwrap();
    let mask = rand_t(&mut rng, &[2, 1, 32, 32])
        .ge(0.0)
        .unwrap()
        .to_dtype(DType::F32)
        .unwrap();
    let run = |net: &ipose::nets::coord::net::CoordNet| {
        let y = net.forward(&x).unwrap();
        let l = masked_huber(&y, &tg, &mask, 0.05).unwrap();
        (y, l.backward().unwrap())
    };
    let (yf, gf) = run(&net);
    net.fast = false;
    let (yr, gr) = run(&net);
    assert!(max_rel(&yf, &yr) < 1e-4, "{}", max_rel(&yf, &yr));
    for (name, v) in vm.data().lock().unwrap().iter() {
        let e = max_rel(
            gf.get(v.as_tensor()).unwrap(),
            gr.get(v.as_tensor()).unwrap(),
        );
        assert!(e < 1e-3, "{name}: gradient differs by {e}");
    }
}

#[test]
fn masked_huber_gradient_matches_finite_differences() {
    let mut rng = StdRng::seed_from_u64(5);
    let p0 = rand_t(&mut rng, &[2, 3, 4, 4]);
    let tg = rand_t(&mut rng, &[2, 2, 3, 4, 4]);
    let mask = rand_t(&mut rng, &[2, 1, 4, 4])
        .ge(-0.3)
        .unwrap()
        .to_dtype(DType::F32)
        .unwrap();
    let p = Var::from_tensor(&p0).unwrap();
    let g = masked_huber(p.as_tensor(), &tg, &mask, 0.3)
        .unwrap()
        .backward()
        .unwrap();
    let gv = g
        .get(p.as_tensor())
        .unwrap()
        .flatten_all()
        .unwrap()
        .to_vec1::<f32>()
        .unwrap();
    let pv = p0.flatten_all().unwrap().to_vec1::<f32>().unwrap();
    let f = |v: Vec<f32>| {
        masked_huber(
            &Tensor::from_vec(v, (2, 3, 4, 4), &Device::Cpu).unwrap(),
            &tg,
            &mask,
            0.3,
        )
        .unwrap()
        .to_scalar::<f32>()
        .unwrap() as f64
    };
    let eps = 1e-3;
    for idx in (0..pv.len()).step_by(7) {
        let mut a = pv.clone();
        a[idx] += eps;
        let mut b = pv.clone();
        b[idx] -= eps;
        let fd = (f(a) - f(b)) / (2.0 * eps as f64);
        assert!(
            (fd - gv[idx] as f64).abs() < 2e-3,
            "element {idx}: fd {fd} vs {}",
            gv[idx]
        );
    }
}

/// The training engine (NHWC, explicit backward, in-place Adam) against candle's autograd on
/// the reference network: same loss, same gradients of every parameter, and the same weights
/// after Adam steps as candle-graph Adam on the reference gradients.
#[test]
fn training_engine_matches_candle_autograd() {
    use ipose::nets::common::adam::{Adam, AdamParams};
    use ipose::nets::coord::engine::{Batch, CoordEngine};
    // The third network has the visible-mask head: its loss adds the weighted binary
    // cross-entropy of the fourth channel on the pixels whose target is not negative. The
    // fourth has that head and the symmetry head too (two symmetric targets): its loss adds the
    // weighted binary cross-entropy of the fifth channel against the variant the minimum chose.
    const VISIBLE_WEIGHT: f64 = 0.3;
    const SYMMETRY_WEIGHT: f64 = 0.2;
    let small = |visible_mask, symmetry_head| CoordNetConfig {
        input_size: 32,
        channels: vec![4, 6, 8, 8, 8],
        fc: 16,
        visible_mask,
        symmetry_head,
        mask_plane: false,
    };
    for (cfg, in_ch, n, k) in [
        (small(false, false), 4, 2, 2),
        (
            CoordNetConfig {
                input_size: 64,
                channels: vec![8, 16, 16, 32, 24],
                fc: 32,
                visible_mask: false,
                symmetry_head: false,
                mask_plane: false,
            },
            3,
            3,
            1,
        ),
        (small(true, false), 3, 2, 2),
        (small(true, true), 4, 2, 2),
    ] {
        let s = cfg.input_size;
        let vm = init_varmap(&cfg, in_ch, 7).unwrap();
        let mut net = build(&cfg, in_ch, &vm).unwrap();
        net.fast = false;
        let params = AdamParams::default();
        let mut engine = CoordEngine::new(&cfg, in_ch, &vm, params).unwrap();
        engine.visible_weight = VISIBLE_WEIGHT;
        engine.symmetry_weight = SYMMETRY_WEIGHT;
        let vars: Vec<(String, Var)> = ipose::nets::common::adam::named_vars(&vm);
        let mut adam = Adam::new(vars.clone(), params);
        let mut rng = StdRng::seed_from_u64(8);
        for step in 0..3 {
            let x = rand_t(&mut rng, &[n, in_ch, s, s]);
            let tg = rand_t(&mut rng, &[n, k, 3, s, s]).abs().unwrap();
            let mask = rand_t(&mut rng, &[n, 1, s, s])
                .ge(-0.2)
                .unwrap()
                .to_dtype(DType::F32)
                .unwrap();
            // Visible-mask targets −1 (ignored), 0 or 1, about a third each.
            let fg = rand_t(&mut rng, &[n, 1, s, s])
                .affine(1.5, 0.0)
                .unwrap()
                .round()
                .unwrap()
                .clamp(-1.0, 1.0)
                .unwrap();
            let y = net.forward(&x).unwrap();
            assert_eq!(y.dim(1).unwrap(), cfg.out_channels());
            let mut l = masked_huber(&y, &tg, &mask, 0.05).unwrap();
            if cfg.visible_mask {
                l = (l + (masked_bce(&y, &fg).unwrap() * VISIBLE_WEIGHT).unwrap()).unwrap();
            }
            if let Some(ch) = cfg.symmetry_channel() {
                let sb = symmetry_bce(&y, &tg, &mask, 0.05, ch).unwrap();
                l = (l + (sb * SYMMETRY_WEIGHT).unwrap()).unwrap();
            }
            let lr = l.to_scalar::<f32>().unwrap() as f64;
            let gr = l.backward().unwrap();
            let flat = |t: &Tensor| t.flatten_all().unwrap().to_vec1::<f32>().unwrap();
            let (xv, tv, mv, fv) = (flat(&x), flat(&tg), flat(&mask), flat(&fg));
            let batch = Batch {
                input: &xv,
                targets: &tv,
                mask: &mv,
                fg: &fv,
                n,
                k,
            };
            let le = engine.loss_and_grad(&batch, 0.05).unwrap();
            assert!(
                (le - lr).abs() < 1e-5 * lr.abs().max(1e-3),
                "step {step}: loss {le} vs candle {lr}"
            );
            let ge = engine.gradients();
            for (name, v) in &vars {
                let r = gr.get(v.as_tensor()).unwrap();
                let e = Tensor::from_vec(ge[name].clone(), r.dims(), &Device::Cpu).unwrap();
                let err = max_rel(&e, r);
                assert!(err < 1e-4, "step {step}, {name}: gradient differs by {err}");
            }
            engine.adam_step();
            adam.step(&gr).unwrap();
            // Compare the updated weights: the engine's, exported into a fresh VarMap.
            let vm2 = init_varmap(&cfg, in_ch, 99).unwrap();
            engine.export(&vm2).unwrap();
            let d2 = vm2.data().lock().unwrap();
            for (name, v) in &vars {
                let err = max_rel(d2[name].as_tensor(), v.as_tensor());
                assert!(err < 1e-4, "step {step}, {name}: weights differ by {err}");
            }
        }
    }
}
