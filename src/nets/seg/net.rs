//! Stage 1: a lightweight Mask R-CNN-style instance segmentation network.
//!
//! Choice of detector: anchor-free centre heatmaps (CenterNet-style: per-class centre heatmap,
//! box size and sub-cell offset at output stride 8), because on a CPU it needs no anchor
//! matching or region-proposal stage and trains from scratch in minutes; boxes are decoded
//! from heatmap peaks and filtered by per-class NMS. Masks come from a Mask R-CNN head:
//! RoIAlign (14×14, bilinear) on the backbone features → conv → transposed conv → per-class
//! 28×28 mask logits, pasted back at full image resolution.

use candle_core::{DType, Device, Result, Tensor, Var};
use candle_nn::{VarBuilder, VarMap};
use rand::rngs::StdRng;
use rand::seq::SliceRandom;
use rand::{Rng, SeedableRng};
use serde::{Deserialize, Serialize};

use super::input::{ColourPlanes, Relief, DEPTH_PLANES, RELIEF, RELIEF_WIDE};
use crate::nets::common::ops;
use crate::nets::common::roi::{roi_align_batch, RoiBox};

/// Output stride of the backbone.
pub const STRIDE: usize = 8;
/// Stride of the backbone features a `mask_fine` mask head adds.
pub const FINE_STRIDE: usize = 4;
/// Largest input side a config may ask for.
pub const MAX_INPUT_SIDE: usize = 4096;
/// Largest layer width a config may ask for.
pub const MAX_WIDTH: usize = 4096;
/// Largest RoIAlign output size a config may ask for.
pub const MAX_ROI_SIZE: usize = 64;

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct SegNetConfig {
    /// Network input size (images are resized to it; a multiple of 16).
    pub input_width: usize,
    pub input_height: usize,
    /// Widths of the 4 stride-2 stages (strides 2, 4, 8, 16). The stride-16 stage is brought
    /// back to stride 8 and added to the stride-8 features (two scales); the heads and the
    /// mask head work on the fused stride-8 features (`channels[2]` wide).
    pub channels: Vec<usize>,
    /// Residual blocks (two 3×3 convolutions with group normalisation) after the stride-2
    /// convolution of stages 3 and 4 (strides 8 and 16: where the receptive field grows
    /// cheaply; at stride 4 they cost 45% of a step).
    pub res_blocks: usize,
    /// Groups of the group normalisation (each width must divide by it).
    pub norm_groups: usize,
    pub roi_size: usize,
    pub mask_size: usize,
    /// RGB-D input: the depth image as two more input channels (see [`depth_planes`]), three
    /// with `depth_relief`. A network trained so needs depth at inference and serves the
    /// RGB-D pipeline only.
    pub depth: bool,
    /// With `depth` (ignored without): one more input plane, the depth's local relief (see
    /// [`relief_plane`]): how each pixel stands out of its 9×9 neighbourhood, in units of
    /// [`RELIEF_UNIT_MM`], so that an object's own shape (a handle, a rim, a curved side)
    /// shows at full contrast rather than as a small ripple on the scene's depth range. On by
    /// default; a checkpoint of an earlier ipose, whose sidecar lacks the key, has none (see
    /// `seg_config::SegCheckpointMeta`).
    pub depth_relief: bool,
    /// With `depth` (ignored without): one more plane, the relief at an object's scale
    /// ([`RELIEF_WIDE`]: against the 25×25 neighbourhood, in 50 mm units), which says which
    /// surfaces stand in front of their surroundings as a whole (an object on its table)
    /// where the 9×9 relief shows their own shape. Off by default.
    pub depth_relief_wide: bool,
    /// Three more input planes after the colour: its local contrast per channel (see
    /// [`crate::nets::seg::input::contrast_planes`]), which a change of lighting or exposure
    /// leaves as it is. Off by default; a sidecar that lacks the key has none.
    pub rgb_contrast: bool,
    /// Three more input planes after the colour (and its contrast planes): the colour decoded,
    /// each value `v` → `v^2.2` (see [`crate::nets::seg::input::decoded_planes`]), so that the
    /// network sees an image both as a camera encodes it and as linear light. Trained with the
    /// rendered scene display-encoded (`[stream] shade_gamma = [0.4545, 0.4545]`) and
    /// the photos as they are, the colour planes then look like a camera's image and the
    /// decoded ones like the linear renders; at inference the image goes in as it is
    /// (`infer_gamma = 1`) and nothing is re-quantised. Off by default; a sidecar that lacks
    /// the key has none.
    pub rgb_decoded: bool,
    /// The mask head also sees the stride-4 backbone features (`channels[1]` wide, RoIAligned
    /// beside the fused stride-8 ones), so that the outline of a small object is drawn from
    /// twice as many feature cells. Off by default: it lifts mask mAP and recall of the
    /// 30-minute RGB-D recipe out of domain (`configs/recipes/segnet_rgbd_30min.toml`), but
    /// the 900-step RGB network of `ipose demo` ended lower with it (README). A sidecar that
    /// lacks the key has none (see `seg_config::SegCheckpointMeta`).
    pub mask_fine: bool,
    /// A second-stage RoI classifier (the box head of Faster/Mask R-CNN): RoIAlign on the
    /// fused features → two 3×3 convolutions (the first of stride 2) → a fully connected layer
    /// → the object classes plus background. At inference it re-labels and re-scores each
    /// heatmap detection from the features over the whole box (the centre heatmap decides
    /// from its centre cell's receptive field alone). A checkpoint of an earlier ipose, which
    /// lacks the key, has none.
    #[serde(default)]
    pub roi_classifier: bool,
    /// Width of the RoI classifier's hidden fully connected layer.
    pub roi_classifier_hidden: usize,
}

impl Default for SegNetConfig {
    fn default() -> Self {
        Self {
            input_width: 256,
            input_height: 192,
            channels: vec![16, 32, 64, 128],
            res_blocks: 1,
            norm_groups: 8,
            roi_size: 14,
            mask_size: 28,
            depth: false,
            depth_relief: true,
            depth_relief_wide: false,
            rgb_contrast: false,
            rgb_decoded: false,
            mask_fine: false,
            roi_classifier: false,
            roi_classifier_hidden: 256,
        }
    }
}

/// Stride of the deepest stage; input sizes must be multiples of it.
pub const DEEP_STRIDE: usize = 16;

impl SegNetConfig {
    pub fn validate(&self) -> std::result::Result<(), String> {
        if self.channels.len() != 4 || self.channels.contains(&0) {
            return Err("seg net.channels needs 4 positive widths".into());
        }
        if !self.input_width.is_multiple_of(DEEP_STRIDE)
            || !self.input_height.is_multiple_of(DEEP_STRIDE)
            || self.input_width == 0
            || self.input_height == 0
        {
            return Err(format!(
                "seg net input size must be a positive multiple of {DEEP_STRIDE}"
            ));
        }
        if self.input_width > MAX_INPUT_SIDE
            || self.input_height > MAX_INPUT_SIDE
            || self.channels.iter().any(|&c| c > MAX_WIDTH)
            || self.roi_size == 0
            || self.roi_size > MAX_ROI_SIZE
            || self.res_blocks > MAX_RES_BLOCKS
        {
            return Err(format!(
                "seg net: input sides ≤ {MAX_INPUT_SIDE}, channels ≤ {MAX_WIDTH}, 1 ≤ roi_size ≤ {MAX_ROI_SIZE}, res_blocks ≤ {MAX_RES_BLOCKS}"
            ));
        }
        if self.norm_groups == 0 || self.channels[2..].iter().any(|c| c % self.norm_groups != 0) {
            return Err(format!(
                "seg net.norm_groups = {}: channels[2] and channels[3] must divide by it",
                self.norm_groups
            ));
        }
        if self.channels[2] < 2 {
            return Err("seg net.channels[2] must be at least 2".into());
        }
        if self.roi_classifier
            && (self.roi_classifier_hidden == 0 || self.roi_classifier_hidden > MAX_WIDTH)
        {
            return Err(format!(
                "seg net.roi_classifier_hidden = {}: needs 1 to {MAX_WIDTH}",
                self.roi_classifier_hidden
            ));
        }
        if self.mask_size != 2 * self.roi_size {
            return Err("mask_size must be twice roi_size".into());
        }
        Ok(())
    }
    pub fn feat_size(&self) -> (usize, usize) {
        (self.input_width / STRIDE, self.input_height / STRIDE)
    }

    /// Input channels: RGB, with `rgb_contrast` its three contrast planes, with `rgb_decoded`
    /// its three decoded planes, and with `depth`
    /// the two depth planes and one per relief plane ([`Self::reliefs`]).
    pub fn in_channels(&self) -> usize {
        self.colour_channels()
            + if self.depth {
                DEPTH_PLANES + self.reliefs().len()
            } else {
                0
            }
    }

    /// Channels of the colour part of the input: RGB, and the planes of
    /// [`Self::colour_planes`].
    pub fn colour_channels(&self) -> usize {
        self.colour_planes().channels()
    }

    /// The planes after the colour: `rgb_contrast`, `rgb_decoded`.
    pub fn colour_planes(&self) -> ColourPlanes {
        ColourPlanes {
            contrast: self.rgb_contrast,
            decoded: self.rgb_decoded,
        }
    }

    /// The relief planes of the depth input (`depth_relief`, `depth_relief_wide`), in
    /// channel order; none without `depth`.
    pub fn reliefs(&self) -> Vec<Relief> {
        if !self.depth {
            return Vec::new();
        }
        [
            (self.depth_relief, RELIEF),
            (self.depth_relief_wide, RELIEF_WIDE),
        ]
        .into_iter()
        .filter_map(|(on, r)| on.then_some(r))
        .collect()
    }

    /// Width of the fused stride-8 features (heads and mask head).
    pub fn feat_channels(&self) -> usize {
        self.channels[2]
    }

    /// Channels the mask head takes from the stride-4 features (`mask_fine`), 0 without.
    pub fn mask_fine_channels(&self) -> usize {
        if self.mask_fine {
            self.channels[1]
        } else {
            0
        }
    }

    /// Side of the RoI classifier's feature grid (RoIAlign output after its stride-2
    /// convolution).
    pub fn cls_grid(&self) -> usize {
        self.roi_size.div_ceil(2)
    }

    /// (name, shape, fan_in) of all parameters.
    pub fn param_specs(&self, classes: usize) -> Vec<(String, Vec<usize>, usize)> {
        let c = &self.channels;
        let f = c[2];
        let mut v = Vec::new();
        let mut conv = |name: &str, o: usize, i: usize, k: usize| conv_spec(&mut v, name, o, i, k);
        conv("enc1", c[0], self.in_channels(), 3);
        conv("enc2", c[1], c[0], 3);
        conv("enc3", c[2], c[1], 3);
        conv("enc4", c[3], c[2], 3);
        for (stage, w) in [(3, c[2]), (4, c[3])] {
            for b in 0..self.res_blocks {
                conv(&format!("res{stage}_{b}.a"), w, w, 3);
                conv(&format!("res{stage}_{b}.b"), w, w, 3);
            }
        }
        conv("fuse", f, f, 3);
        conv("head", f, f, 3);
        conv("heat", classes, f, 1);
        conv("size", 2, f, 1);
        conv("offset", 2, f, 1);
        conv("mask1", f, f + self.mask_fine_channels(), 3);
        conv("mask1b", f, f, 3);
        // Transposed convolutions: weights [in, out, k, k].
        v.push(("up4.weight".into(), vec![c[3], f, 2, 2], c[3] * 4));
        v.push(("up4.bias".into(), vec![f], c[3] * 4));
        v.push(("mask2.weight".into(), vec![f, f / 2, 4, 4], f * 4));
        v.push(("mask2.bias".into(), vec![f / 2], f * 4));
        v.push(("mask3.weight".into(), vec![classes, f / 2, 1, 1], f / 2));
        v.push(("mask3.bias".into(), vec![classes], f / 2));
        if self.roi_classifier {
            let (g, hid) = (self.cls_grid(), self.roi_classifier_hidden);
            conv_spec(&mut v, "cls1", f, f, 3);
            conv_spec(&mut v, "cls2", f, f, 3);
            // Fully connected layers: weights [out, in].
            v.push(("cls_fc.weight".into(), vec![hid, f * g * g], f * g * g));
            v.push(("cls_fc.bias".into(), vec![hid], f * g * g));
            v.push(("cls_out.weight".into(), vec![classes + 1, hid], hid));
            v.push(("cls_out.bias".into(), vec![classes + 1], hid));
        }
        // Group-norm scales and shifts (the second of each block starts at 0: the block
        // starts as the identity).
        for (stage, w) in [(3, c[2]), (4, c[3])] {
            for b in 0..self.res_blocks {
                for n in ["a", "b"] {
                    v.push((format!("res{stage}_{b}.gn_{n}.gamma"), vec![w], 0));
                    v.push((format!("res{stage}_{b}.gn_{n}.beta"), vec![w], 0));
                }
            }
        }
        v
    }
}

/// Appends the (name, shape, fan_in) of a `k × k` convolution `i → o` and its bias.
fn conv_spec(v: &mut Vec<(String, Vec<usize>, usize)>, name: &str, o: usize, i: usize, k: usize) {
    v.push((format!("{name}.weight"), vec![o, i, k, k], i * k * k));
    v.push((format!("{name}.bias"), vec![o], i * k * k));
}

/// First stage with residual blocks.
const RES_FIRST_STAGE: usize = 3;
/// Most residual blocks per stage a config may ask for.
pub const MAX_RES_BLOCKS: usize = 8;

/// Variance floor of the group normalisation.
const GN_EPS: f64 = 1e-5;

/// Prior probability of an object centre (initial heatmap bias, as in CenterNet/RetinaNet).
const HEAT_PRIOR: f64 = 0.01;

pub fn init_varmap(cfg: &SegNetConfig, classes: usize, seed: u64) -> Result<VarMap> {
    cfg.validate().map_err(candle_core::Error::Msg)?;
    let vm = VarMap::new();
    let mut rng = StdRng::seed_from_u64(seed);
    {
        let mut data = vm.data().lock().unwrap();
        for (name, shape, fan) in cfg.param_specs(classes) {
            let n: usize = shape.iter().product();
            let vals: Vec<f32> = if name == "heat.bias" {
                vec![(-((1.0 - HEAT_PRIOR) / HEAT_PRIOR).ln()) as f32; n]
            } else if name.ends_with(".gn_b.gamma") {
                vec![0.0; n]
            } else if name.ends_with(".gamma") {
                vec![1.0; n]
            } else if name.ends_with(".bias") || name.ends_with(".beta") {
                vec![0.0; n]
            } else {
                let b = (6.0 / fan.max(1) as f64).sqrt() as f32;
                (0..n).map(|_| rng.random_range(-b..b)).collect()
            };
            data.insert(
                name,
                Var::from_tensor(&Tensor::from_vec(vals, shape.as_slice(), &Device::Cpu)?)?,
            );
        }
    }
    Ok(vm)
}

struct Layer {
    w: Tensor,
    b: Tensor,
}

pub struct SegNet {
    pub cfg: SegNetConfig,
    pub classes: usize,
    l: std::collections::HashMap<String, Layer>,
    /// Group-norm (gamma, beta) by name.
    gn: std::collections::HashMap<String, (Tensor, Tensor)>,
}

/// Backbone features and dense head outputs for a batch.
pub struct SegOutputs {
    /// `[N, C4, Hf, Wf]`
    pub features: Tensor,
    /// `[N, classes, Hf, Wf]` logits
    pub heat: Tensor,
    /// `[N, 2, Hf, Wf]` log(w, h) in feature cells
    pub size: Tensor,
    /// `[N, 2, Hf, Wf]` sub-cell centre offset
    pub offset: Tensor,
    /// `[N, C2, 2·Hf, 2·Wf]`: the stride-4 backbone features, for the mask head of a
    /// network with `mask_fine`.
    pub fine: Option<Tensor>,
}

impl SegOutputs {
    /// Test-time flip: these outputs averaged with those of the mirrored image (`mirrored`)
    /// mapped back: heatmap, box sizes and centre offsets. A peak trains on the cell that
    /// holds the object's centre at `(cell + offset)` (continuous coordinates, an edge at
    /// an integer), and the mirror of centre `u` on a grid of `w` cells is `w − u`, so the
    /// mirrored cells come back in reverse order with the x offset `1 − ox`. The features
    /// stay these (the mask head reads both views' itself: [`SegNet::masks_mirrored`]).
    pub fn with_mirror(&self, mirrored: &SegOutputs) -> Result<SegOutputs> {
        let mean = |a: &Tensor, b: &Tensor| (a + b)? * 0.5;
        let (ox, oy) = (self.offset.narrow(1, 0, 1)?, self.offset.narrow(1, 1, 1)?);
        let m = mirror_w(&mirrored.offset)?;
        let (mx, my) = (m.narrow(1, 0, 1)?.affine(-1.0, 1.0)?, m.narrow(1, 1, 1)?);
        Ok(SegOutputs {
            features: self.features.clone(),
            heat: mean(&self.heat, &mirror_w(&mirrored.heat)?)?,
            size: mean(&self.size, &mirror_w(&mirrored.size)?)?,
            offset: Tensor::cat(&[mean(&ox, &mx)?, mean(&oy, &my)?], 1)?,
            fine: self.fine.clone(),
        })
    }
}

/// Variance floor of MixStyle's per-channel statistics.
const MIXSTYLE_EPS: f64 = 1e-6;

/// One batch's draw of MixStyle (Zhou et al., "Domain Generalization with MixStyle", ICLR
/// 2021): image `i` takes the feature style (per-channel mean and standard deviation over the
/// image) `λ_i · own + (1 − λ_i) · image perm[i]'s`.
#[derive(Debug, Clone, PartialEq)]
pub struct StyleMix {
    /// A permutation of the batch.
    pub perm: Vec<u32>,
    /// Each image's own share, in [0, 1].
    pub lambda: Vec<f32>,
}

impl StyleMix {
    /// A random permutation of `n` images and `λ ~ Beta(alpha, alpha)` for each.
    pub fn draw(n: usize, alpha: f64, rng: &mut StdRng) -> Self {
        let mut perm: Vec<u32> = (0..n as u32).collect();
        perm.shuffle(rng);
        let lambda = (0..n).map(|_| beta_symmetric(alpha, rng) as f32).collect();
        Self { perm, lambda }
    }
}

/// A draw of `Beta(a, a)` (Jöhnk's method, in logarithms so that small `a` does not underflow).
fn beta_symmetric(a: f64, rng: &mut StdRng) -> f64 {
    loop {
        let (u, v): (f64, f64) = (rng.random(), rng.random());
        if u <= 0.0 || v <= 0.0 {
            continue;
        }
        let (lx, ly) = (u.ln() / a, v.ln() / a);
        let m = lx.max(ly);
        let ls = m + ((lx - m).exp() + (ly - m).exp()).ln();
        if ls <= 0.0 {
            return (lx - ls).exp();
        }
    }
}

/// MixStyle of `[N, C, H, W]` features: each image's features normalised by their own
/// per-channel mean and standard deviation over `H × W`, then given the mixed ones of
/// [`StyleMix`]. The statistics are constants to the gradient (as in the paper), so it
/// flows through the normalised features only. With every `λ = 1` it is the identity (up
/// to [`MIXSTYLE_EPS`]). What a feature's statistics carry in the first layers is mostly
/// the image's style — its colours, contrast, lighting — so mixing them across images makes
/// new styles of the same content, and the network cannot rely on one.
pub fn mix_style(x: &Tensor, m: &StyleMix) -> Result<Tensor> {
    let n = x.dim(0)?;
    if m.perm.len() != n || m.lambda.len() != n {
        candle_core::bail!(
            "mix_style: a draw for {} images on a batch of {n}",
            m.perm.len()
        );
    }
    let mu = x.mean_keepdim(3)?.mean_keepdim(2)?;
    let var = x
        .broadcast_sub(&mu)?
        .sqr()?
        .mean_keepdim(3)?
        .mean_keepdim(2)?;
    let sig = (var + MIXSTYLE_EPS)?.sqrt()?;
    let (mu, sig) = (mu.detach(), sig.detach());
    let normed = x.broadcast_sub(&mu)?.broadcast_div(&sig)?;
    let idx = Tensor::from_vec(m.perm.clone(), n, x.device())?;
    let lam = Tensor::from_vec(m.lambda.clone(), (n, 1, 1, 1), x.device())?;
    let rest = (1.0 - &lam)?;
    let mix = |t: &Tensor| -> Result<Tensor> {
        t.broadcast_mul(&lam)? + t.index_select(&idx, 0)?.broadcast_mul(&rest)?
    };
    normed.broadcast_mul(&mix(&sig)?)?.broadcast_add(&mix(&mu)?)
}

/// `x` mirrored left-right (its last dimension reversed).
pub fn mirror_w(x: &Tensor) -> Result<Tensor> {
    let w = x.dim(candle_core::D::Minus1)?;
    let idx = Tensor::from_vec((0..w as u32).rev().collect::<Vec<_>>(), w, x.device())?;
    x.index_select(&idx, x.rank() - 1)
}

impl SegNet {
    pub fn new(cfg: &SegNetConfig, classes: usize, vb: VarBuilder) -> Result<Self> {
        cfg.validate().map_err(candle_core::Error::Msg)?;
        let mut l = std::collections::HashMap::new();
        let mut gn = std::collections::HashMap::new();
        let specs = cfg.param_specs(classes);
        for (name, shape, _) in &specs {
            if let Some(base) = name.strip_suffix(".gamma") {
                gn.insert(
                    base.to_string(),
                    (
                        vb.get(shape.as_slice(), name)?,
                        vb.get(shape.as_slice(), &format!("{base}.beta"))?,
                    ),
                );
            }
            if let Some(base) = name.strip_suffix(".weight") {
                let bshape = &specs
                    .iter()
                    .find(|(n, _, _)| *n == format!("{base}.bias"))
                    .unwrap()
                    .1;
                l.insert(
                    base.to_string(),
                    Layer {
                        w: vb.get(shape.as_slice(), name)?,
                        b: vb.get(bshape.as_slice(), &format!("{base}.bias"))?,
                    },
                );
            }
        }
        Ok(Self {
            cfg: cfg.clone(),
            classes,
            l,
            gn,
        })
    }

    /// Group normalisation of `[N, C, H, W]` over groups of `norm_groups` channels, then the
    /// per-channel scale and shift `name.gamma`, `name.beta`.
    fn group_norm(&self, x: &Tensor, name: &str) -> Result<Tensor> {
        let (gamma, beta) = &self.gn[name];
        ops::group_norm(x, gamma, beta, self.cfg.norm_groups, GN_EPS)
    }

    /// `relu(x + gn_b(conv_b(relu(gn_a(conv_a(x))))))`.
    fn res_block(&self, x: &Tensor, name: &str) -> Result<Tensor> {
        let a = self.conv(x, &format!("{name}.a"), 1, false)?;
        let a = self.group_norm(&a, &format!("{name}.gn_a"))?.relu()?;
        let b = self.conv(&a, &format!("{name}.b"), 1, false)?;
        let b = self.group_norm(&b, &format!("{name}.gn_b"))?;
        (x + b)?.relu()
    }

    fn stage(&self, x: &Tensor, stage: usize) -> Result<Tensor> {
        let mut h = self.conv(x, &format!("enc{stage}"), 2, true)?;
        if stage < RES_FIRST_STAGE {
            return Ok(h);
        }
        for b in 0..self.cfg.res_blocks {
            h = self.res_block(&h, &format!("res{stage}_{b}"))?;
        }
        Ok(h)
    }

    fn conv(&self, x: &Tensor, name: &str, stride: usize, relu: bool) -> Result<Tensor> {
        let ly = &self.l[name];
        let k = ly.w.dim(2)?;
        ops::bias_act(&ops::conv2d(x, &ly.w, stride, k / 2)?, &ly.b, relu)
    }

    pub fn dense(&self, x: &Tensor) -> Result<SegOutputs> {
        self.dense_mixed(x, None)
    }

    /// [`Self::dense`], with the feature statistics of the first two stages mixed across the
    /// batch by `mix` (training only: [`mix_style`]).
    pub fn dense_mixed(&self, x: &Tensor, mix: Option<&StyleMix>) -> Result<SegOutputs> {
        let styled = |h: Tensor| -> Result<Tensor> {
            match mix {
                Some(m) => mix_style(&h, m),
                None => Ok(h),
            }
        };
        let h = styled(self.conv(x, "enc1", 2, true)?)?;
        let h = styled(self.stage(&h, 2)?)?;
        let c3 = self.stage(&h, 3)?;
        let fine = self.cfg.mask_fine.then_some(h);
        let c4 = self.stage(&c3, 4)?;
        // Two scales: the stride-16 features brought back to stride 8 and added.
        let ly = &self.l["up4"];
        let up = ops::bias_act(&ops::conv_transpose2d(&c4, &ly.w, 2, 0)?, &ly.b, true)?;
        let f = self.conv(&(c3 + up)?, "fuse", 1, true)?;
        let hd = self.conv(&f, "head", 1, true)?;
        Ok(SegOutputs {
            heat: self.conv(&hd, "heat", 1, false)?,
            size: self.conv(&hd, "size", 1, false)?,
            offset: self.conv(&hd, "offset", 1, false)?,
            features: f,
            fine,
        })
    }

    /// Mask logits `[R, classes, M, M]` for boxes (feature coordinates) on image `n`.
    pub fn masks(&self, out: &SegOutputs, n: usize, boxes: &[RoiBox]) -> Result<Tensor> {
        let rois: Vec<(usize, RoiBox)> = boxes.iter().map(|b| (n, *b)).collect();
        self.masks_of(out, &rois)
    }

    /// Mask logits `[R, classes, M, M]` for `(image, box)` RoIs (feature coordinates) of a
    /// batch.
    pub fn masks_of(&self, out: &SegOutputs, rois: &[(usize, RoiBox)]) -> Result<Tensor> {
        let mut r = roi_align_batch(&out.features, rois, self.cfg.roi_size)?;
        if self.cfg.mask_fine {
            let Some(fine) = &out.fine else {
                candle_core::bail!("mask_fine: the dense outputs lack the stride-4 features");
            };
            // Feature cells → stride-4 cells (the same convention: a cell's value at its
            // top-left corner's coordinate).
            let k = (STRIDE / FINE_STRIDE) as f32;
            let fr: Vec<(usize, RoiBox)> =
                rois.iter().map(|&(i, b)| (i, b.map(|v| v * k))).collect();
            let rf = roi_align_batch(fine, &fr, self.cfg.roi_size)?;
            r = Tensor::cat(&[&r, &rf], 1)?;
        }
        let m = self.conv(&r, "mask1", 1, true)?;
        let m = self.conv(&m, "mask1b", 1, true)?;
        let ly = &self.l["mask2"];
        let m = ops::bias_act(&ops::conv_transpose2d(&m, &ly.w, 2, 1)?, &ly.b, true)?;
        self.conv(&m, "mask3", 1, false)
    }

    /// Mask logits of `out`, the dense outputs of the *mirrored* image, for boxes (feature
    /// coordinates) of the unmirrored image `n`, mirrored back: what the network sees of
    /// each box in the mirror image, for test-time flipping.
    pub fn masks_mirrored(&self, out: &SegOutputs, n: usize, boxes: &[RoiBox]) -> Result<Tensor> {
        // Box edges are continuous coordinates (edge u at input pixel edge STRIDE·u), so on
        // a grid of `w` cells the mirror of edge u is w − u; the box's edges swap, and its M
        // bins come out reversed.
        let wf = out.heat.dim(3)? as f32;
        let rois: Vec<(usize, RoiBox)> = boxes
            .iter()
            .map(|b| (n, [wf - b[2], b[1], wf - b[0], b[3]]))
            .collect();
        mirror_w(&self.masks_of(out, &rois)?)
    }

    /// RoI classifier logits `[R, classes + 1]` (the last column is background) for
    /// `(image, box)` RoIs (feature coordinates) of a batch. Needs `roi_classifier`.
    pub fn roi_class_logits(&self, features: &Tensor, rois: &[(usize, RoiBox)]) -> Result<Tensor> {
        if !self.cfg.roi_classifier {
            candle_core::bail!("this segmentation network has no RoI classifier");
        }
        let r = roi_align_batch(features, rois, self.cfg.roi_size)?;
        let h = self.conv(&r, "cls1", 2, true)?;
        let h = self.conv(&h, "cls2", 1, true)?.flatten_from(1)?;
        let fc = &self.l["cls_fc"];
        let h = h.matmul(&fc.w.t()?)?.broadcast_add(&fc.b)?.relu()?;
        let o = &self.l["cls_out"];
        h.matmul(&o.w.t()?)?.broadcast_add(&o.b)
    }
}

pub fn build(cfg: &SegNetConfig, classes: usize, vm: &VarMap) -> Result<SegNet> {
    SegNet::new(
        cfg,
        classes,
        VarBuilder::from_varmap(vm, DType::F32, &Device::Cpu),
    )
}
