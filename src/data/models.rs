//! Which models a command works on: a BOP models folder, the bundled LM-O models (`lmo`) or
//! the built-in objects — the `--models` argument resolved, above the three sources.

use std::path::Path;

use super::mesh::MeshError;
use super::model_info::{find_model, load_models_dir, ObjectModel};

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
