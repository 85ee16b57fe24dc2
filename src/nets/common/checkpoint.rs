//! Checkpoints shared by the networks: weights (`VarMap` tensors, safetensors), Adam state and
//! a JSON sidecar, written **as a set**.
//!
//! A set `STEM` in a folder is `STEM.safetensors`, `STEM.optim.safetensors`, `STEM.json` and
//! `STEM.manifest.json`, the manifest naming the step and each file's size and FNV-1a hash.
//! A save writes the new files beside the old ones as `FILE.partial` (flushed to disk), then
//! commits by renaming `STEM.commit.json` into place, then renames the partial files over the
//! old ones and finally the commit file over the manifest. So after a kill at any point a
//! reader sees either the old complete set (no commit file: the partial files are deleted) or
//! the new one (a commit file: the remaining renames are finished first); [`recover`] does
//! that and every load calls it. A set whose files do not match its manifest (changed by hand,
//! or mixed from different runs by an older ipose) is refused with a message saying what to do.
//! Files are created with the process's default permissions, like every other output.

use std::io::Write;
use std::path::{Path, PathBuf};

use anyhow::{bail, Context, Result};
use serde::de::DeserializeOwned;
use serde::{Deserialize, Serialize};

use crate::nets::common::adam::Adam;

/// Suffix of a file written but not yet committed.
const PARTIAL: &str = "partial";
/// Version of the manifest layout.
const MANIFEST_FORMAT: u32 = 1;

/// Optimiser state written beside the weights.
pub trait OptimizerState {
    /// The state as safetensors bytes.
    fn state_bytes(&self) -> Result<Vec<u8>>;
}

impl OptimizerState for Adam {
    fn state_bytes(&self) -> Result<Vec<u8>> {
        self.state_bytes()
    }
}

/// One file of a set as the manifest records it.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct ManifestEntry {
    /// File name inside the checkpoint folder.
    pub name: String,
    pub bytes: u64,
    /// FNV-1a 64 of the contents, hex.
    pub fnv1a64: String,
}

/// What `STEM.manifest.json` holds.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Manifest {
    pub format: u32,
    /// Training step of the set.
    pub step: u64,
    pub files: Vec<ManifestEntry>,
}

/// FNV-1a, 64 bit: a fast consistency check, not a cryptographic hash.
pub fn fnv1a64(bytes: &[u8]) -> u64 {
    let mut h: u64 = 0xcbf2_9ce4_8422_2325;
    for &b in bytes {
        h ^= b as u64;
        h = h.wrapping_mul(0x0000_0100_0000_01b3);
    }
    h
}

/// The files of a checkpoint set.
#[derive(Debug, Clone)]
pub struct CheckpointSet {
    pub dir: PathBuf,
    pub weights: PathBuf,
    pub sidecar: PathBuf,
    pub optim: PathBuf,
}

impl CheckpointSet {
    /// The set of `(weights, sidecar, optimiser)` paths, all in one folder.
    pub fn new(paths: &(PathBuf, PathBuf, PathBuf)) -> Self {
        let (w, j, o) = paths;
        let dir = match w.parent() {
            Some(p) if !p.as_os_str().is_empty() => p.to_path_buf(),
            _ => PathBuf::from("."),
        };
        Self {
            dir,
            weights: w.clone(),
            sidecar: j.clone(),
            optim: o.clone(),
        }
    }
    fn stem(&self) -> String {
        let n = file_name(&self.weights);
        n.strip_suffix(".safetensors").unwrap_or(&n).to_string()
    }
    pub fn manifest(&self) -> PathBuf {
        self.dir.join(format!("{}.manifest.json", self.stem()))
    }
    fn commit(&self) -> PathBuf {
        self.dir.join(format!("{}.commit.json", self.stem()))
    }
    fn files(&self) -> [&PathBuf; 3] {
        [&self.weights, &self.optim, &self.sidecar]
    }
}

fn file_name(p: &Path) -> String {
    p.file_name()
        .map(|n| n.to_string_lossy().into_owned())
        .unwrap_or_default()
}

fn partial(p: &Path) -> PathBuf {
    let mut s = p.as_os_str().to_owned();
    s.push(format!(".{PARTIAL}"));
    PathBuf::from(s)
}

fn write_synced(path: &Path, bytes: &[u8]) -> Result<()> {
    let mut f =
        std::fs::File::create(path).with_context(|| format!("writing {}", path.display()))?;
    f.write_all(bytes)
        .and_then(|_| f.sync_all())
        .with_context(|| format!("writing {}", path.display()))
}

fn rename(from: &Path, to: &Path) -> Result<()> {
    std::fs::rename(from, to)
        .with_context(|| format!("renaming {} to {}", from.display(), to.display()))
}

/// Where a save stops early; only for tests that simulate a kill.
#[doc(hidden)]
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum StopAfter {
    Never,
    /// The partial files are written, nothing is committed.
    Partials,
    /// The commit file is in place, no file renamed yet.
    Commit,
    /// The commit file is in place and the weights renamed.
    FirstRename,
}

/// Serialises a VarMap's tensors as safetensors bytes (what `VarMap::save` writes).
pub fn varmap_bytes(vm: &candle_nn::VarMap) -> Result<Vec<u8>> {
    let data = vm.data().lock().unwrap();
    let tensors: Vec<(String, candle_core::Tensor)> = data
        .iter()
        .map(|(k, v)| (k.clone(), v.as_tensor().clone()))
        .collect();
    Ok(safetensors::serialize(tensors, None)?)
}

/// Writes weights, optimiser state and sidecar of `step` into the set's folder as one set.
pub fn save<M: Serialize>(
    paths: &(PathBuf, PathBuf, PathBuf),
    vm: &candle_nn::VarMap,
    optim: &dyn OptimizerState,
    meta: &M,
    step: u64,
) -> Result<()> {
    let set = CheckpointSet::new(paths);
    let files = [
        varmap_bytes(vm)?,
        optim.state_bytes()?,
        serde_json::to_string_pretty(meta)?.into_bytes(),
    ];
    write_set(&set, &files, step, StopAfter::Never)
}

/// The save protocol (see the module docs) for `[weights, optimiser, sidecar]` bytes.
#[doc(hidden)]
pub fn write_set(
    set: &CheckpointSet,
    files: &[Vec<u8>; 3],
    step: u64,
    stop: StopAfter,
) -> Result<()> {
    std::fs::create_dir_all(&set.dir).with_context(|| format!("creating {}", set.dir.display()))?;
    recover(set)?;
    let mut entries = Vec::new();
    for (path, bytes) in set.files().into_iter().zip(files) {
        write_synced(&partial(path), bytes)?;
        entries.push(ManifestEntry {
            name: file_name(path),
            bytes: bytes.len() as u64,
            fnv1a64: format!("{:016x}", fnv1a64(bytes)),
        });
    }
    if stop == StopAfter::Partials {
        return Ok(());
    }
    let manifest = Manifest {
        format: MANIFEST_FORMAT,
        step,
        files: entries,
    };
    let commit = set.commit();
    write_synced(
        &partial(&commit),
        serde_json::to_string_pretty(&manifest)?.as_bytes(),
    )?;
    rename(&partial(&commit), &commit)?;
    if stop == StopAfter::Commit {
        return Ok(());
    }
    for (i, path) in set.files().into_iter().enumerate() {
        rename(&partial(path), path)?;
        if i == 0 && stop == StopAfter::FirstRename {
            return Ok(());
        }
    }
    rename(&commit, &set.manifest())
}

/// Brings a set interrupted by a kill back to a complete one: finishes a committed save, or
/// deletes the files of an uncommitted one (and temp files of older ipose versions).
pub fn recover(set: &CheckpointSet) -> Result<()> {
    let commit = set.commit();
    if commit.exists() {
        let m: Manifest = read_json(&commit)?;
        if m.files.len() != 3 {
            bail!("{}: a commit file must name 3 files", commit.display());
        }
        for path in set.files() {
            let p = partial(path);
            if p.exists() {
                rename(&p, path)?;
            }
        }
        rename(&commit, &set.manifest())?;
    }
    let _ = std::fs::remove_file(partial(&commit));
    for path in set.files() {
        let _ = std::fs::remove_file(partial(path));
    }
    // Leftovers of the per-file temp names used before sets were introduced.
    for path in [&set.weights, &set.optim] {
        let _ = std::fs::remove_file(path.with_extension("tmp.safetensors"));
    }
    Ok(())
}

/// Recovers the set, then checks its files against the manifest. Returns the manifest's step,
/// or `None` for a set written before manifests existed (accepted with a warning).
pub fn verify(set: &CheckpointSet) -> Result<Option<u64>> {
    recover(set)?;
    let mpath = set.manifest();
    if !mpath.exists() {
        if set.weights.exists() {
            static WARNED: std::sync::Mutex<Vec<PathBuf>> = std::sync::Mutex::new(Vec::new());
            let mut warned = WARNED.lock().unwrap_or_else(|e| e.into_inner());
            if warned.contains(&set.weights) {
                return Ok(None);
            }
            warned.push(set.weights.clone());
            eprintln!(
                "warning: {} has no manifest (written by an older ipose): its files cannot be \
                 checked as one set",
                set.weights.display()
            );
            return Ok(None);
        }
        bail!("{}: no such checkpoint", set.weights.display());
    }
    let m: Manifest = read_json(&mpath)?;
    if m.format != MANIFEST_FORMAT {
        bail!(
            "{}: manifest format {} is not {MANIFEST_FORMAT}",
            mpath.display(),
            m.format
        );
    }
    let advice = format!(
        "delete the {}.* files in {} and train again, or restore the whole set from a backup",
        set.stem(),
        set.dir.display()
    );
    for path in set.files() {
        let name = file_name(path);
        let Some(e) = m.files.iter().find(|e| e.name == name) else {
            bail!("{}: does not name {name}; {advice}", mpath.display());
        };
        let bytes = std::fs::read(path).with_context(|| {
            format!(
                "{}: the checkpoint set of step {} lacks {}; {advice}",
                mpath.display(),
                m.step,
                path.display()
            )
        })?;
        if bytes.len() as u64 != e.bytes || format!("{:016x}", fnv1a64(&bytes)) != e.fnv1a64 {
            bail!(
                "inconsistent checkpoint set: {} is not the file of step {} that {} names \
                 (changed or from another save); {advice}",
                path.display(),
                m.step,
                mpath.display()
            );
        }
    }
    Ok(Some(m.step))
}

fn read_json<M: DeserializeOwned>(path: &Path) -> Result<M> {
    let text =
        std::fs::read_to_string(path).with_context(|| format!("reading {}", path.display()))?;
    serde_json::from_str(&text).with_context(|| format!("parsing {}", path.display()))
}

/// Reads a sidecar, with errors naming the file.
/// Deserialises a run's config from a sidecar, where each key of `net_keys` missing from its
/// `net` table means `false` (an option added after the sidecar was written: the network it
/// describes lacks it, whatever the default for new configs).
pub fn config_with_legacy_net_keys<'de, D, C>(
    d: D,
    net_keys: &[&str],
) -> std::result::Result<C, D::Error>
where
    D: serde::Deserializer<'de>,
    C: DeserializeOwned,
{
    let mut v = serde_json::Value::deserialize(d)?;
    let Some(obj) = v.as_object_mut() else {
        return Err(serde::de::Error::custom("the config is not a JSON object"));
    };
    let net = obj
        .entry("net")
        .or_insert_with(|| serde_json::Value::Object(Default::default()));
    if let Some(net) = net.as_object_mut() {
        for key in net_keys {
            net.entry(*key).or_insert(serde_json::Value::Bool(false));
        }
    }
    serde_json::from_value(v).map_err(serde::de::Error::custom)
}

pub fn read_meta<M: DeserializeOwned>(path: &Path) -> Result<M> {
    read_json(path)
}

/// Verifies the set and reads its sidecar; the sidecar's `step` must be the manifest's.
pub fn open_set<M: DeserializeOwned>(
    paths: &(PathBuf, PathBuf, PathBuf),
    step_of: impl Fn(&M) -> u64,
) -> Result<M> {
    let set = CheckpointSet::new(paths);
    let step = verify(&set)?;
    let meta: M = read_meta(&set.sidecar)?;
    if let Some(s) = step {
        if step_of(&meta) != s {
            bail!(
                "inconsistent checkpoint set: {} is of step {} but {} names step {s}",
                set.sidecar.display(),
                step_of(&meta),
                set.manifest().display()
            );
        }
    }
    Ok(meta)
}

/// Loads weights into an initialised VarMap, with errors naming the file.
pub fn load_weights(vm: &mut candle_nn::VarMap, path: &Path) -> Result<()> {
    vm.load(path)
        .with_context(|| format!("loading {}", path.display()))
}
