//! External detections: COCO run-length encoding checked against hand-made masks and worked
//! examples, BOP detections files round-trip, and `--seg detections` in `ipose eval` gives the
//! results of the masks it was given.

use std::path::PathBuf;
use std::process::Command;

use ipose::base::mask::Mask;
use ipose::base::rle::{
    counts_from_string, counts_to_string, decode, encode, Rle, RleCounts, RleJson,
};
use ipose::data::bop::BopDataset;
use ipose::data::builtin::builtin_models;
use ipose::data::detections::{write_detections, DetectionRecord, DetectionSet};
use ipose::data::synth::{generate, Backgrounds, SynthConfig};
use rand::rngs::StdRng;
use rand::{Rng, SeedableRng};

fn mask(rows: &[&str]) -> Mask {
    let (h, w) = (rows.len() as u32, rows[0].len() as u32);
    Mask {
        width: w,
        height: h,
        data: rows
            .iter()
            .flat_map(|r| r.bytes().map(|b| b == b'1'))
            .collect(),
    }
}

#[test]
fn rle_matches_hand_worked_examples() {
    // Column-major: column 0 is (0, 0), column 1 is (1, 1), column 2 is (1, 0) → 0 0 1 1 1 0.
    let m = mask(&["011", "010"]);
    let r = encode(&m);
    assert_eq!(r.counts, vec![2, 3, 1]);
    assert_eq!(counts_to_string(&r.counts), "231");
    // A mask that starts with a set pixel begins with a zero-length run of 0s.
    let m2 = mask(&["10", "10"]);
    assert_eq!(encode(&m2).counts, vec![0, 2, 2]);
    // 100 set pixels: 100 = 0b11_00100 → groups 4 (with "more", 4 | 32 = 36 → 'T') then 3.
    let full = mask(&["1111111111"; 10]);
    assert_eq!(encode(&full).counts, vec![0, 100]);
    assert_eq!(counts_to_string(&[0, 100]), "0T3");
    // From the fourth count on, the difference to the count two before: 2 − 3 = −1 is the
    // single group 31 ('O', sign bit set, no "more").
    assert_eq!(counts_to_string(&[5, 3, 7, 2]), "537O");
    assert_eq!(counts_from_string("537O").unwrap(), vec![5, 3, 7, 2]);
    assert_eq!(counts_from_string("0T3").unwrap(), vec![0, 100]);
    // Decoding the hand-made example gives the hand-made mask.
    let back = decode(&Rle {
        height: 2,
        width: 3,
        counts: counts_from_string("231").unwrap(),
    })
    .unwrap();
    assert_eq!(back, m);
    // The JSON form, compressed and plain.
    let j: RleJson = serde_json::from_str(r#"{"size": [2, 3], "counts": "231"}"#).unwrap();
    assert_eq!(j.to_mask().unwrap(), m);
    let j: RleJson = serde_json::from_str(r#"{"size": [2, 3], "counts": [2, 3, 1]}"#).unwrap();
    assert_eq!(j.to_mask().unwrap(), m);
    // Counts that do not cover the image, and foreign characters, are errors.
    assert!(decode(&Rle {
        height: 2,
        width: 3,
        counts: vec![2, 3]
    })
    .is_err());
    assert!(counts_from_string("2 3").is_err());
    assert!(RleJson {
        size: [2, 3],
        counts: RleCounts::Compressed("23".into())
    }
    .to_mask()
    .is_err());
}

#[test]
fn rle_round_trips_random_masks() {
    let mut rng = StdRng::seed_from_u64(3);
    for case in 0..200 {
        let (w, h) = (rng.random_range(1..40), rng.random_range(1..40));
        let p: f64 = rng.random_range(0.0..1.0);
        let m = Mask {
            width: w,
            height: h,
            data: (0..w * h).map(|_| rng.random_bool(p)).collect(),
        };
        let j = RleJson::from_mask(&m);
        let text = serde_json::to_string(&j).unwrap();
        let back: RleJson = serde_json::from_str(&text).unwrap();
        assert_eq!(back.to_mask().unwrap(), m, "case {case}");
    }
}

fn dataset(name: &str) -> PathBuf {
    let root = std::env::temp_dir().join(format!("ipose-det-file-{}-{name}", std::process::id()));
    let _ = std::fs::remove_dir_all(&root);
    let cfg = SynthConfig {
        scenes: 1,
        images_per_scene: 2,
        objects_per_scene: [3, 3],
        seed: 9,
        ..Default::default()
    };
    generate(
        &root,
        "test",
        &builtin_models(),
        &Backgrounds::load(None).unwrap(),
        &cfg,
        &|_, _| {},
    )
    .unwrap();
    root
}

#[test]
fn detections_files_round_trip_and_bad_ones_name_the_entry() {
    let root = dataset("files");
    let ds = BopDataset::open(&root, "test").unwrap();
    let mut recs = Vec::new();
    let mut masks = Vec::new();
    for &(si, im) in &ds.images() {
        let s = &ds.scenes[si];
        for (gi, g) in s.gt[&im].iter().enumerate() {
            let m = s.load_mask(im, gi, true).unwrap();
            recs.push(DetectionRecord::new(
                s.scene_id, im, g.obj_id, 0.9, &m, 0.01,
            ));
            masks.push((s.scene_id, im, g.obj_id, m));
        }
    }
    let p = root.join("dets.json");
    write_detections(&p, &recs).unwrap();
    let set = DetectionSet::load(&p).unwrap();
    for (sid, im, obj, m) in &masks {
        let dets = set.image(*sid, *im, m.width, m.height).unwrap();
        assert!(dets.iter().any(|d| d.obj_id == *obj && d.mask == *m));
        let [x, y, w, h] = m.bbox();
        assert!(dets
            .iter()
            .any(|d| d.bbox == [x as f32, y as f32, (x + w) as f32, (y + h) as f32]));
    }
    // An image the file does not list has no detections; a mask of another size is an error.
    assert!(set.image(7, 7, 640, 480).unwrap().is_empty());
    let (sid, im, _, _) = &masks[0];
    let e = set.image(*sid, *im, 320, 240).unwrap_err().to_string();
    assert!(e.contains("dets.json") && e.contains("640×480"), "{e}");
    // A corrupt RLE names the file and the entry.
    let mut bad = recs.clone();
    bad[1].segmentation = Some(RleJson {
        size: [480, 640],
        counts: RleCounts::Compressed("0T3".into()),
    });
    write_detections(&p, &bad).unwrap();
    let e = DetectionSet::load(&p).unwrap_err().to_string();
    assert!(e.contains("dets.json") && e.contains("entry 1"), "{e}");
    let _ = std::fs::remove_dir_all(&root);
}

#[test]
fn eval_with_a_detections_file_gives_the_results_of_its_masks() {
    let root = dataset("eval");
    let ds = BopDataset::open(&root, "test").unwrap();
    // A detections file holding the GT visible masks (and a false positive of each object
    // in a corner): seg=detections must give seg=gt's poses and perfect box and mask AP.
    let mut recs = Vec::new();
    for &(si, im) in &ds.images() {
        let s = &ds.scenes[si];
        for (gi, g) in s.gt[&im].iter().enumerate() {
            let m = s.load_mask(im, gi, true).unwrap();
            recs.push(DetectionRecord::new(s.scene_id, im, g.obj_id, 0.9, &m, 0.0));
            let mut fp = Mask::new(m.width, m.height);
            for y in 0..10 {
                for x in 0..10 {
                    fp.data[(y * m.width + x) as usize] = true;
                }
            }
            recs.push(DetectionRecord::new(
                s.scene_id, im, g.obj_id, 0.1, &fp, 0.0,
            ));
        }
    }
    let p = root.join("gt_dets.json");
    write_detections(&p, &recs).unwrap();
    let eval = |seg: &str, out: &str, extra: &[&str]| -> serde_json::Value {
        let o = Command::new(env!("CARGO_BIN_EXE_ipose"))
            .args(["eval", "--dataset", root.to_str().unwrap(), "--seg", seg])
            .args(["--coords", "gt", "--stages", "ransac", "--overlays", "0"])
            .args(["--out", root.join(out).to_str().unwrap()])
            .args(extra)
            .output()
            .unwrap();
        assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
        serde_json::from_slice(&std::fs::read(root.join(out).join("metrics.json")).unwrap())
            .unwrap()
    };
    let gt = eval("gt", "gt", &[]);
    let det = eval("detections", "det", &["--detections", p.to_str().unwrap()]);
    // A detection's pose is seeded by the detection (as `ipose predict` seeds it), a GT mask's
    // by the GT instance: the RANSAC draws differ, the poses agree to rounding.
    let (a, b) = (&gt["summary"]["average"], &det["summary"]["average"]);
    for k in ["instances", "add", "proj5", "proj10"] {
        assert_eq!(
            a[k], b[k],
            "seg=detections ≠ seg=gt with GT masks: {k}: {a} vs {b}"
        );
    }
    for k in ["ar_mssd", "ar_mspd"] {
        let (x, y) = (a[k].as_f64().unwrap(), b[k].as_f64().unwrap());
        assert!((x - y).abs() < 0.05, "{k}: {x} vs {y}");
    }
    assert!(gt["summary"]["average"]["instances"].as_u64().unwrap() > 2);
    let ap = &det["detection_ap50"];
    assert!(ap["mean_mask_ap50"].as_f64().unwrap() > 0.999, "{ap}");
    assert!(ap["mean_box_ap50"].as_f64().unwrap() > 0.999, "{ap}");
    // The detections eval writes are the file it read, in the same format.
    let written = DetectionSet::load(&root.join("det/detections.json")).unwrap();
    let read = DetectionSet::load(&p).unwrap();
    assert_eq!(
        written.by_image.values().map(|v| v.len()).sum::<usize>(),
        read.by_image.values().map(|v| v.len()).sum::<usize>()
    );
    // ablate --detections adds seg=detections rows, equal to the seg=gt rows here.
    std::fs::write(
        root.join("ablate.toml"),
        "seg = [\"gt\"]\ncoords = [\"gt\"]\nrgbd_stages = [\"ransac\"]\nrgb = false\n",
    )
    .unwrap();
    let o = Command::new(env!("CARGO_BIN_EXE_ipose"))
        .args(["ablate", "--dataset", root.to_str().unwrap()])
        .args(["--config", root.join("ablate.toml").to_str().unwrap()])
        .args(["--detections", p.to_str().unwrap()])
        .args(["--out", root.join("ablate").to_str().unwrap()])
        .output()
        .unwrap();
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let t: serde_json::Value =
        serde_json::from_slice(&std::fs::read(root.join("ablate/ablation.json")).unwrap()).unwrap();
    let rows = t["rows"].as_array().unwrap();
    assert_eq!(rows.len(), 2, "{rows:?}");
    assert!(rows[1]["variant"]
        .as_str()
        .unwrap()
        .contains("seg=detections"));
    assert_eq!(rows[0]["values"], rows[1]["values"]);
    // Asking for the source without a file is an error, not a table of zeros.
    let o = Command::new(env!("CARGO_BIN_EXE_ipose"))
        .args([
            "eval",
            "--dataset",
            root.to_str().unwrap(),
            "--seg",
            "detections",
        ])
        .output()
        .unwrap();
    assert!(!o.status.success());
    assert!(String::from_utf8_lossy(&o.stderr).contains("--detections FILE"));
    let _ = std::fs::remove_dir_all(&root);
}
