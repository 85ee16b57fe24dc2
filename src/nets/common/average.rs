//! Weight averaging along one run (stochastic weight averaging: Izmailov et al. 2018; for
//! domain generalisation, SWAD: Cha et al. 2021): snapshots of the weights written every few
//! steps late in a run, and their uniform mean as the network.
//!
//! A run's snapshots live beside its checkpoint set, in `STEM.snapshots/` (`STEM` the set's
//! weights file without `.safetensors`), one weights file per step, `step_00012291.safetensors`,
//! each written atomically. They hold the weights only (what `VarMap::save` writes), so any
//! window of them can be averaged after the run as well.

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

use anyhow::{bail, Context, Result};
use candle_core::{Device, Tensor};
use serde::{Deserialize, Serialize};

/// File-name prefix of a snapshot; the step follows, zero-padded to [`STEP_DIGITS`].
pub const SNAPSHOT_PREFIX: &str = "step_";
/// Digits of the step in a snapshot's name.
pub const STEP_DIGITS: usize = 8;

/// What a network's weights are the mean of (recorded in its sidecar).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
pub struct Averaged {
    /// First and last step averaged (inclusive).
    pub from_step: u64,
    pub to_step: u64,
    /// Snapshots averaged.
    pub snapshots: usize,
}

/// The snapshot folder of the set whose weights file is `weights`.
pub fn snapshot_dir(weights: &Path) -> PathBuf {
    let name = weights
        .file_name()
        .map(|n| n.to_string_lossy().into_owned())
        .unwrap_or_default();
    let stem = name.strip_suffix(".safetensors").unwrap_or(&name);
    weights.with_file_name(format!("{stem}.snapshots"))
}

/// The snapshot of `step` in `dir`.
pub fn snapshot_path(dir: &Path, step: u64) -> PathBuf {
    dir.join(format!(
        "{SNAPSHOT_PREFIX}{step:0width$}.safetensors",
        width = STEP_DIGITS
    ))
}

/// Writes the VarMap's weights as the snapshot of `step` in `dir` (atomically).
pub fn write_snapshot(vm: &candle_nn::VarMap, dir: &Path, step: u64) -> Result<PathBuf> {
    let path = snapshot_path(dir, step);
    let bytes = crate::nets::common::checkpoint::varmap_bytes(vm)?;
    crate::util::write_atomic(&path, &bytes)
        .with_context(|| format!("writing snapshot {}", path.display()))?;
    Ok(path)
}

/// The snapshots in `dir`, sorted by step (none when `dir` does not exist). Other files are
/// ignored.
pub fn list_snapshots(dir: &Path) -> Result<Vec<(u64, PathBuf)>> {
    if !dir.exists() {
        return Ok(Vec::new());
    }
    let mut out = Vec::new();
    for e in std::fs::read_dir(dir).with_context(|| format!("reading {}", dir.display()))? {
        let p = e
            .with_context(|| format!("reading {}", dir.display()))?
            .path();
        let name = p
            .file_name()
            .map(|n| n.to_string_lossy().into_owned())
            .unwrap_or_default();
        let step = name
            .strip_prefix(SNAPSHOT_PREFIX)
            .and_then(|r| r.strip_suffix(".safetensors"))
            .and_then(|s| s.parse::<u64>().ok());
        if let Some(s) = step {
            out.push((s, p));
        }
    }
    out.sort();
    Ok(out)
}

/// Deletes the snapshots in `dir` (a fresh run's snapshots must not mix with an earlier
/// run's); other files stay.
pub fn clear_snapshots(dir: &Path) -> Result<()> {
    for (_, p) in list_snapshots(dir)? {
        std::fs::remove_file(&p).with_context(|| format!("removing {}", p.display()))?;
    }
    Ok(())
}

/// The uniform mean of the weights files `paths` (summed in f64, so the mean does not
/// depend on the order beyond rounding). Every file must hold the same tensors with the same
/// shapes, all finite; the error names the file that does not.
pub fn mean_of(paths: &[PathBuf]) -> Result<BTreeMap<String, Tensor>> {
    let Some(first) = paths.first() else {
        bail!("no snapshots to average");
    };
    let mut sums: BTreeMap<String, (Vec<usize>, Vec<f64>)> = BTreeMap::new();
    for (i, p) in paths.iter().enumerate() {
        let ts = candle_core::safetensors::load(p, &Device::Cpu)
            .with_context(|| format!("reading snapshot {}", p.display()))?;
        if i > 0 && ts.len() != sums.len() {
            bail!(
                "snapshot {} holds {} tensors, {} holds {}",
                p.display(),
                ts.len(),
                first.display(),
                sums.len()
            );
        }
        for (name, t) in ts {
            let dims = t.dims().to_vec();
            let v: Vec<f32> = t
                .flatten_all()?
                .to_dtype(candle_core::DType::F32)?
                .to_vec1()
                .with_context(|| format!("snapshot {}: tensor {name}", p.display()))?;
            if v.iter().any(|x| !x.is_finite()) {
                bail!(
                    "snapshot {}: tensor {name} holds non-finite values",
                    p.display()
                );
            }
            match sums.get_mut(&name) {
                None if i == 0 => {
                    sums.insert(name, (dims, v.iter().map(|&x| x as f64).collect()));
                }
                None => bail!(
                    "snapshot {} holds tensor {name}, which {} lacks",
                    p.display(),
                    first.display()
                ),
                Some((d, s)) => {
                    if *d != dims {
                        bail!(
                            "snapshot {}: tensor {name} has shape {dims:?}, {} has {d:?}",
                            p.display(),
                            first.display()
                        );
                    }
                    for (a, b) in s.iter_mut().zip(&v) {
                        *a += *b as f64;
                    }
                }
            }
        }
    }
    let n = paths.len() as f64;
    sums.into_iter()
        .map(|(name, (dims, s))| {
            let v: Vec<f32> = s.iter().map(|x| (x / n) as f32).collect();
            Ok((name, Tensor::from_vec(v, dims, &Device::Cpu)?))
        })
        .collect()
}

/// Sets every variable of `vm` to its tensor in `weights`; a variable missing there, or of
/// another shape, is an error (and nothing is set).
pub fn set_weights(vm: &candle_nn::VarMap, weights: &BTreeMap<String, Tensor>) -> Result<()> {
    let data = vm.data().lock().unwrap();
    for (name, var) in data.iter() {
        match weights.get(name) {
            None => bail!("the averaged weights lack {name}"),
            Some(t) if t.dims() != var.dims() => bail!(
                "the averaged {name} has shape {:?}, the network's {:?}",
                t.dims(),
                var.dims()
            ),
            _ => {}
        }
    }
    for (name, var) in data.iter() {
        var.set(&weights[name])?;
    }
    Ok(())
}

/// The snapshots of `dir` with `from_step ≤ step ≤ to_step`, and what their mean is.
pub fn window(dir: &Path, from_step: u64, to_step: u64) -> Result<(Vec<PathBuf>, Averaged)> {
    let chosen: Vec<(u64, PathBuf)> = list_snapshots(dir)?
        .into_iter()
        .filter(|(s, _)| (from_step..=to_step).contains(s))
        .collect();
    let (Some(first), Some(last)) = (chosen.first(), chosen.last()) else {
        bail!(
            "{}: no snapshots of steps {from_step}..={to_step} to average",
            dir.display()
        );
    };
    let info = Averaged {
        from_step: first.0,
        to_step: last.0,
        snapshots: chosen.len(),
    };
    Ok((chosen.into_iter().map(|(_, p)| p).collect(), info))
}
