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
use rand::{Rng, SeedableRng};
use serde::{Deserialize, Serialize};

use crate::nets::common::ops;
use crate::nets::common::roi::{nms, roi_align_batch, RoiBox};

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
        if self.channels.len() != 4 || self.channels.iter().any(|&c| c == 0) {
            return Err("seg net.channels needs 4 positive widths".into());
        }
        if self.input_width % DEEP_STRIDE != 0
            || self.input_height % DEEP_STRIDE != 0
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

    /// Input channels: RGB, and with `depth` the two depth planes and one per relief plane
    /// ([`Self::reliefs`]).
    pub fn in_channels(&self) -> usize {
        if self.depth {
            3 + DEPTH_PLANES + self.reliefs().len()
        } else {
            3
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
        let h = self.conv(x, "enc1", 2, true)?;
        let h = self.stage(&h, 2)?;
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

/// Image normalisation of the network input: `(v / 255 − MEAN) / STD` per channel.
pub const INPUT_MEAN: f32 = 0.5;
pub const INPUT_STD: f32 = 0.25;

/// An image already at network size as a normalised `[3, H, W]` input.
pub fn normalise_image(rgb: &image::RgbImage) -> Vec<f32> {
    let (w, h) = (rgb.width() as usize, rgb.height() as usize);
    let plane = w * h;
    let mut out = vec![0f32; 3 * plane];
    for (i, p) in rgb.pixels().enumerate() {
        for c in 0..3 {
            out[c * plane + i] = (p.0[c] as f32 / 255.0 - INPUT_MEAN) / INPUT_STD;
        }
    }
    out
}

/// Input planes a depth image adds: the depth relative to the image's median, and whether a
/// pixel has a depth (and with `[net] depth_relief` one more, [`relief_plane`]).
pub const DEPTH_PLANES: usize = 2;
/// Depth differences are divided by this (mm) in the depth plane: a 100 mm object stands
/// 0.33 above its table.
pub const DEPTH_UNIT_MM: f32 = 300.0;
/// The depth plane is clamped to ± this (a far wall does not swamp the objects).
pub const DEPTH_CLAMP: f32 = 4.0;

/// The relief plane's unit (mm): a surface 25 mm in front of its neighbourhood's mean reads 1.
pub const RELIEF_UNIT_MM: f32 = 25.0;
/// The relief plane is clamped to ± this (an object's outline against a far background).
pub const RELIEF_CLAMP: f32 = 3.0;
/// Half the side of the relief plane's neighbourhood (network pixels): 9×9.
pub const RELIEF_RADIUS: usize = 4;

/// A relief plane's neighbourhood and unit.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Relief {
    /// Half the side of the neighbourhood (network pixels).
    pub radius: usize,
    /// Depth difference (mm) that reads 1.
    pub unit_mm: f32,
}

/// The relief of an object's own shape (`[net] depth_relief`): 9×9, 25 mm.
pub const RELIEF: Relief = Relief {
    radius: RELIEF_RADIUS,
    unit_mm: RELIEF_UNIT_MM,
};

/// The relief at an object's scale (`[net] depth_relief_wide`): 25×25 network pixels (an
/// object of LM-O at 0.8 m spans about 30 at 256×192), 50 mm.
pub const RELIEF_WIDE: Relief = Relief {
    radius: 12,
    unit_mm: 50.0,
};

/// The depth input of a network: [`depth_planes`], then the [`relief_plane`] of them at each
/// of `reliefs` ([`SegNetConfig::reliefs`]).
pub fn depth_input(
    depth: &[f32],
    dw: usize,
    dh: usize,
    w: usize,
    h: usize,
    reliefs: &[Relief],
) -> std::result::Result<Vec<f32>, DepthInputError> {
    let mut planes = depth_planes(depth, dw, dh, w, h)?;
    for &r in reliefs {
        // Each reads only the first two planes.
        let p = relief_plane(&planes, w, h, r);
        planes.extend(p);
    }
    Ok(planes)
}

/// Local relief of the depth planes `planes` (`[DEPTH_PLANES, h, w]` as [`depth_planes`]
/// makes them): at each valid pixel, the mean depth of the valid pixels of its
/// `(2·r.radius + 1)²` neighbourhood minus its own depth (positive where the surface is
/// nearer than its surroundings), in units of `r.unit_mm`, clamped to ±[`RELIEF_CLAMP`];
/// 0 where the depth is missing.
pub fn relief_plane(planes: &[f32], w: usize, h: usize, r: Relief) -> Vec<f32> {
    let plane = w * h;
    let (d, valid) = (&planes[..plane], &planes[plane..2 * plane]);
    // Integral image of (sum of the valid depths, their count).
    let iw = w + 1;
    let mut integral = vec![[0f64; 2]; iw * (h + 1)];
    for y in 0..h {
        let mut row = [0f64; 2];
        for x in 0..w {
            if valid[y * w + x] > 0.0 {
                row[0] += d[y * w + x] as f64;
                row[1] += 1.0;
            }
            let above = integral[y * iw + x + 1];
            integral[(y + 1) * iw + x + 1] = [above[0] + row[0], above[1] + row[1]];
        }
    }
    let (radius, scale) = (r.radius, DEPTH_UNIT_MM / r.unit_mm);
    let mut out = vec![0f32; plane];
    for y in 0..h {
        let (y0, y1) = (y.saturating_sub(radius), (y + radius + 1).min(h));
        for x in 0..w {
            let i = y * w + x;
            if valid[i] <= 0.0 {
                continue;
            }
            let (x0, x1) = (x.saturating_sub(radius), (x + radius + 1).min(w));
            let [s, n] = [0, 1].map(|k| {
                integral[y1 * iw + x1][k] - integral[y0 * iw + x1][k] - integral[y1 * iw + x0][k]
                    + integral[y0 * iw + x0][k]
            });
            // n ≥ 1: the pixel itself is valid.
            let mean = s / n;
            out[i] = (((mean - d[i] as f64) as f32) * scale).clamp(-RELIEF_CLAMP, RELIEF_CLAMP);
        }
    }
    out
}

/// Why a depth image cannot be a network input.
#[derive(Debug, thiserror::Error, PartialEq)]
pub enum DepthInputError {
    #[error("depth has {got} values, the image {w}×{h} needs {need}")]
    Size {
        got: usize,
        w: usize,
        h: usize,
        need: usize,
    },
    #[error("depth has no valid pixel (all zero, negative or not finite)")]
    Empty,
}

/// The depth planes of a network input `w × h` from a depth image `dw × dh` (mm, row-major,
/// 0 = missing), sampled at the nearest pixel (no mixing of missing and valid values):
/// `[(d − median) / DEPTH_UNIT_MM clamped to ±DEPTH_CLAMP, 0 where missing]` then
/// `[1 where valid, −1 where missing]`. Relative to the image's median valid depth, so the
/// planes say how a surface stands out from its surroundings, not how far the camera is.
pub fn depth_planes(
    depth: &[f32],
    dw: usize,
    dh: usize,
    w: usize,
    h: usize,
) -> std::result::Result<Vec<f32>, DepthInputError> {
    if depth.len() != dw * dh || dw == 0 || dh == 0 {
        return Err(DepthInputError::Size {
            got: depth.len(),
            w: dw,
            h: dh,
            need: dw * dh,
        });
    }
    let valid = |v: f32| v.is_finite() && v > 0.0;
    let plane = w * h;
    let mut sampled = vec![0f32; plane];
    for y in 0..h {
        let sy = (((y as f64 + 0.5) * dh as f64 / h as f64) as usize).min(dh - 1);
        for x in 0..w {
            let sx = (((x as f64 + 0.5) * dw as f64 / w as f64) as usize).min(dw - 1);
            sampled[y * w + x] = depth[sy * dw + sx];
        }
    }
    let mut vals: Vec<f32> = sampled.iter().copied().filter(|&v| valid(v)).collect();
    if vals.is_empty() {
        return Err(DepthInputError::Empty);
    }
    let mid = vals.len() / 2;
    let median = *vals.select_nth_unstable_by(mid, f32::total_cmp).1;
    let mut out = vec![0f32; DEPTH_PLANES * plane];
    for (i, &v) in sampled.iter().enumerate() {
        if valid(v) {
            out[i] = ((v - median) / DEPTH_UNIT_MM).clamp(-DEPTH_CLAMP, DEPTH_CLAMP);
            out[plane + i] = 1.0;
        } else {
            out[plane + i] = -1.0;
        }
    }
    Ok(out)
}

/// A training image at network resolution with its instances.
#[derive(Debug, Clone)]
pub struct SegSample {
    /// `[C, H, W]` normalised (`C` = [`SegNetConfig::in_channels`]: RGB, then the depth
    /// planes).
    pub input: Vec<f32>,
    pub targets: Vec<SegTarget>,
}

/// A ground-truth instance at network input resolution.
#[derive(Debug, Clone)]
pub struct SegTarget {
    pub class: usize,
    /// `[x0, y0, x1, y1]` in input pixels.
    pub bbox: [f32; 4],
    /// Mask at input resolution (row-major, `input_width × input_height`).
    pub mask: Vec<bool>,
}

/// Numerically stable binary cross-entropy with logits: relu(x) − x·t + log(1 + e^−|x|).
pub fn bce_with_logits(x: &Tensor, t: &Tensor) -> Result<Tensor> {
    let e = x.abs()?.neg()?.exp()?;
    (x.relu()? - (x * t)?)? + (e + 1.0)?.log()?
}

/// The loss terms of one batch (scalars).
pub struct LossTerms {
    /// Centre heatmap focal loss.
    pub heat: Tensor,
    /// Box size and offset L1.
    pub reg: Tensor,
    /// Mask binary cross-entropy.
    pub mask: Tensor,
    /// RoI classifier cross-entropy (0 without one).
    pub cls: Tensor,
}

/// RoIs per image the RoI classifier trains on, besides one jittered box per instance: the
/// strongest heatmap peaks (the detections it will re-label, hard negatives included)...
pub const CLS_PEAK_ROIS: usize = 8;
/// ... and boxes at random (background, mostly).
pub const CLS_RANDOM_ROIS: usize = 2;
/// A RoI is labelled with the class of the instance it overlaps at least this much (IoU)...
pub const CLS_POS_IOU: f32 = 0.5;
/// ... background below this, and left out between the two.
pub const CLS_NEG_IOU: f32 = 0.4;
/// Jitter of the instance boxes: centre shift as a share of the side, and log-scale.
const CLS_JITTER_SHIFT: f32 = 0.12;
const CLS_JITTER_LOG_SCALE: f32 = 0.2;

/// The RoIs the classifier trains on for one image (feature coordinates) and their labels
/// (`classes` = background): jittered instance boxes, the strongest peaks of the current
/// heatmap, random boxes.
fn classifier_rois(
    gts: &[(RoiBox, usize)],
    peaks_of_image: &[Peak],
    classes: usize,
    hf: usize,
    wf: usize,
    rng: &mut StdRng,
) -> (Vec<RoiBox>, Vec<usize>) {
    let mut cand: Vec<RoiBox> = Vec::new();
    for (b, _) in gts {
        let (w, h) = (b[2] - b[0], b[3] - b[1]);
        let (cx, cy) = (
            (b[0] + b[2]) / 2.0 + rng.random_range(-CLS_JITTER_SHIFT..CLS_JITTER_SHIFT) * w,
            (b[1] + b[3]) / 2.0 + rng.random_range(-CLS_JITTER_SHIFT..CLS_JITTER_SHIFT) * h,
        );
        let sw = rng
            .random_range(-CLS_JITTER_LOG_SCALE..CLS_JITTER_LOG_SCALE)
            .exp();
        let sh = rng
            .random_range(-CLS_JITTER_LOG_SCALE..CLS_JITTER_LOG_SCALE)
            .exp();
        cand.push([
            cx - w * sw / 2.0,
            cy - h * sh / 2.0,
            cx + w * sw / 2.0,
            cy + h * sh / 2.0,
        ]);
    }
    let mut order: Vec<&Peak> = peaks_of_image.iter().collect();
    order.sort_by(|a, b| {
        b.score
            .partial_cmp(&a.score)
            .unwrap_or(std::cmp::Ordering::Equal)
    });
    cand.extend(order.iter().take(CLS_PEAK_ROIS).map(|q| q.bbox));
    let side = (wf.min(hf) as f32).max(2.0);
    for _ in 0..CLS_RANDOM_ROIS {
        let w = rng.random_range(1.0f32.ln()..(side / 2.0).ln()).exp();
        let h = (w * rng.random_range(0.5f32..2.0)).min(hf as f32);
        let x0 = rng.random_range(0.0..(wf as f32 - w).max(0.01));
        let y0 = rng.random_range(0.0..(hf as f32 - h).max(0.01));
        cand.push([x0, y0, x0 + w, y0 + h]);
    }
    let mut boxes = Vec::new();
    let mut labels = Vec::new();
    for b in cand {
        let best = gts
            .iter()
            .map(|(g, cl)| (crate::nets::common::roi::iou_xyxy(&b, g), *cl))
            .fold((0.0f32, classes), |a, v| if v.0 > a.0 { v } else { a });
        let label = if best.0 >= CLS_POS_IOU {
            best.1
        } else if best.0 < CLS_NEG_IOU {
            classes
        } else {
            continue;
        };
        boxes.push(b);
        labels.push(label);
    }
    (boxes, labels)
}

/// Losses of one batch.
pub fn losses(
    net: &SegNet,
    x: &Tensor,
    targets: &[Vec<SegTarget>],
    rng: &mut StdRng,
) -> Result<LossTerms> {
    let out = net.dense(x)?;
    let (n, c, hf, wf) = out.heat.dims4()?;
    let cells = hf * wf;
    // Heatmap targets: Gaussians at centres; positives at the centre cell.
    let mut heat_t = vec![0f32; n * c * cells];
    let mut centre_idx = Vec::new(); // (flat index into [N, cells], image)
    let mut size_t = Vec::new();
    let mut off_t = Vec::new();
    for (bi, ts) in targets.iter().enumerate() {
        for t in ts {
            let (x0, y0, x1, y1) = (
                t.bbox[0] / STRIDE as f32,
                t.bbox[1] / STRIDE as f32,
                t.bbox[2] / STRIDE as f32,
                t.bbox[3] / STRIDE as f32,
            );
            let (cx, cy) = ((x0 + x1) / 2.0, (y0 + y1) / 2.0);
            let (ix, iy) = (
                (cx.floor() as usize).min(wf - 1),
                (cy.floor() as usize).min(hf - 1),
            );
            let sigma = ((x1 - x0).min(y1 - y0) / 6.0).max(0.7);
            let plane = &mut heat_t[(bi * c + t.class) * cells..(bi * c + t.class + 1) * cells];
            for yy in 0..hf {
                for xx in 0..wf {
                    let d2 = ((xx as f32 - ix as f32).powi(2) + (yy as f32 - iy as f32).powi(2))
                        / (2.0 * sigma * sigma);
                    let v = (-d2).exp();
                    let cell = &mut plane[yy * wf + xx];
                    *cell = cell.max(v);
                }
            }
            plane[iy * wf + ix] = 1.0;
            centre_idx.push((bi * cells + iy * wf + ix) as u32);
            size_t.push([(x1 - x0).max(0.1).ln(), (y1 - y0).max(0.1).ln()]);
            off_t.push([cx - ix as f32, cy - iy as f32]);
        }
    }
    let dev = &Device::Cpu;
    let y = Tensor::from_vec(heat_t, (n, c, hf, wf), dev)?;
    let pos = y.ge(0.999)?.to_dtype(DType::F32)?;
    let neg = (1.0 - &pos)?;
    let p = candle_nn::ops::sigmoid(&out.heat)?.clamp(1e-4, 1.0 - 1e-4)?;
    let pos_l = ((1.0 - &p)?.sqr()? * p.log()? * &pos)?;
    let neg_w = (1.0 - &y)?.powf(4.0)?;
    let neg_l = (p.sqr()? * (1.0 - &p)?.log()? * neg_w * neg)?;
    let npos = centre_idx.len().max(1) as f64;
    let focal = ((pos_l + neg_l)?.sum_all()? * (-1.0 / npos))?;
    // Size and offset at the centre cells.
    let reg = if centre_idx.is_empty() {
        Tensor::zeros((), DType::F32, dev)?
    } else {
        let k = centre_idx.len();
        let ids = Tensor::from_vec(centre_idx.clone(), k, dev)?;
        let gather = |t: &Tensor| -> Result<Tensor> {
            t.permute((1, 0, 2, 3))?
                .reshape((2, n * cells))?
                .index_select(&ids, 1)
        };
        let st = Tensor::from_vec(
            size_t.iter().flat_map(|v| *v).collect::<Vec<f32>>(),
            (k, 2),
            dev,
        )?
        .t()?;
        let ot = Tensor::from_vec(
            off_t.iter().flat_map(|v| *v).collect::<Vec<f32>>(),
            (k, 2),
            dev,
        )?
        .t()?;
        let ls = (gather(&out.size)? - st)?.abs()?.mean_all()?;
        let lo = (gather(&out.offset)? - ot)?.abs()?.mean_all()?;
        (ls + lo)?
    };
    // Masks on jittered GT boxes.
    let ms = net.cfg.mask_size;
    let (iw, ih) = (net.cfg.input_width, net.cfg.input_height);
    // All images' RoIs go through the mask head at once; the loss is the mean over images of
    // per-image means.
    let mut rois: Vec<(usize, RoiBox)> = Vec::new();
    let mut mt = Vec::new();
    let mut sel = Vec::new();
    for (bi, ts) in targets.iter().enumerate() {
        for t in ts {
            let (w, h) = (t.bbox[2] - t.bbox[0], t.bbox[3] - t.bbox[1]);
            let j = |r: &mut StdRng, s: f32| r.random_range(-0.08f32..0.08) * s;
            let b = [
                t.bbox[0] + j(rng, w),
                t.bbox[1] + j(rng, h),
                t.bbox[2] + j(rng, w),
                t.bbox[3] + j(rng, h),
            ];
            sel.push((rois.len() * c + t.class) as u32);
            rois.push((bi, b.map(|v| v / STRIDE as f32)));
            for yy in 0..ms {
                for xx in 0..ms {
                    let px = (b[0] + (xx as f32 + 0.5) * (b[2] - b[0]) / ms as f32).round();
                    let py = (b[1] + (yy as f32 + 0.5) * (b[3] - b[1]) / ms as f32).round();
                    let inside = px >= 0.0 && py >= 0.0 && (px as usize) < iw && (py as usize) < ih;
                    mt.push(if inside && t.mask[py as usize * iw + px as usize] {
                        1f32
                    } else {
                        0.0
                    });
                }
            }
        }
    }
    let mask = if rois.is_empty() {
        Tensor::zeros((), DType::F32, dev)?
    } else {
        let r = rois.len();
        let logits = net.masks_of(&out, &rois)?.reshape((r * c, ms * ms))?;
        let picked = logits.index_select(&Tensor::from_vec(sel, r, dev)?, 0)?;
        let tgt = Tensor::from_vec(mt, (r, ms * ms), dev)?;
        let bce = bce_with_logits(&picked, &tgt)?;
        let mut per_image = Vec::new();
        let mut start = 0;
        for ts in targets.iter().filter(|ts| !ts.is_empty()) {
            per_image.push(bce.narrow(0, start, ts.len())?.mean_all()?);
            start += ts.len();
        }
        Tensor::stack(&per_image, 0)?.mean_all()?
    };
    let cls = if net.cfg.roi_classifier {
        classifier_loss(net, &out, targets, rng)?
    } else {
        Tensor::zeros((), DType::F32, dev)?
    };
    Ok(LossTerms {
        heat: focal,
        reg,
        mask,
        cls,
    })
}

/// Cross-entropy of the RoI classifier over [`classifier_rois`] of every image (the mean over
/// images of per-image means, as for the masks).
fn classifier_loss(
    net: &SegNet,
    out: &SegOutputs,
    targets: &[Vec<SegTarget>],
    rng: &mut StdRng,
) -> Result<Tensor> {
    let dev = &Device::Cpu;
    let (n, c, hf, wf) = out.heat.dims4()?;
    let mut per_image = Vec::new();
    for (bi, ts) in targets.iter().enumerate().take(n) {
        let found = image_peaks(out, bi, 0.0)?;
        let gts: Vec<(RoiBox, usize)> = ts
            .iter()
            .map(|t| (t.bbox.map(|v| v / STRIDE as f32), t.class))
            .collect();
        let (boxes, labels) = classifier_rois(&gts, &found, c, hf, wf, rng);
        if !boxes.is_empty() {
            per_image.push((bi, boxes, labels));
        }
    }
    if per_image.is_empty() {
        return Tensor::zeros((), DType::F32, dev);
    }
    let mut rois = Vec::new();
    let mut onehot = Vec::new();
    for (bi, boxes, labels) in &per_image {
        let w = 1.0 / (boxes.len() * per_image.len()) as f32;
        for (b, &l) in boxes.iter().zip(labels) {
            rois.push((*bi, *b));
            let mut row = vec![0f32; c + 1];
            row[l] = w;
            onehot.extend(row);
        }
    }
    let r = rois.len();
    let logits = net.roi_class_logits(&out.features, &rois)?;
    let weighted = Tensor::from_vec(onehot, (r, c + 1), dev)?;
    let lsm = candle_nn::ops::log_softmax(&logits, 1)?;
    (lsm * weighted)?.sum_all()?.neg()
}

/// One detected instance at full image resolution.
#[derive(Debug, Clone, Serialize)]
pub struct Instance {
    pub class: usize,
    pub score: f32,
    /// `[x0, y0, x1, y1]` in image pixels.
    pub bbox: [f32; 4],
    #[serde(skip)]
    pub mask: Vec<bool>,
    pub mask_pixels: usize,
}

/// How heatmap peaks become detections.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct DetectParams {
    /// Smallest centre-heatmap probability of a peak.
    pub score_threshold: f32,
    /// Per-class NMS overlap.
    pub nms_iou: f32,
    pub max_detections: usize,
    /// Re-label and re-score with the RoI classifier (when the network has one).
    pub roi_rescore: bool,
}

impl DetectParams {
    /// Per-class NMS, then at most `max_detections`: indices of the kept detections, best
    /// first.
    pub fn select(&self, boxes: &[RoiBox], scores: &[f32], classes: &[usize]) -> Vec<usize> {
        let mut keep = nms(boxes, scores, classes, self.nms_iou);
        keep.truncate(self.max_detections);
        keep
    }
}

/// A class the RoI classifier gives a box at least this probability becomes a detection of
/// that box (so a box keeps a second guess when the classifier is unsure).
pub const ROI_MIN_CLASS_PROB: f32 = 0.1;

/// A centre-heatmap peak, decoded to a box in feature cells.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Peak {
    pub class: usize,
    pub score: f32,
    /// `[x0, y0, x1, y1]` in feature cells.
    pub bbox: RoiBox,
}

/// Local maxima (3×3) of each class plane of `heat` (probabilities, `[c, hf, wf]`) at or
/// above `threshold`, with their boxes from `size` (log w, h) and `off` (sub-cell offset).
pub fn peaks(
    heat: &[f32],
    size: &[f32],
    off: &[f32],
    c: usize,
    hf: usize,
    wf: usize,
    threshold: f32,
) -> Vec<Peak> {
    let cells = hf * wf;
    let mut res = Vec::new();
    for cl in 0..c {
        let plane = &heat[cl * cells..(cl + 1) * cells];
        for y in 0..hf {
            for x in 0..wf {
                let v = plane[y * wf + x];
                if v < threshold {
                    continue;
                }
                let mut peak = true;
                for dy in -1i64..=1 {
                    for dx in -1i64..=1 {
                        let (xx, yy) = (x as i64 + dx, y as i64 + dy);
                        if (dx != 0 || dy != 0)
                            && xx >= 0
                            && yy >= 0
                            && (xx as usize) < wf
                            && (yy as usize) < hf
                            && plane[yy as usize * wf + xx as usize] > v
                        {
                            peak = false;
                        }
                    }
                }
                if !peak {
                    continue;
                }
                let i = y * wf + x;
                let (cx, cy) = (x as f32 + off[i], y as f32 + off[cells + i]);
                let (w, h) = (
                    size[i].clamp(-3.0, 5.0).exp(),
                    size[cells + i].clamp(-3.0, 5.0).exp(),
                );
                res.push(Peak {
                    class: cl,
                    score: v,
                    bbox: [cx - w / 2.0, cy - h / 2.0, cx + w / 2.0, cy + h / 2.0],
                });
            }
        }
    }
    res
}

/// The heatmap peaks of image `n` of a batch at or above `threshold` (no gradient).
pub fn image_peaks(out: &SegOutputs, n: usize, threshold: f32) -> Result<Vec<Peak>> {
    let (_, c, hf, wf) = out.heat.dims4()?;
    let heat = candle_nn::ops::sigmoid(&out.heat.get(n)?.detach())?
        .flatten_all()?
        .to_vec1::<f32>()?;
    let size = out.size.get(n)?.flatten_all()?.to_vec1::<f32>()?;
    let off = out.offset.get(n)?.flatten_all()?.to_vec1::<f32>()?;
    Ok(peaks(&heat, &size, &off, c, hf, wf, threshold))
}

/// Decodes detections for image `n` of a batch; masks pasted at `full_w × full_h`.
pub fn detect(
    net: &SegNet,
    out: &SegOutputs,
    n: usize,
    full_w: u32,
    full_h: u32,
    p: &DetectParams,
) -> Result<Vec<Instance>> {
    detect_flipped(net, out, None, n, full_w, full_h, p)
}

/// [`detect`] with test-time flipping when `mirrored` (the dense outputs of the same image
/// mirrored left-right) is given: peaks of the mean heatmap, box sizes and centre offsets
/// ([`SegOutputs::with_mirror`]), masks from the mean of both views' mask logits
/// ([`SegNet::masks_mirrored`]).
pub fn detect_flipped(
    net: &SegNet,
    out: &SegOutputs,
    mirrored: Option<&SegOutputs>,
    n: usize,
    full_w: u32,
    full_h: u32,
    p: &DetectParams,
) -> Result<Vec<Instance>> {
    let merged = mirrored.map(|m| out.with_mirror(m)).transpose()?;
    let out = merged.as_ref().unwrap_or(out);
    let (_, c, hf, wf) = out.heat.dims4()?;
    let found = image_peaks(out, n, p.score_threshold)?;
    let mut boxes: Vec<RoiBox> = found.iter().map(|q| q.bbox).collect();
    let mut scores: Vec<f32> = found.iter().map(|q| q.score).collect();
    let mut classes: Vec<usize> = found.iter().map(|q| q.class).collect();
    let mut keep = p.select(&boxes, &scores, &classes);
    if keep.is_empty() {
        return Ok(Vec::new());
    }
    if p.roi_rescore && net.cfg.roi_classifier {
        // Every class the RoI classifier finds likely becomes a detection of the box, scored
        // by the geometric mean of the peak's and the classifier's probabilities; then NMS
        // again, since peaks of several class planes on one object now share a class.
        let kb: Vec<(usize, RoiBox)> = keep.iter().map(|&i| (n, boxes[i])).collect();
        let probs = candle_nn::ops::softmax(&net.roi_class_logits(&out.features, &kb)?, 1)?
            .to_vec2::<f32>()?;
        let (mut nb, mut ns, mut nc) = (Vec::new(), Vec::new(), Vec::new());
        for (r, &i) in keep.iter().enumerate() {
            for (cl, &pc) in probs[r][..c].iter().enumerate() {
                if pc >= ROI_MIN_CLASS_PROB {
                    nb.push(boxes[i]);
                    ns.push((scores[i] * pc).sqrt());
                    nc.push(cl);
                }
            }
        }
        (boxes, scores, classes) = (nb, ns, nc);
        keep = p.select(&boxes, &scores, &classes);
        if keep.is_empty() {
            return Ok(Vec::new());
        }
    }
    let kb: Vec<RoiBox> = keep.iter().map(|&i| boxes[i]).collect();
    let mut logits = net.masks(out, n, &kb)?;
    if let Some(m) = mirrored {
        logits = ((logits + net.masks_mirrored(m, n, &kb)?)? * 0.5)?;
    }
    let ms = net.cfg.mask_size;
    let probs = candle_nn::ops::sigmoid(&logits)?
        .flatten_all()?
        .to_vec1::<f32>()?;
    // The input size is the feature size times the stride (any multiple of the deep stride
    // works: the network is fully convolutional).
    let sx = full_w as f32 / (wf * STRIDE) as f32;
    let sy = full_h as f32 / (hf * STRIDE) as f32;
    let mut res = Vec::new();
    for (r, &i) in keep.iter().enumerate() {
        let fb = boxes[i];
        // Feature cells → input pixels → image pixels.
        let bb = [
            fb[0] * STRIDE as f32 * sx,
            fb[1] * STRIDE as f32 * sy,
            fb[2] * STRIDE as f32 * sx,
            fb[3] * STRIDE as f32 * sy,
        ];
        let m = &probs[(r * c + classes[i]) * ms * ms..(r * c + classes[i] + 1) * ms * ms];
        let mut mask = vec![false; (full_w * full_h) as usize];
        let (bw, bh) = ((bb[2] - bb[0]).max(1e-3), (bb[3] - bb[1]).max(1e-3));
        let (x0, y0) = (bb[0].floor().max(0.0) as u32, bb[1].floor().max(0.0) as u32);
        let (x1, y1) = (
            (bb[2].ceil().max(0.0) as u32).min(full_w),
            (bb[3].ceil().max(0.0) as u32).min(full_h),
        );
        let mut count = 0;
        for y in y0..y1 {
            for x in x0..x1 {
                // Bilinear lookup in the M×M mask (bin centres at (i + 0.5)·bw/M).
                let u = ((x as f32 - bb[0]) / bw * ms as f32 - 0.5).clamp(0.0, (ms - 1) as f32);
                let v = ((y as f32 - bb[1]) / bh * ms as f32 - 0.5).clamp(0.0, (ms - 1) as f32);
                let (u0, v0) = (u.floor() as usize, v.floor() as usize);
                let (u1, v1) = ((u0 + 1).min(ms - 1), (v0 + 1).min(ms - 1));
                let (fu, fv) = (u - u0 as f32, v - v0 as f32);
                let p = (m[v0 * ms + u0] * (1.0 - fu) + m[v0 * ms + u1] * fu) * (1.0 - fv)
                    + (m[v1 * ms + u0] * (1.0 - fu) + m[v1 * ms + u1] * fu) * fv;
                if p > 0.5 {
                    mask[(y * full_w + x) as usize] = true;
                    count += 1;
                }
            }
        }
        res.push(Instance {
            class: classes[i],
            score: scores[i],
            bbox: bb,
            mask,
            mask_pixels: count,
        });
    }
    Ok(res)
}
