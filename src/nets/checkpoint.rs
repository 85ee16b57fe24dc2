//! Checkpoint files shared by the networks: weights (`VarMap::save`, safetensors), Adam state
//! and a JSON sidecar, each written atomically (temp file, then rename).

use std::path::Path;

use anyhow::{Context, Result};
use serde::de::DeserializeOwned;
use serde::Serialize;

use super::adam::Adam;
use super::engine::CoordEngine;

/// Optimiser state written beside the weights.
pub trait OptimizerState {
    /// Writes the state to `path` atomically.
    fn save_state(&self, path: &Path) -> Result<()>;
}

impl OptimizerState for Adam {
    fn save_state(&self, path: &Path) -> Result<()> {
        self.save(path)
    }
}

impl OptimizerState for CoordEngine {
    fn save_state(&self, path: &Path) -> Result<()> {
        self.save_optimizer(path)
    }
}

/// Writes weights, optimiser state and sidecar into `dir`.
pub fn save<M: Serialize>(
    dir: &Path,
    paths: &(std::path::PathBuf, std::path::PathBuf, std::path::PathBuf),
    vm: &candle_nn::VarMap,
    optim: &dyn OptimizerState,
    meta: &M,
) -> Result<()> {
    std::fs::create_dir_all(dir).with_context(|| format!("creating {}", dir.display()))?;
    let (w, j, o) = paths;
    let tmp = w.with_extension("tmp.safetensors");
    vm.save(&tmp)
        .with_context(|| format!("writing {}", tmp.display()))?;
    std::fs::rename(&tmp, w).with_context(|| format!("writing {}", w.display()))?;
    optim.save_state(o)?;
    crate::util::write_atomic(j, serde_json::to_string_pretty(meta)?.as_bytes())
        .with_context(|| format!("writing {}", j.display()))?;
    Ok(())
}

/// Reads a sidecar, with errors naming the file.
pub fn read_meta<M: DeserializeOwned>(path: &Path) -> Result<M> {
    let text =
        std::fs::read_to_string(path).with_context(|| format!("reading {}", path.display()))?;
    serde_json::from_str(&text).with_context(|| format!("parsing {}", path.display()))
}

/// Loads weights into an initialised VarMap, with errors naming the file.
pub fn load_weights(vm: &mut candle_nn::VarMap, path: &Path) -> Result<()> {
    vm.load(path)
        .with_context(|| format!("loading {}", path.display()))
}
