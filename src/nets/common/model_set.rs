//! A model folder's manifest, `model.json`: which objects and modalities it serves, which
//! networks it holds, how long each trained and what it scored out of domain. Written by
//! `ipose train --objects …` after every network (atomically), read by `ipose predict`.

use std::path::{Path, PathBuf};

use anyhow::{bail, Context, Result};
use serde::{Deserialize, Serialize};

use crate::base::modality::Modality;

/// The manifest's file name in a checkpoints folder.
pub const MODEL_SET_FILE: &str = "model.json";
/// The manifest's format version.
pub const MODEL_SET_FORMAT: u32 = 1;

/// What a network is.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum NetKind {
    /// An object-coordinate network (stage 2) of one object.
    Coordinates,
    /// The segmentation network (stage 1) of all objects.
    Segmentation,
    /// The second look of stage 1 in colour ([`crate::nets::cls`]) of all objects.
    SecondLook,
}

/// One network of the set.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct NetEntry {
    pub kind: NetKind,
    /// The object's name (coordinate networks).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub object: Option<String>,
    pub modality: Modality,
    /// The weights file, relative to the folder.
    pub file: String,
    /// Training steps done, and whether the budget asked for was spent (an interrupted
    /// network is resumed by the next `ipose train --objects …`).
    pub steps: u64,
    pub complete: bool,
    /// Seconds of training, over all runs.
    pub train_seconds: f64,
    /// The held-out figures at the end: in domain and, with `--val-dataset`, out of domain
    /// (coordinate networks: inlier rates; segmentation: box/mask AP@0.5 and recall).
    #[serde(default)]
    pub validation: serde_json::Value,
}

/// The manifest.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct ModelSet {
    pub format: u32,
    pub ipose_version: String,
    /// The models the networks were trained for: `lmo`, `builtin`, or a models folder.
    pub models: String,
    /// Object ids and names.
    pub objects: Vec<(u32, String)>,
    pub modalities: Vec<Modality>,
    pub networks: Vec<NetEntry>,
}

impl ModelSet {
    pub fn new(models: &str, objects: Vec<(u32, String)>, modalities: Vec<Modality>) -> Self {
        Self {
            format: MODEL_SET_FORMAT,
            ipose_version: env!("CARGO_PKG_VERSION").to_string(),
            models: models.to_string(),
            objects,
            modalities,
            networks: Vec::new(),
        }
    }

    pub fn path(dir: &Path) -> PathBuf {
        dir.join(MODEL_SET_FILE)
    }

    /// Reads `dir/model.json`; `Ok(None)` when there is none.
    pub fn load(dir: &Path) -> Result<Option<Self>> {
        let p = Self::path(dir);
        if !p.exists() {
            return Ok(None);
        }
        let text =
            std::fs::read_to_string(&p).with_context(|| format!("reading {}", p.display()))?;
        let m: Self = serde_json::from_str(&text)
            .with_context(|| format!("{}: not an ipose model manifest", p.display()))?;
        if m.format != MODEL_SET_FORMAT {
            bail!(
                "{}: manifest format {} (this ipose reads {MODEL_SET_FORMAT})",
                p.display(),
                m.format
            );
        }
        Ok(Some(m))
    }

    /// Writes `dir/model.json` atomically.
    pub fn save(&self, dir: &Path) -> Result<()> {
        crate::util::write_atomic(
            &Self::path(dir),
            serde_json::to_string_pretty(self)?.as_bytes(),
        )
        .with_context(|| format!("writing {}", Self::path(dir).display()))
    }

    /// The entry of a network, if the set has one.
    pub fn entry(
        &self,
        kind: NetKind,
        object: Option<&str>,
        modality: Modality,
    ) -> Option<&NetEntry> {
        self.networks
            .iter()
            .find(|e| e.kind == kind && e.object.as_deref() == object && e.modality == modality)
    }

    /// Adds or replaces the entry of the same network.
    pub fn upsert(&mut self, e: NetEntry) {
        match self
            .networks
            .iter_mut()
            .find(|x| x.kind == e.kind && x.object == e.object && x.modality == e.modality)
        {
            Some(x) => *x = e,
            None => self.networks.push(e),
        }
    }
}
