//! Segmentation network speed: inference ms per 640×480 image (network at 256×192, masks pasted
//! at full size), training images/s, and the image stream's images/s on one thread (LM-O
//! models, photo backgrounds when `../shared/backgrounds` exists). Run with
//! `cargo bench --bench segnet`.

mod common;

use candle_core::{Device, Tensor};
use common::{median, time_ms};
use ipose::nets::common::adam::{Adam, AdamParams};
use ipose::nets::seg::decode::{detect, detect_flipped, DetectParams};
use ipose::nets::seg::loss::{losses, SegTarget};
use ipose::nets::seg::net::{build, init_varmap, mirror_w, SegNetConfig};
use rand::rngs::StdRng;
use rand::{Rng, SeedableRng};

fn main() {
    ipose::util::tune_allocator();
    for (roi_classifier, mask_fine) in [(false, false), (true, false), (false, true)] {
        network(&SegNetConfig {
            roi_classifier,
            mask_fine,
            ..Default::default()
        });
    }
    // Decoding a 640×480 camera image before the network (`infer_gamma = 2.2`).
    let photo = image::RgbImage::from_fn(640, 480, |x, y| {
        image::Rgb([(x % 256) as u8, (y % 256) as u8, ((x + y) % 256) as u8])
    });
    let t = time_ms(2, 20, || {
        let _ = ipose::nets::seg::predict::decode_image(&photo, 2.2);
    });
    println!(
        "segnet input decoding (v^2.2) of a 640×480 image: median {:.2} ms",
        median(&t)
    );
    // The colour part of the network input at scale 1.5 (384×288) of that image, without and
    // with the decoded planes (`[net] rgb_decoded`: a `powf` per value).
    for decoded in [false, true] {
        let net = SegNetConfig {
            rgb_decoded: decoded,
            ..Default::default()
        };
        let t = time_ms(2, 20, || {
            let _ = ipose::nets::seg::config::colour_input(&net, &photo, 384, 288);
        });
        println!(
            "segnet colour input at 384×288 of a 640×480 image{}: median {:.2} ms",
            if decoded {
                " with the decoded planes"
            } else {
                ""
            },
            median(&t)
        );
    }
    // Refining one detection's mask by the image's colours (`infer_refine`): a 60-px disc and
    // a 120-px one, 4 px too large, on a textured 640×480 image (the default parameters, two
    // passes).
    for r in [30.0f64, 60.0] {
        let mut mask = ipose::base::mask::Mask::new(640, 480);
        for y in 0..480u32 {
            for x in 0..640u32 {
                let (dx, dy) = (x as f64 - 320.0, y as f64 - 240.0);
                mask.data[(y * 640 + x) as usize] = dx * dx + dy * dy <= (r + 4.0) * (r + 4.0);
            }
        }
        let p = ipose::nets::seg::refine::RefineParams::default();
        let t = time_ms(2, 50, || {
            let _ = ipose::nets::seg::refine::refine_mask(&photo, &mask, &p);
        });
        println!(
            "segnet mask refinement of a {}-px detection in a 640×480 image: median {:.2} ms",
            2.0 * r,
            median(&t)
        );
        // Its agreement with the image (`infer_refine_score`): the IoU of the two masks.
        let refined = ipose::nets::seg::refine::refine_mask(&photo, &mask, &p);
        let t = time_ms(2, 50, || {
            let _ = ipose::nets::seg::refine::mask_agreement(&mask.data, &refined.data);
        });
        println!(
            "segnet mask agreement (IoU before/after refinement) of a {}-px detection: median {:.3} ms",
            2.0 * r,
            median(&t)
        );
    }
    // The soft suppression across classes (`infer_cross_class`) of 20 detections (the
    // default cap) in a 640×480 image: 60-px squares on a 5 × 4 grid, each pair of neighbours
    // overlapping by half and of alternating classes, so every pair's IoU is counted.
    let found: Vec<ipose::base::detection::Instance> = (0..20)
        .map(|i| {
            let (x0, y0) = (40 + (i % 5) * 30, 40 + (i / 5) * 30);
            let mut mask = vec![false; 640 * 480];
            for y in y0..y0 + 60 {
                for x in x0..x0 + 60 {
                    mask[y * 640 + x] = true;
                }
            }
            let bbox = [x0 as f32, y0 as f32, (x0 + 60) as f32, (y0 + 60) as f32];
            ipose::base::detection::Instance::from_mask(i % 2, 1.0 - i as f32 * 0.01, bbox, mask)
        })
        .collect();
    let t = time_ms(2, 50, || {
        let mut f = found.clone();
        ipose::nets::seg::predict::suppress_across_classes(
            &mut f,
            640,
            ipose::nets::seg::predict::CROSS_CLASS_IOU,
        );
    });
    println!(
        "segnet suppression across classes of 20 overlapping detections in a 640×480 image (with their copy): median {:.2} ms",
        median(&t)
    );
    recipe_inference(&photo);
    stream(&SegNetConfig::default(), Default::default(), "the defaults");
    // The RGB recipe's cluttered stream (configs/recipes/segnet_rgb_30min.toml).
    stream(
        &SegNetConfig::default(),
        ipose::nets::seg::stream::SegStreamConfig {
            distractors: [2, 8],
            distractor_photo_prob: 0.7,
            ..Default::default()
        },
        "2–8 distractors, 70% photo-textured",
    );
    // The same with cast shadows in every image (`shadow_prob = 1`: a shadow map per light).
    stream(
        &SegNetConfig::default(),
        ipose::nets::seg::stream::SegStreamConfig {
            distractors: [2, 8],
            distractor_photo_prob: 0.7,
            shadow_prob: 1.0,
            ..Default::default()
        },
        "2–8 distractors, 70% photo-textured, shadows in every image",
    );
    // The same with a display tone drawn for every image (`shade_gamma`: one power per image,
    // applied to every rendered pixel).
    stream(
        &SegNetConfig::default(),
        ipose::nets::seg::stream::SegStreamConfig {
            distractors: [2, 8],
            distractor_photo_prob: 0.7,
            shade_gamma: [0.4545, 1.0],
            ..Default::default()
        },
        "2–8 distractors, 70% photo-textured, display tone 1/2.2–1",
    );
    // The same with the photos decoded in every image (`photo_gamma`: one power per image, a
    // table per photo value for the background, a power per texel of the patches).
    stream(
        &SegNetConfig::default(),
        ipose::nets::seg::stream::SegStreamConfig {
            distractors: [2, 8],
            distractor_photo_prob: 0.7,
            photo_gamma: [1.0, 2.2],
            ..Default::default()
        },
        "2–8 distractors, 70% photo-textured, photos decoded by 1–2.2",
    );
    // The rendered scene display-encoded and the decoded planes in each input (`[net]
    // rgb_decoded`, with `shade_gamma = [0.4545, 0.4545]`).
    stream(
        &SegNetConfig {
            rgb_decoded: true,
            ..Default::default()
        },
        ipose::nets::seg::stream::SegStreamConfig {
            distractors: [2, 8],
            distractor_photo_prob: 0.7,
            shade_gamma: [0.4545, 0.4545],
            ..Default::default()
        },
        "2–8 distractors, 70% photo-textured, display-encoded, with the decoded planes",
    );
    // The recipe's clutter picked among 64 random shapes as well (`distractor_shapes`).
    stream(
        &SegNetConfig::default(),
        ipose::nets::seg::stream::SegStreamConfig {
            distractors: [2, 8],
            distractor_photo_prob: 0.7,
            distractor_shapes: 64,
            ..Default::default()
        },
        "2–8 distractors among 12 + 64 random shapes, 70% photo-textured",
    );
}

/// Training and inference speed of one network layout.
fn network(cfg: &SegNetConfig) {
    let variant = match (cfg.roi_classifier, cfg.mask_fine) {
        (true, _) => "with RoI classifier",
        (false, true) => "heatmap classes, stride-4 mask features",
        (false, false) => "heatmap classes",
    };
    let classes = 8;
    let vm = init_varmap(cfg, classes, 0).unwrap();
    let net = build(cfg, classes, &vm).unwrap();
    let (w, h) = (cfg.input_width, cfg.input_height);
    let mut rng = StdRng::seed_from_u64(0);
    let batch = 4;
    let x = Tensor::from_vec(
        (0..batch * 3 * w * h)
            .map(|_| rng.random_range(-1.0f32..1.0))
            .collect::<Vec<_>>(),
        (batch, 3, h, w),
        &Device::Cpu,
    )
    .unwrap();
    let targets: Vec<Vec<SegTarget>> = (0..batch)
        .map(|_| {
            (0..4)
                .map(|i| {
                    let (x0, y0) = (
                        rng.random_range(0.0..180.0f32),
                        rng.random_range(0.0..120.0f32),
                    );
                    let b = [x0, y0, x0 + 50.0, y0 + 50.0];
                    let mut mask = vec![false; w * h];
                    for y in y0 as usize..(y0 + 50.0) as usize {
                        for x in x0 as usize..(x0 + 50.0) as usize {
                            mask[y * w + x] = true;
                        }
                    }
                    SegTarget {
                        class: i % classes,
                        bbox: b,
                        mask,
                    }
                })
                .collect()
        })
        .collect();
    // Every detection is kept (threshold 0), so the masks and the RoI classifier see 10 boxes.
    let bench_params = DetectParams {
        score_threshold: 0.0,
        max_detections: 10,
        ..ipose::nets::seg::config::SegTrainConfig::default().detect_params()
    };
    let vars = ipose::nets::common::adam::named_vars(&vm);
    let mut adam = Adam::new(vars, AdamParams::default());
    let t = time_ms(1, 8, || {
        let lt = losses(&net, &x, &targets, None, &mut rng).unwrap();
        let l = (((lt.heat + lt.reg).unwrap() + lt.mask).unwrap() + lt.cls).unwrap();
        let g = l.backward().unwrap();
        adam.step(&g).unwrap();
    });
    println!(
        "segnet ({variant}) train fwd+bwd+Adam {w}×{h} batch {batch}: {:.1} images/s",
        batch as f64 * 1e3 / median(&t)
    );
    let x1 = x.narrow(0, 0, 1).unwrap();
    let t = time_ms(2, 20, || {
        let out = net.dense(&x1).unwrap();
        let _ = detect(&net, &out, 0, 640, 480, &bench_params).unwrap();
    });
    println!(
        "segnet ({variant}) inference (10 detections, masks at 640×480): median {:.1} ms per image",
        median(&t)
    );
    // Inference at scale 1.5 (`infer_scales = [1.5]`: small, distant objects).
    let (w15, h15) = ipose::nets::seg::predict::scaled_input_size(cfg, 1.5);
    let x15 = Tensor::zeros((1, 3, h15, w15), candle_core::DType::F32, &Device::Cpu).unwrap();
    let t = time_ms(2, 20, || {
        let out = net.dense(&x15).unwrap();
        let _ = detect(&net, &out, 0, 640, 480, &bench_params).unwrap();
    });
    println!(
        "segnet ({variant}) inference at scale 1.5 ({w15}×{h15}; 10 detections, masks at 640×480): median {:.1} ms per image",
        median(&t)
    );
    // The same with test-time flipping (`infer_flip`, the default): a second dense pass on
    // the mirrored input and the mirrored mask head.
    let t = time_ms(2, 20, || {
        let out = net.dense(&x15).unwrap();
        let m = net.dense(&mirror_w(&x15).unwrap()).unwrap();
        let _ = detect_flipped(&net, &out, Some(&m), 0, 640, 480, &bench_params).unwrap();
    });
    println!(
        "segnet ({variant}) inference at scale 1.5 with test-time flipping: median {:.1} ms per image",
        median(&t)
    );
}

/// The RGB recipe's whole inference on one 640×480 image (`nets::seg::predict::predict`: the
/// decoding, both flipped views, up to 40 detections with the masks refined by colour and
/// scored by their agreement, their boxes from their masks, the suppression across classes;
/// an untrained network with the score threshold at 0, so that every image fills the cap as
/// every `ood` image does): at 1.5 alone, the recipe's one scale before, and at its three
/// scales averaged (`infer_scales = [1.25, 1.5, 1.75]`, `infer_scale_merge = "mean"`).
fn recipe_inference(photo: &image::RgbImage) {
    let path = std::path::Path::new(env!("CARGO_MANIFEST_DIR"))
        .join("configs/recipes/segnet_rgb_30min.toml");
    let mut cfg: ipose::nets::seg::config::SegConfig =
        toml::from_str(&std::fs::read_to_string(&path).unwrap()).unwrap();
    cfg.train.score_threshold = 0.0;
    let vm = init_varmap(&cfg.net, 8, 0).unwrap();
    let net = build(&cfg.net, 8, &vm).unwrap();
    let recipe = cfg.train.infer_scales.clone();
    for (what, scales) in [("1.5 alone", vec![1.5]), ("the recipe's, averaged", recipe)] {
        cfg.train.infer_scales = scales.clone();
        let mut n = 0;
        let t = time_ms(1, 5, || {
            n = ipose::nets::seg::predict::predict(&net, &cfg, photo, None)
                .unwrap()
                .len();
        });
        println!(
            "segnet RGB recipe inference, scales {scales:?} ({what}), 640×480 image: median {:.1} ms ({n} detections)",
            median(&t)
        );
    }
}

/// The image stream's speed on one thread.
fn stream(cfg: &SegNetConfig, stream_cfg: ipose::nets::seg::stream::SegStreamConfig, what: &str) {
    let (w, h) = (cfg.input_width, cfg.input_height);
    let models = ipose::data::lmo::models().unwrap();
    let bg_dir = ipose::util::shared_dir().join("backgrounds");
    let photos = bg_dir.exists();
    let bg = ipose::data::synth::Backgrounds::load(photos.then_some(bg_dir.as_path())).unwrap();
    let gen =
        ipose::nets::seg::stream::SegGenerator::new(ipose::nets::seg::stream::SegGeneratorSpec {
            cfg: stream_cfg,
            width: w,
            height: h,
            k: ipose::base::camera::Intrinsics::linemod(),
            models: &models,
            distractors: ipose::data::builtin::builtin_models(),
            backgrounds: bg,
            seed: 0,
            depth: false,
            reliefs: Vec::new(),
            colour: cfg.colour_planes(),
        })
        .unwrap();
    let mut i = 0;
    let t = time_ms(1, 40, || {
        gen.sample(i).unwrap();
        i += 1;
    });
    println!(
        "segmentation stream {w}×{h} (LM-O, {}, {what}): {:.1} images/s on one thread",
        if photos {
            "photo backgrounds"
        } else {
            "procedural backgrounds"
        },
        1e3 / median(&t)
    );
}
