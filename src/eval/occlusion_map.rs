//! The paper's on-object occlusion histogram: the model's 3D box split into 20×20×20 voxels;
//! for every GT instance, each pixel of the rendered full mask that is not in the visible mask
//! is occluded, and its object coordinate is counted in its voxel. The per-voxel occlusion rate
//! (occluded / rendered) shows where objects get occluded.

use nalgebra::{Point3, Vector3};

use crate::base::camera::Intrinsics;
use crate::base::mask::Mask;
use crate::base::mesh::Mesh;
use crate::base::object::ObjectModel;
use crate::base::pose::Pose;
use crate::render::Renderer;

/// Voxels per axis.
pub const OCCLUSION_VOXELS: usize = 20;
/// Voxels rendered fewer times than this are left out of the statistics.
pub const MIN_SEEN: u64 = 10;

#[derive(Debug, Clone)]
pub struct OcclusionHistogram {
    pub min: Vector3<f64>,
    pub size: Vector3<f64>,
    /// Rendered (full-mask) pixel count per voxel.
    pub seen: Vec<u64>,
    /// Occluded pixel count per voxel.
    pub occluded: Vec<u64>,
    pub instances: usize,
}

/// Summary statistics of a histogram.
#[derive(Debug, Clone, serde::Serialize)]
pub struct OcclusionStats {
    pub instances: usize,
    pub voxels: usize,
    pub mean_rate: f64,
    /// Coefficient of variation (std / mean) of the per-voxel occlusion rate: lower = more
    /// uniform occlusion over the object.
    pub cv: f64,
    pub max_rate: f64,
}

impl OcclusionHistogram {
    pub fn new(model: &ObjectModel) -> Self {
        let n = OCCLUSION_VOXELS.pow(3);
        Self {
            min: model.info.min(),
            size: model.info.size(),
            seen: vec![0; n],
            occluded: vec![0; n],
            instances: 0,
        }
    }

    /// Voxel of a model-frame point (clamped to the box).
    pub fn voxel(&self, p: &Point3<f64>) -> usize {
        let n = OCCLUSION_VOXELS;
        let q = (p.coords - self.min).component_div(&self.size.map(|v| v.max(1e-9)));
        let idx = |v: f64| ((v * n as f64) as isize).clamp(0, n as isize - 1) as usize;
        (idx(q.z) * n + idx(q.y)) * n + idx(q.x)
    }

    /// Adds one instance: renders the full mask under `pose` and compares with `visib`.
    pub fn add(
        &mut self,
        model: &ObjectModel,
        pose: &Pose,
        visib: &Mask,
        k: &Intrinsics,
        r: &mut Renderer,
    ) {
        let item = r.render_model(model, pose, k);
        let Some((x0, y0, x1, y1)) = r.touched() else {
            return;
        };
        self.instances += 1;
        for y in y0..y1.min(visib.height) {
            for x in x0..x1.min(visib.width) {
                if let Some(p) = r.xyz(&item, x, y) {
                    let v = self.voxel(&p);
                    self.seen[v] += 1;
                    if !visib.get(x, y) {
                        self.occluded[v] += 1;
                    }
                }
            }
        }
    }

    pub fn rate(&self, v: usize) -> Option<f64> {
        (self.seen[v] >= MIN_SEEN).then(|| self.occluded[v] as f64 / self.seen[v] as f64)
    }

    pub fn stats(&self) -> OcclusionStats {
        let rates: Vec<f64> = (0..self.seen.len()).filter_map(|v| self.rate(v)).collect();
        let n = rates.len().max(1) as f64;
        let mean = rates.iter().sum::<f64>() / n;
        let var = rates.iter().map(|r| (r - mean).powi(2)).sum::<f64>() / n;
        OcclusionStats {
            instances: self.instances,
            voxels: rates.len(),
            mean_rate: mean,
            cv: if mean > 0.0 {
                var.sqrt() / mean
            } else {
                f64::INFINITY
            },
            max_rate: rates.iter().cloned().fold(0.0, f64::max),
        }
    }

    /// The model coloured by its vertices' voxel rates (blue rare → red often, relative to
    /// `max_rate`); grey where a voxel was rendered too rarely.
    pub fn colored_mesh(&self, mesh: &Mesh, max_rate: f64) -> Mesh {
        let mut m = mesh.clone();
        for (c, v) in m.colors.iter_mut().zip(&mesh.vertices) {
            *c = match self.rate(self.voxel(v)) {
                Some(r) => heat((r / max_rate.max(1e-9)) as f32),
                None => [0.5, 0.5, 0.5],
            };
        }
        m
    }
}

/// Blue → cyan → green → yellow → red for t in [0, 1].
pub fn heat(t: f32) -> [f32; 3] {
    let t = t.clamp(0.0, 1.0) * 4.0;
    match t as u32 {
        0 => [0.0, t, 1.0],
        1 => [0.0, 1.0, 2.0 - t],
        2 => [t - 2.0, 1.0, 0.0],
        _ => [1.0, (4.0 - t).max(0.0), 0.0],
    }
}
