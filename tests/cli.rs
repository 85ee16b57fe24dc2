//! The binary as a user runs it: an LM-O object name trains from a clean folder with no files
//! outside it, `--objects` restricts what eval scores, a missing network is an error, not
//! a table of zeros, and a missing dataset an error that names it and says why once.

use std::path::{Path, PathBuf};
use std::process::Command;

use ipose::data::builtin::builtin_models;
use ipose::data::synth::{generate, Backgrounds, SynthConfig};

fn ipose() -> Command {
    Command::new(env!("CARGO_BIN_EXE_ipose"))
}

fn temp(name: &str) -> PathBuf {
    let d = std::env::temp_dir().join(format!("ipose-cli-{}-{name}", std::process::id()));
    let _ = std::fs::remove_dir_all(&d);
    std::fs::create_dir_all(&d).unwrap();
    d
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
save_every = 2
[stream]
workers = 1
"#;

#[test]
fn an_lmo_name_trains_in_a_clean_folder() {
    let dir = temp("lmo-name");
    std::fs::write(dir.join("tiny.toml"), TINY).unwrap();
    let out = ipose()
        .current_dir(&dir)
        .args([
            "train",
            "--object",
            "ape",
            "--steps",
            "2",
            "--config",
            "tiny.toml",
        ])
        .output()
        .unwrap();
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(
        out.status.success(),
        "ipose train --object ape failed: {err}"
    );
    assert!(dir.join("checkpoints/ape_rgb.safetensors").exists());
    let report: serde_json::Value = serde_json::from_slice(&out.stdout).unwrap();
    assert_eq!(report["object"], "ape");
    assert_eq!(report["steps"], 2);
    // With output to a pipe, progress comes as plain lines.
    assert!(err.contains("train: "), "no plain progress lines in: {err}");
    // Validating on a dataset whose object 1 is another object is refused, not scored.
    dataset(&dir.join("builtin"));
    let out = ipose()
        .current_dir(&dir)
        .args([
            "train",
            "--object",
            "ape",
            "--steps",
            "1",
            "--config",
            "tiny.toml",
        ])
        .args(["--val-dataset", "builtin"])
        .output()
        .unwrap();
    assert!(!out.status.success(), "ape validated on another object 1");
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(err.contains("object id 1 is 'pebble'"), "{err}");
    let _ = std::fs::remove_dir_all(&dir);
}

fn dataset(dir: &Path) {
    let cfg = SynthConfig {
        scenes: 1,
        images_per_scene: 3,
        objects_per_scene: [3, 3],
        seed: 2,
        ..Default::default()
    };
    generate(
        dir,
        "test",
        &builtin_models(),
        &Backgrounds::load(None).unwrap(),
        &cfg,
        &|_, _| {},
    )
    .unwrap();
}

#[test]
fn objects_restrict_eval_and_missing_networks_are_errors() {
    let dir = temp("objects");
    dataset(&dir);
    let eval = |objects: Option<&str>, coords: &str, out: &str| {
        let mut c = ipose();
        c.current_dir(&dir).args([
            "eval",
            "--dataset",
            ".",
            "--modality",
            "rgb",
            "--seg",
            "gt",
            "--coords",
            coords,
            "--overlays",
            "0",
            "--out",
            out,
            "--checkpoints",
            "none",
        ]);
        if let Some(o) = objects {
            c.args(["--objects", o]);
        }
        c.output().unwrap()
    };
    let ids = |out: &str| -> Vec<u64> {
        let m: serde_json::Value =
            serde_json::from_slice(&std::fs::read(dir.join(out).join("metrics.json")).unwrap())
                .unwrap();
        m["instances"]
            .as_array()
            .unwrap()
            .iter()
            .map(|r| r["obj_id"].as_u64().unwrap())
            .collect()
    };
    let all = eval(None, "gt", "all");
    assert!(
        all.status.success(),
        "{}",
        String::from_utf8_lossy(&all.stderr)
    );
    let all_ids = ids("all");
    assert!(
        all_ids.iter().any(|&i| i != all_ids[0]),
        "the dataset should hold several objects"
    );
    let one = eval(Some(&all_ids[0].to_string()), "gt", "one");
    assert!(
        one.status.success(),
        "{}",
        String::from_utf8_lossy(&one.stderr)
    );
    let one_ids = ids("one");
    assert!(
        !one_ids.is_empty() && one_ids.iter().all(|&i| i == all_ids[0]),
        "{one_ids:?}"
    );
    assert_eq!(
        one_ids.len(),
        all_ids.iter().filter(|&&i| i == all_ids[0]).count()
    );
    // Unknown object: an error that lists the known ones.
    let bad = eval(Some("nosuch"), "gt", "bad");
    assert!(!bad.status.success());
    assert!(String::from_utf8_lossy(&bad.stderr).contains("unknown object 'nosuch'"));
    // Networks that are not there: a non-zero exit that says which, not a table of zeros.
    let net = eval(None, "net", "net");
    assert!(
        !net.status.success(),
        "eval --coords net without networks exited 0"
    );
    let msg = String::from_utf8_lossy(&net.stderr);
    assert!(msg.contains("no rgb coordinate network"), "{msg}");
    // A dataset that is not there: the error names the folder and says why, once.
    let gone = ipose()
        .current_dir(&dir)
        .args([
            "eval",
            "--dataset",
            "no_such_dataset",
            "--seg",
            "gt",
            "--coords",
            "gt",
        ])
        .output()
        .unwrap();
    assert!(!gone.status.success());
    let msg = String::from_utf8_lossy(&gone.stderr);
    assert!(msg.contains("no_such_dataset"), "{msg}");
    assert!(
        msg.matches("os error 2").count() == 1,
        "the cause should be said once: {msg}"
    );
    let _ = std::fs::remove_dir_all(&dir);
}

#[test]
fn synth_refuses_to_mix_into_a_used_folder() {
    let dir = temp("synth-used");
    let run = |extra: &[&str]| {
        ipose()
            .current_dir(&dir)
            .args(["synth", "--out", "ds", "--scenes", "1", "--images", "1"])
            .args(extra)
            .output()
            .unwrap()
    };
    assert!(run(&[]).status.success());
    let again = run(&[]);
    assert!(
        !again.status.success(),
        "a second synth into the same split succeeded"
    );
    assert!(String::from_utf8_lossy(&again.stderr).contains("--overwrite"));
    // Another split of the same models is fine; other models are not.
    assert!(run(&["--split", "test"]).status.success());
    assert!(!run(&["--split", "val", "--models", "lmo"]).status.success());
    // --overwrite replaces the split: exactly one image is left.
    assert!(run(&["--overwrite"]).status.success());
    let imgs = std::fs::read_dir(dir.join("ds/train/000000/rgb"))
        .unwrap()
        .count();
    assert_eq!(imgs, 1);
    let _ = std::fs::remove_dir_all(&dir);
}

/// Rounds to `digits` significant digits, as BOP's published `scene_gt.json` files are.
fn round_sig(v: f64, digits: i32) -> f64 {
    if v == 0.0 {
        return 0.0;
    }
    let scale = 10f64.powi(digits - 1 - v.abs().log10().floor() as i32);
    (v * scale).round() / scale
}

#[test]
fn rotations_rounded_as_bop_stores_them_score_as_the_exact_ones() {
    let dir = temp("rounded");
    dataset(&dir);
    let eval = |out: &str| {
        let o = ipose()
            .current_dir(&dir)
            .args(["eval", "--dataset", ".", "--modality", "rgbd"])
            .args(["--seg", "gt", "--coords", "gt", "--stages", "icp"])
            .args(["--overlays", "0", "--checkpoints", "none", "--out", out])
            .output()
            .unwrap();
        let err = String::from_utf8_lossy(&o.stderr).into_owned();
        assert!(o.status.success(), "eval failed: {err}");
        let m: serde_json::Value =
            serde_json::from_slice(&std::fs::read(dir.join(out).join("metrics.json")).unwrap())
                .unwrap();
        (m, err)
    };
    let (exact, exact_err) = eval("exact");
    assert!(!exact_err.contains("re-orthonormalised"), "{exact_err}");
    // Round every rotation to 4 significant digits (BOP's LM-O test set reaches 1.4e-2).
    let gt_path = dir.join("test/000000/scene_gt.json");
    let mut v: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(&gt_path).unwrap()).unwrap();
    let (mut n, mut worst) = (0usize, 0f64);
    for insts in v.as_object_mut().unwrap().values_mut() {
        for g in insts.as_array_mut().unwrap() {
            let r: Vec<f64> = g["cam_R_m2c"]
                .as_array()
                .unwrap()
                .iter()
                .map(|x| round_sig(x.as_f64().unwrap(), 4))
                .collect();
            let dev = ipose::base::pose::check_rotation(&r).unwrap();
            worst = worst.max(dev);
            n += 1;
            g["cam_R_m2c"] = serde_json::json!(r);
        }
    }
    assert!(
        worst > 1e-4,
        "rounding should move the rotations: {worst:.2e}"
    );
    // A rotation off by ~1e-2 (BOP's LM-O reaches 1.4e-2) is read too.
    let first = &mut v.as_object_mut().unwrap().values_mut().next().unwrap()[0]["cam_R_m2c"];
    let mut r: Vec<f64> = first
        .as_array()
        .unwrap()
        .iter()
        .map(|x| x.as_f64().unwrap())
        .collect();
    for x in r.iter_mut().take(3) {
        *x *= 1.008;
    }
    worst = worst.max(ipose::base::pose::check_rotation(&r).unwrap());
    assert!(worst > 7e-3, "{worst:.2e}");
    *first = serde_json::json!(r);
    std::fs::write(&gt_path, serde_json::to_string(&v).unwrap()).unwrap();
    let (rounded, err) = eval("rounded");
    assert!(
        err.contains("scene_gt.json") && err.contains(&format!("of {n} rotations")),
        "no note of the re-orthonormalised rotations in: {err}"
    );
    assert!(
        err.contains("re-orthonormalised") && err.contains(&format!("{worst:.2e}")),
        "{err}"
    );
    // The same instances are scored the same way; the errors move by rounding only.
    let (a, b) = (
        exact["instances"].as_array().unwrap(),
        rounded["instances"].as_array().unwrap(),
    );
    assert_eq!(a.len(), b.len());
    assert!(!a.is_empty());
    for (x, y) in a.iter().zip(b) {
        assert_eq!(x["correct"]["add"], y["correct"]["add"], "{x} vs {y}");
        assert_eq!(x["correct"]["proj5"], y["correct"]["proj5"], "{x} vs {y}");
        let (ex, ey) = (
            x["errors"]["add"].as_f64().unwrap(),
            y["errors"]["add"].as_f64().unwrap(),
        );
        assert!((ex - ey).abs() < 2.0, "ADD {ex} mm against {ey} mm");
    }
    let (sa, sb) = (&exact["summary"]["average"], &rounded["summary"]["average"]);
    for k in ["instances", "add", "proj5", "proj10"] {
        assert_eq!(sa[k], sb[k], "{k}: {sa} vs {sb}");
    }
    for k in ["ar_mssd", "ar_mspd"] {
        let (x, y) = (sa[k].as_f64().unwrap(), sb[k].as_f64().unwrap());
        assert!((x - y).abs() < 0.02, "{k}: {x} vs {y}");
    }
    // Beyond the tolerance (a matrix scaled by 5%) it stays an error naming the instance.
    let first = &mut v.as_object_mut().unwrap().values_mut().next().unwrap()[0]["cam_R_m2c"];
    let scaled: Vec<f64> = first
        .as_array()
        .unwrap()
        .iter()
        .map(|x| x.as_f64().unwrap() * 1.05)
        .collect();
    *first = serde_json::json!(scaled);
    std::fs::write(&gt_path, serde_json::to_string(&v).unwrap()).unwrap();
    let o = ipose()
        .current_dir(&dir)
        .args(["eval", "--dataset", ".", "--seg", "gt", "--coords", "gt"])
        .args(["--checkpoints", "none", "--out", "bad"])
        .output()
        .unwrap();
    let err = String::from_utf8_lossy(&o.stderr);
    assert!(!o.status.success());
    assert!(
        err.contains("scene_gt.json")
            && err.contains("instance 0")
            && err.contains("not a rotation"),
        "{err}"
    );
    let _ = std::fs::remove_dir_all(&dir);
}

const TINY_SEG: &str = r#"
[net]
input_width = 64
input_height = 48
channels = [8, 8, 16, 16]
[train]
batch_size = 2
steps = 2
pool_size = 4
val_images = 2
val_every = 1000
save_every = 1000
warmup_steps = 1
[stream]
workers = 1
"#;

#[test]
fn minutes_is_the_budget_in_train_seg_and_the_synthetic_set_is_named_and_keyed() {
    let dir = temp("seg-budget");
    std::fs::write(dir.join("tiny.toml"), TINY_SEG).unwrap();
    let run = |extra: &[&str]| {
        let o = ipose()
            .current_dir(&dir)
            .args(["train-seg", "--config", "tiny.toml", "--checkpoints", "ck"])
            .args(extra)
            .output()
            .unwrap();
        let err = String::from_utf8_lossy(&o.stderr).into_owned();
        assert!(o.status.success(), "train-seg {extra:?} failed: {err}");
        let r: serde_json::Value = serde_json::from_slice(&o.stdout).unwrap();
        (r, err)
    };
    // 3 seconds: the config's 2 steps do not cap the time budget.
    let (r, err) = run(&["--minutes", "0.05"]);
    assert_eq!(r["stopped_by"], "time", "{r}");
    assert!(r["steps"].as_u64().unwrap() > 2, "{r}");
    assert!(r["train_seconds"].as_f64().unwrap() >= 3.0, "{r}");
    // The synthetic set is said, written under the checkpoints, never into the working folder.
    assert!(err.contains("ck/synth/"), "{err}");
    assert!(!dir.join("out").exists());
    let synth: Vec<_> = std::fs::read_dir(dir.join("ck/synth"))
        .unwrap()
        .map(|e| e.unwrap().file_name().to_string_lossy().into_owned())
        .collect();
    assert_eq!(synth.len(), 1, "{synth:?}");
    // An explicit --steps caps the budget, and the run says it ended early.
    let (r, err) = run(&["--minutes", "5", "--steps", "3"]);
    assert_eq!(r["steps"], 3);
    assert_eq!(r["stopped_by"], "steps");
    assert!(
        err.contains("the --steps cap") && err.contains("of 5 minutes"),
        "{err}"
    );
    assert!(
        err.contains("using the synthetic set"),
        "the set was not reused: {err}"
    );
    // Other models get their own set.
    run(&["--steps", "1", "--models", "lmo", "--objects", "ape"]);
    assert_eq!(std::fs::read_dir(dir.join("ck/synth")).unwrap().count(), 2);
    let _ = std::fs::remove_dir_all(&dir);
}
