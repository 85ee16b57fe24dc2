//! Stage 2 of the pipeline: object coordinates of a mask's pixels, from the ground-truth pose
//! (rendered) or from the object's coordinate network (one pass for several crops).

use anyhow::{anyhow, Result};
use candle_core::{Device, Tensor};
use nalgebra::Point3;

use super::{Correspondences, Pipeline, MIN_MASK_PIXELS};
use crate::base::mask::Mask;
use crate::base::modality::Modality;
use crate::base::object::ObjectModel;
use crate::base::pose::Pose;
use crate::data::bop::Frame;
use crate::nets::coord::crops::{make_input, CropWindow};
use crate::nets::coord::data::loss_symmetries;
use crate::nets::coord::net::symmetry_says_turned;

/// A pixel is kept when the visible-mask logit is at least this (probability ≥ 0.5).
pub const VISIBLE_LOGIT_MIN: f32 = 0.0;

/// A coordinate network's output for one mask: `(x, y, object coordinate in mm)` of each pixel
/// it kept.
pub type NetCoords = Vec<(u32, u32, Point3<f64>)>;

/// The symmetry a symmetry head's logit refers to: the second of the loss's targets (the
/// first is the identity).
fn symmetry_turn(model: &ObjectModel) -> Result<Pose> {
    let syms = loss_symmetries(model)?;
    match syms.as_slice() {
        [_, s] => Ok(*s),
        _ => Err(anyhow!(
            "'{}': a coordinate network with a symmetry head needs an object with exactly one \
             symmetry besides the identity; its models_info has {}",
            model.name,
            syms.len().saturating_sub(1)
        )),
    }
}

impl Pipeline<'_> {
    /// True object coordinates of `pixels` (rendered from the GT pose; `None` where the
    /// object is not drawn).
    pub fn gt_coords(
        &mut self,
        model: &ObjectModel,
        gt: &Pose,
        frame: &Frame,
        pixels: &[(u32, u32)],
    ) -> Vec<Option<Point3<f64>>> {
        let item = self.renderer.render_model(model, gt, &frame.k);
        pixels
            .iter()
            .map(|&(x, y)| self.renderer.xyz(&item, x, y))
            .collect()
    }

    /// Predicted object coordinates of the mask pixels.
    pub fn net_coords(
        &mut self,
        model: &ObjectModel,
        modality: Modality,
        frame: &Frame,
        mask: &Mask,
        use_mask: bool,
    ) -> Result<NetCoords> {
        Ok(self
            .net_coords_batch(model, modality, frame, &[mask], use_mask)?
            .pop()
            .expect("one result per mask"))
    }

    /// [`Self::net_coords`] for several masks of one object in one pass of its network.
    pub fn net_coords_batch(
        &mut self,
        model: &ObjectModel,
        modality: Modality,
        frame: &Frame,
        masks: &[&Mask],
        use_mask: bool,
    ) -> Result<Vec<NetCoords>> {
        let pred = self.predictor(model, modality)?;
        let net_cfg = &pred.meta.config.net;
        let (size, in_ch) = (net_cfg.input_size, net_cfg.in_channels(modality));
        let mut wins = Vec::with_capacity(masks.len());
        let mut input = Vec::with_capacity(masks.len() * in_ch * size * size);
        for mask in masks {
            let win = CropWindow::from_mask(mask, pred.meta.config.train.crop_padding)
                .ok_or_else(|| anyhow!("empty mask"))?;
            input.extend(make_input(
                &frame.rgb,
                frame.depth.as_deref(),
                use_mask.then_some(*mask),
                &win,
                size,
                modality,
                model.diameter(),
                net_cfg.mask_plane,
            ));
            wins.push(win);
        }
        let x = Tensor::from_vec(input, (masks.len(), in_ch, size, size), &Device::Cpu)?;
        let out = pred.predict(&x)?;
        let plane = size * size;
        let (oc, visible, symmetry) = (
            net_cfg.out_channels(),
            net_cfg.visible_channel(),
            net_cfg.symmetry_channel(),
        );
        let norm = pred.meta.norm;
        // The symmetry a symmetry head's logit refers to (the second loss target).
        let turn = match symmetry {
            Some(_) => Some(symmetry_turn(model)?),
            None => None,
        };
        let mut all = Vec::with_capacity(masks.len());
        for (b, (mask, win)) in masks.iter().zip(&wins).enumerate() {
            let out = &out[b * oc * plane..(b + 1) * oc * plane];
            let mut res = Vec::new();
            let mut logit_sum = 0f64;
            for (x, y) in mask.pixels() {
                if let Some((i, j)) = win.to_crop(x as f64, y as f64, size) {
                    let o = j * size + i;
                    // A network with a visible-mask head drops the mask's pixels it does
                    // not see as the object (a detector's mask that leaks into the
                    // background or a neighbour).
                    if visible.is_some_and(|c| out[c * plane + o] < VISIBLE_LOGIT_MIN) {
                        continue;
                    }
                    if let Some(c) = symmetry {
                        logit_sum += out[c * plane + o] as f64;
                    }
                    let p = norm.denormalize(&[out[o], out[plane + o], out[2 * plane + o]]);
                    res.push((x, y, Point3::new(p[0] as f64, p[1] as f64, p[2] as f64)));
                }
            }
            // The symmetry head says the crop shows the object turned by its symmetry
            // relative to the coordinates: the ground truth's frame is that turn of them.
            if let Some(s) = turn.filter(|_| symmetry_says_turned(logit_sum, res.len())) {
                for (_, _, p) in res.iter_mut() {
                    *p = s * *p;
                }
            }
            all.push(res);
        }
        Ok(all)
    }

    /// Stage 2 alone for one detected instance: the object coordinates of the mask pixels
    /// (the coordinate network on the crop of `mask`, or [`Self::coordinate_override`]).
    pub fn correspondences(
        &mut self,
        frame: &Frame,
        obj_id: u32,
        mask: &Mask,
        modality: Modality,
        use_mask: bool,
    ) -> Result<Correspondences> {
        self.correspondences_batch(frame, obj_id, &[mask], modality, use_mask)?
            .pop()
            .expect("one result per mask")
    }

    /// [`Self::correspondences`] for several instances of one object, the crops through its
    /// network in one pass; one result per mask (a mask too small, or too few pixels with
    /// coordinates, is an error of its own). The outer error is the network's.
    pub fn correspondences_batch(
        &mut self,
        frame: &Frame,
        obj_id: u32,
        masks: &[&Mask],
        modality: Modality,
        use_mask: bool,
    ) -> Result<Vec<Result<Correspondences>>> {
        let model = self.model(obj_id)?;
        let pixels: Vec<Vec<(u32, u32)>> = masks.iter().map(|m| m.pixels()).collect();
        let usable: Vec<usize> = (0..masks.len())
            .filter(|&i| pixels[i].len() >= MIN_MASK_PIXELS)
            .collect();
        let mut found: Vec<Option<Correspondences>> = vec![None; masks.len()];
        match &self.coordinate_override {
            Some(f) => {
                for &i in &usable {
                    let (p, c): (Vec<_>, Vec<_>) = pixels[i]
                        .iter()
                        .zip(f(model, frame, &pixels[i]))
                        .filter_map(|(p, c)| c.map(|c| (*p, c)))
                        .unzip();
                    found[i] = Some(Correspondences {
                        pixels: p,
                        coords: c,
                    });
                }
            }
            None if !usable.is_empty() => {
                let sel: Vec<&Mask> = usable.iter().map(|&i| masks[i]).collect();
                let preds = self.net_coords_batch(model, modality, frame, &sel, use_mask)?;
                for (&i, pred) in usable.iter().zip(preds) {
                    found[i] = Some(Correspondences {
                        pixels: pred.iter().map(|&(x, y, _)| (x, y)).collect(),
                        coords: pred.into_iter().map(|(_, _, p)| p).collect(),
                    });
                }
            }
            None => {}
        }
        Ok(found
            .into_iter()
            .zip(&pixels)
            .map(|(c, px)| match c {
                None => Err(anyhow!(
                    "the mask has {} pixels (at least {MIN_MASK_PIXELS} are needed)",
                    px.len()
                )),
                Some(c) if c.pixels.len() < MIN_MASK_PIXELS => Err(anyhow!(
                    "{} of the mask's {} pixels with object coordinates (the others are off \
                     the crop or, for a network with a visible-mask head, not seen as the object)",
                    c.pixels.len(),
                    px.len()
                )),
                Some(c) => Ok(c),
            })
            .collect())
    }
}
