//! The second look at inference: the classifier loaded from its checkpoint, and the
//! relabelling of a frame's detections ([`relabel`]).

use std::path::Path;

use anyhow::{anyhow, bail, Context, Result};
use candle_core::{Device, Module, Tensor};
use candle_nn::VarMap;
use image::RgbImage;

use super::net::{init_varmap, ClsNet};
use super::train::{checkpoint_paths, ClsMeta, MODALITY};
use crate::base::detection::Instance;
use crate::base::detection::{mask_box, mask_iou_within};
use crate::base::mask::Mask;
use crate::nets::coord::crops::{make_input, CropWindow};

/// Fewest mask pixels a detection is looked at again with (below, it keeps its class).
pub const MIN_LOOK_PIXELS: usize = 16;
/// Relabelling keeps at most this many detections of each detection it was given (its best
/// scored candidates that NMS leaves).
pub const MAX_PER_DETECTION: usize = 2;

/// A trained second look.
pub struct ClsPredictor {
    pub meta: ClsMeta,
    net: ClsNet,
    _vm: VarMap,
    /// Further classifiers of the same objects whose probabilities are averaged with this
    /// one's ([`Self::add_member`]: the second looks of an ensemble's members); empty: this
    /// classifier alone.
    members: Vec<ClsPredictor>,
}

impl ClsPredictor {
    /// Loads the checkpoint set in `dir`; an error names the folder and the command that
    /// trains it.
    pub fn load(dir: &Path) -> Result<Self> {
        let paths = checkpoint_paths(dir);
        if !paths.0.exists() {
            bail!(
                "no second look in {} ({} is missing): train it with `ipose train-cls --checkpoints {}`",
                dir.display(),
                paths.0.display(),
                dir.display()
            );
        }
        let meta: ClsMeta =
            crate::nets::common::checkpoint::open_set(&paths, |m: &ClsMeta| m.step)?;
        meta.config
            .validate()
            .map_err(|e| anyhow!("{}: {e}", paths.1.display()))?;
        let classes = meta.obj_ids.len() + 1;
        let mut vm = init_varmap(&meta.config.net, MODALITY.channels(), classes, 0)?;
        crate::nets::common::checkpoint::load_weights(&mut vm, &paths.0).with_context(|| {
            format!(
                "{} does not fit its sidecar's network: train it again with `ipose train-cls`",
                paths.0.display()
            )
        })?;
        let net = ClsNet::from_varmap(&meta.config.net, MODALITY.channels(), classes, &vm)?;
        Ok(Self {
            meta,
            net,
            _vm: vm,
            members: Vec::new(),
        })
    }

    /// Adds a classifier whose class probabilities are averaged with this one's (the second
    /// look of an ensemble member: another seed's); it must know the same objects in the same
    /// order. Its own crop size and padding are kept; this one's weight and thresholds decide.
    pub fn add_member(&mut self, other: ClsPredictor) -> Result<()> {
        if other.meta.obj_ids != self.meta.obj_ids {
            bail!(
                "second look of objects {:?} cannot be merged with one of {:?}: train both on the same models",
                other.meta.obj_ids,
                self.meta.obj_ids
            );
        }
        self.members.push(other);
        Ok(())
    }

    /// Number of classifiers whose probabilities are averaged (1 without members).
    pub fn networks(&self) -> usize {
        1 + self.members.len()
    }

    /// Sets the classifier's weight `a` in a detection's score `s^(1−a) · p^a`
    /// (`[infer] weight`); an error outside 0–1.
    pub fn set_weight(&mut self, a: f32) -> Result<()> {
        check_weight(a)?;
        self.meta.config.infer.weight = a;
        Ok(())
    }

    /// The class probabilities (objects, then background) of each mask's instance-aware
    /// crop of `rgb`, averaged over the members ([`Self::add_member`]); `None` for a mask of
    /// fewer than [`MIN_LOOK_PIXELS`] pixels.
    pub fn probabilities(&self, rgb: &RgbImage, masks: &[Mask]) -> Result<Vec<Option<Vec<f32>>>> {
        let mut sum = self.own_probabilities(rgb, masks)?;
        for m in &self.members {
            for (acc, p) in sum.iter_mut().zip(m.own_probabilities(rgb, masks)?) {
                if let (Some(acc), Some(p)) = (acc.as_mut(), p) {
                    acc.iter_mut().zip(p).for_each(|(a, v)| *a += v);
                }
            }
        }
        let n = self.networks() as f32;
        for p in sum.iter_mut().flatten() {
            p.iter_mut().for_each(|v| *v /= n);
        }
        Ok(sum)
    }

    /// [`Self::probabilities`] of this classifier alone.
    fn own_probabilities(&self, rgb: &RgbImage, masks: &[Mask]) -> Result<Vec<Option<Vec<f32>>>> {
        let s = self.meta.config.net.input_size;
        let pad = self.meta.config.train.crop_padding;
        let mut x = Vec::new();
        let mut which = Vec::new();
        for (i, m) in masks.iter().enumerate() {
            if let Some(input) = look_input(rgb, m, s, pad) {
                x.extend(input);
                which.push(i);
            }
        }
        let mut out = vec![None; masks.len()];
        if which.is_empty() {
            return Ok(out);
        }
        let n = which.len();
        let t = Tensor::from_vec(x, (n, MODALITY.channels(), s, s), &Device::Cpu)?;
        let probs = candle_nn::ops::softmax(&self.net.forward(&t)?, 1)?.to_vec2::<f32>()?;
        for (row, i) in probs.into_iter().zip(which) {
            if row.iter().any(|v| !v.is_finite()) {
                bail!("the second look gave non-finite class probabilities for detection {i}");
            }
            out[i] = Some(row);
        }
        Ok(out)
    }
}

/// The second look's input for the detection of mask `mask` in `rgb`: the instance-aware
/// crop of the coordinate networks (the mask's tight box made square and enlarged by
/// `padding`, resized to `size` × `size`, the pixels outside the mask zeroed), `[3, S, S]`;
/// `None` for a mask of fewer than [`MIN_LOOK_PIXELS`] pixels.
pub fn look_input(rgb: &RgbImage, mask: &Mask, size: usize, padding: f64) -> Option<Vec<f32>> {
    if mask.count() < MIN_LOOK_PIXELS {
        return None;
    }
    let win = CropWindow::from_mask(mask, padding)?;
    Some(make_input(
        rgb,
        None,
        Some(mask),
        &win,
        size,
        MODALITY,
        1.0,
        false,
    ))
}

/// An error unless `a` is a weight of the second look (0–1).
pub fn check_weight(a: f32) -> Result<()> {
    if !(0.0..=1.0).contains(&a) {
        bail!("the second look's weight {a}: needs 0 to 1");
    }
    Ok(())
}

/// The detector's evidence that detection `d` is of class `k`: its score for its own class;
/// for another, the centre heatmap's probability of `k` scaled as the score was scaled from
/// the heatmap's probability of its own class (the mask's agreement, the suppression across
/// classes); its score where the heatmap's probabilities are not kept.
pub fn detector_score(d: &Instance, k: usize) -> f32 {
    if k == d.class {
        return d.score;
    }
    match (d.class_scores.get(k), d.class_scores.get(d.class)) {
        (Some(&hk), Some(&own)) if own > 0.0 => hk * d.score / own,
        _ => d.score,
    }
}

/// The second look a command runs, loaded: `asked` (`--second-look`), else by default the
/// one of a colour pipeline (`modality` RGB) of the segmentation network (`seg_net`) whose
/// `checkpoints` hold one — said on stderr unless `quiet`. Asked for, it must load: an error
/// says what is missing, or that the masks do not come from the segmentation network. The
/// segmentation network's ensemble members (`ensemble`, `--seg-ensemble`) that hold a second
/// look of their own add it ([`ClsPredictor::add_member`]: the classifiers' probabilities
/// averaged); one that holds none is said on stderr unless `quiet`.
pub fn second_look_wanted(
    asked: Option<bool>,
    seg_net: bool,
    modality: crate::base::modality::Modality,
    checkpoints: &Path,
    ensemble: &[std::path::PathBuf],
    quiet: bool,
) -> Result<Option<ClsPredictor>> {
    let mut p = match asked {
        Some(false) => return Ok(None),
        Some(true) => {
            if !seg_net {
                bail!("--second-look decides the segmentation network's detections again: it needs the network's masks (--seg net, no --detections)");
            }
            ClsPredictor::load(checkpoints)?
        }
        None => {
            if !(seg_net && modality == MODALITY && checkpoint_paths(checkpoints).0.exists()) {
                return Ok(None);
            }
            let p = ClsPredictor::load(checkpoints)?;
            if !quiet {
                eprintln!(
                    "the second look in {} decides the detections' classes again (--second-look false: the detector's own)",
                    checkpoints.display()
                );
            }
            p
        }
    };
    for dir in ensemble {
        if !checkpoint_paths(dir).0.exists() {
            if !quiet {
                eprintln!(
                    "ensemble member {} holds no second look: the others' decide",
                    dir.display()
                );
            }
            continue;
        }
        let m = ClsPredictor::load(dir)
            .with_context(|| format!("ensemble member {}", dir.display()))?;
        p.add_member(m)
            .with_context(|| format!("ensemble member {}", dir.display()))?;
    }
    Ok(Some(p))
}

/// A frame's detections (object id, instance; `seg_ids` maps an instance's class index to
/// its object id) decided again by the second look ([`super`]): each becomes a detection of
/// every object the classifier gives at least `min_class_prob`, of its likeliest object and
/// of the class the detector gave it, scored `d^(1−a) · p^a` (`d` = [`detector_score`] where
/// `detector_per_class`, else the detection's score), with the mask head's mask of that class
/// (its own where the head's probabilities are not kept); objects the segmentation network
/// does not know are skipped. Then NMS within each object by mask IoU, best first, at most
/// [`MAX_PER_DETECTION`] of each detection given. A detection the classifier cannot look at
/// (a tiny mask) is kept as it is.
pub fn relabel(
    pred: &ClsPredictor,
    rgb: &RgbImage,
    mut dets: Vec<(u32, Instance)>,
    seg_ids: &[u32],
) -> Result<Vec<(u32, Instance)>> {
    let (w, h) = rgb.dimensions();
    if dets.iter().any(|(_, d)| d.mask.len() != (w * h) as usize) {
        bail!("the second look: a detection's mask is not of the image's size {w}×{h}");
    }
    // The crops read the masks: lent to them and given back, not copied.
    let masks: Vec<Mask> = dets
        .iter_mut()
        .map(|(_, d)| Mask {
            width: w,
            height: h,
            data: std::mem::take(&mut d.mask),
        })
        .collect();
    let probs = pred.probabilities(rgb, &masks);
    for ((_, d), m) in dets.iter_mut().zip(masks) {
        d.mask = m.data;
    }
    let probs = probs?;
    let inf = &pred.meta.config.infer;
    let objects = pred.meta.obj_ids.len();
    let n_dets = dets.len();
    // Each candidate with a box that holds every pixel of its mask (what the IoU below needs)
    // and the index of its detection: the detection's own mask's tight box joined with its
    // box, in which the mask head's masks of the other classes are pasted — one scan of the
    // image per detection, not per candidate.
    let mut out: Vec<(u32, Instance, [f32; 4], usize)> = Vec::new();
    for (di, ((id, d), p)) in dets.into_iter().zip(probs).enumerate() {
        let b = d.bbox;
        let own = mask_box(&d.mask, w as usize).unwrap_or(b);
        let holder = [
            own[0].min(b[0].floor()),
            own[1].min(b[1].floor()),
            own[2].max(b[2].ceil()),
            own[3].max(b[3].ceil()),
        ];
        let Some(p) = p else {
            out.push((id, d, holder, di));
            continue;
        };
        let best = super::train::argmax(&p[..objects]);
        for (j, &pj) in p[..objects].iter().enumerate() {
            let obj = pred.meta.obj_ids[j];
            if pj < inf.min_class_prob && j != best && obj != id {
                continue;
            }
            let Some(k) = seg_ids.iter().position(|&o| o == obj) else {
                continue;
            };
            let Some((mask, n)) = d.mask_of(k, w, h) else {
                continue;
            };
            if n == 0 {
                continue;
            }
            let a = inf.weight;
            let s = if inf.detector_per_class {
                detector_score(&d, k)
            } else {
                d.score
            };
            let score = s.max(0.0).powf(1.0 - a) * pj.powf(a);
            out.push((
                obj,
                Instance {
                    class: k,
                    score,
                    bbox: d.bbox,
                    mask,
                    mask_pixels: n,
                    class_scores: d.class_scores.clone(),
                    mask_probs: d.mask_probs.clone(),
                },
                holder,
                di,
            ));
        }
    }
    out.sort_by(|a, b| b.1.score.total_cmp(&a.1.score));
    let mut kept: Vec<(u32, Instance, [f32; 4])> = Vec::new();
    let mut per = vec![0usize; n_dets];
    for (id, d, b, di) in out {
        if per[di] >= MAX_PER_DETECTION {
            continue;
        }
        let dup = kept.iter().any(|(kid, k, kb)| {
            *kid == id && mask_iou_within(&k.mask, kb, &d.mask, &b, w as usize) > inf.nms_iou
        });
        if !dup {
            per[di] += 1;
            kept.push((id, d, b));
        }
    }
    Ok(kept.into_iter().map(|(id, d, _)| (id, d)).collect())
}
