//! A trained object-coordinate network for inference: loaded from its checkpoint set,
//! predicting normalised coordinates (NaNs are an error).

use std::path::Path;

use anyhow::{bail, Result};
use candle_core::Module;
use candle_core::Tensor;

use crate::nets::coord::config::{checkpoint_paths, CoordCheckpointMeta};
use crate::nets::coord::net::{build, init_varmap, CoordNet, Modality};

/// A trained network for inference.
pub struct CoordPredictor {
    pub meta: CoordCheckpointMeta,
    pub net: CoordNet,
    _varmap: candle_nn::VarMap,
}

impl CoordPredictor {
    /// Loads `dir/<object>_<modality>.safetensors` and its sidecar.
    pub fn load(dir: &Path, object: &str, modality: Modality) -> Result<Self> {
        let paths = checkpoint_paths(dir, object, modality);
        let meta: CoordCheckpointMeta =
            crate::nets::common::checkpoint::open_set(&paths, |m: &CoordCheckpointMeta| m.step)?;
        let w = paths.0;
        let in_ch = meta.config.net.in_channels(modality);
        let mut vm = init_varmap(&meta.config.net, in_ch, 0)?;
        crate::nets::common::checkpoint::load_weights(&mut vm, &w)?;
        let net = build(&meta.config.net, in_ch, &vm)?;
        Ok(Self {
            meta,
            net,
            _varmap: vm,
        })
    }

    /// Predicts `[B,O,S,S]` for inputs `[B,C,S,S]`: normalised coordinates in channels 0–2 and,
    /// with a visible-mask head, its logit in channel 3, with a symmetry head, its logit in the
    /// last channel (`O` = `config.net.out_channels()`); NaNs are an error.
    pub fn predict(&self, x: &Tensor) -> Result<Vec<f32>> {
        let v = self.net.forward(x)?.flatten_all()?.to_vec1::<f32>()?;
        if v.iter().any(|f| !f.is_finite()) {
            bail!(
                "coordinate network '{}' produced non-finite values",
                self.meta.object
            );
        }
        Ok(v)
    }
}
