//! Which of a symmetric object's poses the image shows. A pose `P` and its turn `P·S` by a
//! symmetry `S` of the object have the same silhouette and the same depth, so neither stage 3's
//! reprojection inliers nor its depth scoring can tell them apart; the object's colours can,
//! where they are not symmetric themselves (the label on one side of LM-O's glue). The 2D
//! projection error (BOP's `proj`, the paper's metric) and real
//! annotations do tell them apart.
//!
//! [`turn_by_colour`] is stage 3's last step when `Pipeline::colour_turns` is on.

use nalgebra::Vector3;

use crate::base::object::ObjectModel;
use crate::base::pose::Pose;
use crate::data::bop::Frame;
use crate::render::{Renderer, Shading};

/// How much better (in [`colour_agreement`]) a symmetric variant must agree than the pose
/// stage 3 found before the pose is turned to it.
pub const TURN_MARGIN: f64 = 0.0;
/// Fewest mask pixels the model must cover for an agreement score.
pub const MIN_AGREEMENT_PIXELS: usize = 50;

/// Agreement of the object's vertex colours rendered at `pose` with the image on `pixels`: the
/// Pearson correlation, averaged over the three channels, between the rendered albedo and the
/// image's colour over the pixels the model covers (a gain and an offset per channel, as
/// light and camera give them, do not change it). In [−1, 1]; `None` when the model covers
/// fewer than [`MIN_AGREEMENT_PIXELS`] of the pixels or a channel is flat.
pub fn colour_agreement(
    renderer: &mut Renderer,
    model: &ObjectModel,
    pose: &Pose,
    frame: &Frame,
    pixels: &[(u32, u32)],
) -> Option<f64> {
    let items = renderer.render_model(model, pose, &frame.k);
    let albedo = Shading {
        light_dir: Vector3::z(),
        ambient: 1.0,
        intensity: 1.0,
    };
    // Per channel: Σa, Σo, Σa², Σo², Σao.
    let mut sums = [[0f64; 5]; 3];
    let mut n = 0usize;
    for &(x, y) in pixels {
        let Some(a) = renderer.color(&items, x, y, &albedo) else {
            continue;
        };
        let o = frame.rgb.get_pixel(x, y).0;
        for c in 0..3 {
            let (a, o) = (a[c] as f64, o[c] as f64 / 255.0);
            let s = &mut sums[c];
            s[0] += a;
            s[1] += o;
            s[2] += a * a;
            s[3] += o * o;
            s[4] += a * o;
        }
        n += 1;
    }
    if n < MIN_AGREEMENT_PIXELS {
        return None;
    }
    let nf = n as f64;
    let mut total = 0.0;
    for s in &sums {
        let va = s[2] - s[0] * s[0] / nf;
        let vo = s[3] - s[1] * s[1] / nf;
        let cov = s[4] - s[0] * s[1] / nf;
        if va <= 1e-9 * nf || vo <= 1e-9 * nf {
            return None;
        }
        total += cov / (va * vo).sqrt();
    }
    Some(total / 3.0)
}

/// The symmetric variant `pose·S⁻¹` (S one of the object's symmetries) whose colours agree
/// best with the image on `pixels` ([`colour_agreement`]), for an object with discrete
/// symmetries only (`models_info`'s `symmetries_discrete`; a continuous symmetry leaves the
/// pose as it is, as does an asymmetric object). The pose is kept unless a variant agrees better by more than
/// `min_margin`, or when the colours cannot be scored. Returns the pose and whether it was
/// turned.
pub fn turn_by_colour(
    renderer: &mut Renderer,
    model: &ObjectModel,
    pose: &Pose,
    frame: &Frame,
    pixels: &[(u32, u32)],
    min_margin: f64,
) -> (Pose, bool) {
    if model.info.symmetries_discrete.is_empty() || !model.info.symmetries_continuous.is_empty() {
        return (*pose, false);
    }
    let Ok(syms) = model.info.symmetry_transforms() else {
        return (*pose, false);
    };
    let Some(own) = colour_agreement(renderer, model, pose, frame, pixels) else {
        return (*pose, false);
    };
    let mut best = (own + min_margin, None);
    for s in syms.iter().skip(1) {
        // A network trained on the target S⁻¹·x of variant S poses P·S; its turn back is
        // P·S·S⁻¹ (BOP's fitted symmetries are not exactly involutory: LM-O's glue turns by
        // 178.5°, so P·S·S would be 3° off).
        let turned = pose * s.inverse();
        if let Some(a) = colour_agreement(renderer, model, &turned, frame, pixels) {
            if a > best.0 {
                best = (a, Some(turned));
            }
        }
    }
    match best.1 {
        Some(p) => (p, true),
        None => (*pose, false),
    }
}
