//! Poses for images without ground truth: the model set one command trains (and resumes),
//! the GT-free inference API on the exact geometric path (coordinates forced to the truth
//! through the test hook), the verified score that keeps out what is not there, and
//! `ipose predict` giving the poses the evaluation gives, its files and its errors.

use std::cell::RefCell;
use std::path::{Path, PathBuf};
use std::process::Command;
use std::sync::OnceLock;

use ipose::base::modality::Modality;
use ipose::base::object::ObjectModel;
use ipose::base::pose::Pose;
use ipose::data::bop::{BopDataset, Frame};
use ipose::data::builtin::builtin_models;
use ipose::data::detections::{write_detections, DetectionRecord, DetectionSet};
use ipose::data::synth::{generate, Backgrounds, SynthConfig};
use ipose::eval::bop_results::{parse_csv, BopResult};
use ipose::nets::common::model_set::{ModelSet, NetKind};
use ipose::pipeline::estimator::{Estimator, EstimatorOptions, Stage1};
use ipose::render::Renderer;
use nalgebra::Point3;

fn ipose() -> Command {
    Command::new(env!("CARGO_BIN_EXE_ipose"))
}

const TINY: &str = r#"
[net]
input_size = 32
channels = [4, 8, 8, 16, 16]
fc = 16
[train]
batch_size = 4
val_size = 4
warmup_steps = 1
val_every = 2
save_every = 1
[stream]
workers = 1
"#;

const TINY_SEG: &str = r#"
[net]
input_width = 64
input_height = 48
channels = [8, 8, 16, 16]
[train]
batch_size = 2
pool_size = 4
val_images = 2
val_every = 1000
save_every = 1
warmup_steps = 1
score_threshold = 0.0
max_detections = 4
[stream]
workers = 1
"#;

/// The test folder: a synthesised test split of the built-in objects and a model set of
/// tiny networks trained by `ipose train --objects all … --seg`, killed once and resumed.
struct Setup {
    dir: PathBuf,
    data: PathBuf,
    ck: PathBuf,
}

fn setup() -> &'static Setup {
    static S: OnceLock<Setup> = OnceLock::new();
    S.get_or_init(|| {
        let dir = std::env::temp_dir().join(format!("ipose-predict-{}", std::process::id()));
        let _ = std::fs::remove_dir_all(&dir);
        std::fs::create_dir_all(&dir).unwrap();
        std::fs::write(dir.join("tiny.toml"), TINY).unwrap();
        std::fs::write(dir.join("tiny_seg.toml"), TINY_SEG).unwrap();
        let data = dir.join("data");
        let cfg = SynthConfig {
            scenes: 1,
            images_per_scene: 2,
            objects_per_scene: [3, 3],
            seed: 7,
            ..Default::default()
        };
        generate(
            &data,
            "test",
            &builtin_models(),
            &Backgrounds::load(None).unwrap(),
            &cfg,
            &|_, _| {},
        )
        .unwrap();
        let ck = dir.join("ck");
        train_set(&dir, &ck);
        Setup { dir, data, ck }
    })
}

fn train_cmd(dir: &Path, ck: &Path) -> Command {
    let mut c = ipose();
    c.current_dir(dir)
        .args(["train", "--objects", "all", "--modality", "rgb,rgbd"])
        .args(["--steps", "3", "--seg", "--config", "tiny.toml"])
        .args(["--seg-config", "tiny_seg.toml", "--checkpoints"])
        .arg(ck);
    c
}

/// Trains the set, killing the first run once a network is complete, then resuming.
fn train_set(dir: &Path, ck: &Path) {
    let mut child = train_cmd(dir, ck)
        .stdout(std::process::Stdio::null())
        .stderr(std::process::Stdio::null())
        .spawn()
        .unwrap();
    let t0 = std::time::Instant::now();
    let mut first: Option<(String, u64)> = None;
    while t0.elapsed().as_secs() < 120 {
        if let Ok(Some(s)) = ModelSet::load(ck) {
            if let Some(e) = s.networks.iter().find(|e| e.complete) {
                first = Some((e.file.clone(), e.steps));
                break;
            }
        }
        std::thread::sleep(std::time::Duration::from_millis(20));
    }
    child.kill().unwrap();
    let _ = child.wait();
    let (first_file, first_steps) = first.expect("no network completed within 2 minutes");
    let out = train_cmd(dir, ck).output().unwrap();
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(
        out.status.success(),
        "the resumed set training failed: {err}"
    );
    assert!(
        err.contains("complete, skipped"),
        "nothing was skipped: {err}"
    );
    let set = ModelSet::load(ck).unwrap().unwrap();
    // 4 objects × 2 modalities, a segmentation network per modality and the second look of
    // the colour one, all complete.
    assert_eq!(set.networks.len(), 11, "{set:?}");
    assert!(
        set.networks.iter().all(|e| e.complete && e.steps == 3),
        "{set:?}"
    );
    assert_eq!(set.models, "builtin");
    assert_eq!(set.objects.len(), 4);
    let again = set.networks.iter().find(|e| e.file == first_file).unwrap();
    assert_eq!(again.steps, first_steps);
    for m in [Modality::Rgb, Modality::Rgbd] {
        let e = set.entry(NetKind::Segmentation, None, m).unwrap();
        assert!(ck.join(&e.file).exists(), "{}", e.file);
    }
    assert!(
        ck.join("segnet_rgb.safetensors").exists() && ck.join("segnet_rgbd.safetensors").exists()
    );
    let e = set.entry(NetKind::SecondLook, None, Modality::Rgb).unwrap();
    assert_eq!(e.file, "clsnet_rgb.safetensors");
    assert!(ck.join(&e.file).exists());
    // A third run has nothing to do.
    let out = train_cmd(dir, ck).output().unwrap();
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(out.status.success());
    assert_eq!(err.matches("complete, skipped").count(), 11, "{err}");
}

/// The BOP detections of image `im`: each well-visible GT instance's visible mask, and two
/// that are wrong — a background patch and a real object's pixels, both labelled as the
/// object that is not in the image.
fn detections(ds: &BopDataset, im: u32, absent: u32, duplicate: bool) -> Vec<DetectionRecord> {
    let s = &ds.scenes[0];
    let mut recs = Vec::new();
    let mut first_mask = None;
    for (gi, g) in s.gt[&im].iter().enumerate() {
        let m = s.load_mask(im, gi, true).unwrap();
        if s.info(im, gi).unwrap().visib_fract < 0.3 || m.count() < 200 {
            continue;
        }
        recs.push(DetectionRecord::new(s.scene_id, im, g.obj_id, 0.9, &m, 0.1));
        first_mask.get_or_insert(m);
    }
    let first = first_mask.expect("a well-visible instance");
    if duplicate {
        // The first instance found twice.
        let mut again = recs[0].clone();
        again.score = 0.85;
        recs.push(again);
    }
    recs.push(DetectionRecord::new(
        s.scene_id, im, absent, 0.8, &first, 0.1,
    ));
    // A 40×40 patch where no object is.
    let mut all = ipose::base::mask::Mask::new(first.width, first.height);
    for gi in 0..s.gt[&im].len() {
        let m = s.load_mask(im, gi, false).unwrap();
        for (a, b) in all.data.iter_mut().zip(&m.data) {
            *a |= *b;
        }
    }
    let mut patch = None;
    'find: for y0 in (0..first.height - 40).step_by(20) {
        for x0 in (0..first.width - 40).step_by(20) {
            if (y0..y0 + 40).all(|y| (x0..x0 + 40).all(|x| !all.get(x, y))) {
                let mut m = ipose::base::mask::Mask::new(first.width, first.height);
                m.fill_rect(x0 as i64, y0 as i64, x0 as i64 + 40, y0 as i64 + 40);
                patch = Some(m);
                break 'find;
            }
        }
    }
    recs.push(DetectionRecord::new(
        s.scene_id,
        im,
        absent,
        0.7,
        &patch.unwrap(),
        0.1,
    ));
    recs
}

fn add(m: &ObjectModel, a: &Pose, b: &Pose) -> f64 {
    m.mesh
        .vertices
        .iter()
        .map(|v| (a * v - b * v).norm())
        .sum::<f64>()
        / m.mesh.vertices.len() as f64
}

#[test]
fn the_api_poses_what_is_there_and_its_score_keeps_out_what_is_not() {
    let s = setup();
    let ds = BopDataset::open(&s.data, "test").unwrap();
    let models = ds.models().unwrap();
    let scene = &ds.scenes[0];
    let im = scene.image_ids()[0];
    let frame = scene.load_frame(im).unwrap();
    let present: Vec<u32> = scene.gt[&im].iter().map(|g| g.obj_id).collect();
    let absent = models
        .iter()
        .map(|m| m.id)
        .find(|id| !present.contains(id))
        .unwrap();
    let recs = detections(&ds, im, absent, true);
    let det_path = s.dir.join("api_detections.json");
    write_detections(&det_path, &recs).unwrap();
    let truth: Vec<(u32, Pose)> = scene.gt[&im].iter().map(|g| (g.obj_id, g.pose())).collect();
    for modality in [Modality::Rgb, Modality::Rgbd] {
        let mut est = Estimator::with_stage1(
            &models,
            &s.ck,
            modality,
            EstimatorOptions::default(),
            Stage1::Detections(DetectionSet::load(&det_path).unwrap()),
        )
        .unwrap();
        // The exact geometric path: coordinates rendered from the true pose of the object the
        // detection names; an object that is not there gets the scattered coordinates a
        // network gives on pixels it does not know (points of its model in pixel order).
        let renderer = RefCell::new(Renderer::new());
        let truth2 = truth.clone();
        est.pipeline().coordinate_override = Some(Box::new(
            move |m: &ObjectModel, f: &Frame, px: &[(u32, u32)]| -> Vec<Option<Point3<f64>>> {
                match truth2.iter().find(|(id, _)| *id == m.id) {
                    Some((_, gt)) => {
                        let mut r = renderer.borrow_mut();
                        let item = r.render_model(m, gt, &f.k);
                        px.iter().map(|&(x, y)| r.xyz(&item, x, y)).collect()
                    }
                    None => (0..px.len())
                        .map(|i| Some(m.mesh.vertices[(i * 7919) % m.mesh.vertices.len()]))
                        .collect(),
                }
            },
        ));
        let out = est
            .estimate_seeded(
                &frame.rgb,
                frame.depth.as_deref(),
                &frame.k,
                (scene.scene_id, im),
                5,
            )
            .unwrap();
        for o in &out.objects {
            eprintln!(
                "{modality:?}: {} score {:.3} (silhouette {:.3}, reprojection {:?}, depth {:?})",
                o.name,
                o.score,
                o.verification.silhouette,
                o.verification.reprojection,
                o.verification.depth
            );
        }
        eprintln!(
            "{modality:?}: {} rejected, failed {:?}",
            out.rejected, out.failed
        );
        let mut wanted: Vec<u32> = recs
            .iter()
            .filter(|r| r.category_id != absent)
            .map(|r| r.category_id)
            .collect();
        wanted.sort();
        wanted.dedup();
        assert!(!wanted.is_empty());
        for id in &wanted {
            let o = out
                .objects
                .iter()
                .find(|o| o.obj_id == *id)
                .unwrap_or_else(|| panic!("{modality:?}: object {id} is there but not returned"));
            let m = models.iter().find(|m| m.id == *id).unwrap();
            let gt = truth.iter().find(|(i, _)| i == id).unwrap().1;
            let e = add(m, &o.pose, &gt);
            assert!(
                e < 0.1 * m.diameter(),
                "{modality:?}: object {id} ADD {e:.1} mm"
            );
            assert!(
                o.score > 0.6,
                "{modality:?}: a true pose scored {:.3}",
                o.score
            );
        }
        assert!(
            out.objects.iter().all(|o| o.obj_id != absent),
            "{modality:?}: the absent object {absent} was returned"
        );
        assert_eq!(out.rejected + out.failed.len(), 2, "{modality:?}: {out:?}");
        // The instance found twice comes back once.
        assert_eq!(out.duplicates, 1, "{modality:?}: {out:?}");
        assert_eq!(out.objects.len(), wanted.len());
        // Best first.
        for w in out.objects.windows(2) {
            assert!(w[0].score >= w[1].score);
        }
    }
}

fn csv_rows(path: &Path) -> Vec<BopResult> {
    parse_csv(&std::fs::read_to_string(path).unwrap()).unwrap()
}

#[test]
fn predict_gives_the_poses_of_the_eval_path_and_files_that_read_back() {
    let s = setup();
    let ds = BopDataset::open(&s.data, "test").unwrap();
    let scene = &ds.scenes[0];
    let im = scene.image_ids()[0];
    let present: Vec<u32> = scene.gt[&im].iter().map(|g| g.obj_id).collect();
    let models = ds.models().unwrap();
    let absent = models
        .iter()
        .map(|m| m.id)
        .find(|id| !present.contains(id))
        .unwrap();
    let det = s.dir.join("cli_detections.json");
    write_detections(&det, &detections(&ds, im, absent, false)).unwrap();
    let img = scene.dir.join(format!("rgb/{im:06}.png"));
    let depth = scene.dir.join(format!("depth/{im:06}.png"));
    let camera = s.data.join("camera.json");
    for (modality, extra) in [
        ("rgb", vec![]),
        (
            "rgbd",
            vec!["--depth".to_string(), depth.display().to_string()],
        ),
    ] {
        let ev = s.dir.join(format!("eval-{modality}"));
        let o = ipose()
            .args(["eval", "--dataset"])
            .arg(&s.data)
            .args([
                "--modality",
                modality,
                "--seg",
                "detections",
                "--detections",
            ])
            .arg(&det)
            .args(["--coords", "net", "--stages", "icp", "--max-images", "1"])
            .args(["--overlays", "0", "--checkpoints"])
            .arg(&s.ck)
            .arg("--out")
            .arg(&ev)
            .output()
            .unwrap();
        assert!(
            o.status.success(),
            "eval: {}",
            String::from_utf8_lossy(&o.stderr)
        );
        let csv = std::fs::read_dir(&ev)
            .unwrap()
            .map(|e| e.unwrap().path())
            .find(|p| p.extension().is_some_and(|e| e == "csv"))
            .expect("eval wrote a CSV");
        let eval_rows = csv_rows(&csv);
        let out = s.dir.join(format!("predict-{modality}"));
        let o = ipose()
            .arg("predict")
            .arg("--image")
            .arg(&img)
            .args(&extra)
            .arg("--camera")
            .arg(&camera)
            .arg("--models")
            .arg(s.data.join("models"))
            .arg("--checkpoints")
            .arg(&s.ck)
            .arg("--detections")
            .arg(&det)
            .args(["--min-score", "0", "--stages", "icp", "--bop-csv", "--out"])
            .arg(&out)
            .output()
            .unwrap();
        let err = String::from_utf8_lossy(&o.stderr);
        assert!(o.status.success(), "predict: {err}");
        let pred_rows = csv_rows(&out.join("poses_bop19.csv"));
        eprintln!(
            "{modality}: eval {} poses, predict {}",
            eval_rows.len(),
            pred_rows.len()
        );
        assert!(!eval_rows.is_empty());
        // Every pose eval gave for a detection is the pose predict gives for it.
        for e in &eval_rows {
            let p = pred_rows
                .iter()
                .find(|p| p.obj_id == e.obj_id && p.im_id == e.im_id)
                .unwrap_or_else(|| {
                    panic!("{modality}: predict has no pose of object {}", e.obj_id)
                });
            let dr = ipose::base::pose::rotation_error_deg(&e.pose, &p.pose);
            let dt = ipose::base::pose::translation_error(&e.pose, &p.pose);
            assert!(
                dr < 1e-5 && dt < 1e-4,
                "{modality}: object {}: {dr}° {dt} mm apart",
                e.obj_id
            );
            assert!(
                (e.score - p.score).abs() < 1e-5,
                "{modality}: score {} vs {}",
                e.score,
                p.score
            );
        }
        // poses.json reads back as written, with masks that decode to the detections'.
        let text = std::fs::read_to_string(out.join("poses.json")).unwrap();
        let file: ipose::commands::predict::PosesFile = serde_json::from_str(&text).unwrap();
        let again = serde_json::to_string_pretty(&file).unwrap();
        assert_eq!(text, again, "poses.json does not round-trip");
        assert_eq!(file.images.len(), 1);
        let rec = &file.images[0];
        assert_eq!(rec.objects.len(), pred_rows.len());
        for (p, r) in rec.objects.iter().zip(&pred_rows) {
            let m = p.mask.to_mask().unwrap();
            assert_eq!((m.width, m.height), (640, 480));
            assert!(m.count() > 0);
            assert_eq!(r.obj_id, p.obj_id);
            assert!((r.pose.translation.vector - nalgebra::Vector3::from(p.t)).norm() < 1e-3);
        }
        assert!(std::fs::read_dir(&out).unwrap().any(|e| e
            .unwrap()
            .file_name()
            .to_string_lossy()
            .starts_with("overlay_")));
    }
}

#[test]
fn predict_names_what_is_wrong() {
    let s = setup();
    let scene = s.data.join("test/000000");
    let img = scene.join("rgb/000000.png");
    let run = |args: &[&str]| {
        let o = ipose()
            .arg("predict")
            .arg("--image")
            .arg(&img)
            .args(args)
            .output()
            .unwrap();
        assert!(!o.status.success(), "predict {args:?} succeeded");
        String::from_utf8_lossy(&o.stderr).into_owned()
    };
    let ck = s.ck.display().to_string();
    let cam = s.dir.join("small_camera.json");
    std::fs::write(
        &cam,
        r#"{"fx": 572.4, "fy": 573.6, "cx": 160.0, "cy": 120.0, "width": 320, "height": 240}"#,
    )
    .unwrap();
    let e = run(&["--camera", &cam.display().to_string(), "--checkpoints", &ck]);
    assert!(
        e.contains("000000.png") && e.contains("640×480") && e.contains("320×240"),
        "{e}"
    );
    let cam4 = "572.4,573.6,325.3,242.0";
    let e = run(&[
        "--camera",
        cam4,
        "--checkpoints",
        &ck,
        "--objects",
        "nosuch",
    ]);
    assert!(e.contains("unknown object 'nosuch'"), "{e}");
    // A folder with the segmentation network but no coordinate network for the block.
    let partial = s.dir.join("partial");
    let _ = std::fs::remove_dir_all(&partial);
    std::fs::create_dir_all(&partial).unwrap();
    for e in std::fs::read_dir(&s.ck).unwrap() {
        let p = e.unwrap().path();
        let n = p.file_name().unwrap().to_string_lossy().into_owned();
        if p.is_file() && !n.starts_with("block_") {
            std::fs::copy(&p, partial.join(&n)).unwrap();
        }
    }
    let e = run(&[
        "--camera",
        cam4,
        "--checkpoints",
        &partial.display().to_string(),
    ]);
    assert!(
        e.contains("'block'") && e.contains("rgb") && e.contains("ipose train"),
        "{e}"
    );
    // Depth with no scale to read it by.
    let depth = scene.join("depth/000000.png");
    let e = run(&[
        "--camera",
        cam4,
        "--checkpoints",
        &ck,
        "--depth",
        &depth.display().to_string(),
    ]);
    assert!(e.contains("depth scale"), "{e}");
    // No segmentation network at all.
    let empty = s.dir.join("empty");
    std::fs::create_dir_all(&empty).unwrap();
    let e = run(&[
        "--camera",
        cam4,
        "--checkpoints",
        &empty.display().to_string(),
    ]);
    assert!(
        e.contains("segmentation network") && e.contains("ipose train-seg"),
        "{e}"
    );
}

#[test]
fn predict_runs_the_segmentation_network_over_a_folder_of_frames() {
    let s = setup();
    let scene = s.data.join("test/000000");
    // `predict` over the scene's frames, with `--seg-ensemble` where a member folder is given.
    let run = |ensemble: Option<&Path>, out: &Path| {
        let mut c = ipose();
        c.arg("predict")
            .arg("--image")
            .arg(scene.join("rgb"))
            .arg("--depth")
            .arg(scene.join("depth"))
            .arg("--camera")
            .arg(s.data.join("camera.json"))
            .arg("--checkpoints")
            .arg(&s.ck);
        if let Some(e) = ensemble {
            c.arg("--seg-ensemble").arg(e);
        }
        c.args(["--min-score", "0", "--stages", "ransac", "--out"])
            .arg(out)
            .output()
            .unwrap()
    };
    let out = s.dir.join("predict-folder");
    let o = run(None, &out);
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let file: ipose::commands::predict::PosesFile =
        serde_json::from_str(&std::fs::read_to_string(out.join("poses.json")).unwrap()).unwrap();
    assert_eq!(file.modality, Modality::Rgbd);
    assert_eq!(file.images.len(), 2);
    assert_eq!(
        file.images.iter().map(|i| i.im_id).collect::<Vec<_>>(),
        vec![0, 1]
    );
    for i in &file.images {
        assert!(i.segmentation_seconds > 0.0 && i.seconds >= i.segmentation_seconds);
        for o in &i.objects {
            assert!((0.0..=1.0).contains(&o.score));
        }
    }
    let summary: serde_json::Value = serde_json::from_slice(&o.stdout).unwrap();
    assert_eq!(summary["images"].as_array().unwrap().len(), 2);

    // `--seg-ensemble`: the network merged with itself poses what it poses alone (the same
    // objects, detection scores, boxes and poses); a member folder without a network is
    // refused, naming it.
    let twin_out = s.dir.join("predict-folder-twin");
    let o = run(Some(&s.ck), &twin_out);
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let twin: ipose::commands::predict::PosesFile =
        serde_json::from_str(&std::fs::read_to_string(twin_out.join("poses.json")).unwrap())
            .unwrap();
    let key = |f: &ipose::commands::predict::PosesFile| {
        f.images
            .iter()
            .map(|i| {
                i.objects
                    .iter()
                    .map(|o| (o.obj_id, o.detection_score, o.bbox_xyxy, o.r, o.t))
                    .collect::<Vec<_>>()
            })
            .collect::<Vec<_>>()
    };
    assert_eq!(key(&file), key(&twin));
    let missing = s.dir.join("no-such-model-folder");
    let o = run(Some(&missing), &s.dir.join("predict-folder-missing"));
    let err = String::from_utf8_lossy(&o.stderr);
    assert!(
        !o.status.success()
            && err.contains("ensemble member")
            && err.contains("no-such-model-folder"),
        "{err}"
    );
}

#[test]
fn the_verified_stage1_relabels_by_the_pose_and_drops_what_it_cannot_pose() {
    use ipose::nets::seg::decode::Instance;
    use ipose::pipeline::verified::ClassVerification;
    use ipose::pipeline::Pipeline;
    let s = setup();
    let ds = BopDataset::open(&s.data, "test").unwrap();
    let models = ds.models().unwrap();
    let scene = &ds.scenes[0];
    let im = scene.image_ids()[0];
    let frame = scene.load_frame(im).unwrap();
    let class_ids: Vec<u32> = models.iter().map(|m| m.id).collect();
    let present: Vec<u32> = scene.gt[&im].iter().map(|g| g.obj_id).collect();
    let absent = *class_ids.iter().find(|id| !present.contains(id)).unwrap();
    let class_of = |id: u32| class_ids.iter().position(|&c| c == id).unwrap();
    // Each well-visible instance detected as the absent object, the detector's second
    // guess (at its centre) its true class; the first instance found three times, and a
    // patch of background.
    let recs = detections(&ds, im, absent, true);
    let path = s.dir.join("verified_detections.json");
    write_detections(&path, &recs).unwrap();
    let ext = DetectionSet::load(&path)
        .unwrap()
        .image(scene.scene_id, im, frame.k.width, frame.k.height)
        .unwrap();
    assert_eq!(ext.len(), recs.len());
    let mut dets: Vec<(u32, Instance)> = Vec::new();
    let mut truth_of: Vec<Option<u32>> = Vec::new();
    let n_true = recs.len() - 2;
    for (i, (r, e)) in recs.iter().zip(ext).enumerate() {
        let m = e.mask;
        let [x, y, w, h] = m.bbox();
        let mut d = Instance::from_mask(
            class_of(absent),
            0.9 - 0.01 * i as f32,
            [x as f32, y as f32, (x + w) as f32, (y + h) as f32],
            m.data,
        );
        let mut scores = vec![0.01; class_ids.len()];
        scores[class_of(absent)] = 0.5;
        if i < n_true {
            scores[class_of(r.category_id)] = 0.3;
        } else if i == n_true {
            // The first instance's pixels, labelled as the absent object.
            scores[class_of(recs[0].category_id)] = 0.3;
        }
        d.class_scores = scores;
        dets.push((absent, d));
        truth_of.push((i < n_true).then_some(r.category_id));
    }
    let truth: Vec<(u32, Pose)> = scene.gt[&im].iter().map(|g| (g.obj_id, g.pose())).collect();
    for modality in [Modality::Rgb, Modality::Rgbd] {
        let mut pipe = Pipeline::new(&models, &s.ck);
        let renderer = RefCell::new(Renderer::new());
        let truth2 = truth.clone();
        // The exact path as above: true coordinates of a present object where it is drawn
        // (none elsewhere), scattered model points for the absent one.
        pipe.coordinate_override = Some(Box::new(
            move |m: &ObjectModel, f: &Frame, px: &[(u32, u32)]| -> Vec<Option<Point3<f64>>> {
                match truth2.iter().find(|(id, _)| *id == m.id) {
                    Some((_, gt)) => {
                        let mut r = renderer.borrow_mut();
                        let item = r.render_model(m, gt, &f.k);
                        px.iter().map(|&(x, y)| r.xyz(&item, x, y)).collect()
                    }
                    None => (0..px.len())
                        .map(|i| Some(m.mesh.vertices[(i * 7919) % m.mesh.vertices.len()]))
                        .collect(),
                }
            },
        ));
        let run = |pipe: &mut Pipeline, candidates: usize| {
            let cv = ClassVerification {
                candidates,
                ..Default::default()
            };
            pipe.verify_detections(&frame, dets.clone(), &class_ids, modality, &cv, 11)
                .unwrap()
        };
        let (out, counts) = run(&mut pipe, 3);
        eprintln!("{modality:?}: {counts:?}");
        for (id, d) in &out {
            eprintln!("  {id} score {:.3} mask {}", d.score, d.mask_pixels);
        }
        // Every instance comes back once, as its own object, with a high score.
        let mut want: Vec<u32> = truth_of.iter().flatten().copied().collect();
        want.sort();
        want.dedup();
        for id in &want {
            let found: Vec<&Instance> = out
                .iter()
                .filter(|(o, _)| o == id)
                .map(|(_, d)| d)
                .collect();
            assert_eq!(
                found.len(),
                1,
                "{modality:?}: object {id} came back {} times",
                found.len()
            );
            assert!(
                found[0].score > 0.6,
                "{modality:?}: object {id} scored {}",
                found[0].score
            );
            assert_eq!(class_ids[found[0].class], *id);
        }
        assert_eq!(counts.relabelled, n_true + 1, "{modality:?}: {counts:?}");
        // The first instance's two repeats are dropped, whatever their labels; the
        // background patch is kept as it was labelled, with a low score.
        assert_eq!(counts.dropped, 2, "{modality:?}: {counts:?}");
        assert_eq!(out.len(), want.len() + 1, "{modality:?}");
        for (id, d) in &out {
            if !want.contains(id) {
                assert!(
                    d.score < 0.6,
                    "{modality:?}: a false detection of {id} scored {}",
                    d.score
                );
            }
        }
        // With one candidate (the detector's class only) nothing is relabelled and every
        // detection of the absent object scores low: the pose, not the list, decides.
        let (out1, counts1) = run(&mut pipe, 1);
        assert_eq!(counts1.relabelled, 0);
        assert!(
            out1.iter().all(|(id, d)| *id == absent && d.score < 0.6),
            "{modality:?}"
        );
        // With the detector's weight at 1 a candidate scores what the detector gave its
        // class, whatever the pose: every score is one of the detector's.
        let cv = ClassVerification {
            candidates: 3,
            detector_weight: 1.0,
            ..Default::default()
        };
        let (outd, _) = pipe
            .verify_detections(&frame, dets.clone(), &class_ids, modality, &cv, 11)
            .unwrap();
        assert!(!outd.is_empty());
        let given: Vec<f32> = dets
            .iter()
            .flat_map(|(_, d)| std::iter::once(d.score).chain(d.class_scores.iter().copied()))
            .collect();
        for (id, d) in &outd {
            assert!(
                given.iter().any(|g| (g - d.score).abs() < 1e-5),
                "{modality:?}: {id} scored {}, not a detector score",
                d.score
            );
        }
    }
}

/// The second look (`clsnet_rgb.*`, trained by `ipose train --objects … --seg` with rgb) is
/// used by default in colour and says so, changes the detections, stays out of RGB-D, and
/// asking for it where it cannot act is an error.
#[test]
fn the_second_look_runs_by_default_in_colour_and_changes_the_detections() {
    let s = setup();
    let eval = |extra: &[&str], out: &str| {
        let o = ipose()
            .args(["eval", "--dataset"])
            .arg(&s.data)
            .args(["--coords", "gt", "--stages", "ransac", "--checkpoints"])
            .arg(&s.ck)
            .args(extra)
            .arg("--out")
            .arg(s.dir.join(out))
            .output()
            .unwrap();
        let err = String::from_utf8_lossy(&o.stderr).to_string();
        (o.status.success(), err)
    };
    let metrics = |out: &str| -> serde_json::Value {
        serde_json::from_str(
            &std::fs::read_to_string(s.dir.join(out).join("metrics.json")).unwrap(),
        )
        .unwrap()
    };
    let dets =
        |out: &str| std::fs::read_to_string(s.dir.join(out).join("detections.json")).unwrap();
    let (ok, err) = eval(&["--modality", "rgb", "--seg", "net"], "look-on");
    assert!(ok, "{err}");
    assert!(err.contains("the second look"), "{err}");
    assert_eq!(metrics("look-on")["second_look"], true);
    let (ok, err) = eval(
        &[
            "--modality",
            "rgb",
            "--seg",
            "net",
            "--second-look",
            "false",
        ],
        "look-off",
    );
    assert!(ok && !err.contains("the second look"), "{err}");
    assert_eq!(metrics("look-off")["second_look"], false);
    assert_ne!(
        dets("look-on"),
        dets("look-off"),
        "the second look changed nothing"
    );
    let (ok, err) = eval(&["--modality", "rgbd", "--seg", "net"], "look-rgbd");
    assert!(ok, "{err}");
    assert_eq!(metrics("look-rgbd")["second_look"], false);
    let (ok, err) = eval(
        &["--modality", "rgb", "--seg", "gt", "--second-look", "true"],
        "look-gt",
    );
    assert!(!ok && err.contains("--seg net"), "{err}");
    let (ok, err) = eval(
        &[
            "--modality",
            "rgb",
            "--seg",
            "net",
            "--second-look-weight",
            "1.5",
        ],
        "look-weight",
    );
    assert!(!ok && err.contains("--second-look-weight"), "{err}");
}

/// `ipose eval` of the test split with the colour segmentation network of `ck` (its second
/// look left out), true coordinates and RANSAC, `extra` flags, into `out`.
fn eval_detector(s: &Setup, ck: &Path, extra: &[&str], out: &str) -> std::process::Output {
    ipose()
        .args(["eval", "--dataset"])
        .arg(&s.data)
        .args([
            "--modality",
            "rgb",
            "--seg",
            "net",
            "--second-look",
            "false",
        ])
        .args(["--coords", "gt", "--stages", "ransac", "--checkpoints"])
        .arg(ck)
        .args(extra)
        .arg("--out")
        .arg(s.dir.join(out))
        .output()
        .unwrap()
}

/// `ipose train-cls --dataset` without a detections file has the colour segmentation network
/// of its folder detect the dataset's images: the detections it writes are those `eval --seg
/// net` gives (apart from the timing), the second look trains on what they mine and records
/// it; a folder without that network is an error naming what is missing.
#[test]
fn train_cls_mines_the_segmentation_networks_own_detections() {
    let s = setup();
    let ck = s.dir.join("mine-ck");
    let _ = std::fs::remove_dir_all(&ck);
    std::fs::create_dir_all(&ck).unwrap();
    for e in std::fs::read_dir(&s.ck).unwrap() {
        let p = e.unwrap().path();
        let name = p.file_name().unwrap().to_string_lossy().to_string();
        if name.starts_with("segnet_rgb.") {
            std::fs::copy(&p, ck.join(&name)).unwrap();
        }
    }
    let train = |dir: &Path| {
        ipose()
            .args(["train-cls", "--dataset"])
            .arg(&s.data)
            .args(["--split", "test", "--steps", "3", "--checkpoints"])
            .arg(dir)
            .output()
            .unwrap()
    };
    let o = train(&ck);
    let err = String::from_utf8_lossy(&o.stderr);
    assert!(o.status.success(), "{err}");
    assert!(err.contains("hard negatives"), "{err}");
    let o = eval_detector(s, &ck, &[], "mine-eval");
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let records = |p: PathBuf| -> Vec<serde_json::Value> {
        let v: serde_json::Value =
            serde_json::from_str(&std::fs::read_to_string(&p).unwrap()).unwrap();
        v.as_array()
            .unwrap()
            .iter()
            .map(|r| {
                let mut r = r.clone();
                r.as_object_mut().unwrap().remove("time");
                r
            })
            .collect()
    };
    let mined = records(ck.join("clsnet_rgb.mined_detections.json"));
    let evald = records(s.dir.join("mine-eval").join("detections.json"));
    assert!(!mined.is_empty());
    assert_eq!(
        mined, evald,
        "train-cls detected otherwise than eval --seg net"
    );
    let meta: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(ck.join("clsnet_rgb.json")).unwrap())
            .unwrap();
    assert_eq!(meta["mined"]["detections_seen"], mined.len());

    let empty = s.dir.join("mine-empty");
    let _ = std::fs::remove_dir_all(&empty);
    let o = train(&empty);
    let err = String::from_utf8_lossy(&o.stderr);
    assert!(
        !o.status.success()
            && err.contains("segmentation network")
            && err.contains("--dataset-detections"),
        "{err}"
    );
}

/// `--seg-max-detections N` caps the segmentation network's detections per image (the tiny
/// network's checkpoint keeps 4): with 1, no image has more than one detection before the
/// second look, and 0 is an error naming the setting.
#[test]
fn seg_max_detections_caps_the_detections_per_image() {
    let s = setup();
    let eval = |n: &str, out: &str| eval_detector(s, &s.ck, &["--seg-max-detections", n], out);
    let per_image = |out: &str| {
        let v: serde_json::Value = serde_json::from_str(
            &std::fs::read_to_string(s.dir.join(out).join("detections.json")).unwrap(),
        )
        .unwrap();
        let mut n = std::collections::BTreeMap::new();
        for r in v.as_array().unwrap() {
            *n.entry((r["scene_id"].as_u64(), r["image_id"].as_u64()))
                .or_insert(0) += 1;
        }
        n.values().copied().max().unwrap_or(0)
    };
    let o = eval("4", "cap4");
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    assert!(
        per_image("cap4") > 1,
        "the tiny network gives more than one detection an image"
    );
    let o = eval("1", "cap1");
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    assert_eq!(per_image("cap1"), 1);
    let o = eval("0", "cap0");
    let err = String::from_utf8_lossy(&o.stderr);
    assert!(
        !o.status.success() && err.contains("max_detections"),
        "{err}"
    );
}

/// `infer_scale_merge = "mean"` (`--seg-scale-merge mean`): each scale runs the whole
/// inference on its own and a detection is scored by the mean over the scales of their best
/// same-class detection overlapping it (box IoU above the NMS threshold; 0 for a scale
/// without one). Two runs of one scale give that scale's own detections; two scales give
/// the mean of what each alone gives; with a scale split it is an error naming both keys.
#[test]
fn the_scales_merged_by_their_mean_score_are_an_ensemble_of_the_scales() {
    use ipose::nets::common::roi::iou_xyxy;
    use ipose::nets::seg::config::ScaleMerge;
    use ipose::nets::seg::predict::{SegOverrides, SegPredictor};
    let s = setup();
    let img = image::open(s.data.join("test/000000/rgb/000000.png"))
        .unwrap()
        .to_rgb8();
    let run = |scales: &[f32], merge: ScaleMerge| {
        let o = SegOverrides {
            scales: Some(scales.to_vec()),
            scale_merge: Some(merge),
            ..Default::default()
        };
        let p = SegPredictor::load_with(&s.ck, Modality::Rgb, &o).unwrap();
        let nms_iou = p.meta.config.train.nms_iou;
        (p.predict(&img, None).unwrap(), nms_iou)
    };
    let key = |d: &ipose::base::detection::Instance| (d.class, d.bbox, d.score);
    let (one, _) = run(&[1.0], ScaleMerge::Nms);
    let (twice, _) = run(&[1.0, 1.0], ScaleMerge::Mean);
    assert!(!one.is_empty(), "the tiny network detects something");
    assert_eq!(
        one.iter().map(key).collect::<Vec<_>>(),
        twice.iter().map(key).collect::<Vec<_>>(),
        "one scale run twice and averaged is that scale"
    );
    let (a, _) = run(&[1.0], ScaleMerge::Nms);
    let (b, _) = run(&[1.5], ScaleMerge::Nms);
    let (m, iou) = run(&[1.0, 1.5], ScaleMerge::Mean);
    assert!(!m.is_empty());
    let best = |list: &[ipose::base::detection::Instance], d: &ipose::base::detection::Instance| {
        list.iter()
            .filter(|e| {
                e.class == d.class && (e.bbox == d.bbox || iou_xyxy(&e.bbox, &d.bbox) > iou)
            })
            .map(|e| e.score)
            .fold(0.0f32, f32::max)
    };
    let mut halved = 0;
    for d in &m {
        let (sa, sb) = (best(&a, d), best(&b, d));
        assert!(
            (d.score - 0.5 * (sa + sb)).abs() < 1e-5,
            "{} is not the mean of {sa} and {sb}",
            d.score
        );
        halved += (sa == 0.0 || sb == 0.0) as usize;
    }
    eprintln!(
        "scale 1: {}, 1.5: {}, merged: {} detections ({halved} found at one scale only)",
        a.len(),
        b.len(),
        m.len()
    );
    let o = SegOverrides {
        scales: Some(vec![1.0, 1.5]),
        split_px: Some(30.0),
        scale_merge: Some(ScaleMerge::Mean),
        ..Default::default()
    };
    let err = SegPredictor::load_with(&s.ck, Modality::Rgb, &o)
        .err()
        .map(|e| format!("{e:#}"))
        .unwrap_or_default();
    assert!(
        err.contains("infer_scale_merge") && err.contains("infer_split_px"),
        "{err}"
    );
}
