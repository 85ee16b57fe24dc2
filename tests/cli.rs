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
