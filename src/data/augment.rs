//! Training-sample augmentation.
//!
//! * [`paste_on_background`] (segmentation net): objects cut out by their visible masks and
//!   pasted at random places (and scales) over background images; later pastes occlude
//!   earlier ones and their masks are updated.
//! * [`occlude`] (coordinate net, iPose Sec. 3.4, *object-centric plausible occlusion*): the
//!   ground plane and the target's base point come from its GT pose (model +z is up, the base
//!   is the centre of the model's bottom face); the surface of interest is the part of that
//!   plane in front of the target, a 90° cone opening towards the camera. Instances of other
//!   objects whose ground normal is close to the target's are moved, parallel to the image
//!   plane (so their depth is unchanged and their pixels move exactly), until their base lies
//!   in that surface at the matching depth; they are composited into the RGB and depth images
//!   with a per-pixel depth test, and the target's visible mask and fraction are recomputed.

use image::{Rgb, RgbImage};
use nalgebra::{Isometry3, Point3, Translation3, Vector3};
use rand::rngs::StdRng;
use rand::Rng;

use super::bop::{BopDataset, BopError, Frame, Mask};
use super::model_info::ObjectModel;
use super::synth::footprint_radius;
use crate::base::pose::Pose;
use crate::render::{RenderItem, RenderOptions, Renderer};

/// One GT instance of a dataset with its ground-plane geometry (camera frame, mm).
#[derive(Debug, Clone)]
pub struct InstanceRef {
    pub scene: usize,
    pub im_id: u32,
    pub gt_id: usize,
    pub obj_id: u32,
    /// Index into the model list.
    pub model: usize,
    pub pose: Pose,
    /// Ground-plane normal (the model's +z axis in the camera frame).
    pub normal: Vector3<f64>,
    /// Base point: the centre of the model's bottom, in the camera frame.
    pub base: Point3<f64>,
    /// Radius of the model's footprint (mm).
    pub radius: f64,
    pub visib_fract: f64,
    pub px_count_all: u64,
}

/// Base point and ground normal of a model under a pose.
pub fn ground_of(model: &ObjectModel, pose: &Pose) -> (Point3<f64>, Vector3<f64>) {
    let c = model.info.min() + model.info.size() / 2.0;
    let base_m = Point3::new(c.x, c.y, model.info.min_z);
    (pose * base_m, pose.rotation * Vector3::z())
}

/// All GT instances of a dataset (annotations only; no images are read).
pub fn index_instances(ds: &BopDataset, models: &[ObjectModel]) -> Vec<InstanceRef> {
    let mut out = Vec::new();
    for (si, s) in ds.scenes.iter().enumerate() {
        for (&im_id, gts) in &s.gt {
            for (gi, g) in gts.iter().enumerate() {
                let Some(mi) = models.iter().position(|m| m.id == g.obj_id) else {
                    continue;
                };
                let pose = g.pose();
                let (base, normal) = ground_of(&models[mi], &pose);
                let info = s.info(im_id, gi);
                out.push(InstanceRef {
                    scene: si,
                    im_id,
                    gt_id: gi,
                    obj_id: g.obj_id,
                    model: mi,
                    pose,
                    normal,
                    base,
                    radius: footprint_radius(&models[mi]),
                    visib_fract: info.map(|i| i.visib_fract).unwrap_or(1.0),
                    px_count_all: info.map(|i| i.px_count_all).unwrap_or(0),
                });
            }
        }
    }
    out
}

/// Parameters of the object-centric occlusion.
#[derive(Debug, Clone, Copy)]
pub struct OcclusionParams {
    /// Largest angle between the occluder's and the target's ground normals (degrees).
    pub max_normal_angle_deg: f64,
    /// Half opening angle of the cone in front of the target (45° = the paper's 90° cone).
    pub cone_half_angle_deg: f64,
    /// Occluder base distance from the target base, as multiples of the summed footprint radii.
    pub min_separation: f64,
    pub max_separation: f64,
    /// Occluders pasted per sample (at most).
    pub max_occluders: usize,
    /// Candidate draws per occluder.
    pub tries: usize,
    /// Occluder sources must be at least this visible in their own image.
    pub min_source_visib: f64,
    /// A placement is kept only if the occluder's projected box covers at least this share
    /// of the target's visible box (an occluder in front but beside the target hides nothing).
    pub min_box_overlap: f64,
}

impl Default for OcclusionParams {
    fn default() -> Self {
        Self {
            max_normal_angle_deg: 12.0,
            cone_half_angle_deg: 45.0,
            min_separation: 1.05,
            max_separation: 2.2,
            max_occluders: 2,
            tries: 60,
            min_source_visib: 0.85,
            min_box_overlap: 0.15,
        }
    }
}

/// An image of one target instance, ready for augmentation and cropping.
#[derive(Debug, Clone)]
pub struct InstanceSample {
    pub frame: Frame,
    /// Visible mask of the target.
    pub mask_visib: Mask,
    pub obj_id: u32,
    pub pose: Pose,
    /// Pixels of the unoccluded object (for visib_fract).
    pub px_count_all: u64,
}

impl InstanceSample {
    pub fn visib_fract(&self) -> f64 {
        if self.px_count_all == 0 {
            0.0
        } else {
            self.mask_visib.count() as f64 / self.px_count_all as f64
        }
    }
}

/// Loads the image and visible mask of an instance.
pub fn load_instance(ds: &BopDataset, inst: &InstanceRef) -> Result<InstanceSample, BopError> {
    let s = &ds.scenes[inst.scene];
    let frame = s.load_frame(inst.im_id)?;
    let mask_visib = s.load_mask(inst.im_id, inst.gt_id, true)?;
    Ok(InstanceSample {
        frame,
        mask_visib,
        obj_id: inst.obj_id,
        pose: inst.pose,
        px_count_all: inst.px_count_all,
    })
}

/// An occluder composited into a sample.
#[derive(Debug, Clone)]
pub struct PlacedOccluder {
    pub obj_id: u32,
    /// Its base point after the move, in the target's camera frame (mm).
    pub base: Point3<f64>,
    /// Its footprint radius (mm).
    pub radius: f64,
    /// Its pose in the target's camera frame.
    pub pose: Pose,
    /// Target pixels it hid.
    pub hidden_pixels: usize,
}

/// Finds a placement of instance `b` in front of target `a`: the camera-frame shift δ
/// (δz = 0, so `b`'s depth and pixels stay exact) that puts `b`'s base in `a`'s surface of
/// interest. Points of `a`'s plane at `b`'s depth form a line; a point of it is drawn inside
/// the cone and the allowed distance band.
fn place_in_front(
    a: &InstanceRef,
    b: &InstanceRef,
    p: &OcclusionParams,
    rng: &mut StdRng,
) -> Option<Vector3<f64>> {
    if a.normal.angle(&b.normal).to_degrees() > p.max_normal_angle_deg {
        return None;
    }
    let n = a.normal;
    // Direction from the target base towards the camera, within the plane.
    let to_cam = -a.base.coords;
    let v = (to_cam - n * n.dot(&to_cam)).try_normalize(1e-9)?;
    // Steepest change of camera z within the plane, and the in-plane direction of constant z.
    let uz = (Vector3::z() - n * n.z).try_normalize(1e-9)?;
    let along = n.cross(&Vector3::z()).try_normalize(1e-9)?;
    let lambda = (b.base.z - a.base.z) / uz.z;
    if !lambda.is_finite() {
        return None;
    }
    let p0 = a.base + uz * lambda;
    let rsum = a.radius + b.radius;
    let (dmin, dmax) = (p.min_separation * rsum, p.max_separation * rsum);
    let half = p.cone_half_angle_deg.to_radians();
    for _ in 0..8 {
        let q = p0 + along * rng.random_range(-dmax..dmax);
        let d = q - a.base;
        let dist = d.norm();
        if dist >= dmin && dist <= dmax && d.angle(&v) <= half {
            let delta = q - b.base;
            return Some(Vector3::new(delta.x, delta.y, 0.0));
        }
    }
    None
}

/// Object-centric plausible occlusion of `sample` (the target `target`): pastes up to
/// `max_occluders` occluders from other images of `ds`. Returns what was pasted.
#[allow(clippy::too_many_arguments)]
pub fn occlude(
    sample: &mut InstanceSample,
    target: &InstanceRef,
    ds: &BopDataset,
    index: &[InstanceRef],
    models: &[ObjectModel],
    params: &OcclusionParams,
    renderer: &mut Renderer,
    rng: &mut StdRng,
) -> Result<Vec<PlacedOccluder>, BopError> {
    // Candidates: other objects, well visible in their images, with a similar ground normal and
    // a base depth that lies in front of the target within the allowed distance.
    let cands: Vec<&InstanceRef> = index
        .iter()
        .filter(|b| {
            let reach = params.max_separation * (target.radius + b.radius);
            b.obj_id != target.obj_id
                && b.visib_fract >= params.min_source_visib
                && b.normal.angle(&target.normal).to_degrees() <= params.max_normal_angle_deg
                && b.base.z < target.base.z
                && b.base.z > target.base.z - reach
        })
        .collect();
    let mut placed: Vec<PlacedOccluder> = Vec::new();
    let k = sample.frame.k;
    let (w, h) = (k.width, k.height);
    let tb = sample.mask_visib.bbox();
    if tb[0] < 0 {
        return Ok(placed);
    }
    let tbox = (
        tb[0] as f64,
        tb[1] as f64,
        (tb[0] + tb[2]) as f64,
        (tb[1] + tb[3]) as f64,
    );
    let tarea = (tb[2] * tb[3]) as f64;
    for _ in 0..params.max_occluders {
        if cands.is_empty() {
            break;
        }
        let mut found = None;
        for _ in 0..params.tries {
            let b = cands[rng.random_range(0..cands.len())];
            if placed.iter().any(|p| p.obj_id == b.obj_id) {
                continue;
            }
            if let Some(d) = place_in_front(target, b, params, rng) {
                // Keep clear of already pasted occluders.
                let nb = Point3::from(b.base.coords + d);
                let pose = Isometry3::from_parts(
                    Translation3::from(d),
                    nalgebra::UnitQuaternion::identity(),
                ) * b.pose;
                let Some(r) = projected_box(&models[b.model], &pose, &k) else {
                    continue;
                };
                let ox = (r.2.min(tbox.2) - r.0.max(tbox.0)).max(0.0);
                let oy = (r.3.min(tbox.3) - r.1.max(tbox.1)).max(0.0);
                if ox * oy < params.min_box_overlap * tarea {
                    continue;
                }
                if placed
                    .iter()
                    .all(|p| (p.base - nb).norm() > b.radius + p.radius)
                {
                    found = Some((b, d));
                    break;
                }
            }
        }
        let Some((b, delta)) = found else { break };
        let src_scene = &ds.scenes[b.scene];
        let src = src_scene.load_frame(b.im_id)?;
        if src.rgb.dimensions() != (w, h) {
            continue;
        }
        let src_mask = src_scene.load_mask(b.im_id, b.gt_id, true)?;
        let new_pose = Isometry3::from_parts(
            Translation3::from(delta),
            nalgebra::UnitQuaternion::identity(),
        ) * b.pose;
        let item = [RenderItem {
            mesh: &models[b.model].mesh,
            pose: new_pose,
            label: 1,
        }];
        renderer.render(
            &item,
            &k,
            &RenderOptions {
                cull_back_faces: models[b.model].cullable,
                ..Default::default()
            },
        );
        let Some((x0, y0, x1, y1)) = renderer.touched() else {
            continue;
        };
        let mut hidden = 0usize;
        let mut any = false;
        for y in y0..y1 {
            for x in x0..x1 {
                let zr = renderer.depth(x, y);
                if zr <= 0.0 {
                    continue;
                }
                // Same 3D point minus δ, same depth: exact source pixel.
                let us = (x as f64 - k.fx * delta.x / zr as f64).round();
                let vs = (y as f64 - k.fy * delta.y / zr as f64).round();
                if us < 0.0 || vs < 0.0 || us >= w as f64 || vs >= h as f64 {
                    continue;
                }
                let (us, vs) = (us as u32, vs as u32);
                if !src_mask.get(us, vs) {
                    continue;
                }
                let si = (vs * w + us) as usize;
                let z = match &src.depth {
                    Some(d) if d[si] > 0.0 => d[si],
                    _ => zr,
                };
                let ti = (y * w + x) as usize;
                let behind = match &sample.frame.depth {
                    Some(d) => d[ti] > 0.0 && d[ti] <= z,
                    None => false,
                };
                // Depth test: paste only where the occluder is in front (without depth, the
                // placement in front of the target decides).
                if behind {
                    continue;
                }
                sample.frame.rgb.put_pixel(x, y, *src.rgb.get_pixel(us, vs));
                if let Some(d) = sample.frame.depth.as_mut() {
                    d[ti] = z;
                }
                if sample.mask_visib.data[ti] {
                    sample.mask_visib.data[ti] = false;
                    hidden += 1;
                }
                any = true;
            }
        }
        if any {
            placed.push(PlacedOccluder {
                obj_id: b.obj_id,
                base: Point3::from(b.base.coords + delta),
                radius: b.radius,
                pose: new_pose,
                hidden_pixels: hidden,
            });
        }
    }
    Ok(placed)
}

/// Image rectangle (x0, y0, x1, y1) of a model's projected 3D box; `None` if behind the camera.
pub fn projected_box(
    m: &ObjectModel,
    pose: &Pose,
    k: &crate::base::camera::Intrinsics,
) -> Option<(f64, f64, f64, f64)> {
    let (mn, sz) = (m.info.min(), m.info.size());
    let mut r = (
        f64::INFINITY,
        f64::INFINITY,
        f64::NEG_INFINITY,
        f64::NEG_INFINITY,
    );
    for c in 0..8 {
        let p = Point3::new(
            mn.x + sz.x * (c & 1) as f64,
            mn.y + sz.y * ((c >> 1) & 1) as f64,
            mn.z + sz.z * ((c >> 2) & 1) as f64,
        );
        let uv = k.project(&(pose * p))?;
        r = (r.0.min(uv.x), r.1.min(uv.y), r.2.max(uv.x), r.3.max(uv.y));
    }
    Some(r)
}

/// An object cut out of an image by its visible mask.
#[derive(Debug, Clone)]
pub struct Cutout {
    pub obj_id: u32,
    pub rgb: RgbImage,
    /// Row-major mask of the cutout's box.
    pub mask: Vec<bool>,
}

impl Cutout {
    /// Cuts instance `gt_id` out of a frame by its visible mask (`None` when too small).
    pub fn from_instance(
        frame: &Frame,
        mask: &Mask,
        obj_id: u32,
        min_pixels: usize,
    ) -> Option<Self> {
        if mask.count() < min_pixels {
            return None;
        }
        let [x, y, bw, bh] = mask.bbox();
        let (x, y, bw, bh) = (x as u32, y as u32, bw as u32, bh as u32);
        let rgb = RgbImage::from_fn(bw, bh, |i, j| *frame.rgb.get_pixel(x + i, y + j));
        let m = (0..bh)
            .flat_map(|j| (0..bw).map(move |i| (i, j)))
            .map(|(i, j)| mask.get(x + i, y + j))
            .collect();
        Some(Self {
            obj_id,
            rgb,
            mask: m,
        })
    }
}

/// An image for the segmentation net with its instances.
#[derive(Debug, Clone)]
pub struct SegSample {
    pub rgb: RgbImage,
    pub masks: Vec<Mask>,
    pub obj_ids: Vec<u32>,
}

/// Pastes `n` random cutouts, scaled by a factor in `scale`, at random positions over
/// `background`. Instances left with fewer than `min_pixels` visible pixels are dropped.
pub fn paste_on_background(
    background: RgbImage,
    cutouts: &[Cutout],
    n: usize,
    scale: (f64, f64),
    min_pixels: usize,
    rng: &mut StdRng,
) -> SegSample {
    let (w, h) = background.dimensions();
    let mut rgb = background;
    let mut masks: Vec<Mask> = Vec::new();
    let mut ids = Vec::new();
    if cutouts.is_empty() {
        return SegSample {
            rgb,
            masks,
            obj_ids: ids,
        };
    }
    for _ in 0..n {
        let c = &cutouts[rng.random_range(0..cutouts.len())];
        let s = rng.random_range(scale.0..=scale.1);
        let (cw, ch) = c.rgb.dimensions();
        let (tw, th) = (
            ((cw as f64 * s).round() as u32).max(1),
            ((ch as f64 * s).round() as u32).max(1),
        );
        if tw >= w || th >= h {
            continue;
        }
        let ox = rng.random_range(0..=(w - tw));
        let oy = rng.random_range(0..=(h - th));
        let mut m = Mask::new(w, h);
        for j in 0..th {
            for i in 0..tw {
                let si = ((i as f64 + 0.5) / s) as u32;
                let sj = ((j as f64 + 0.5) / s) as u32;
                let (si, sj) = (si.min(cw - 1), sj.min(ch - 1));
                if c.mask[(sj * cw + si) as usize] {
                    let (x, y) = (ox + i, oy + j);
                    rgb.put_pixel(x, y, *c.rgb.get_pixel(si, sj));
                    m.data[(y * w + x) as usize] = true;
                }
            }
        }
        for prev in masks.iter_mut() {
            for (p, &q) in prev.data.iter_mut().zip(&m.data) {
                *p &= !q;
            }
        }
        masks.push(m);
        ids.push(c.obj_id);
    }
    let keep: Vec<bool> = masks.iter().map(|m| m.count() >= min_pixels).collect();
    let masks = masks
        .into_iter()
        .zip(&keep)
        .filter(|(_, &k)| k)
        .map(|(m, _)| m)
        .collect();
    let ids = ids
        .into_iter()
        .zip(&keep)
        .filter(|(_, &k)| k)
        .map(|(i, _)| i)
        .collect();
    SegSample {
        rgb,
        masks,
        obj_ids: ids,
    }
}

/// Fills an image with a colour (helper for tests and procedural backgrounds).
pub fn solid(w: u32, h: u32, c: [u8; 3]) -> RgbImage {
    RgbImage::from_pixel(w, h, Rgb(c))
}
