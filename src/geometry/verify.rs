//! Verification of a pose against what was observed: the confidence a user thresholds.
//!
//! A pose is scored by what the geometry confirms, never by the detector's belief alone:
//! * the **silhouette**: the share of the instance's mask that the model, rendered at the
//!   pose, covers (an occluded object's visible mask lies inside its full silhouette, so
//!   occlusion costs nothing);
//! * for RGB, the **reprojection**: the share of the mask pixels whose predicted object
//!   coordinates project within `reprojection_px` of their pixel under the pose;
//! * for RGB-D, the **depth agreement**: the share of the mask pixels with a measured depth
//!   where the rendered depth agrees within `depth_fraction · diameter`, and the
//!   **coordinate agreement**: the share of the pixels with a measured depth whose predicted
//!   object coordinates, moved by the pose, lie within `depth_fraction · diameter` of the
//!   back-projected measurement (the 3D form of the reprojection; a pose that merely lies on
//!   a surface, such as a table under a false detection, agrees in depth but not here).
//!
//! The score is the geometric mean of these shares — of reprojection and silhouette (RGB), of
//! depth agreement, coordinate agreement and silhouette (RGB-D) — in [0, 1]: a pose scores
//! 0.6 when its evidence is, on average over the checks, 60% of the mask. A wrong detection — another object's pixels, clutter — gets coordinates that no
//! single pose explains, and so a low score whatever the detector said.

use nalgebra::{Point2, Point3};
use serde::Serialize;

use crate::base::camera::Intrinsics;
use crate::base::object::ObjectModel;
use crate::base::pose::Pose;
use crate::render::{RenderItem, RenderOptions, Renderer, Window};

/// Reprojection threshold of the RGB verification (px): BOP's tightest 2D-projection bound.
pub const VERIFY_REPROJECTION_PX: f64 = 5.0;
/// Depth agreement of the RGB-D verification, as a fraction of the object's diameter (the
/// RGB-D hypothesis scoring's own tolerance).
pub const VERIFY_DEPTH_FRACTION: f64 = 0.1;

/// Verification settings; `Default` holds the constants above.
#[derive(Debug, Clone, Copy)]
pub struct VerifyParams {
    pub reprojection_px: f64,
    pub depth_fraction: f64,
}

impl Default for VerifyParams {
    fn default() -> Self {
        Self {
            reprojection_px: VERIFY_REPROJECTION_PX,
            depth_fraction: VERIFY_DEPTH_FRACTION,
        }
    }
}

/// What the geometry verifies of one pose; every share is in [0, 1].
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct Verification {
    /// Share of the mask pixels covered by the model rendered at the pose.
    pub silhouette: f64,
    /// RGB: share of the mask pixels whose predicted coordinates reproject within
    /// `reprojection_px`.
    pub reprojection: Option<f64>,
    /// RGB-D: share of the mask pixels with depth whose rendered depth agrees.
    pub depth: Option<f64>,
    /// RGB-D: share of the correspondences with depth whose coordinates, moved by the pose,
    /// agree with the back-projected depth.
    pub coordinates: Option<f64>,
    /// The confidence: the geometric mean of reprojection and silhouette (RGB), or of depth,
    /// coordinates and silhouette (RGB-D).
    pub score: f64,
}

/// Pixels `(x, y)` and their predicted object coordinates (mm, model frame), index by index.
pub type PixelCoordinates<'a> = (&'a [(u32, u32)], &'a [Point3<f64>]);

/// What was observed of one instance.
pub struct VerifyInput<'a> {
    pub k: &'a Intrinsics,
    /// The instance's mask pixels `(x, y)`.
    pub mask: &'a [(u32, u32)],
    /// Predicted object coordinates (mm, model frame) of pixels: the RGB reprojection, and
    /// with depth the coordinate agreement.
    pub correspondences: Option<PixelCoordinates<'a>>,
    /// Depth (mm, row-major, 0 = missing) for the RGB-D agreement.
    pub depth: Option<&'a [f32]>,
}

/// Verifies `pose` of `model` against the observation (see the module doc). Renders the
/// model's scoring mesh once, inside the mask's bounding box.
pub fn verify_pose(
    renderer: &mut Renderer,
    model: &ObjectModel,
    pose: &Pose,
    obs: &VerifyInput,
    params: &VerifyParams,
) -> Verification {
    let n = obs.mask.len();
    if n == 0 {
        return Verification {
            silhouette: 0.0,
            reprojection: obs.correspondences.map(|_| 0.0),
            depth: obs.depth.map(|_| 0.0),
            coordinates: obs.depth.and(obs.correspondences).map(|_| 0.0),
            score: 0.0,
        };
    }
    let (mut x0, mut y0, mut x1, mut y1) = (u32::MAX, u32::MAX, 0, 0);
    for &(x, y) in obs.mask {
        x0 = x0.min(x);
        y0 = y0.min(y);
        x1 = x1.max(x);
        y1 = y1.max(y);
    }
    let window = Window::clipped(x0 as i64, y0 as i64, x1 as i64 + 1, y1 as i64 + 1, obs.k);
    let item = [RenderItem {
        mesh: &model.scoring_mesh,
        pose: *pose,
        label: 1,
    }];
    renderer.render(
        &item,
        obs.k,
        &RenderOptions {
            window,
            cull_back_faces: model.cullable,
            ..Default::default()
        },
    );
    let covered = obs
        .mask
        .iter()
        .filter(|&&(x, y)| renderer.depth(x, y) > 0.0)
        .count();
    let silhouette = covered as f64 / n as f64;
    let reprojection = obs
        .correspondences
        .filter(|_| obs.depth.is_none())
        .map(|(px, coords)| {
            let inl = px
                .iter()
                .zip(coords)
                .filter(|((x, y), p)| {
                    obs.k.project(&(pose * *p)).is_some_and(|uv| {
                        (uv - Point2::new(*x as f64, *y as f64)).norm() < params.reprojection_px
                    })
                })
                .count();
            inl as f64 / px.len().max(1) as f64
        });
    let depth = obs.depth.map(|d| {
        let tol = (params.depth_fraction * model.diameter()) as f32;
        let w = obs.k.width as usize;
        let (mut valid, mut agree) = (0usize, 0usize);
        for &(x, y) in obs.mask {
            let o = d.get(y as usize * w + x as usize).copied().unwrap_or(0.0);
            if !(o > 0.0) {
                continue;
            }
            valid += 1;
            let r = renderer.depth(x, y);
            agree += (r > 0.0 && (r - o).abs() < tol) as usize;
        }
        agree as f64 / valid.max(1) as f64
    });
    let coordinates = obs.depth.zip(obs.correspondences).map(|(d, (px, coords))| {
        let tol = params.depth_fraction * model.diameter();
        let w = obs.k.width as usize;
        let (mut valid, mut agree) = (0usize, 0usize);
        for (&(x, y), p) in px.iter().zip(coords) {
            let z = d.get(y as usize * w + x as usize).copied().unwrap_or(0.0) as f64;
            if !(z > 0.0) {
                continue;
            }
            valid += 1;
            let seen = obs.k.backproject(x as f64, y as f64, z);
            agree += (((pose * p) - seen).norm() < tol) as usize;
        }
        agree as f64 / valid.max(1) as f64
    });
    let shares: Vec<f64> = [Some(silhouette), reprojection, depth, coordinates]
        .into_iter()
        .flatten()
        .collect();
    let product: f64 = shares.iter().product();
    Verification {
        silhouette,
        reprojection,
        depth,
        coordinates,
        score: product
            .max(0.0)
            .powf(1.0 / shares.len() as f64)
            .clamp(0.0, 1.0),
    }
}
