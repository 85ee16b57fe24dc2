//! The second look's classifier: stride-2 3×3 convolutions with ReLU, the last map flattened,
//! a hidden fully connected layer with ReLU and a linear layer to `objects + 1` logits (the
//! last is background).

use candle_core::{DType, Device, Module, Result, Tensor};
use candle_nn::{VarBuilder, VarMap};

use super::config::ClsNetConfig;
use crate::nets::common::ops;

/// Kernel, stride and padding of every convolution.
const CONV: (usize, usize, usize) = (3, 2, 1);

/// (name, shape, fan-in) of every parameter for `in_ch` input planes and `classes` outputs
/// (objects plus background).
pub fn param_specs(
    cfg: &ClsNetConfig,
    in_ch: usize,
    classes: usize,
) -> Vec<(String, Vec<usize>, usize)> {
    let (k, _, _) = CONV;
    let mut v = Vec::new();
    let mut prev = in_ch;
    for (i, &o) in cfg.channels.iter().enumerate() {
        v.push((
            format!("enc{}.weight", i + 1),
            vec![o, prev, k, k],
            prev * k * k,
        ));
        v.push((format!("enc{}.bias", i + 1), vec![o], prev * k * k));
        prev = o;
    }
    let side = cfg.input_size >> cfg.channels.len();
    let flat = prev * side * side;
    v.push(("fc1.weight".into(), vec![cfg.hidden, flat], flat));
    v.push(("fc1.bias".into(), vec![cfg.hidden], flat));
    v.push(("out.weight".into(), vec![classes, cfg.hidden], cfg.hidden));
    v.push(("out.bias".into(), vec![classes], cfg.hidden));
    v
}

/// A VarMap of freshly initialised parameters (He-uniform weights, zero biases) drawn from
/// `seed` (candle's CPU generator cannot be seeded).
pub fn init_varmap(cfg: &ClsNetConfig, in_ch: usize, classes: usize, seed: u64) -> Result<VarMap> {
    crate::nets::common::init::he_uniform_varmap(param_specs(cfg, in_ch, classes), seed)
}

/// The classifier.
pub struct ClsNet {
    pub cfg: ClsNetConfig,
    convs: Vec<(Tensor, Tensor)>,
    fc1: (Tensor, Tensor),
    out: (Tensor, Tensor),
}

impl ClsNet {
    /// The network over `in_ch` input planes with `classes` outputs (objects plus
    /// background); parameters `enc1`…, `fc1`, `out` from `vb`.
    pub fn new(cfg: &ClsNetConfig, in_ch: usize, classes: usize, vb: VarBuilder) -> Result<Self> {
        let specs = param_specs(cfg, in_ch, classes);
        let get = |i: usize| vb.get(specs[i].1.as_slice(), &specs[i].0);
        let n = cfg.channels.len();
        let convs = (0..n)
            .map(|l| Ok((get(2 * l)?, get(2 * l + 1)?)))
            .collect::<Result<Vec<_>>>()?;
        Ok(Self {
            cfg: cfg.clone(),
            convs,
            fc1: (get(2 * n)?, get(2 * n + 1)?),
            out: (get(2 * n + 2)?, get(2 * n + 3)?),
        })
    }

    /// The network on a VarMap made by [`init_varmap`] (or loaded into one).
    pub fn from_varmap(
        cfg: &ClsNetConfig,
        in_ch: usize,
        classes: usize,
        vm: &VarMap,
    ) -> Result<Self> {
        Self::new(
            cfg,
            in_ch,
            classes,
            VarBuilder::from_varmap(vm, DType::F32, &Device::Cpu),
        )
    }
}

fn linear(x: &Tensor, (w, b): &(Tensor, Tensor)) -> Result<Tensor> {
    x.matmul(&w.t()?)?.broadcast_add(b)
}

impl Module for ClsNet {
    /// `[N, C, S, S]` crops → `[N, objects + 1]` logits.
    fn forward(&self, x: &Tensor) -> Result<Tensor> {
        let (_, stride, pad) = CONV;
        let mut h = x.clone();
        for (w, b) in &self.convs {
            h = ops::bias_act(&ops::conv2d(&h, w, stride, pad)?, b, true)?;
        }
        let h = h.flatten_from(1)?;
        let h = linear(&h, &self.fc1)?.relu()?;
        linear(&h, &self.out)
    }
}
