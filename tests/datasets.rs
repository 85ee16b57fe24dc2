//! BOP I/O, the synthetic generator, augmentation and the occlusion histogram.

use std::path::PathBuf;

use image::{ImageBuffer, Luma, Rgb, RgbImage};
use ipose::data::augment::{
    ground_of, index_instances, load_instance, occlude, paste_on_background, solid, Cutout,
    OcclusionParams,
};
use ipose::data::bop::{BopDataset, BopScene, Mask};
use ipose::data::builtin::builtin_models;
use ipose::data::synth::{generate, Backgrounds, SynthConfig};
use ipose::eval::occlusion_map::OcclusionHistogram;
use ipose::geometry::camera::Intrinsics;
use ipose::render::{RenderItem, RenderOptions, Renderer};
use rand::rngs::StdRng;
use rand::SeedableRng;

fn tmp(name: &str) -> PathBuf {
    let d = std::env::temp_dir().join(format!("ipose-ds-{}-{name}", std::process::id()));
    let _ = std::fs::remove_dir_all(&d);
    std::fs::create_dir_all(&d).unwrap();
    d
}

fn synth(name: &str, scenes: usize, images: usize, seed: u64) -> PathBuf {
    let root = tmp(name);
    let cfg = SynthConfig {
        scenes,
        images_per_scene: images,
        seed,
        ..Default::default()
    };
    let bgs = Backgrounds::load(None).unwrap();
    generate(&root, "train", &builtin_models(), &bgs, &cfg, &|_, _| {}).unwrap();
    root
}

#[test]
fn synth_round_trip_rerenders_masks_and_depth() {
    let root = synth("rt", 1, 4, 1);
    let ds = BopDataset::open(&root, "train").unwrap();
    let models = ds.models().unwrap();
    assert_eq!(
        models.iter().map(|m| m.name.as_str()).collect::<Vec<_>>(),
        ["pebble", "block", "bottle", "horn"]
    );
    let scene = &ds.scenes[0];
    assert_eq!(scene.image_ids().len(), 4);
    let mut r = Renderer::new();
    let mut checked = 0;
    for im in scene.image_ids() {
        let frame = scene.load_frame(im).unwrap();
        let depth = frame.depth.as_ref().unwrap();
        let gts = &scene.gt[&im];
        assert!(gts.len() >= 3);
        let items: Vec<RenderItem> = gts
            .iter()
            .enumerate()
            .map(|(i, g)| {
                let m = models.iter().find(|m| m.id == g.obj_id).unwrap();
                RenderItem {
                    mesh: &m.mesh,
                    pose: g.pose(),
                    label: i as u16 + 1,
                }
            })
            .collect();
        r.render(&items, &frame.k, &RenderOptions::default());
        for (gi, _) in gts.iter().enumerate() {
            let mv = scene.load_mask(im, gi, true).unwrap();
            let mut re = Mask::new(mv.width, mv.height);
            let (mut dsum, mut dn) = (0.0f64, 0usize);
            for y in 0..mv.height {
                for x in 0..mv.width {
                    if r.label(x, y) == gi as u16 + 1 {
                        re.data[(y * mv.width + x) as usize] = true;
                        dsum += (r.depth(x, y) - depth[(y * mv.width + x) as usize]).abs() as f64;
                        dn += 1;
                    }
                }
            }
            let info = scene.info(im, gi).unwrap();
            if info.px_count_visib < 50 {
                continue;
            }
            let iou = re.iou(&mv);
            assert!(iou >= 0.99, "image {im} instance {gi}: IoU {iou}");
            let mad = dsum / dn as f64;
            assert!(
                mad < 2.0,
                "image {im} instance {gi}: mean depth difference {mad} mm"
            );
            assert_eq!(info.px_count_visib as usize, mv.count());
            assert!(info.visib_fract <= 1.0 && info.visib_fract > 0.0);
            checked += 1;
        }
    }
    assert!(checked >= 8);
    // Some occlusion happens between objects.
    let occluded = scene
        .gt_info
        .as_ref()
        .unwrap()
        .values()
        .flatten()
        .filter(|i| i.visib_fract < 0.95)
        .count();
    assert!(occluded > 0, "no instance is occluded");
}

#[test]
fn synth_is_deterministic() {
    let a = synth("det_a", 1, 2, 7);
    let b = synth("det_b", 1, 2, 7);
    for f in [
        "scene_gt.json",
        "scene_camera.json",
        "scene_gt_info.json",
        "rgb/000001.png",
        "depth/000001.png",
    ] {
        let fa = std::fs::read(a.join("train/000000").join(f)).unwrap();
        let fb = std::fs::read(b.join("train/000000").join(f)).unwrap();
        assert!(fa == fb, "{f} differs between two runs with the same seed");
    }
}

#[test]
fn hand_written_bop_scene_loads_with_the_right_units() {
    let root = tmp("hand");
    let sd = root.join("test/000003");
    for sub in ["rgb", "depth", "mask", "mask_visib"] {
        std::fs::create_dir_all(sd.join(sub)).unwrap();
    }
    std::fs::write(
        sd.join("scene_camera.json"),
        r#"{"0": {"cam_K": [572.4114, 0.0, 325.2611, 0.0, 573.57043, 242.04899, 0.0, 0.0, 1.0], "depth_scale": 0.1}}"#,
    )
    .unwrap();
    std::fs::write(
        sd.join("scene_gt.json"),
        r#"{"0": [
            {"cam_R_m2c": [1, 0, 0, 0, 1, 0, 0, 0, 1], "cam_t_m2c": [-50.5, 20.0, 700.0], "obj_id": 1},
            {"cam_R_m2c": [0, -1, 0, 1, 0, 0, 0, 0, 1], "cam_t_m2c": [60.0, -10.0, 850.25], "obj_id": 5}]}"#,
    )
    .unwrap();
    std::fs::write(
        sd.join("scene_gt_info.json"),
        r#"{"0": [
            {"bbox_obj": [1, 1, 2, 2], "bbox_visib": [1, 1, 2, 2], "px_count_all": 4, "px_count_valid": 4, "px_count_visib": 4, "visib_fract": 1.0},
            {"bbox_obj": [4, 4, 2, 2], "bbox_visib": [4, 4, 1, 2], "px_count_all": 4, "px_count_valid": 4, "px_count_visib": 2, "visib_fract": 0.5}]}"#,
    )
    .unwrap();
    let (w, h) = (8u32, 6u32);
    RgbImage::from_pixel(w, h, Rgb([10, 20, 30]))
        .save(sd.join("rgb/000000.png"))
        .unwrap();
    let depth: ImageBuffer<Luma<u16>, Vec<u16>> =
        ImageBuffer::from_fn(w, h, |x, _| Luma([7000 + x as u16]));
    depth.save(sd.join("depth/000000.png")).unwrap();
    for (g, (x0, y0)) in [(1u32, 1u32), (4, 4)].iter().enumerate() {
        let m: ImageBuffer<Luma<u8>, Vec<u8>> = ImageBuffer::from_fn(w, h, |x, y| {
            Luma([if x >= *x0 && x < x0 + 2 && y >= *y0 && y < y0 + 2 {
                255
            } else {
                0
            }])
        });
        m.save(sd.join(format!("mask/000000_{g:06}.png"))).unwrap();
        m.save(sd.join(format!("mask_visib/000000_{g:06}.png")))
            .unwrap();
    }
    let ds = BopDataset::open(&root, "test").unwrap();
    let s = &ds.scenes[0];
    assert_eq!(s.scene_id, 3);
    let f = s.load_frame(0).unwrap();
    assert_eq!((f.k.width, f.k.height), (8, 6));
    assert!((f.k.fx - 572.4114).abs() < 1e-9 && (f.k.cy - 242.04899).abs() < 1e-9);
    let d = f.depth.unwrap();
    assert!(
        (d[0] - 700.0).abs() < 1e-3,
        "depth 7000 × 0.1 = 700 mm, got {}",
        d[0]
    );
    assert!((d[3] - 700.3).abs() < 1e-3);
    let gts = &s.gt[&0];
    assert_eq!(gts.len(), 2);
    assert_eq!(gts[1].obj_id, 5);
    let p = gts[1].pose();
    assert!((p.translation.z - 850.25).abs() < 1e-9);
    let x = p * nalgebra::Point3::new(1.0, 0.0, 0.0);
    assert!(
        (x.y - (-10.0 + 1.0)).abs() < 1e-9,
        "row-major R: x axis maps to +y"
    );
    assert_eq!(s.info(0, 1).unwrap().px_count_visib, 2);
    assert_eq!(s.load_mask(0, 1, true).unwrap().count(), 4);
    // Corrupt files: errors name the file.
    std::fs::write(sd.join("depth/000000.png"), b"not a png").unwrap();
    let e = s.load_frame(0).unwrap_err().to_string();
    assert!(e.contains("depth/000000.png"), "{e}");
    std::fs::write(sd.join("scene_gt.json"), b"{\"0\": [{\"obj_id\": 1}]}").unwrap();
    let e = BopScene::load(&sd).unwrap_err().to_string();
    assert!(
        e.contains("scene_gt.json") && e.contains("cam_R_m2c"),
        "{e}"
    );
    std::fs::write(
        sd.join("scene_camera.json"),
        r#"{"0": {"cam_K": [1,0,0,0,1,0,0,0,1], "depth_scale": 0}}"#,
    )
    .unwrap();
    let e = BopScene::load(&sd).unwrap_err().to_string();
    assert!(e.contains("depth_scale"), "{e}");
}

#[test]
fn object_centric_occlusion_is_physically_plausible() {
    let root = synth("aug", 3, 14, 3);
    let ds = BopDataset::open(&root, "train").unwrap();
    let models = ds.models().unwrap();
    let index = index_instances(&ds, &models);
    let params = OcclusionParams::default();
    let mut rng = StdRng::seed_from_u64(0);
    let mut r = Renderer::new();
    let (mut tried, mut with_occluder) = (0, 0);
    for target in index.iter().filter(|t| t.visib_fract > 0.9).take(25) {
        tried += 1;
        let mut s = load_instance(&ds, target).unwrap();
        let before = s.clone();
        let placed = occlude(
            &mut s, target, &ds, &index, &models, &params, &mut r, &mut rng,
        )
        .unwrap();
        if placed.iter().all(|p| p.hidden_pixels == 0) {
            continue;
        }
        with_occluder += 1;
        assert!(
            s.visib_fract() < before.visib_fract(),
            "visib_fract must drop"
        );
        let d0 = before.frame.depth.as_ref().unwrap();
        let d1 = s.frame.depth.as_ref().unwrap();
        for i in 0..before.mask_visib.data.len() {
            if before.mask_visib.data[i] && !s.mask_visib.data[i] {
                assert!(
                    d1[i] < d0[i],
                    "an occluder pixel is behind the target ({} ≥ {})",
                    d1[i],
                    d0[i]
                );
            }
        }
        let (b, n) = ground_of(&models[target.model], &target.pose);
        for p in &placed {
            let off = n.dot(&(p.base - b)).abs();
            assert!(
                off < 3.0,
                "occluder base {off:.2} mm off the target's ground plane"
            );
            // In front: nearer to the camera than the target base.
            assert!(p.base.coords.norm() < b.coords.norm());
        }
    }
    assert!(
        with_occluder * 2 >= tried,
        "only {with_occluder}/{tried} targets got an occluder"
    );
}

#[test]
fn augmentation_makes_the_occlusion_histogram_more_uniform() {
    let root = synth("hist", 3, 14, 5);
    let ds = BopDataset::open(&root, "train").unwrap();
    let models = ds.models().unwrap();
    let index = index_instances(&ds, &models);
    let mut rng = StdRng::seed_from_u64(1);
    let mut r = Renderer::new();
    let target = &models[0];
    let mut base = OcclusionHistogram::new(target);
    let mut aug = OcclusionHistogram::new(target);
    for inst in index.iter().filter(|i| i.obj_id == target.id) {
        let s = &ds.scenes[inst.scene];
        let mask = s.load_mask(inst.im_id, inst.gt_id, true).unwrap();
        let k = Intrinsics::from_k(&s.camera[&inst.im_id].cam_k, mask.width, mask.height);
        base.add(target, &inst.pose, &mask, &k, &mut r);
        let mut smp = load_instance(&ds, inst).unwrap();
        occlude(
            &mut smp,
            inst,
            &ds,
            &index,
            &models,
            &OcclusionParams::default(),
            &mut r,
            &mut rng,
        )
        .unwrap();
        aug.add(target, &inst.pose, &smp.mask_visib, &k, &mut r);
    }
    let (sb, sa) = (base.stats(), aug.stats());
    assert!(sb.voxels > 100);
    assert!(
        sa.mean_rate > sb.mean_rate,
        "augmentation must add occlusion: {sa:?} vs {sb:?}"
    );
    assert!(
        sa.cv < sb.cv,
        "augmented CV {} must be below base CV {}",
        sa.cv,
        sb.cv
    );
}

#[test]
fn paste_on_background_keeps_masks_disjoint() {
    let root = synth("paste", 1, 2, 9);
    let ds = BopDataset::open(&root, "train").unwrap();
    let s = &ds.scenes[0];
    let f = s.load_frame(0).unwrap();
    let cutouts: Vec<Cutout> = (0..s.gt[&0].len())
        .filter_map(|g| {
            Cutout::from_instance(
                &f,
                &s.load_mask(0, g, true).unwrap(),
                s.gt[&0][g].obj_id,
                50,
            )
        })
        .collect();
    assert!(cutouts.len() >= 2);
    let mut rng = StdRng::seed_from_u64(2);
    let smp = paste_on_background(
        solid(640, 480, [0, 0, 255]),
        &cutouts,
        6,
        (0.8, 1.2),
        30,
        &mut rng,
    );
    assert!(smp.masks.len() >= 3);
    assert_eq!(smp.masks.len(), smp.obj_ids.len());
    for i in 0..smp.masks.len() {
        for j in i + 1..smp.masks.len() {
            assert!(
                smp.masks[i]
                    .data
                    .iter()
                    .zip(&smp.masks[j].data)
                    .all(|(a, b)| !(a & b)),
                "masks {i} and {j} overlap"
            );
        }
        // Masked pixels were overwritten (background is pure blue).
        let m = &smp.masks[i];
        let non_bg = m
            .pixels()
            .iter()
            .filter(|&&(x, y)| *smp.rgb.get_pixel(x, y) != Rgb([0, 0, 255]))
            .count();
        assert!(non_bg * 10 >= m.count() * 9);
    }
}

#[test]
fn a_missing_depth_scale_is_an_error_when_there_is_depth() {
    let root = synth("noscale", 1, 2, 3);
    let scene = root.join("train/000000");
    let cam = scene.join("scene_camera.json");
    let text = std::fs::read_to_string(&cam).unwrap();
    let mut v: serde_json::Value = serde_json::from_str(&text).unwrap();
    for (_, c) in v.as_object_mut().unwrap() {
        c.as_object_mut().unwrap().remove("depth_scale");
    }
    std::fs::write(&cam, serde_json::to_string(&v).unwrap()).unwrap();
    let e = BopDataset::open(&root, "train").unwrap_err().to_string();
    assert!(
        e.contains("scene_camera.json") && e.contains("no depth_scale"),
        "{e}"
    );
    // Without depth images the scale is not needed.
    std::fs::remove_dir_all(scene.join("depth")).unwrap();
    let ds = BopDataset::open(&root, "train").unwrap();
    let (si, im) = ds.images()[0];
    assert!(ds.scenes[si].load_frame(im).unwrap().depth.is_none());
}

#[test]
fn a_mask_of_another_size_than_its_image_is_an_error() {
    let root = synth("masksize", 1, 1, 4);
    let ds = BopDataset::open(&root, "train").unwrap();
    let (si, im) = ds.images()[0];
    let scene = &ds.scenes[si];
    let p = scene
        .dir
        .join("mask_visib")
        .join(format!("{im:06}_{:06}.png", 0));
    ImageBuffer::<Luma<u8>, Vec<u8>>::new(320, 240)
        .save(&p)
        .unwrap();
    let e = scene.load_mask(im, 0, true).unwrap_err().to_string();
    assert!(
        e.contains("mask_visib") && e.contains("320×240") && e.contains("640×480"),
        "{e}"
    );
}

#[test]
fn numbers_that_cannot_be_a_camera_or_a_pose_are_errors_naming_the_file() {
    let root = synth("numbers", 1, 1, 5);
    let scene = root.join("train/000000");
    let edit = |file: &str, f: &dyn Fn(&mut serde_json::Value)| {
        let p = scene.join(file);
        let orig = std::fs::read_to_string(&p).unwrap();
        let mut v: serde_json::Value = serde_json::from_str(&orig).unwrap();
        f(&mut v);
        std::fs::write(&p, serde_json::to_string(&v).unwrap()).unwrap();
        let e = BopDataset::open(&root, "train").unwrap_err().to_string();
        std::fs::write(&p, orig).unwrap();
        e
    };
    let first = |v: &mut serde_json::Value| -> serde_json::Value { v["0"].clone() };
    // A reflection, a scaled matrix, a NaN translation, an object behind the camera.
    for (r, what) in [
        (
            vec![-1.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 1.0],
            "det = -1",
        ),
        (
            vec![2.0, 0.0, 0.0, 0.0, 2.0, 0.0, 0.0, 0.0, 2.0],
            "not a rotation",
        ),
    ] {
        let e = edit("scene_gt.json", &|v| {
            let _ = first(v);
            v["0"][0]["cam_R_m2c"] = serde_json::json!(r);
        });
        assert!(e.contains("scene_gt.json") && e.contains(what), "{e}");
    }
    let e = edit("scene_gt.json", &|v| {
        v["0"][0]["cam_t_m2c"] = serde_json::json!([0.0, 0.0, -500.0])
    });
    assert!(
        e.contains("scene_gt.json") && e.contains("in front of the camera"),
        "{e}"
    );
    let e = edit("scene_camera.json", &|v| {
        v["0"]["cam_K"][4] = serde_json::json!(-572.0)
    });
    assert!(
        e.contains("scene_camera.json") && e.contains("focal"),
        "{e}"
    );
    let e = edit("scene_gt_info.json", &|v| {
        v["0"][0]["visib_fract"] = serde_json::json!(1.5)
    });
    assert!(
        e.contains("scene_gt_info.json") && e.contains("visib_fract"),
        "{e}"
    );
    // The unedited files still load.
    BopDataset::open(&root, "train").unwrap();
    // models_info: a symmetry that is not rigid.
    let info = root.join("models/models_info.json");
    let mut v: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(&info).unwrap()).unwrap();
    let id = v.as_object().unwrap().keys().next().unwrap().clone();
    v[&id]["symmetries_discrete"] = serde_json::json!([[
        1.0, 0.0, 0.0, 0.0, 0.0, 3.0, 0.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 0.0, 1.0
    ]]);
    std::fs::write(&info, serde_json::to_string(&v).unwrap()).unwrap();
    let e = BopDataset::open(&root, "train")
        .unwrap()
        .models()
        .unwrap_err()
        .to_string();
    assert!(
        e.contains("models_info.json") && e.contains("symmetries_discrete"),
        "{e}"
    );
}
