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
        crate::nets::common::ops::timed("adam", || {
            crate::util::with_flushed_denormals(|| self.step_inner(grads))
        })
    }

    fn step_inner(&mut self, grads: &candle_core::backprop::GradStore) -> candle_core::Result<()> {
        self.t += 1;
        for (((_, var), m), v) in self
            .vars
            .iter()
            .zip(self.m.iter_mut())
            .zip(self.v.iter_mut())
        {
            let Some(g) = grads.get(var.as_tensor()) else {
                continue;
            };
            let mut w = crate::nets::common::ops::with_f32(var.as_tensor(), "adam weight", |w| {
                Ok(w.to_vec())
            })?;
            crate::nets::common::ops::with_f32(g, "adam gradient", |g| {
                update(&self.params, self.t, &mut w, m, v, g);
                Ok(())
            })?;
            var.set(&Tensor::from_vec(w, var.shape(), var.device())?)?;
        }
        Ok(())
    }

    /// The moments and the step count as safetensors bytes.
    pub fn state_bytes(&self) -> anyhow::Result<Vec<u8>> {
        let entries: Vec<(&str, &[f32], &[f32])> = self
            .vars
            .iter()
            .enumerate()
            .map(|(i, (name, _))| (name.as_str(), &self.m[i][..], &self.v[i][..]))
            .collect();
        moments_bytes(&entries, self.t)
    }

    /// Restores the state saved by [`Adam::state_bytes`].
    pub fn load(&mut self, path: &Path) -> anyhow::Result<()> {
        let params: Vec<(&str, usize)> = self
            .vars
            .iter()
            .map(|(name, v)| (name.as_str(), v.elem_count()))
            .collect();
        let (moments, t) = load_moments(path, &params)?;
        for (i, (m, v)) in moments.into_iter().enumerate() {
            self.m[i] = m;
            self.v[i] = v;
        }
        self.t = t;
        Ok(())
    }
}

/// The variables of a VarMap with their names.
pub fn named_vars(vm: &candle_nn::VarMap) -> Vec<(String, Var)> {
    vm.data()
        .lock()
        .unwrap()
        .iter()
        .map(|(k, v)| (k.clone(), v.clone()))
        .collect()
}

/// Adam state as safetensors bytes: `m.NAME` and `v.NAME` (flat f32, candle
/// layout) per parameter `(NAME, m, v)`, and the step count `t`.
pub(crate) fn moments_bytes(entries: &[(&str, &[f32], &[f32])], t: u64) -> anyhow::Result<Vec<u8>> {
    let mut map: BTreeMap<String, Tensor> = BTreeMap::new();
    for (name, m, v) in entries {
        map.insert(
            format!("m.{name}"),
            Tensor::from_slice(m, m.len(), &Device::Cpu)?,
        );
        map.insert(
            format!("v.{name}"),
            Tensor::from_slice(v, v.len(), &Device::Cpu)?,
        );
    }
    map.insert(
        "t".into(),
        Tensor::from_slice(&[t as f64], 1, &Device::Cpu)?,
    );
    Ok(safetensors::serialize(map, None)?)
}

/// Adam's first and second moments `(m, v)` of each parameter, in the parameters' order.
pub(crate) type Moments = Vec<(Vec<f32>, Vec<f32>)>;

/// Reads the state written by [`moments_bytes`] for parameters `(NAME, number of values)`:
/// their `(m, v)` in the same order and the step count; errors name the file and the entry.
pub(crate) fn load_moments(
    path: &Path,
    params: &[(&str, usize)],
) -> anyhow::Result<(Moments, u64)> {
    let map = candle_core::safetensors::load(path, &Device::Cpu)
        .map_err(|e| anyhow::anyhow!("{}: {e}", path.display()))?;
    let get = |key: String, len: usize| -> anyhow::Result<Vec<f32>> {
        let t = map
            .get(&key)
            .ok_or_else(|| anyhow::anyhow!("{}: missing {key}", path.display()))?;
        let v = t.flatten_all()?.to_vec1::<f32>()?;
        if v.len() != len {
            anyhow::bail!(
                "{}: {key} has {} values, expected {len}",
                path.display(),
                v.len()
            );
        }
        Ok(v)
    };
    let moments = params
        .iter()
        .map(|&(name, len)| {
            Ok((
                get(format!("m.{name}"), len)?,
                get(format!("v.{name}"), len)?,
            ))
        })
        .collect::<anyhow::Result<Vec<_>>>()?;
    let t = map
        .get("t")
        .ok_or_else(|| anyhow::anyhow!("{}: missing t", path.display()))?;
    Ok((moments, t.to_vec1::<f64>()?[0] as u64))
}

/// One Adam update in place of flat weights `w`, moments `m`, `v` and gradients `g` at step
/// `t` ≥ 1 (bias-corrected; parallel over fixed chunks, so the result does not depend on the
/// thread count).
pub(crate) fn update(
    p: &AdamParams,
    t: u64,
    w: &mut [f32],
    m: &mut [f32],
    v: &mut [f32],
    g: &[f32],
) {
    use rayon::prelude::*;
    /// Elements per parallel work item.
    const CHUNK: usize = 1 << 15;
    let (b1, b2) = (p.beta1 as f32, p.beta2 as f32);
    let bc1 = 1.0 - p.beta1.powi(t as i32);
    let bc2 = 1.0 - p.beta2.powi(t as i32);
    let step = (p.lr * bc2.sqrt() / bc1) as f32;
    let eps = (p.eps * bc2.sqrt()) as f32;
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
}
