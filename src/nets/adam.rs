//! Adam (Kingma & Ba) fused over flat parameter buffers.
//!
//! candle-nn 0.11 has only AdamW, whose step runs ~10 tensor ops per variable, each allocating
//! a new tensor; this one updates each variable in a single pass over its data and keeps its
//! moments as plain vectors, which also makes its state easy to checkpoint for an exact resume.

use std::collections::BTreeMap;
use std::path::Path;

use candle_core::{Device, Tensor, Var};
use serde::{Deserialize, Serialize};

/// Adam hyper-parameters.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct AdamParams {
    pub lr: f64,
    pub beta1: f64,
    pub beta2: f64,
    pub eps: f64,
}

impl Default for AdamParams {
    fn default() -> Self {
        Self {
            lr: 1e-3,
            beta1: 0.9,
            beta2: 0.999,
            eps: 1e-8,
        }
    }
}

/// Adam over named candle variables.
pub struct Adam {
    pub params: AdamParams,
    vars: Vec<(String, Var)>,
    m: Vec<Vec<f32>>,
    v: Vec<Vec<f32>>,
    /// Steps taken.
    pub t: u64,
}

impl Adam {
    /// `vars` are sorted by name so the state layout is deterministic.
    pub fn new(mut vars: Vec<(String, Var)>, params: AdamParams) -> Self {
        vars.sort_by(|a, b| a.0.cmp(&b.0));
        let m = vars
            .iter()
            .map(|(_, v)| vec![0f32; v.elem_count()])
            .collect();
        let v = vars
            .iter()
            .map(|(_, v)| vec![0f32; v.elem_count()])
            .collect();
        Self {
            params,
            vars,
            m,
            v,
            t: 0,
        }
    }

    /// One update from the gradients of `loss` (as returned by `loss.backward()`).
    pub fn step(&mut self, grads: &candle_core::backprop::GradStore) -> candle_core::Result<()> {
        super::ops::timed("adam", || {
            crate::util::with_flushed_denormals(|| self.step_inner(grads))
        })
    }

    fn step_inner(&mut self, grads: &candle_core::backprop::GradStore) -> candle_core::Result<()> {
        self.t += 1;
        let p = self.params;
        let (b1, b2) = (p.beta1 as f32, p.beta2 as f32);
        let bc1 = 1.0 - p.beta1.powi(self.t as i32);
        let bc2 = 1.0 - p.beta2.powi(self.t as i32);
        let step = (p.lr * bc2.sqrt() / bc1) as f32;
        let eps = (p.eps * bc2.sqrt()) as f32;
        use rayon::prelude::*;
        /// Elements per parallel work item.
        const CHUNK: usize = 1 << 15;
        for (((_, var), m), v) in self
            .vars
            .iter()
            .zip(self.m.iter_mut())
            .zip(self.v.iter_mut())
        {
            let Some(g) = grads.get(var.as_tensor()) else {
                continue;
            };
            let mut w = super::ops::with_f32(var.as_tensor(), "adam weight", |w| Ok(w.to_vec()))?;
            super::ops::with_f32(g, "adam gradient", |g| {
                w.par_chunks_mut(CHUNK)
                    .zip(m.par_chunks_mut(CHUNK))
                    .zip(v.par_chunks_mut(CHUNK))
                    .zip(g.par_chunks(CHUNK))
                    .for_each(|(((w, m), v), g)| {
                        for j in 0..w.len() {
                            let gj = g[j];
                            m[j] = b1 * m[j] + (1.0 - b1) * gj;
                            v[j] = b2 * v[j] + (1.0 - b2) * gj * gj;
                            w[j] -= step * m[j] / (v[j].sqrt() + eps);
                        }
                    });
                Ok(())
            })?;
            var.set(&Tensor::from_vec(w, var.shape(), var.device())?)?;
        }
        Ok(())
    }

    /// Saves the moments and the step count (safetensors, written atomically).
    pub fn save(&self, path: &Path) -> anyhow::Result<()> {
        let mut map: BTreeMap<String, Tensor> = BTreeMap::new();
        for (i, (name, _)) in self.vars.iter().enumerate() {
            map.insert(
                format!("m.{name}"),
                Tensor::from_slice(&self.m[i], self.m[i].len(), &Device::Cpu)?,
            );
            map.insert(
                format!("v.{name}"),
                Tensor::from_slice(&self.v[i], self.v[i].len(), &Device::Cpu)?,
            );
        }
        let t = self.t as f64;
        map.insert("t".into(), Tensor::from_slice(&[t], 1, &Device::Cpu)?);
        let tmp = path.with_extension("tmp.safetensors");
        candle_core::safetensors::save(&map.into_iter().collect(), &tmp)?;
        std::fs::rename(&tmp, path)?;
        Ok(())
    }

    /// Restores the state saved by [`Adam::save`].
    pub fn load(&mut self, path: &Path) -> anyhow::Result<()> {
        let map = candle_core::safetensors::load(path, &Device::Cpu)
            .map_err(|e| anyhow::anyhow!("{}: {e}", path.display()))?;
        for (i, (name, _)) in self.vars.iter().enumerate() {
            for (key, dst) in [
                (format!("m.{name}"), &mut self.m[i]),
                (format!("v.{name}"), &mut self.v[i]),
            ] {
                let t = map
                    .get(&key)
                    .ok_or_else(|| anyhow::anyhow!("{}: missing {key}", path.display()))?;
                let v = t.to_vec1::<f32>()?;
                if v.len() != dst.len() {
                    anyhow::bail!(
                        "{}: {key} has {} values, expected {}",
                        path.display(),
                        v.len(),
                        dst.len()
                    );
                }
                *dst = v;
            }
        }
        let t = map
            .get("t")
            .ok_or_else(|| anyhow::anyhow!("{}: missing t", path.display()))?;
        self.t = t.to_vec1::<f64>()?[0] as u64;
        Ok(())
    }
}
