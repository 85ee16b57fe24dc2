//! The object-coordinate network (iPose stage 2): an encoder of 5 stride-2 convolutions, 3
//! fully connected layers, and a decoder of 5 stride-2 transposed convolutions with skip
//! connections (concatenation) between symmetric layers, ending in a 1×1 convolution to the
//! 3 output channels (X, Y, Z in the object's frame, normalised by its bounding box).

use candle_core::{DType, Device, Module, Result, Tensor, Var};
use candle_nn::{VarBuilder, VarMap};
use rand::rngs::StdRng;
use rand::{Rng, SeedableRng};
use serde::{Deserialize, Serialize};

use super::ops;

/// Input modality: 3 channels (RGB) or 4 (RGB + depth normalised per crop).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Serialize, Deserialize, clap::ValueEnum)]
#[serde(rename_all = "lowercase")]
pub enum Modality {
    Rgb,
    Rgbd,
}

impl Modality {
    pub fn channels(self) -> usize {
        match self {
            Modality::Rgb => 3,
            Modality::Rgbd => 4,
        }
    }
    pub fn name(self) -> &'static str {
        match self {
            Modality::Rgb => "rgb",
            Modality::Rgbd => "rgbd",
        }
    }
    pub fn parse(s: &str) -> Option<Self> {
        match s {
            "rgb" => Some(Modality::Rgb),
            "rgbd" => Some(Modality::Rgbd),
            _ => None,
        }
    }
}

/// Encoder convolutions and decoder layers.
pub const DEPTH: usize = 5;
const ENC_KERNEL: usize = 3;
const DEC_KERNEL: usize = 4;

/// Architecture (the `[net]` table of `configs/coordnet.toml`).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct CoordNetConfig {
    /// Square input size in pixels; a multiple of 32.
    pub input_size: usize,
    /// Output channels of the 5 encoder convolutions.
    pub channels: Vec<usize>,
    /// Width of the fully connected layers.
    pub fc: usize,
}

impl Default for CoordNetConfig {
    fn default() -> Self {
        Self {
            input_size: 64,
            channels: vec![32, 64, 128, 256, 256],
            fc: 256,
        }
    }
}

impl CoordNetConfig {
    pub fn validate(&self) -> std::result::Result<(), String> {
        if self.channels.len() != DEPTH {
            return Err(format!(
                "net.channels needs {DEPTH} values, got {}",
                self.channels.len()
            ));
        }
        if self.input_size == 0 || self.input_size % 32 != 0 {
            return Err(format!(
                "net.input_size must be a positive multiple of 32, got {}",
                self.input_size
            ));
        }
        if self.channels.iter().any(|&c| c == 0) || self.fc == 0 {
            return Err("net.channels and net.fc must be positive".into());
        }
        Ok(())
    }

    /// Spatial size at the bottleneck.
    pub fn bottleneck(&self) -> usize {
        self.input_size >> DEPTH
    }

    /// (name, shape, fan_in) of every parameter, in a fixed order.
    pub fn param_specs(&self, in_ch: usize) -> Vec<(String, Vec<usize>, usize)> {
        let c = &self.channels;
        let b = self.bottleneck();
        let flat = c[4] * b * b;
        let mut out = Vec::new();
        let mut prev = in_ch;
        for (i, &o) in c.iter().enumerate() {
            let k = ENC_KERNEL;
            out.push((
                format!("enc{}.weight", i + 1),
                vec![o, prev, k, k],
                prev * k * k,
            ));
            out.push((format!("enc{}.bias", i + 1), vec![o], prev * k * k));
            prev = o;
        }
        for (i, (a, o)) in [(flat, self.fc), (self.fc, self.fc), (self.fc, flat)]
            .iter()
            .enumerate()
        {
            out.push((format!("fc{}.weight", i + 1), vec![*o, *a], *a));
            out.push((format!("fc{}.bias", i + 1), vec![*o], *a));
        }
        let (din, dout) = self.decoder_channels();
        for i in 0..DEPTH {
            let k = DEC_KERNEL;
            // Transposed-conv weight [C_in, C_out, k, k]; fan-in of the equivalent conv.
            let fan = din[i] * k * k / 4;
            out.push((
                format!("dec{}.weight", i + 1),
                vec![din[i], dout[i], k, k],
                fan,
            ));
            out.push((format!("dec{}.bias", i + 1), vec![dout[i]], fan));
        }
        out.push((
            "out.weight".into(),
            vec![3, dout[DEPTH - 1], 1, 1],
            dout[DEPTH - 1],
        ));
        out.push(("out.bias".into(), vec![3], dout[DEPTH - 1]));
        out
    }

    /// Input and output channels of the decoder layers (inputs include the skip connection).
    pub fn decoder_channels(&self) -> (Vec<usize>, Vec<usize>) {
        let c = &self.channels;
        let dout = vec![c[3], c[2], c[1], c[0], c[0]];
        let din = vec![
            c[4] + c[4],
            dout[0] + c[3],
            dout[1] + c[2],
            dout[2] + c[1],
            dout[3] + c[0],
        ];
        (din, dout)
    }

    pub fn num_params(&self, in_ch: usize) -> usize {
        self.param_specs(in_ch)
            .iter()
            .map(|(_, s, _)| s.iter().product::<usize>())
            .sum()
    }
}

/// Creates a VarMap holding freshly initialised parameters (He-uniform weights, zero biases)
/// from `seed`; candle's CPU RNG cannot be seeded, so initialisation happens here.
pub fn init_varmap(cfg: &CoordNetConfig, in_ch: usize, seed: u64) -> Result<VarMap> {
    let vm = VarMap::new();
    let mut rng = StdRng::seed_from_u64(seed);
    {
        let mut data = vm.data().lock().unwrap();
        for (name, shape, fan_in) in cfg.param_specs(in_ch) {
            let n: usize = shape.iter().product();
            let vals: Vec<f32> = if name.ends_with(".bias") {
                vec![0.0; n]
            } else {
                let bound = (6.0 / fan_in.max(1) as f64).sqrt() as f32;
                let scale = if name.starts_with("out.") { 0.1 } else { 1.0 };
                (0..n)
                    .map(|_| rng.random_range(-bound..bound) * scale)
                    .collect()
            };
            let t = Tensor::from_vec(vals, shape.as_slice(), &Device::Cpu)?;
            data.insert(name, Var::from_tensor(&t)?);
        }
    }
    Ok(vm)
}

struct ConvLayer {
    w: Tensor,
    b: Tensor,
}

/// The network. `fast` selects our custom conv ops; `false` runs candle's own conv ops (the
/// reference used by the tests and the "before" figure of the benchmark).
pub struct CoordNet {
    pub cfg: CoordNetConfig,
    pub in_ch: usize,
    enc: Vec<ConvLayer>,
    fc: Vec<candle_nn::Linear>,
    dec: Vec<ConvLayer>,
    out: ConvLayer,
    pub fast: bool,
}

impl CoordNet {
    pub fn new(cfg: &CoordNetConfig, in_ch: usize, vb: VarBuilder) -> Result<Self> {
        cfg.validate().map_err(candle_core::Error::Msg)?;
        let specs = cfg.param_specs(in_ch);
        let get = |name: &str| -> Result<Tensor> {
            let (_, shape, _) = specs
                .iter()
                .find(|(n, _, _)| n == name)
                .expect("known parameter");
            vb.get(shape.as_slice(), name)
        };
        let layer = |p: &str| -> Result<ConvLayer> {
            Ok(ConvLayer {
                w: get(&format!("{p}.weight"))?,
                b: get(&format!("{p}.bias"))?,
            })
        };
        let enc = (1..=DEPTH)
            .map(|i| layer(&format!("enc{i}")))
            .collect::<Result<Vec<_>>>()?;
        let fc = (1..=3)
            .map(|i| {
                Ok(candle_nn::Linear::new(
                    get(&format!("fc{i}.weight"))?,
                    Some(get(&format!("fc{i}.bias"))?),
                ))
            })
            .collect::<Result<Vec<_>>>()?;
        let dec = (1..=DEPTH)
            .map(|i| layer(&format!("dec{i}")))
            .collect::<Result<Vec<_>>>()?;
        let out = layer("out")?;
        Ok(Self {
            cfg: cfg.clone(),
            in_ch,
            enc,
            fc,
            dec,
            out,
            fast: true,
        })
    }

    fn conv(
        &self,
        x: &Tensor,
        l: &ConvLayer,
        stride: usize,
        pad: usize,
        relu: bool,
    ) -> Result<Tensor> {
        if self.fast {
            ops::bias_act(&ops::conv2d(x, &l.w, stride, pad)?, &l.b, relu)
        } else {
            let y = x
                .conv2d(&l.w, pad, stride, 1, 1)?
                .broadcast_add(&l.b.reshape((1, (), 1, 1))?)?;
            if relu {
                y.relu()
            } else {
                Ok(y)
            }
        }
    }

    fn deconv(&self, x: &Tensor, l: &ConvLayer) -> Result<Tensor> {
        if self.fast {
            ops::bias_act(&ops::conv_transpose2d(x, &l.w, 2, 1)?, &l.b, true)
        } else {
            x.conv_transpose2d(&l.w, 1, 0, 2, 1)?
                .broadcast_add(&l.b.reshape((1, (), 1, 1))?)?
                .relu()
        }
    }
}

impl Module for CoordNet {
    /// `[N, C, S, S]` → `[N, 3, S, S]` normalised object coordinates.
    fn forward(&self, x: &Tensor) -> Result<Tensor> {
        let n = x.dim(0)?;
        let mut skips = Vec::with_capacity(DEPTH);
        let mut h = x.clone();
        for l in &self.enc {
            h = self.conv(&h, l, 2, 1, true)?;
            skips.push(h.clone());
        }
        let (c, b) = (self.cfg.channels[DEPTH - 1], self.cfg.bottleneck());
        let mut f = h.flatten_from(1)?;
        for l in &self.fc {
            f = l.forward(&f)?.relu()?;
        }
        let mut d = f.reshape((n, c, b, b))?;
        for (i, l) in self.dec.iter().enumerate() {
            let cat = Tensor::cat(&[&d, &skips[DEPTH - 1 - i]], 1)?;
            d = self.deconv(&cat, l)?;
        }
        self.conv(&d, &self.out, 1, 0, false)
    }
}

/// Builds a network over an existing VarMap.
pub fn build(cfg: &CoordNetConfig, in_ch: usize, vm: &VarMap) -> Result<CoordNet> {
    CoordNet::new(
        cfg,
        in_ch,
        VarBuilder::from_varmap(vm, DType::F32, &Device::Cpu),
    )
}

/// Masked Huber loss, the minimum over symmetric targets per sample, averaged over the batch.
///
/// `pred [N,3,S,S]`, `targets [N,K,3,S,S]` (K symmetric variants, K ≥ 1), `mask [N,1,S,S]`
/// (1 inside the object). Huber(a) = q·(a − q/2) with q = min(a, δ).
pub fn masked_huber(pred: &Tensor, targets: &Tensor, mask: &Tensor, delta: f64) -> Result<Tensor> {
    let (n, kk, c, s, s2) = targets.dims5()?;
    let p = pred.unsqueeze(1)?.broadcast_as((n, kk, c, s, s2))?;
    let a = (p - targets)?.abs()?;
    let q = a.clamp(0.0, delta)?;
    let hub = (&q * (a - (&q * 0.5)?)?)?;
    let m = mask.unsqueeze(1)?.broadcast_as((n, kk, c, s, s2))?;
    let per = (hub * &m)?.sum((2, 3, 4))?; // [N, K]
    let cnt = (mask.sum((1, 2, 3))? * c as f64)?.clamp(1.0, f64::INFINITY)?; // [N]
    let best = per.min(1)?; // [N]
    (best / cnt)?.mean_all()
}
