//! iPose's RGB-D pose.
//!
//! 1. Draw 3 mask pixels; their back-projected depths and predicted object coordinates give
//!    3D–3D correspondences; Kabsch; keep the hypothesis if all three transformed coordinates
//!    lie within `agreement_fraction · diameter` of their observed points; collect
//!    `hypotheses` (210).
//! 2. Score each by rendering the (decimated) model inside the mask's box and counting the
//!    mask pixels whose rendered and observed depths agree within `depth_fraction · diameter`,
//!    divided by the mask size.
//! 3. Point-to-plane ICP of the top `icp_top_k` (20): the observed cloud registered to the
//!    model; keep the lowest ICP error.
//! 4. Rendering-based refinement: render the model's *visible* surface under that pose inside
//!    the mask and ICP the observed cloud to it; `final = H_ICP · H_ref`.

use nalgebra::Point3;
use rand::rngs::StdRng;
use rand::SeedableRng;
use thiserror::Error;

use super::icp::{icp_point_to_plane, IcpError, IcpParams, IcpTarget};
use super::kabsch::kabsch;
use super::rgb_pose::sample_distinct;
use crate::base::camera::Intrinsics;
use crate::base::object::ObjectModel;
use crate::base::pose::Pose;
use crate::render::{RenderItem, RenderOptions, Renderer, Window};

/// Fewest valid mask pixels (depth and coordinates) for a pose.
pub const RGBD_MIN_PIXELS: usize = 12;
/// Pixels added around the mask's box for rendering.
const WINDOW_MARGIN_PX: i64 = 4;

#[derive(Debug, Error, PartialEq)]
pub enum RgbdPoseError {
    #[error("mask has {0} pixels; at least {RGBD_MIN_PIXELS} with valid depth are needed")]
    MaskTooSmall(usize),
    #[error("no mask pixel has a valid (positive, finite) depth")]
    NoDepth,
    #[error("only {0} mask pixels have finite coordinates and depth (need {RGBD_MIN_PIXELS})")]
    TooFewValid(usize),
    #[error("input sizes disagree: {0}")]
    Shape(String),
    #[error("no hypothesis passed the agreement check in {0} tries")]
    NoHypothesis(usize),
    #[error("ICP failed: {0}")]
    Icp(#[from] IcpError),
}

/// Which stages to run (the ablation's `ransac`, `+icp`, `+refine`).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct RgbdStages {
    pub icp: bool,
    pub refine: bool,
}

impl Default for RgbdStages {
    fn default() -> Self {
        Self {
            icp: true,
            refine: true,
        }
    }
}

/// Parameters; `Default` holds the paper's numbers.
#[derive(Debug, Clone, Copy)]
pub struct RgbdPoseParams {
    pub hypotheses: usize,
    /// Kabsch check: transformed coordinates within this fraction of the diameter (0.1).
    pub agreement_fraction: f64,
    pub max_tries: usize,
    /// Scoring: rendered and observed depths agree within this fraction of the diameter (0.1).
    pub depth_fraction: f64,
    /// Image scale of the scoring renders (depth agreement barely depends on resolution; 0.5
    /// renders a quarter of the pixels).
    pub scoring_scale: f64,
    /// Hypotheses refined by ICP (20).
    pub icp_top_k: usize,
    /// ICP settings; `max_correspondence_dist` is taken as `icp_dist_fraction · diameter`.
    pub icp: IcpParams,
    pub icp_dist_fraction: f64,
    /// Render → ICP rounds of the rendering-based refinement.
    pub refine_rounds: usize,
    pub stages: RgbdStages,
    pub seed: u64,
}

impl Default for RgbdPoseParams {
    fn default() -> Self {
        Self {
            hypotheses: 210,
            agreement_fraction: 0.1,
            max_tries: 20_000,
            depth_fraction: 0.1,
            scoring_scale: 0.5,
            icp_top_k: 20,
            icp: IcpParams {
                max_iterations: 15,
                eps_rot: 1e-4,
                eps_t: 1e-2,
                max_points_per_iteration: 500,
                max_points_eval: 1000,
                ..IcpParams::default()
            },
            icp_dist_fraction: 0.1,
            refine_rounds: 2,
            stages: RgbdStages::default(),
            seed: 0,
        }
    }
}

/// Result of the RGB-D pose.
#[derive(Debug, Clone)]
pub struct RgbdPoseResult {
    pub pose: Pose,
    /// Render score of the chosen hypothesis before ICP (share of mask pixels, 0–1).
    pub score: f64,
    /// Truncated ICP error (mm) of the final pose on the observed cloud (against the model).
    pub residual: f64,
    /// Share of observed points within the ICP distance of the model.
    pub inlier_fraction: f64,
    pub hypotheses: usize,
    pub tries: usize,
}

/// An object prepared for RGB-D pose: model plus kd-tree over its vertices.
pub struct RgbdModel<'a> {
    pub model: &'a ObjectModel,
    target: IcpTarget,
}

impl<'a> RgbdModel<'a> {
    pub fn new(model: &'a ObjectModel) -> Self {
        let target = IcpTarget::new(model.mesh.vertices.clone(), model.mesh.normals.clone())
            .expect("a validated mesh has vertices and normals");
        Self { model, target }
    }
}

/// The observation of one instance: depth image (mm, row-major, `k.width × k.height`, 0 =
/// missing), its mask pixels and one predicted object coordinate (model frame, mm) per pixel.
pub struct RgbdObservation<'a> {
    pub k: &'a Intrinsics,
    pub depth: &'a [f32],
    pub pixels: &'a [(u32, u32)],
    pub coords: &'a [Point3<f64>],
}

/// Estimates the pose of one instance from depth + predicted coordinates.
pub fn estimate_rgbd_pose(
    obs: &RgbdObservation,
    model: &RgbdModel,
    params: &RgbdPoseParams,
    renderer: &mut Renderer,
) -> Result<RgbdPoseResult, RgbdPoseError> {
    let k = obs.k;
    let (w, h) = (k.width as usize, k.height as usize);
    if obs.depth.len() != w * h {
        return Err(RgbdPoseError::Shape(format!(
            "depth has {} values for {w}×{h}",
            obs.depth.len()
        )));
    }
    if obs.pixels.len() != obs.coords.len() {
        return Err(RgbdPoseError::Shape(format!(
            "{} pixels, {} coordinates",
            obs.pixels.len(),
            obs.coords.len()
        )));
    }
    if obs.pixels.len() < RGBD_MIN_PIXELS {
        return Err(RgbdPoseError::MaskTooSmall(obs.pixels.len()));
    }
    let diameter = model.model.diameter();
    // Observed cloud and valid correspondences.
    let mut cloud = Vec::with_capacity(obs.pixels.len());
    let mut cam = Vec::new();
    let mut objc = Vec::new();
    let (mut x0, mut y0, mut x1, mut y1) = (i64::MAX, i64::MAX, i64::MIN, i64::MIN);
    let mut mask_obs: Vec<(u32, u32, f32)> = Vec::with_capacity(obs.pixels.len());
    for (&(x, y), c) in obs.pixels.iter().zip(obs.coords) {
        if x as usize >= w || y as usize >= h {
            return Err(RgbdPoseError::Shape(format!(
                "mask pixel ({x}, {y}) outside {w}×{h}"
            )));
        }
        let d = obs.depth[y as usize * w + x as usize];
        (x0, y0, x1, y1) = (
            x0.min(x as i64),
            y0.min(y as i64),
            x1.max(x as i64),
            y1.max(y as i64),
        );
        if !(d.is_finite() && d > 0.0) {
            continue;
        }
        let p = k.backproject(x as f64, y as f64, d as f64);
        cloud.push(p);
        mask_obs.push((x, y, d));
        if c.coords.iter().all(|v| v.is_finite()) {
            cam.push(p);
            objc.push(*c);
        }
    }
    if cloud.is_empty() {
        return Err(RgbdPoseError::NoDepth);
    }
    if cloud.len() < RGBD_MIN_PIXELS {
        return Err(RgbdPoseError::MaskTooSmall(cloud.len()));
    }
    if cam.len() < RGBD_MIN_PIXELS {
        return Err(RgbdPoseError::TooFewValid(cam.len()));
    }
    let m = WINDOW_MARGIN_PX;
    let window = Window::clipped(x0 - m, y0 - m, x1 + 1 + m, y1 + 1 + m, k);

    // 1. Hypotheses.
    let mut rng = StdRng::seed_from_u64(params.seed);
    let tol = params.agreement_fraction * diameter;
    let mut hyps: Vec<Pose> = Vec::with_capacity(params.hypotheses);
    let mut tries = 0;
    while hyps.len() < params.hypotheses && tries < params.max_tries {
        tries += 1;
        let s = sample_distinct::<3>(&mut rng, cam.len());
        let src = [objc[s[0]], objc[s[1]], objc[s[2]]];
        let dst = [cam[s[0]], cam[s[1]], cam[s[2]]];
        let Ok(r) = kabsch(&src, &dst) else { continue };
        if (0..3).all(|i| (r.pose * src[i] - dst[i]).norm() < tol) && r.pose.translation.z > 0.0 {
            hyps.push(r.pose);
        }
    }
    if hyps.is_empty() {
        return Err(RgbdPoseError::NoHypothesis(tries));
    }

    // 2. Render-based scoring, at `scoring_scale` of the image resolution.
    let dtol = (params.depth_fraction * diameter) as f32;
    let ss = params.scoring_scale.clamp(0.05, 1.0);
    let ks = k.scaled(ss);
    let to_s = |v: u32| (((v as f64 + 0.5) * ss - 0.5).round().max(0.0)) as u32;
    let mask_s: Vec<(u32, u32, f32)> = mask_obs
        .iter()
        .map(|&(x, y, d)| (to_s(x), to_s(y), d))
        .collect();
    let (sx0, sy0) = (
        to_s(x0.max(0) as u32) as i64 - 2,
        to_s(y0.max(0) as u32) as i64 - 2,
    );
    let (sx1, sy1) = (
        to_s(x1.max(0) as u32) as i64 + 3,
        to_s(y1.max(0) as u32) as i64 + 3,
    );
    let score_opts = RenderOptions {
        window: Window::clipped(sx0, sy0, sx1, sy1, &ks),
        cull_back_faces: model.model.cullable,
        ..Default::default()
    };
    let opts = RenderOptions {
        window,
        cull_back_faces: model.model.cullable,
        ..Default::default()
    };
    let mut scored: Vec<(f64, usize)> = Vec::with_capacity(hyps.len());
    for (i, hp) in hyps.iter().enumerate() {
        let item = [RenderItem {
            mesh: &model.model.scoring_mesh,
            pose: *hp,
            label: 1,
        }];
        renderer.render(&item, &ks, &score_opts);
        let agree = mask_s
            .iter()
            .filter(|(x, y, d)| {
                let r = renderer.depth(*x, *y);
                r > 0.0 && (r - d).abs() < dtol
            })
            .count();
        scored.push((agree as f64 / obs.pixels.len() as f64, i));
    }
    scored.sort_by(|a, b| b.0.partial_cmp(&a.0).unwrap().then(a.1.cmp(&b.1)));
    let (score, best_i) = scored[0];
    let mut pose = hyps[best_i];

    // 3. ICP of the top hypotheses: observed cloud → model; keep the lowest error.
    let icp_params = IcpParams {
        max_correspondence_dist: params.icp_dist_fraction * diameter,
        ..params.icp
    };
    if params.stages.icp {
        let mut best: Option<(f64, Pose)> = None;
        for &(_, i) in scored.iter().take(params.icp_top_k.max(1)) {
            let init = hyps[i].inverse();
            let Ok(r) = icp_point_to_plane(&cloud, &model.target, &init, &icp_params) else {
                continue;
            };
            if best.map(|b| r.error < b.0).unwrap_or(true) {
                best = Some((r.error, r.pose.inverse()));
            }
        }
        if let Some((_, p)) = best {
            pose = p;
        }
    }

    // 4. Rendering-based refinement on the visible surface inside the mask.
    if params.stages.refine {
        for _ in 0..params.refine_rounds {
            let item = [RenderItem {
                mesh: &model.model.mesh,
                pose,
                label: 1,
            }];
            renderer.render(&item, k, &opts);
            let mut pts = Vec::new();
            let mut nrm = Vec::new();
            for &(x, y) in obs.pixels {
                if let (Some(p), Some(n)) =
                    (renderer.xyz(&item, x, y), renderer.normal(&item, x, y))
                {
                    pts.push(pose * p);
                    nrm.push(pose.rotation * n);
                }
            }
            if pts.len() < RGBD_MIN_PIXELS {
                break;
            }
            let target = IcpTarget::new(pts, nrm)?;
            match icp_point_to_plane(&cloud, &target, &Pose::identity(), &icp_params) {
                Ok(r) => pose = r.pose.inverse() * pose,
                Err(_) => break,
            }
        }
    }

    let fin = super::icp::evaluate(
        &cloud,
        &model.target,
        &pose.inverse(),
        icp_params.max_correspondence_dist,
        0,
    );
    Ok(RgbdPoseResult {
        pose,
        score,
        residual: fin.error,
        inlier_fraction: fin.inlier_fraction,
        hypotheses: hyps.len(),
        tries,
    })
}
