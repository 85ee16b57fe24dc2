//! Object metadata in the BOP `models_info.json` format, and the object model bundle used by
//! every stage (mesh + info + a decimated mesh for render-based scoring).

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

use super::mesh::{Mesh, MeshError};
pub use crate::base::object::{
    ContinuousSymmetry, ModelInfo, ObjectModel, CULLABLE_CONSISTENCY, MAX_SYM_DISC_STEP,
    SCORING_MESH_FACES,
};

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

/// Reads `models_info.json` (keys are string object ids).
pub fn load_models_info(path: &Path) -> Result<BTreeMap<u32, ModelInfo>, MeshError> {
    let text = std::fs::read_to_string(path).map_err(|e| MeshError::Io {
        path: path.to_path_buf(),
        err: e,
    })?;
    parse_models_info(&text, path)
}

/// Parses `models_info.json` text (`path` names it in errors).
pub fn parse_models_info(text: &str, path: &Path) -> Result<BTreeMap<u32, ModelInfo>, MeshError> {
    let raw: BTreeMap<String, ModelInfo> = serde_json::from_str(text)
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
        check_info(&v).map_err(|e| MeshError::invalid(path, format!("object {id}: {e}")))?;
        out.insert(id, v);
    }
    Ok(out)
}

/// Checks what the diameter check does not: finite extents, symmetry transforms that are
/// rigid (a rotation and a finite translation), continuous-symmetry axes that are directions.
fn check_info(v: &ModelInfo) -> Result<(), String> {
    let ext = [v.min_x, v.min_y, v.min_z, v.size_x, v.size_y, v.size_z];
    if ext.iter().any(|x| !x.is_finite()) || v.size_x < 0.0 || v.size_y < 0.0 || v.size_z < 0.0 {
        return Err("min_*/size_* must be finite and sizes ≥ 0".into());
    }
    for (i, m) in v.symmetries_discrete.iter().enumerate() {
        if m.len() != 16 {
            return Err(format!(
                "symmetries_discrete[{i}] has {} values, not 16",
                m.len()
            ));
        }
        let r = [m[0], m[1], m[2], m[4], m[5], m[6], m[8], m[9], m[10]];
        crate::base::pose::check_rotation(&r)
            .map_err(|e| format!("symmetries_discrete[{i}]: {e}"))?;
        if [m[3], m[7], m[11]].iter().any(|x| !x.is_finite()) {
            return Err(format!("symmetries_discrete[{i}]: non-finite translation"));
        }
    }
    for (i, c) in v.symmetries_continuous.iter().enumerate() {
        let n = c.axis.iter().map(|a| a * a).sum::<f64>().sqrt();
        if !(n.is_finite() && n > 1e-9) || c.offset.iter().any(|x| !x.is_finite()) {
            return Err(format!(
                "symmetries_continuous[{i}]: the axis must be a finite non-zero direction and the offset finite"
            ));
        }
    }
    Ok(())
}

/// Writes `models_info.json` atomically.
pub fn save_models_info(path: &Path, infos: &BTreeMap<u32, ModelInfo>) -> std::io::Result<()> {
    let map: BTreeMap<String, &ModelInfo> = infos.iter().map(|(k, v)| (k.to_string(), v)).collect();
    let text = serde_json::to_string_pretty(&map).expect("model info serialises");
    crate::util::write_atomic(path, text.as_bytes())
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
        err: e,
    })?;
    let mut files: Vec<(u32, PathBuf)> = Vec::new();
    for entry in rd {
        let entry = entry.map_err(|e| MeshError::Io {
            path: dir.to_path_buf(),
            err: e,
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
            err: e,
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
