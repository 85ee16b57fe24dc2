//! Object models as every stage sees them: the mesh, its BOP `models_info.json` entry
//! (box, diameter, symmetries) and a decimated copy for render-based scoring. Loading them
//! is `data::model_info`.

use nalgebra::{Matrix3, Matrix4, UnitQuaternion, Vector3};
use serde::{Deserialize, Serialize};

use super::mesh::Mesh;
use super::pose::{rotation_from_matrix, Pose};

/// Orientation consistency above which back faces may be culled (see
/// [`Mesh::orientation_consistency`]).
pub const CULLABLE_CONSISTENCY: f64 = 0.98;
/// Faces of the decimated mesh used for hypothesis scoring.
pub const SCORING_MESH_FACES: usize = 1000;
/// Largest angle step (as a fraction of the diameter, bop_toolkit's `max_sym_disc_step`) when
/// discretising continuous symmetries.
pub const MAX_SYM_DISC_STEP: f64 = 0.01;

/// A continuous symmetry: rotation about `axis` through `offset` (mm).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct ContinuousSymmetry {
    pub axis: [f64; 3],
    pub offset: [f64; 3],
}

/// One entry of `models_info.json` (lengths in mm).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct ModelInfo {
    pub diameter: f64,
    pub min_x: f64,
    pub min_y: f64,
    pub min_z: f64,
    pub size_x: f64,
    pub size_y: f64,
    pub size_z: f64,
    /// Row-major 4×4 transforms (translation in mm).
    #[serde(default, skip_serializing_if = "Vec::is_empty")]
    pub symmetries_discrete: Vec<Vec<f64>>,
    #[serde(default, skip_serializing_if = "Vec::is_empty")]
    pub symmetries_continuous: Vec<ContinuousSymmetry>,
}

impl ModelInfo {
    /// Computed from a mesh (no symmetries).
    pub fn from_mesh(mesh: &Mesh) -> Self {
        let bb = mesh.aabb();
        let s = bb.size();
        Self {
            diameter: mesh.diameter(),
            min_x: bb.min.x,
            min_y: bb.min.y,
            min_z: bb.min.z,
            size_x: s.x,
            size_y: s.y,
            size_z: s.z,
            symmetries_discrete: Vec::new(),
            symmetries_continuous: Vec::new(),
        }
    }

    pub fn is_symmetric(&self) -> bool {
        !self.symmetries_discrete.is_empty() || !self.symmetries_continuous.is_empty()
    }

    pub fn min(&self) -> Vector3<f64> {
        Vector3::new(self.min_x, self.min_y, self.min_z)
    }

    pub fn size(&self) -> Vector3<f64> {
        Vector3::new(self.size_x, self.size_y, self.size_z)
    }

    /// All symmetry transforms including the identity, as bop_toolkit's
    /// `get_symmetry_transformations`: discrete ones, continuous ones discretised with an angle
    /// step such that points at the diameter move at most `MAX_SYM_DISC_STEP·diameter`, and their
    /// products.
    pub fn symmetry_transforms(&self) -> Result<Vec<Pose>, String> {
        let mut disc = vec![Pose::identity()];
        for (i, m) in self.symmetries_discrete.iter().enumerate() {
            if m.len() != 16 {
                return Err(format!(
                    "symmetries_discrete[{i}] has {} values, expected 16",
                    m.len()
                ));
            }
            let m4 = Matrix4::from_row_slice(m);
            let r: Matrix3<f64> = m4.fixed_view::<3, 3>(0, 0).into();
            let t = Vector3::new(m4[(0, 3)], m4[(1, 3)], m4[(2, 3)]);
            disc.push(Pose::from_parts(t.into(), rotation_from_matrix(&r)));
        }
        let mut cont = vec![Pose::identity()];
        for s in &self.symmetries_continuous {
            let axis = Vector3::from(s.axis);
            let Some(axis) = axis.try_normalize(1e-12) else {
                return Err("continuous symmetry with a zero axis".into());
            };
            let offset = Vector3::from(s.offset);
            let steps = (std::f64::consts::PI / (MAX_SYM_DISC_STEP).asin())
                .ceil()
                .max(1.0) as usize;
            for k in 1..steps {
                let ang = std::f64::consts::TAU * k as f64 / steps as f64;
                let rot = UnitQuaternion::from_scaled_axis(axis * ang);
                let t = offset - rot * offset;
                cont.push(Pose::from_parts(t.into(), rot));
            }
        }
        let mut out = Vec::with_capacity(disc.len() * cont.len());
        for d in &disc {
            for c in &cont {
                out.push(d * c);
            }
        }
        Ok(out)
    }
}

/// An object known to the pipeline.
#[derive(Debug, Clone)]
pub struct ObjectModel {
    pub id: u32,
    pub name: String,
    pub mesh: Mesh,
    pub info: ModelInfo,
    /// Decimated copy of `mesh` for fast render-based scoring.
    pub scoring_mesh: Mesh,
    /// Whether the mesh is closed enough and outward-oriented, so that renders may cull back
    /// faces (about 2.5× faster) without changing the visible surface.
    pub cullable: bool,
}

impl ObjectModel {
    pub fn new(id: u32, name: impl Into<String>, mesh: Mesh, info: Option<ModelInfo>) -> Self {
        let info = info.unwrap_or_else(|| ModelInfo::from_mesh(&mesh));
        let scoring_mesh = mesh.decimated(SCORING_MESH_FACES);
        let cullable =
            mesh.orientation_consistency() > CULLABLE_CONSISTENCY && mesh.signed_volume() > 0.0;
        Self {
            id,
            name: name.into(),
            mesh,
            info,
            scoring_mesh,
            cullable,
        }
    }

    pub fn diameter(&self) -> f64 {
        self.info.diameter
    }
}
