//! The object-coordinate network (iPose stage 2): an encoder of 5 stride-2 convolutions, 3
//! fully connected layers, and a decoder of 5 stride-2 transposed convolutions with skip
//! connections (concatenation) between symmetric layers, ending in a 1×1 convolution to the
//! 3 output channels (X, Y, Z in the object's frame, normalised by its bounding box) and,
//! with `[net] visible_mask`, a fourth: the logit of "this pixel shows the object" (the object
//! probabilities of Brachmann et al. 2014, GDR-Net's visible mask), so that the pixels of an
//! input mask that are not the object can be dropped before the pose.

use candle_core::{DType, Device, Module, Result, Tensor};
use candle_nn::{VarBuilder, VarMap};
use serde::{Deserialize, Serialize};

use crate::nets::common::ops;

pub use crate::base::modality::Modality;

/// Encoder convolutions and decoder layers.
pub const DEPTH: usize = 5;
/// Encoder convolutions: kernel, stride, padding.
const ENCODER: (usize, usize, usize) = (3, 2, 1);
/// Decoder transposed convolutions: kernel, stride, padding.
const DECODER: (usize, usize, usize) = (4, 2, 1);
/// Coordinate output channels: X, Y, Z (channels 0–2 of the output).
pub const OUT_CHANNELS: usize = 3;
/// The output channel of the visible-mask logit, when the network has one.
pub const VISIBLE_CHANNEL: usize = 3;
/// Symmetric targets a symmetry head tells apart: the identity and one symmetry (a half
/// turn, as LM-O's eggbox and glue have; BOP's are fitted, the glue's is 178.5°).
pub const SYMMETRY_HEAD_VARIANTS: usize = 2;
/// A crop shows the object turned by its symmetry relative to the predicted coordinates when
/// the mean of the symmetry head's logits over its pixels is above this (0: the turn is
/// likelier than not).
pub const SYMMETRY_LOGIT_MIN: f64 = 0.0;

/// The symmetry head's decision for a crop from the sum of its logits over `n` pixels
/// (stage 2 and the training's validation decide alike).
pub fn symmetry_says_turned(logit_sum: f64, n: usize) -> bool {
    n > 0 && logit_sum > SYMMETRY_LOGIT_MIN * n as f64
}

/// What a layer of the coordinate network is.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum LayerKind {
    Conv,
    Linear,
    ConvTranspose,
}

/// One layer of the coordinate network (see [`CoordNetConfig::layers`]). Sizes are square
/// spatial sizes (1 for fully connected layers, whose channels are features).
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct LayerSpec {
    /// Parameter prefix: `enc1`…, `fc1`…, `dec1`…, `out`.
    pub name: String,
    pub kind: LayerKind,
    /// Input channels, including a concatenated skip connection.
    pub in_ch: usize,
    pub out_ch: usize,
    pub kernel: usize,
    pub stride: usize,
    pub pad: usize,
    pub in_size: usize,
    pub out_size: usize,
    /// ReLU after the bias.
    pub relu: bool,
    /// Index of the encoder layer whose output is concatenated after this layer's input.
    pub skip: Option<usize>,
}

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
    /// A fourth output channel: the logit that a pixel of the input mask shows the object
    /// (trained with a binary cross-entropy on the input mask's pixels, weighted by
    /// `[train] visible_weight`). A checkpoint sidecar written before this key existed
    /// lacks it: its network has no such channel, whatever the default for new configs.
    pub visible_mask: bool,
    /// For an object with exactly one symmetry besides the identity (a half turn): a last
    /// output channel, the logit that the crop shows the object turned by its symmetry
    /// relative to the coordinates predicted (trained with a binary cross-entropy on the mask's
    /// pixels against the symmetric target the loss's minimum chose, weighted by
    /// `[train] symmetry_weight`). The coordinates alone are right up to the symmetry (the
    /// loss is the minimum over the symmetric targets); where the object's colours tell the
    /// two apart, the head says which one the ground truth uses, and inference turns the
    /// coordinates by the symmetry where its mean logit over the mask is positive. Dropped
    /// (and recorded as off in the checkpoint) for an object without exactly one symmetry.
    /// A sidecar without the key: off.
    pub symmetry_head: bool,
    /// The crop as it is, with the input mask as one more input plane, instead of the pixels
    /// outside the mask zeroed (`crops::make_input`): the network sees the object's own
    /// outline in the image beside the mask's, for masks a detector gets wrong (a neighbour's
    /// pixels, a part cut off). Off: iPose's instance-aware input. A sidecar without the key:
    /// off.
    pub mask_plane: bool,
}

impl Default for CoordNetConfig {
    fn default() -> Self {
        Self {
            input_size: 64,
            channels: vec![32, 64, 128, 256, 256],
            fc: 256,
            visible_mask: false,
            symmetry_head: false,
            mask_plane: false,
        }
    }
}

/// Largest input size a config may ask for.
pub const MAX_INPUT_SIZE: usize = 1024;
/// Largest layer width a config may ask for.
pub const MAX_WIDTH: usize = 8192;
/// Largest parameter count a config may ask for (1 GiB of f32 weights).
pub const MAX_PARAMS: usize = 1 << 28;

impl CoordNetConfig {
    pub fn validate(&self) -> std::result::Result<(), String> {
        if self.channels.len() != DEPTH {
            return Err(format!(
                "net.channels needs {DEPTH} values, got {}",
                self.channels.len()
            ));
        }
        if self.input_size == 0 || !self.input_size.is_multiple_of(32) {
            return Err(format!(
                "net.input_size must be a positive multiple of 32, got {}",
                self.input_size
            ));
        }
        if self.channels.contains(&0) || self.fc == 0 {
            return Err("net.channels and net.fc must be positive".into());
        }
        if self.input_size > MAX_INPUT_SIZE
            || self.channels.iter().any(|&c| c > MAX_WIDTH)
            || self.fc > MAX_WIDTH
        {
            return Err(format!(
                "net.input_size ≤ {MAX_INPUT_SIZE} and net.channels, net.fc ≤ {MAX_WIDTH}"
            ));
        }
        let params: u128 = self
            .layers(4)
            .iter()
            .map(|l| l.in_ch as u128 * l.out_ch as u128 * (l.kernel * l.kernel) as u128)
            .sum();
        if params > MAX_PARAMS as u128 {
            return Err(format!(
                "the network would have {params} parameters (at most {MAX_PARAMS})"
            ));
        }
        Ok(())
    }

    /// Input channels for `modality`: its image planes and, with `mask_plane`, the mask's.
    pub fn in_channels(&self, modality: Modality) -> usize {
        modality.channels() + self.mask_plane as usize
    }

    /// Output channels: X, Y, Z, the visible-mask logit when there is one, and the
    /// symmetry logit when there is one (last).
    pub fn out_channels(&self) -> usize {
        OUT_CHANNELS + self.visible_mask as usize + self.symmetry_head as usize
    }

    /// The channel of the visible-mask logit ([`VISIBLE_CHANNEL`]), if the network has one.
    pub fn visible_channel(&self) -> Option<usize> {
        self.visible_mask.then_some(VISIBLE_CHANNEL)
    }

    /// The channel of the symmetry logit (the last), if the network has one.
    pub fn symmetry_channel(&self) -> Option<usize> {
        self.symmetry_head.then(|| self.out_channels() - 1)
    }

    /// Spatial size at the bottleneck.
    pub fn bottleneck(&self) -> usize {
        self.input_size >> DEPTH
    }

    /// The network, layer by layer, in forward order: the one description from which both
    /// the candle module ([`CoordNet`]) and the training engine ([`crate::nets::coord::engine`]) are built.
    /// Encoder: [`DEPTH`] stride-2 convolutions; 3 fully connected layers on the flattened
    /// bottleneck (the last one's output is reshaped back to it); [`DEPTH`] stride-2
    /// transposed convolutions whose input is the layer below with the symmetric encoder
    /// layer's output concatenated after it; a 1×1 convolution to X, Y, Z without ReLU.
    pub fn layers(&self, in_ch: usize) -> Vec<LayerSpec> {
        let c = &self.channels;
        let mut out = Vec::new();
        let (mut size, mut prev) = (self.input_size, in_ch);
        for (i, &o) in c.iter().enumerate() {
            let (k, st, p) = ENCODER;
            let next = (size + 2 * p - k) / st + 1;
            out.push(LayerSpec {
                name: format!("enc{}", i + 1),
                kind: LayerKind::Conv,
                in_ch: prev,
                out_ch: o,
                kernel: k,
                stride: st,
                pad: p,
                in_size: size,
                out_size: next,
                relu: true,
                skip: None,
            });
            size = next;
            prev = o;
        }
        let flat = c[DEPTH - 1] * size * size;
        for (i, (a, o)) in [(flat, self.fc), (self.fc, self.fc), (self.fc, flat)]
            .into_iter()
            .enumerate()
        {
            out.push(LayerSpec {
                name: format!("fc{}", i + 1),
                kind: LayerKind::Linear,
                in_ch: a,
                out_ch: o,
                kernel: 1,
                stride: 1,
                pad: 0,
                in_size: 1,
                out_size: 1,
                relu: true,
                skip: None,
            });
        }
        let dout = [c[3], c[2], c[1], c[0], c[0]];
        let mut below = c[DEPTH - 1];
        for (i, &o) in dout.iter().enumerate() {
            let (k, st, p) = DECODER;
            let skip = DEPTH - 1 - i;
            let next = (size - 1) * st + k - 2 * p;
            out.push(LayerSpec {
                name: format!("dec{}", i + 1),
                kind: LayerKind::ConvTranspose,
                in_ch: below + c[skip],
                out_ch: o,
                kernel: k,
                stride: st,
                pad: p,
                in_size: size,
                out_size: next,
                relu: true,
                skip: Some(skip),
            });
            size = next;
            below = o;
        }
        out.push(LayerSpec {
            name: "out".into(),
            kind: LayerKind::Conv,
            in_ch: below,
            out_ch: self.out_channels(),
            kernel: 1,
            stride: 1,
            pad: 0,
            in_size: size,
            out_size: size,
            relu: false,
            skip: None,
        });
        out
    }

    /// (name, shape, fan_in) of every parameter, in a fixed order (from [`Self::layers`]).
    pub fn param_specs(&self, in_ch: usize) -> Vec<(String, Vec<usize>, usize)> {
        let mut out = Vec::new();
        for l in self.layers(in_ch) {
            let (i, o, k) = (l.in_ch, l.out_ch, l.kernel);
            let (shape, fan) = match l.kind {
                LayerKind::Conv => (vec![o, i, k, k], i * k * k),
                LayerKind::Linear => (vec![o, i], i),
                // Transposed-conv weight [C_in, C_out, k, k]; fan-in of the equivalent conv.
                LayerKind::ConvTranspose => (vec![i, o, k, k], i * k * k / (l.stride * l.stride)),
            };
            out.push((format!("{}.weight", l.name), shape, fan));
            out.push((format!("{}.bias", l.name), vec![o], fan));
        }
        out
    }

    /// Input and output channels of the decoder layers (inputs include the skip connection).
    pub fn decoder_channels(&self) -> (Vec<usize>, Vec<usize>) {
        self.layers(0)
            .iter()
            .filter(|l| l.kind == LayerKind::ConvTranspose)
            .map(|l| (l.in_ch, l.out_ch))
            .unzip()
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
    cfg.validate().map_err(candle_core::Error::Msg)?;
    crate::nets::common::init::he_uniform_varmap(cfg.param_specs(in_ch), seed)
}

struct ConvLayer {
    w: Tensor,
    b: Tensor,
    spec: LayerSpec,
}

/// The network. `fast` selects our custom conv ops; `false` runs candle's own conv ops (the
/// reference used by the tests and the "before" figure of the benchmark).
pub struct CoordNet {
    pub cfg: CoordNetConfig,
    pub in_ch: usize,
    enc: Vec<ConvLayer>,
    fc: Vec<(candle_nn::Linear, bool)>,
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
        let specs_l = cfg.layers(in_ch);
        let layer = |l: &LayerSpec| -> Result<ConvLayer> {
            Ok(ConvLayer {
                w: get(&format!("{}.weight", l.name))?,
                b: get(&format!("{}.bias", l.name))?,
                spec: l.clone(),
            })
        };
        let of = |k: LayerKind| specs_l.iter().filter(move |l| l.kind == k);
        let mut convs = of(LayerKind::Conv).map(layer).collect::<Result<Vec<_>>>()?;
        let out = convs.pop().expect("the output layer");
        let enc = convs;
        let fc = of(LayerKind::Linear)
            .map(|l| {
                Ok((
                    candle_nn::Linear::new(
                        get(&format!("{}.weight", l.name))?,
                        Some(get(&format!("{}.bias", l.name))?),
                    ),
                    l.relu,
                ))
            })
            .collect::<Result<Vec<_>>>()?;
        let dec = of(LayerKind::ConvTranspose)
            .map(layer)
            .collect::<Result<Vec<_>>>()?;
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

    fn conv(&self, x: &Tensor, l: &ConvLayer) -> Result<Tensor> {
        let (stride, pad, relu) = (l.spec.stride, l.spec.pad, l.spec.relu);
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
        let (stride, pad, relu) = (l.spec.stride, l.spec.pad, l.spec.relu);
        if self.fast {
            return ops::bias_act(&ops::conv_transpose2d(x, &l.w, stride, pad)?, &l.b, relu);
        }
        let y = x
            .conv_transpose2d(&l.w, pad, 0, stride, 1)?
            .broadcast_add(&l.b.reshape((1, (), 1, 1))?)?;
        if relu {
            y.relu()
        } else {
            Ok(y)
        }
    }
}

impl Module for CoordNet {
    /// `[N, C, S, S]` → `[N, O, S, S]`: normalised object coordinates (channels 0–2) and,
    /// with a visible-mask head, its logit (channel [`VISIBLE_CHANNEL`]).
    fn forward(&self, x: &Tensor) -> Result<Tensor> {
        let n = x.dim(0)?;
        let mut skips = Vec::with_capacity(DEPTH);
        let mut h = x.clone();
        for l in &self.enc {
            h = self.conv(&h, l)?;
            skips.push(h.clone());
        }
        let (c, b) = (h.dim(1)?, h.dim(2)?);
        let mut f = h.flatten_from(1)?;
        for (l, relu) in &self.fc {
            f = l.forward(&f)?;
            if *relu {
                f = f.relu()?;
            }
        }
        let mut d = f.reshape((n, c, b, b))?;
        for l in &self.dec {
            if let Some(s) = l.spec.skip {
                d = Tensor::cat(&[&d, &skips[s]], 1)?;
            }
            d = self.deconv(&d, l)?;
        }
        self.conv(&d, &self.out)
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
/// `pred [N,O,S,S]` (its first 3 channels are the coordinates), `targets [N,K,3,S,S]` (K
/// symmetric variants, K ≥ 1), `mask [N,1,S,S]` (1 inside the object).
/// Huber(a) = q·(a − q/2) with q = min(a, δ).
pub fn masked_huber(pred: &Tensor, targets: &Tensor, mask: &Tensor, delta: f64) -> Result<Tensor> {
    let c = targets.dim(2)?;
    let per = per_target_huber(pred, targets, mask, delta)?; // [N, K]
    let cnt = (mask.sum((1, 2, 3))? * c as f64)?.clamp(1.0, f64::INFINITY)?; // [N]
    let best = per.min(1)?; // [N]
    (best / cnt)?.mean_all()
}

/// The masked Huber sum of each sample against each of its symmetric targets, `[N, K]` (the
/// terms [`masked_huber`] takes the minimum of).
fn per_target_huber(pred: &Tensor, targets: &Tensor, mask: &Tensor, delta: f64) -> Result<Tensor> {
    let (n, kk, c, s, s2) = targets.dims5()?;
    let pred = pred.narrow(1, 0, c)?;
    let p = pred.unsqueeze(1)?.broadcast_as((n, kk, c, s, s2))?;
    let a = (p - targets)?.abs()?;
    let q = a.clamp(0.0, delta)?;
    let hub = (&q * (a - (&q * 0.5)?)?)?;
    let m = mask.unsqueeze(1)?.broadcast_as((n, kk, c, s, s2))?;
    (hub * &m)?.sum((2, 3, 4))
}

/// `log(1 + e^z)`, written stably as `max(z, 0) + log(1 + e^−|z|)`: the binary cross-entropy
/// of logits `z` against targets `t` is `softplus(z) − t·z`.
fn softplus(z: &Tensor) -> Result<Tensor> {
    z.relu()? + (z.abs()?.neg()?.exp()? + 1.0)?.log()?
}

/// The visible-mask loss: binary cross-entropy of the logits `pred[:, VISIBLE_CHANNEL]` against
/// `fg [N,1,S,S]` (1: the object, 0: not the object, negative: ignored — outside the input
/// mask), averaged over each sample's counted pixels, then over the batch.
pub fn masked_bce(pred: &Tensor, fg: &Tensor) -> Result<Tensor> {
    let z = pred.narrow(1, VISIBLE_CHANNEL, 1)?;
    let w = fg.ge(0.0)?.to_dtype(DType::F32)?;
    let t = fg.clamp(0.0, 1.0)?;
    let l = ((softplus(&z)? - (&t * &z)?)? * &w)?.sum((1, 2, 3))?;
    let cnt = w.sum((1, 2, 3))?.clamp(1.0, f64::INFINITY)?;
    (l / cnt)?.mean_all()
}

/// The symmetry head's loss: binary cross-entropy of the logits `pred[:, channel]` on the
/// mask's pixels against 1 where the minimum of [`masked_huber`] chose the second of the
/// [`SYMMETRY_HEAD_VARIANTS`] targets, 0 where it chose the first (the identity); averaged
/// over each sample's mask pixels, then over the batch. `targets [N,2,3,S,S]`.
pub fn symmetry_bce(
    pred: &Tensor,
    targets: &Tensor,
    mask: &Tensor,
    delta: f64,
    channel: usize,
) -> Result<Tensor> {
    let (n, kk, _, s, s2) = targets.dims5()?;
    if kk != SYMMETRY_HEAD_VARIANTS {
        candle_core::bail!("a symmetry head needs {SYMMETRY_HEAD_VARIANTS} targets, got {kk}");
    }
    // The variant the minimum chose per sample; the identity wins a tie, as in the loss.
    let per = per_target_huber(&pred.detach(), targets, mask, delta)?.to_vec2::<f32>()?;
    let chose: Vec<f32> = per.iter().map(|r| (r[1] < r[0]) as u8 as f32).collect();
    let t = Tensor::from_vec(chose, (n, 1, 1, 1), pred.device())?.broadcast_as((n, 1, s, s2))?;
    let z = pred.narrow(1, channel, 1)?;
    let l = ((softplus(&z)? - (&t * &z)?)? * mask)?.sum((1, 2, 3))?;
    let cnt = mask.sum((1, 2, 3))?.clamp(1.0, f64::INFINITY)?;
    (l / cnt)?.mean_all()
}

#[cfg(test)]
mod tests {
    use super::*;

    /// The description is what both implementations are built from: its shapes are the
    /// parameters' shapes, its sizes halve down the encoder and double up the decoder, and each
    /// decoder layer takes the symmetric encoder output after the layer below.
    #[test]
    fn the_layer_description_drives_the_network() {
        let cfg = CoordNetConfig {
            input_size: 64,
            channels: vec![8, 16, 24, 32, 40],
            fc: 12,
            ..Default::default()
        };
        let layers = cfg.layers(4);
        let names: Vec<&str> = layers.iter().map(|l| l.name.as_str()).collect();
        assert_eq!(
            names,
            [
                "enc1", "enc2", "enc3", "enc4", "enc5", "fc1", "fc2", "fc3", "dec1", "dec2",
                "dec3", "dec4", "dec5", "out"
            ]
        );
        let enc: Vec<usize> = layers[..5].iter().map(|l| l.out_size).collect();
        assert_eq!(enc, [32, 16, 8, 4, 2]);
        let dec: Vec<usize> = layers[8..13].iter().map(|l| l.out_size).collect();
        assert_eq!(dec, [4, 8, 16, 32, 64]);
        for (i, l) in layers[8..13].iter().enumerate() {
            let s = l.skip.unwrap();
            assert_eq!(s, 4 - i);
            let below = if i == 0 { 40 } else { layers[8 + i - 1].out_ch };
            assert_eq!(l.in_ch, below + cfg.channels[s]);
            assert_eq!(
                l.in_size, layers[s].out_size,
                "skip from a layer of another size"
            );
        }
        assert_eq!(layers[5].in_ch, 40 * 2 * 2);
        assert!(!layers[13].relu && layers[13].out_ch == 3);
        // The candle module is built from it: its VarMap holds exactly these shapes.
        let vm = init_varmap(&cfg, 4, 0).unwrap();
        let data = vm.data().lock().unwrap();
        for (name, shape, _) in cfg.param_specs(4) {
            assert_eq!(data[&name].dims(), shape.as_slice(), "{name}");
        }
        assert_eq!(data.len(), 2 * layers.len());
        drop(data);
        let net = build(&cfg, 4, &vm).unwrap();
        let y = net
            .forward(&Tensor::zeros((2, 4, 64, 64), DType::F32, &Device::Cpu).unwrap())
            .unwrap();
        assert_eq!(y.dims(), [2, 3, 64, 64]);
    }
}
