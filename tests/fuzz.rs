//! Fuzzing the readers: valid PLY (ASCII and binary), OBJ, BOP JSON (`scene_camera`,
//! `scene_gt`, `scene_gt_info`, `models_info`, detections with COCO RLE masks), PNG (colour,
//! depth, mask) and checkpoint files
//! (weights, optimiser state, sidecar, manifest) are mutated at random (truncated, bytes
//! flipped, spans overwritten, inserted, deleted or repeated, numbers replaced by extreme
//! ones) and read back. Every reader must return an error or a valid value: no panic, no
//! input that takes seconds, no allocation beyond a fixed cap (a global allocator records the
//! largest request and refuses absurd ones).
//!
//! Seeded, so a failure names a case that can be replayed. `IPOSE_FUZZ_CASES=N` sets the cases
//! per format (default 60, a few seconds); the long run in the closing note used 5000.

use std::alloc::{GlobalAlloc, Layout, System};
use std::panic::{catch_unwind, AssertUnwindSafe};
use std::path::{Path, PathBuf};
use std::process::Command;
use std::sync::atomic::{AtomicUsize, Ordering};
use std::time::{Duration, Instant};

use ipose::base::modality::Modality;
use ipose::data::bop::BopScene;
use ipose::data::builtin::builtin_models;
use ipose::data::detections::{write_detections, DetectionRecord, DetectionSet};
use ipose::data::mesh::load_obj;
use ipose::data::model_info::parse_models_info;
use ipose::data::ply::parse_ply;
use ipose::data::synth::{generate, Backgrounds, SynthConfig};
use ipose::nets::coord::predict::CoordPredictor;
use ipose::nets::seg::predict::SegPredictor;
use rand::rngs::StdRng;
use rand::{Rng, SeedableRng};

/// Largest single allocation any reader may make on these small inputs.
const ALLOC_CAP: usize = 512 << 20;
/// Requests above this are refused outright (the process aborts, and the test fails).
const ALLOC_REFUSE: usize = 8 << 30;
/// Longest time one input may take.
const TIME_CAP: Duration = Duration::from_secs(5);

struct Capped;
static LARGEST: AtomicUsize = AtomicUsize::new(0);

// SAFETY: forwards to the system allocator; only records sizes and refuses absurd requests.
unsafe impl GlobalAlloc for Capped {
    unsafe fn alloc(&self, l: Layout) -> *mut u8 {
        if l.size() > ALLOC_REFUSE {
            return std::ptr::null_mut();
        }
        LARGEST.fetch_max(l.size(), Ordering::Relaxed);
        System.alloc(l)
    }
    unsafe fn dealloc(&self, p: *mut u8, l: Layout) {
        System.dealloc(p, l)
    }
    unsafe fn alloc_zeroed(&self, l: Layout) -> *mut u8 {
        if l.size() > ALLOC_REFUSE {
            return std::ptr::null_mut();
        }
        LARGEST.fetch_max(l.size(), Ordering::Relaxed);
        System.alloc_zeroed(l)
    }
    unsafe fn realloc(&self, p: *mut u8, l: Layout, new: usize) -> *mut u8 {
        if new > ALLOC_REFUSE {
            return std::ptr::null_mut();
        }
        LARGEST.fetch_max(new, Ordering::Relaxed);
        System.realloc(p, l, new)
    }
}

#[global_allocator]
static ALLOC: Capped = Capped;

const NUMBERS: [&str; 10] = [
    "0",
    "-1",
    "1e308",
    "-1e308",
    "4000000000",
    "18446744073709551615",
    "NaN",
    "nan",
    "1.5",
    "99999999999999999999999",
];

/// One random mutation of `b`.
fn mutate(b: &[u8], rng: &mut StdRng) -> Vec<u8> {
    let mut v = b.to_vec();
    let n = v.len().max(1);
    let span = |rng: &mut StdRng| {
        let a = rng.random_range(0..n);
        let len = rng.random_range(1..=64.min(n - a).max(1));
        (a, (a + len).min(v.len()))
    };
    match rng.random_range(0..7) {
        0 => v.truncate(rng.random_range(0..n)),
        1 => {
            for _ in 0..rng.random_range(1..=8) {
                if !v.is_empty() {
                    let i = rng.random_range(0..v.len());
                    v[i] ^= 1 << rng.random_range(0..8);
                }
            }
        }
        2 => {
            let (a, e) = span(rng);
            for x in &mut v[a..e] {
                *x = rng.random();
            }
        }
        3 => {
            let at = rng.random_range(0..=v.len());
            let ins: Vec<u8> = (0..rng.random_range(1..32)).map(|_| rng.random()).collect();
            v.splice(at..at, ins);
        }
        4 => {
            let (a, e) = span(rng);
            v.drain(a..e);
        }
        5 => {
            let (a, e) = span(rng);
            let rep: Vec<u8> = v[a..e].to_vec();
            for _ in 0..rng.random_range(1..4) {
                v.splice(e..e, rep.iter().cloned());
            }
        }
        _ => {
            // Replace a number (a run of digits, maybe signed or with a point) by an extreme one.
            let starts: Vec<usize> = (0..v.len())
                .filter(|&i| v[i].is_ascii_digit() && (i == 0 || !v[i - 1].is_ascii_digit()))
                .collect();
            if starts.is_empty() {
                v.truncate(n / 2);
            } else {
                let a = starts[rng.random_range(0..starts.len())];
                let mut e = a;
                while e < v.len() && (v[e].is_ascii_digit() || v[e] == b'.') {
                    e += 1;
                }
                let s = NUMBERS[rng.random_range(0..NUMBERS.len())];
                v.splice(a..e, s.bytes());
            }
        }
    }
    v
}

/// Counts of one harness run.
#[derive(Default)]
struct Tally {
    cases: usize,
    errors: usize,
    accepted: usize,
    failures: Vec<String>,
    slowest: Duration,
    largest_alloc: usize,
}

impl Tally {
    /// Runs `read` on one case; a panic, an over-long run or an oversized allocation fails it.
    fn case(&mut self, what: &str, seed: u64, read: impl FnOnce() -> Result<(), String>) {
        LARGEST.store(0, Ordering::Relaxed);
        let t = Instant::now();
        let r = catch_unwind(AssertUnwindSafe(read));
        let dt = t.elapsed();
        let big = LARGEST.load(Ordering::Relaxed);
        self.cases += 1;
        self.slowest = self.slowest.max(dt);
        self.largest_alloc = self.largest_alloc.max(big);
        match r {
            Ok(Ok(())) => self.accepted += 1,
            Ok(Err(_)) => self.errors += 1,
            Err(_) => self.failures.push(format!("{what} case {seed}: panicked")),
        }
        if dt > TIME_CAP {
            self.failures.push(format!(
                "{what} case {seed}: took {:.1} s",
                dt.as_secs_f64()
            ));
        }
        if big > ALLOC_CAP {
            self.failures.push(format!(
                "{what} case {seed}: allocated {} MiB at once",
                big >> 20
            ));
        }
    }
}

fn cases() -> u64 {
    std::env::var("IPOSE_FUZZ_CASES")
        .ok()
        .and_then(|v| v.parse().ok())
        .unwrap_or(60)
}

fn temp(name: &str) -> PathBuf {
    let d = std::env::temp_dir().join(format!("ipose-fuzz-{}-{name}", std::process::id()));
    let _ = std::fs::remove_dir_all(&d);
    std::fs::create_dir_all(&d).unwrap();
    d
}

fn copy_dir(from: &Path, to: &Path) {
    std::fs::create_dir_all(to).unwrap();
    for e in std::fs::read_dir(from).unwrap() {
        let e = e.unwrap();
        let p = e.path();
        if p.is_dir() {
            copy_dir(&p, &to.join(e.file_name()));
        } else {
            std::fs::copy(&p, to.join(e.file_name())).unwrap();
        }
    }
}

/// A small binary little-endian PLY: a tetrahedron with colours.
fn binary_ply() -> Vec<u8> {
    let mut b = b"ply\nformat binary_little_endian 1.0\nelement vertex 4\nproperty float x\n\
property float y\nproperty float z\nproperty uchar red\nproperty uchar green\nproperty uchar blue\n\
element face 4\nproperty list uchar int vertex_indices\nend_header\n"
        .to_vec();
    for (i, p) in [[0f32, 0., 0.], [50., 0., 0.], [0., 50., 0.], [0., 0., 50.]]
        .iter()
        .enumerate()
    {
        for c in p {
            b.extend(c.to_le_bytes());
        }
        b.extend([40 * i as u8, 200, 100]);
    }
    for f in [[0i32, 2, 1], [0, 1, 3], [0, 3, 2], [1, 2, 3]] {
        b.push(3);
        for i in f {
            b.extend(i.to_le_bytes());
        }
    }
    b
}

const OBJ: &str =
    "# cube\nv 0 0 0\nv 40 0 0\nv 40 40 0\nv 0 40 0\nv 0 0 40\nv 40 0 40\nv 40 40 40\n\
v 0 40 40\nvn 0 0 1\nvt 0 0\nvt 1 0\nvt 1 1\nf 1/1/1 2/2/1 3/3/1 4/1/1\nf 5 6 7\nf -1 -2 -3\n\
f 1 5 8 4\nf 2 3 7 6\n";

fn check_mesh(m: &ipose::data::Mesh) -> Result<(), String> {
    let n = m.vertices.len();
    if m.faces.iter().flatten().any(|&i| i as usize >= n)
        || m.vertices
            .iter()
            .any(|v| !v.coords.iter().all(|c| c.is_finite()))
    {
        return Err("invalid mesh accepted".into());
    }
    Ok(())
}

/// A small dataset (1 scene, 2 images) and tiny trained networks of one object.
fn fixtures(dir: &Path) -> (PathBuf, PathBuf) {
    let ds = dir.join("ds");
    let cfg = SynthConfig {
        scenes: 1,
        images_per_scene: 2,
        objects_per_scene: [2, 2],
        seed: 4,
        ..Default::default()
    };
    generate(
        &ds,
        "train",
        &builtin_models(),
        &Backgrounds::load(None).unwrap(),
        &cfg,
        &|_, _| {},
    )
    .unwrap();
    std::fs::write(
        dir.join("coord.toml"),
        "[net]\ninput_size = 32\nchannels = [4, 8, 8, 16, 16]\nfc = 16\n[train]\nbatch_size = 2\n\
val_size = 2\nwarmup_steps = 1\n[stream]\nworkers = 1\n",
    )
    .unwrap();
    std::fs::write(
        dir.join("seg.toml"),
        "[net]\ninput_width = 64\ninput_height = 48\nchannels = [4, 8, 8, 8]\n[train]\n\
pool_size = 2\nval_images = 1\nbatch_size = 2\n",
    )
    .unwrap();
    let ck = dir.join("ck");
    for args in [
        vec![
            "train",
            "--object",
            "pebble",
            "--steps",
            "1",
            "--config",
            "coord.toml",
        ],
        vec![
            "train-seg",
            "--dataset",
            "ds",
            "--steps",
            "1",
            "--config",
            "seg.toml",
        ],
    ] {
        let out = Command::new(env!("CARGO_BIN_EXE_ipose"))
            .current_dir(dir)
            .args(&args)
            .args(["--checkpoints", ck.to_str().unwrap()])
            .output()
            .unwrap();
        assert!(
            out.status.success(),
            "{args:?}: {}",
            String::from_utf8_lossy(&out.stderr)
        );
    }
    (ds, ck)
}

/// Loads every image, mask and depth of a scene folder.
fn read_scene(dir: &Path) -> Result<(), String> {
    let s = BopScene::load(dir).map_err(|e| e.to_string())?;
    for im in s.image_ids() {
        let f = s.load_frame(im).map_err(|e| e.to_string())?;
        if let Some(d) = &f.depth {
            if d.iter().any(|v| !v.is_finite() || *v < 0.0) {
                return Err("invalid depth accepted".into());
            }
        }
        for g in 0..s.gt.get(&im).map(|v| v.len()).unwrap_or(0) {
            for visib in [true, false] {
                s.load_mask(im, g, visib).map_err(|e| e.to_string())?;
            }
        }
    }
    Ok(())
}

fn run_harness(n: u64) -> Tally {
    let dir = temp("harness");
    let (ds, ck) = fixtures(&dir);
    let mut t = Tally::default();
    let rng_for = |what: &str, i: u64| {
        StdRng::seed_from_u64(
            i ^ what
                .bytes()
                .fold(0u64, |h, b| h.wrapping_mul(31) ^ b as u64),
        )
    };
    // Meshes.
    let ascii_ply = std::fs::read(ds.join("models/obj_000001.ply")).unwrap();
    for (what, base) in [("ascii PLY", ascii_ply), ("binary PLY", binary_ply())] {
        assert!(parse_ply(&base).is_ok(), "{what} fixture does not parse");
        for i in 0..n {
            let m = mutate(&base, &mut rng_for(what, i));
            t.case(what, i, || parse_ply(&m).and_then(|m| check_mesh(&m)));
        }
    }
    let obj = dir.join("m.obj");
    std::fs::write(&obj, OBJ).unwrap();
    assert!(load_obj(&obj).is_ok(), "OBJ fixture does not load");
    for i in 0..n {
        let m = mutate(OBJ.as_bytes(), &mut rng_for("OBJ", i));
        std::fs::write(&obj, &m).unwrap();
        t.case("OBJ", i, || {
            load_obj(&obj)
                .map_err(|e| e.to_string())
                .and_then(|m| check_mesh(&m))
        });
    }
    let info = std::fs::read(ds.join("models/models_info.json")).unwrap();
    for i in 0..n {
        let m = mutate(&info, &mut rng_for("models_info", i));
        t.case("models_info.json", i, || {
            let text = String::from_utf8_lossy(&m);
            parse_models_info(&text, Path::new("models_info.json"))
                .map(|_| ())
                .map_err(|e| e.to_string())
        });
    }
    // A scene's JSON and PNG files, one mutated at a time in a fresh copy.
    let scene = ds.join("train/000000");
    let s = BopScene::load(&scene).unwrap();
    let im = s.image_ids()[0];
    // A BOP detections file (COCO RLE masks) of that scene.
    let recs: Vec<DetectionRecord> = (0..s.gt[&im].len())
        .map(|g| {
            let m = s.load_mask(im, g, true).unwrap();
            DetectionRecord::new(0, im, s.gt[&im][g].obj_id, 0.5, &m, 0.1)
        })
        .collect();
    let dets = dir.join("detections.json");
    write_detections(&dets, &recs).unwrap();
    let orig = std::fs::read(&dets).unwrap();
    for i in 0..n {
        let m = mutate(&orig, &mut rng_for("detections", i));
        std::fs::write(&dets, &m).unwrap();
        t.case("detections.json", i, || {
            let set = DetectionSet::load(&dets).map_err(|e| e.to_string())?;
            for &(sid, iid) in set.by_image.keys() {
                set.image(sid, iid, 640, 480).map_err(|e| e.to_string())?;
            }
            Ok(())
        });
    }
    let files = [
        "scene_camera.json".to_string(),
        "scene_gt.json".into(),
        "scene_gt_info.json".into(),
        format!("rgb/{im:06}.png"),
        format!("depth/{im:06}.png"),
        format!("mask_visib/{im:06}_000000.png"),
    ];
    let work = dir.join("work/000000");
    copy_dir(&scene, &work);
    read_scene(&work).unwrap();
    for f in &files {
        let orig = std::fs::read(scene.join(f)).unwrap();
        for i in 0..n {
            let m = mutate(&orig, &mut rng_for(f, i));
            std::fs::write(work.join(f), &m).unwrap();
            t.case(f, i, || read_scene(&work));
        }
        std::fs::write(work.join(f), &orig).unwrap();
    }
    // Checkpoints: each file mutated, with the manifest (which must catch every change) and
    // without it (an older set: the parsers themselves must cope).
    let ck_files = [
        "pebble_rgb.safetensors",
        "pebble_rgb.optim.safetensors",
        "pebble_rgb.json",
        "pebble_rgb.manifest.json",
        "segnet_rgb.safetensors",
        "segnet_rgb.json",
        "segnet_rgb.manifest.json",
    ];
    let wck = dir.join("wck");
    for legacy in [false, true] {
        for f in ck_files {
            if legacy && f.ends_with("manifest.json") {
                continue;
            }
            let what = format!("{f}{}", if legacy { " (no manifest)" } else { "" });
            let orig = std::fs::read(ck.join(f)).unwrap();
            for i in 0..n {
                let _ = std::fs::remove_dir_all(&wck);
                copy_dir(&ck, &wck);
                if legacy {
                    for m in ["pebble_rgb.manifest.json", "segnet_rgb.manifest.json"] {
                        std::fs::remove_file(wck.join(m)).unwrap();
                    }
                }
                let m = mutate(&orig, &mut rng_for(&what, i));
                let changed = m != orig;
                std::fs::write(wck.join(f), &m).unwrap();
                let mut accepted = false;
                t.case(&what, i, || {
                    let r = if f.starts_with("segnet") {
                        SegPredictor::load(&wck, Modality::Rgb).map(|_| ())
                    } else {
                        CoordPredictor::load(&wck, "pebble", Modality::Rgb).map(|_| ())
                    };
                    accepted = r.is_ok();
                    r.map_err(|e| format!("{e:#}"))
                });
                // With a manifest, no changed weights or sidecar may be accepted.
                if !legacy && changed && accepted && !f.ends_with("manifest.json") {
                    t.failures.push(format!(
                        "{what} case {i}: a changed file passed the manifest"
                    ));
                }
            }
        }
    }
    let _ = std::fs::remove_dir_all(&dir);
    t
}

#[test]
fn mutated_files_give_errors_or_valid_values_never_panics() {
    let n = cases();
    let t0 = Instant::now();
    let t = run_harness(n);
    eprintln!(
        "fuzz: {} inputs in {:.1} s: {} errors, {} accepted, {} failures; slowest input {:.0} ms, \
         largest allocation {} KiB",
        t.cases,
        t0.elapsed().as_secs_f64(),
        t.errors,
        t.accepted,
        t.failures.len(),
        t.slowest.as_secs_f64() * 1e3,
        t.largest_alloc >> 10
    );
    assert!(
        t.failures.is_empty(),
        "{} failures, first: {:#?}",
        t.failures.len(),
        &t.failures[..t.failures.len().min(10)]
    );
    assert!(
        t.errors > 0 && t.accepted > 0,
        "the mutations exercised nothing"
    );
}
