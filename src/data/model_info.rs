//! Object metadata in the BOP `models_info.json` format, and the object model bundle used by
//! every stage (mesh + info + a decimated mesh for render-based scoring).

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

use nalgebra::{Matrix3, Matrix4, UnitQuaternion, Vector3};
use serde::{Deserialize, Serialize};

use super::mesh::{Mesh, MeshError};
use crate::geometry::pose::{rotation_from_matrix, Pose};

/// Orientation consistency above which back faces may be culled (see
/// [`Mesh::orientation_consistency`]).
pub const CULLABLE_CONSISTENCY: f64 = 0.98;
/// Faces of the decimated mesh used for hypothesis scoring.
pub const SCORING_MESH_FACES: usize = 1000;
/// Largest angle step (as a fraction of the diameter, bop_toolkit's `max_sym_disc_step`) when
/// discretising continuous symmetries.
pub const MAX_SYM_DISC_STEP: f64 = 0.01;

/// The LINEMOD object ids and names (BOP lm / lmo).
pub const LINEMOD_NAMES: [(u32, &str); 15] = [
    (1, "ape"),
    (2, "benchvise"),
    (3, "bowl"),
    (4, "camera"),
    (5, "can"),
    (6, "cat"),
    (7, "cup"),
    (8, "driller"),
    (9, "duck"),
    (10, "eggbox"),
    (11, "glue"),
    (12, "holepuncher"),
    (13, "iron"),
    (14, "lamp"),
    (15, "phone"),
];

/// Optional file in a models folder mapping object ids to names.
pub const NAMES_FILE: &str = "names.json";

/// Finds a model by name or numeric id.
pub fn find_model<'a>(models: &'a [ObjectModel], key: &str) -> Option<&'a ObjectModel> {
    models.iter().find(|m| m.name == key).or_else(|| {
        key.parse::<u32>()
            .ok()
            .and_then(|id| models.iter().find(|m| m.id == id))
    })
}

/// The ids of the models named (by name or id) in `keys`; `None` for an empty list (all).
/// An unknown key is an error that lists the known names.
pub fn select_models(
    models: &[ObjectModel],
    keys: &[String],
) -> Result<Option<std::collections::BTreeSet<u32>>, String> {
    if keys.is_empty() {
        return Ok(None);
    }
    keys.iter()
        .map(|k| {
            find_model(models, k.trim()).map(|m| m.id).ok_or_else(|| {
                format!(
                    "unknown object '{k}' (known: {})",
                    models
                        .iter()
                        .map(|m| m.name.as_str())
                        .collect::<Vec<_>>()
                        .join(", ")
                )
            })
        })
        .collect::<Result<_, _>>()
        .map(Some)
}

/// The eight objects of Occluded-LINEMOD.
pub const LMO_IDS: [u32; 8] = [1, 5, 6, 8, 9, 10, 11, 12];

/// Name of a LINEMOD object id, if it is one.
pub fn linemod_name(id: u32) -> Option<&'static str> {
    LINEMOD_NAMES
        .iter()
        .find(|(i, _)| *i == id)
        .map(|(_, n)| *n)
}

/// Id of a LINEMOD object name (`"ape"` → 1).
pub fn linemod_id(name: &str) -> Option<u32> {
    LINEMOD_NAMES
        .iter()
        .find(|(_, n)| *n == name)
        .map(|(i, _)| *i)
}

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

/// Reads `models_info.json` (keys are string object ids).
pub fn load_models_info(path: &Path) -> Result<BTreeMap<u32, ModelInfo>, MeshError> {
    let text = std::fs::read_to_string(path).map_err(|e| MeshError::Io {
        path: path.to_path_buf(),
        source: e,
    })?;
    parse_models_info(&text, path)
}

/// Parses `models_info.json` text (`path` names it in errors).
pub fn parse_models_info(text: &str, path: &Path) -> Result<BTreeMap<u32, ModelInfo>, MeshError> {
    let raw: BTreeMap<String, ModelInfo> = serde_json::from_str(&text)
        .map_err(|e| MeshError::invalid(path, format!("models_info: {e}")))?;
    let mut out = BTreeMap::new();
    for (k, v) in raw {
        let id: u32 = k
            .parse()
            .map_err(|_| MeshError::invalid(path, format!("object id '{k}' is not a number")))?;
        if !(v.diameter.is_finite() && v.diameter > 0.0) {
            return Err(MeshError::invalid(
                path,
                format!("object {id}: diameter {} is not positive", v.diameter),
            ));
        }
        out.insert(id, v);
    }
    Ok(out)
}

/// Writes `models_info.json` atomically.
pub fn save_models_info(path: &Path, infos: &BTreeMap<u32, ModelInfo>) -> std::io::Result<()> {
    let map: BTreeMap<String, &ModelInfo> = infos.iter().map(|(k, v)| (k.to_string(), v)).collect();
    let text = serde_json::to_string_pretty(&map).expect("model info serialises");
    crate::util::write_atomic(path, text.as_bytes())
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

/// Loads every `obj_XXXXXX.ply` of a BOP models folder, with `models_info.json` when present
/// in the folder (BOP layout) or beside it (else the info is computed from the meshes).
/// LINEMOD ids get their names.
pub fn load_models_dir(dir: &Path) -> Result<Vec<ObjectModel>, MeshError> {
    let inside = dir.join("models_info.json");
    let beside = dir.parent().map(|p| p.join("models_info.json"));
    let infos = if inside.exists() {
        load_models_info(&inside)?
    } else if let Some(b) = beside.filter(|b| b.exists()) {
        load_models_info(&b)?
    } else {
        BTreeMap::new()
    };
    let rd = std::fs::read_dir(dir).map_err(|e| MeshError::Io {
        path: dir.to_path_buf(),
        source: e,
    })?;
    let mut files: Vec<(u32, PathBuf)> = Vec::new();
    for entry in rd {
        let entry = entry.map_err(|e| MeshError::Io {
            path: dir.to_path_buf(),
            source: e,
        })?;
        let name = entry.file_name().to_string_lossy().into_owned();
        if let Some(id) = name
            .strip_prefix("obj_")
            .and_then(|s| s.strip_suffix(".ply"))
            .and_then(|s| s.parse().ok())
        {
            files.push((id, entry.path()));
        }
    }
    if files.is_empty() {
        return Err(MeshError::invalid(
            dir,
            "no obj_XXXXXX.ply models in this folder",
        ));
    }
    files.sort();
    // Optional `names.json` ({"1": "pebble", ...}, written by ipose synth) overrides names.
    let names_path = dir.join(NAMES_FILE);
    let names: BTreeMap<String, String> = if names_path.exists() {
        let t = std::fs::read_to_string(&names_path).map_err(|e| MeshError::Io {
            path: names_path.clone(),
            source: e,
        })?;
        serde_json::from_str(&t)
            .map_err(|e| MeshError::invalid(&names_path, format!("bad JSON: {e}")))?
    } else {
        BTreeMap::new()
    };
    let mut out = Vec::new();
    for (id, path) in files {
        let mesh = Mesh::load(&path)?;
        let name = names
            .get(&id.to_string())
            .cloned()
            .or_else(|| linemod_name(id).map(str::to_string))
            .unwrap_or_else(|| format!("obj_{id:06}"));
        out.push(ObjectModel::new(id, name, mesh, infos.get(&id).cloned()));
    }
    Ok(out)
}

/// The `--models` value that names the bundled LM-O models (when no such folder exists).
pub const BUNDLED_LMO: &str = "lmo";

/// Resolves a `--models` argument: a BOP models folder, `lmo` for the bundled LM-O models, or
/// `None` for the built-in objects.
pub fn load_models(dir: Option<&Path>) -> Result<Vec<ObjectModel>, MeshError> {
    match dir {
        Some(d) if d == Path::new(BUNDLED_LMO) && !d.exists() => super::lmo::models(),
        Some(d) => load_models_dir(d),
        None => Ok(super::builtin::builtin_models()),
    }
}

/// The models that hold object `key` (name or id): those of `dir` when given; else the
/// built-in objects when one of them is meant, else the bundled LM-O models (so every LM-O
/// name works with no files at all).
pub fn models_for(dir: Option<&Path>, key: &str) -> Result<Vec<ObjectModel>, MeshError> {
    if dir.is_some() {
        return load_models(dir);
    }
    let builtin = super::builtin::builtin_models();
    if find_model(&builtin, key).is_some() {
        return Ok(builtin);
    }
    let lmo = super::lmo::models()?;
    if find_model(&lmo, key).is_some() {
        return Ok(lmo);
    }
    Ok(builtin)
}
