//! A trained segmentation network for inference: loaded from its checkpoint set (the one a
//! pipeline of a modality uses, [`seg_for`]), run at the config's inference scales with
//! test-time flipping, the scales' detections merged by NMS or by their mean score.

use std::path::{Path, PathBuf};

use anyhow::{Context, Result};
use candle_core::{Device, Tensor};
use image::RgbImage;

use crate::base::detection::{mask_box, mask_iou_within};
use crate::base::modality::Modality;
use crate::nets::seg::config::{
    net_input, seg_for, seg_refusal, ScaleMerge, SegCheckpointMeta, SegConfig, SegTrainConfig,
};
use crate::nets::seg::decode::{detect_flipped, Instance};
use crate::nets::seg::net::{build, init_varmap, mirror_w, SegNet, SegNetConfig, DEEP_STRIDE};
use crate::nets::seg::refine::{refine_instances, RefineParams};

/// Runs the network on one full-resolution image at each of the config's inference scales
/// and merges the detections (per-class NMS on the full-resolution boxes); with
/// `infer_refine`, the masks are then re-drawn by the image's colours (with
/// `infer_refine_score` each score multiplied by its mask's agreement with them,
/// [`crate::nets::seg::refine::mask_agreement`]), and with `infer_mask_box` each box becomes
/// its mask's; with `infer_cross_class` a detection that overlaps a better one of another
/// class is scored down ([`suppress_across_classes`]). `depth` (mm, row-major
/// at the image's size, 0 = missing) is needed by a network with depth input and ignored by
/// the others.
///
/// With several scales and `infer_scale_merge = "mean"`, each scale runs through all of this
/// on its own and their detections are merged as an ensemble's ([`merge_ensemble`]).
pub fn predict(
    net: &SegNet,
    cfg: &SegConfig,
    rgb: &RgbImage,
    depth: Option<&[f32]>,
) -> Result<Vec<Instance>> {
    predict_decoded(net, cfg, rgb, depth, cfg.train.infer_gamma)
}

/// [`predict`] with the image decoded by `gamma` ([`decode_image`]) instead of the config's
/// `infer_gamma` (1: as it is).
pub fn predict_decoded(
    net: &SegNet,
    cfg: &SegConfig,
    rgb: &RgbImage,
    depth: Option<&[f32]>,
    gamma: f32,
) -> Result<Vec<Instance>> {
    let t = &cfg.train;
    if t.infer_scales.len() > 1 && t.infer_scale_merge == ScaleMerge::Mean {
        let mut one = cfg.clone();
        let mut lists = Vec::with_capacity(t.infer_scales.len());
        for &s in &t.infer_scales {
            one.train.infer_scales = vec![s];
            lists.push(predict_decoded(net, &one, rgb, depth, gamma)?);
        }
        return Ok(merge_ensemble(lists, t.nms_iou, t.max_detections));
    }
    let image = rgb;
    let decoded = (gamma != 1.0).then(|| decode_image(rgb, gamma));
    let rgb = decoded.as_ref().unwrap_or(rgb);
    let scales = &t.infer_scales;
    // Network pixels per image pixel at each scale.
    let ratios: Vec<f32> = scales
        .iter()
        .map(|&s| scaled_input_size(&cfg.net, s).0 as f32 / rgb.width().max(1) as f32)
        .collect();
    let mut all = Vec::new();
    for (si, &s) in scales.iter().enumerate() {
        let (w, h) = scaled_input_size(&cfg.net, s);
        let c = cfg.net.in_channels();
        let x = Tensor::from_vec(
            net_input(&cfg.net, rgb, depth, w, h)?,
            (1, c, h, w),
            &Device::Cpu,
        )?;
        let out = net.dense(&x)?;
        let mirrored = if t.infer_flip {
            Some(net.dense(&mirror_w(&x)?)?)
        } else {
            None
        };
        let found = detect_flipped(
            net,
            &out,
            mirrored.as_ref(),
            0,
            rgb.width(),
            rgb.height(),
            &t.detect_params(),
        )?;
        if scales.len() > 1 && t.infer_split_px > 0.0 {
            all.extend(found.into_iter().filter(|d| {
                let [x0, y0, x1, y1] = d.bbox;
                let size = ((x1 - x0).max(0.0) * (y1 - y0).max(0.0)).sqrt();
                responsible_scale(size, &ratios, t.infer_split_px) == si
            }));
        } else {
            all.extend(found);
        }
    }
    let mut found = if scales.len() == 1 {
        all
    } else {
        let boxes: Vec<[f32; 4]> = all.iter().map(|d| d.bbox).collect();
        let scores: Vec<f32> = all.iter().map(|d| d.score).collect();
        let classes: Vec<usize> = all.iter().map(|d| d.class).collect();
        let keep = t.detect_params().select(&boxes, &scores, &classes);
        let mut slots: Vec<Option<Instance>> = all.into_iter().map(Some).collect();
        keep.into_iter().filter_map(|i| slots[i].take()).collect()
    };
    if t.infer_refine {
        let agreement = refine_instances(image, &mut found, &RefineParams::default());
        if t.infer_refine_score {
            for (d, a) in found.iter_mut().zip(agreement) {
                d.score *= a;
            }
            found.sort_by(|a, b| b.score.total_cmp(&a.score));
        }
    }
    if t.infer_mask_box {
        let w = image.width() as usize;
        for d in &mut found {
            if let Some(b) = mask_box(&d.mask, w) {
                d.bbox = b;
            }
        }
    }
    if t.infer_cross_class {
        suppress_across_classes(&mut found, image.width() as usize, CROSS_CLASS_IOU);
    }
    Ok(found)
}

/// Mask IoU above which [`suppress_across_classes`] lowers a detection's score: the IoU at
/// which the evaluation takes a detection for an instance
/// ([`crate::base::detection::MATCH_IOU`]), so that two detections that would both claim one
/// instance are the ones that compete.
pub const CROSS_CLASS_IOU: f32 = crate::base::detection::MATCH_IOU as f32;

/// Soft suppression across classes (`[train] infer_cross_class`): the per-class NMS lets one
/// object be detected as two classes, and the weaker detection is a false positive of its
/// class that may outrank that class's right detections. Greedily from the best score (as
/// soft-NMS), each detection of another class whose mask overlaps a kept one's by an IoU
/// above `iou` has its score multiplied by `1 − IoU`; nothing is dropped and classes, boxes
/// and masks stay, so that the recall is unchanged. Best first afterwards. `width`: the
/// masks' image width (row-major masks of one image).
pub fn suppress_across_classes(found: &mut [Instance], width: usize, iou: f32) {
    let boxes: Vec<Option<[f32; 4]>> = found.iter().map(|d| mask_box(&d.mask, width)).collect();
    let n = found.len();
    let mut done = vec![false; n];
    for _ in 0..n {
        let Some(i) = (0..n)
            .filter(|&k| !done[k])
            .max_by(|&a, &b| found[a].score.total_cmp(&found[b].score).then(b.cmp(&a)))
        else {
            break;
        };
        done[i] = true;
        let Some(bi) = boxes[i] else { continue };
        for j in 0..n {
            if done[j] || found[j].class == found[i].class {
                continue;
            }
            let Some(bj) = boxes[j] else { continue };
            if bi[2] <= bj[0] || bj[2] <= bi[0] || bi[3] <= bj[1] || bj[3] <= bi[1] {
                continue;
            }
            let o = mask_iou_within(&found[i].mask, &bi, &found[j].mask, &bj, width) as f32;
            if o > iou {
                found[j].score *= 1.0 - o;
            }
        }
    }
    found.sort_by(|a, b| b.score.total_cmp(&a.score));
}

/// Merges the detections of several networks on one image (an ensemble): per-class NMS at
/// box IoU `nms_iou` over all of them, and each kept detection scored by the mean over the
/// networks of their best same-class detection overlapping it by more than `nms_iou` (0 for
/// a network without one: the networks' probabilities averaged, so that what one network
/// alone finds counts for less than what all find); its box, class and mask are the
/// best-scored detection's. Best first, at most `max_detections`.
pub fn merge_ensemble(
    lists: Vec<Vec<Instance>>,
    nms_iou: f32,
    max_detections: usize,
) -> Vec<Instance> {
    let networks = lists.len();
    let all: Vec<(usize, Instance)> = lists
        .into_iter()
        .enumerate()
        .flat_map(|(m, l)| l.into_iter().map(move |d| (m, d)))
        .collect();
    let boxes: Vec<[f32; 4]> = all.iter().map(|(_, d)| d.bbox).collect();
    let scores: Vec<f32> = all.iter().map(|(_, d)| d.score).collect();
    let classes: Vec<usize> = all.iter().map(|(_, d)| d.class).collect();
    let keep = crate::nets::common::roi::nms(&boxes, &scores, &classes, nms_iou);
    let mut merged: Vec<Instance> = keep
        .into_iter()
        .map(|i| {
            // Each network's best detection of this object (0: none).
            let mut best = vec![0.0f32; networks];
            for (j, (m, d)) in all.iter().enumerate() {
                if j == i
                    || (d.class == classes[i]
                        && crate::nets::common::roi::iou_xyxy(&boxes[j], &boxes[i]) > nms_iou)
                {
                    best[*m] = best[*m].max(d.score);
                }
            }
            let mut d = all[i].1.clone();
            d.score = best.iter().sum::<f32>() / networks.max(1) as f32;
            d
        })
        .collect();
    merged.sort_by(|a, b| b.score.total_cmp(&a.score));
    merged.truncate(max_detections);
    merged
}

/// The inference scale responsible for an object `size` image pixels across (√ of its box
/// area) under `[train] infer_split_px = max_px`: of the scales at which it spans at most
/// `max_px` network pixels, the one that gives it the most; when it spans more at every
/// scale, the smallest. `ratios[i]` is scale `i`'s network pixels per image pixel (any
/// order, at least one). Every size has exactly one responsible scale, so a detection is
/// kept from one scale and dropped from the others.
pub fn responsible_scale(size: f32, ratios: &[f32], max_px: f32) -> usize {
    let by = |a: &(usize, &f32), b: &(usize, &f32)| a.1.total_cmp(b.1);
    ratios
        .iter()
        .enumerate()
        .filter(|(_, &r)| size * r <= max_px)
        .max_by(by)
        .or_else(|| ratios.iter().enumerate().min_by(by))
        .map_or(0, |(i, _)| i)
}

/// The image with every colour value `v` (0–1) raised to `gamma` (`SegTrainConfig::infer_gamma`:
/// 2.2 decodes a camera's display encoding to linear light), rounded to the nearest level.
pub fn decode_image(rgb: &RgbImage, gamma: f32) -> RgbImage {
    let lut: Vec<u8> = (0..=255u32)
        .map(|v| ((v as f32 / 255.0).powf(gamma) * 255.0).round() as u8)
        .collect();
    let mut out = rgb.clone();
    for p in out.pixels_mut() {
        p.0 = p.0.map(|v| lut[v as usize]);
    }
    out
}

/// The network input size at inference scale `s`: the training size times `s`, rounded to a
/// multiple of the deep stride (the network is fully convolutional).
pub fn scaled_input_size(net: &SegNetConfig, s: f32) -> (usize, usize) {
    let r =
        |v: usize| (((v as f32 * s) / DEEP_STRIDE as f32).round() as usize).max(1) * DEEP_STRIDE;
    (r(net.input_width), r(net.input_height))
}

/// Inference settings that replace a checkpoint's (`None`: the checkpoint's own), and further
/// networks merged with it: what `eval`, `predict` and `segment` flags and a
/// [`crate::pipeline::Pipeline`] set ([`SegPredictor::load_with`]).
#[derive(Debug, Clone, Default, PartialEq)]
pub struct SegOverrides {
    /// Inference scales (`infer_scales`).
    pub scales: Option<Vec<f32>>,
    /// Each object from one scale by its size (`infer_split_px`, network pixels; 0 off).
    pub split_px: Option<f32>,
    /// How the scales' detections are merged (`infer_scale_merge`).
    pub scale_merge: Option<ScaleMerge>,
    /// The RoI classifier's re-labelling (`roi_rescore`).
    pub roi_rescore: Option<bool>,
    /// Test-time flipping (`infer_flip`).
    pub flip: Option<bool>,
    /// The input decoding (`infer_gamma`: 1 the image as it is, 2.2 a camera's image decoded
    /// to linear light).
    pub gamma: Option<f32>,
    /// The masks' refinement by the image's colours (`infer_refine`).
    pub refine: Option<bool>,
    /// Each score times its mask's agreement with the image's colours
    /// (`infer_refine_score`).
    pub refine_score: Option<bool>,
    /// The detections' boxes from their masks (`infer_mask_box`).
    pub mask_box: Option<bool>,
    /// Soft suppression across classes (`infer_cross_class`).
    pub cross_class: Option<bool>,
    /// Detections kept per image at most (`max_detections`).
    pub max_detections: Option<usize>,
    /// Checkpoint folders of further networks of the same objects whose detections are
    /// merged with the network's ([`SegPredictor::add_member`]: an ensemble); empty: one
    /// network.
    pub ensemble: Vec<PathBuf>,
}

/// A trained segmentation network for inference.
pub struct SegPredictor {
    pub meta: SegCheckpointMeta,
    pub net: SegNet,
    _vm: candle_nn::VarMap,
    /// Further networks of the same objects and input whose detections are merged with this
    /// one's ([`merge_ensemble`]); empty: this network alone.
    members: Vec<SegPredictor>,
}

impl SegPredictor {
    /// Loads the segmentation network a pipeline of `modality` uses in `dir` ([`seg_for`]);
    /// an error says what is missing.
    pub fn load(dir: &Path, modality: Modality) -> Result<Self> {
        let (paths, _) = seg_for(dir, modality)
            .ok_or_else(|| anyhow::anyhow!(seg_refusal(dir, modality).unwrap_or_default()))?;
        Self::load_set(paths)
    }

    /// [`Self::load`], with the ensemble members and the inference settings of `o` (the
    /// settings apply to every member); an error names the member folder or the setting.
    pub fn load_with(dir: &Path, modality: Modality, o: &SegOverrides) -> Result<Self> {
        let mut p = Self::load(dir, modality)?;
        for m in &o.ensemble {
            let member = Self::load(m, modality)
                .with_context(|| format!("ensemble member {}", m.display()))?;
            p.add_member(member)
                .with_context(|| format!("ensemble member {}", m.display()))?;
        }
        if let Some(s) = &o.scales {
            p.set_scales(s)?;
        }
        if o.split_px.is_some() || o.scale_merge.is_some() {
            p.set_scale_split_and_merge(o.split_px, o.scale_merge)?;
        }
        if let Some(on) = o.roi_rescore {
            p.set_roi_rescore(on);
        }
        if let Some(on) = o.flip {
            p.set_flip(on);
        }
        if let Some(g) = o.gamma {
            p.set_gamma(g)?;
        }
        if let Some(on) = o.refine {
            p.set_refine(on);
        }
        if let Some(on) = o.mask_box {
            p.set_mask_box(on);
        }
        if let Some(on) = o.refine_score {
            p.set_refine_score(on);
        }
        if let Some(on) = o.cross_class {
            p.set_cross_class(on);
        }
        if let Some(n) = o.max_detections {
            p.set_max_detections(n)?;
        }
        Ok(p)
    }

    /// Loads one checkpoint set (weights, sidecar, optimiser state).
    pub fn load_set(paths: (PathBuf, PathBuf, PathBuf)) -> Result<Self> {
        let meta: SegCheckpointMeta =
            crate::nets::common::checkpoint::open_set(&paths, |m: &SegCheckpointMeta| m.step)?;
        let w = paths.0;
        let mut vm = init_varmap(&meta.config.net, meta.obj_ids.len(), 0)?;
        crate::nets::common::checkpoint::load_weights(&mut vm, &w).with_context(|| {
            format!(
                "{} does not fit the current network layout (a checkpoint of an earlier \
                 ipose?): train it again with `ipose train-seg`",
                w.display()
            )
        })?;
        let net = build(&meta.config.net, meta.obj_ids.len(), &vm)?;
        Ok(Self {
            meta,
            net,
            _vm: vm,
            members: Vec::new(),
        })
    }
    /// Detections in a full-resolution image; `depth` as for [`predict`]. With ensemble
    /// members ([`SegPredictor::add_member`]), every network's detections merged
    /// ([`merge_ensemble`]).
    pub fn predict(&self, rgb: &RgbImage, depth: Option<&[f32]>) -> Result<Vec<Instance>> {
        let own = predict(&self.net, &self.meta.config, rgb, depth)?;
        if self.members.is_empty() {
            return Ok(own);
        }
        let mut lists = vec![own];
        for m in &self.members {
            lists.push(m.predict(rgb, depth)?);
        }
        let t = &self.meta.config.train;
        Ok(merge_ensemble(lists, t.nms_iou, t.max_detections))
    }

    /// Adds a network whose detections are merged with this one's (an ensemble of runs of
    /// other seeds or recipes); it must detect the same objects, in the same order, from the
    /// same input (colour, or colour and depth). The inference settings set after this
    /// apply to every member.
    pub fn add_member(&mut self, other: SegPredictor) -> Result<()> {
        if other.meta.obj_ids != self.meta.obj_ids {
            anyhow::bail!(
                "ensemble member detects objects {:?}, this network {:?}: train both on the \
                 same models",
                other.meta.obj_ids,
                self.meta.obj_ids
            );
        }
        if other.takes_depth() != self.takes_depth() {
            anyhow::bail!("ensemble member and network differ in depth input");
        }
        self.members.push(other);
        Ok(())
    }

    /// Number of networks whose detections are merged (1 without members).
    pub fn networks(&self) -> usize {
        1 + self.members.len()
    }

    /// Whether the network takes depth (then it serves RGB-D only).
    pub fn takes_depth(&self) -> bool {
        self.meta.config.net.depth
    }

    /// Runs inference at these scales instead of the checkpoint's `infer_scales`.
    pub fn set_scales(&mut self, scales: &[f32]) -> Result<()> {
        self.set_checked("segmentation scales", |t| t.infer_scales = scales.to_vec())
    }

    /// Takes each object from one inference scale only ([`responsible_scale`], the
    /// checkpoint's `infer_split_px` otherwise; 0: all scales merged by NMS); an error names
    /// the allowed range.
    pub fn set_split_px(&mut self, max_px: f32) -> Result<()> {
        self.set_checked("segmentation scale split", |t| t.infer_split_px = max_px)
    }

    /// Sets the scale split ([`Self::set_split_px`]) and how the scales' detections are
    /// merged ([`ScaleMerge`]; the checkpoint's `infer_scale_merge` otherwise), each where
    /// given, checked together: `mean` takes no split, and one asked for with the other may
    /// lift the checkpoint's conflict; an error for `mean` with a split left above 0.
    pub fn set_scale_split_and_merge(
        &mut self,
        split_px: Option<f32>,
        merge: Option<ScaleMerge>,
    ) -> Result<()> {
        self.set_checked("segmentation scale split and merge", |t| {
            if let Some(m) = split_px {
                t.infer_split_px = m;
            }
            if let Some(m) = merge {
                t.infer_scale_merge = m;
            }
        })
    }

    /// Turns the RoI classifier's re-labelling at inference on or off (the checkpoint's
    /// `roi_rescore` otherwise); off gives the heatmap's own classes and scores.
    pub fn set_roi_rescore(&mut self, on: bool) {
        self.for_all(&|t| t.roi_rescore = on);
    }

    /// Turns test-time flipping on or off (the checkpoint's `infer_flip` otherwise).
    pub fn set_flip(&mut self, on: bool) {
        self.for_all(&|t| t.infer_flip = on);
    }

    /// Turns the masks' refinement by the image's colours on or off (the checkpoint's
    /// `infer_refine` otherwise).
    pub fn set_refine(&mut self, on: bool) {
        self.for_all(&|t| t.infer_refine = on);
    }

    /// Multiplies each detection's score by its mask's agreement with the image's colours
    /// (the IoU of the mask before and after the refinement), or not (the checkpoint's
    /// `infer_refine_score` otherwise); without the refinement it does nothing.
    pub fn set_refine_score(&mut self, on: bool) {
        self.for_all(&|t| t.infer_refine_score = on);
    }

    /// Gives each detection its mask's tight box instead of the regressed one, or not (the
    /// checkpoint's `infer_mask_box` otherwise).
    pub fn set_mask_box(&mut self, on: bool) {
        self.for_all(&|t| t.infer_mask_box = on);
    }

    /// Lowers the scores of detections that overlap a better one of another class, or not
    /// (the checkpoint's `infer_cross_class` otherwise; [`suppress_across_classes`]).
    pub fn set_cross_class(&mut self, on: bool) {
        self.for_all(&|t| t.infer_cross_class = on);
    }

    /// Keeps at most `n` detections per image instead of the checkpoint's `max_detections`
    /// (the cap applies after the per-class NMS, to the network's and to an ensemble's merged
    /// list); an error for 0.
    pub fn set_max_detections(&mut self, n: usize) -> Result<()> {
        self.set_checked("segmentation max_detections", |t| t.max_detections = n)
    }

    /// Decodes the images by this power instead of the checkpoint's `infer_gamma` (1: as
    /// they are; 2.2: a camera's images); an error names the allowed range.
    pub fn set_gamma(&mut self, gamma: f32) -> Result<()> {
        self.set_checked("segmentation input decoding", |t| t.infer_gamma = gamma)
    }

    /// Applies `f` to the inference settings of this network and of every ensemble member.
    fn for_all(&mut self, f: &impl Fn(&mut SegTrainConfig)) {
        f(&mut self.meta.config.train);
        self.members.iter_mut().for_each(|m| m.for_all(f));
    }

    /// [`Self::for_all`] for a setting that must pass [`SegTrainConfig::validate`] (each
    /// setting is checked on its own, so what passes for this network passes for its
    /// members); on an error, prefixed by `what`, nothing changes.
    fn set_checked(&mut self, what: &str, f: impl Fn(&mut SegTrainConfig)) -> Result<()> {
        let mut t = self.meta.config.train.clone();
        f(&mut t);
        t.validate().map_err(|e| anyhow::anyhow!("{what}: {e}"))?;
        self.for_all(&f);
        Ok(())
    }
}
