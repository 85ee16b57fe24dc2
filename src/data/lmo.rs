//! The 8 Occluded-LINEMOD object models, bundled in the binary so that every LM-O name (ape,
//! can, cat, driller, duck, eggbox, glue, holepuncher) resolves with no files outside the
//! clone. The files in `src/data/lmo/` are the BOP LM/LM-O models, unmodified (Hinterstoisser
//! et al. 2012; Brachmann et al. 2014), licensed CC BY-SA 4.0: see `src/data/lmo/LICENSE.md`.

use std::path::Path;

use super::mesh::MeshError;
use super::model_info::{linemod_name, parse_models_info, ObjectModel};
use super::ply::parse_ply;

const INFO: &str = include_str!("lmo/models_info.json");

const PLY: [(u32, &[u8]); 8] = [
    (1, include_bytes!("lmo/obj_000001.ply")),
    (5, include_bytes!("lmo/obj_000005.ply")),
    (6, include_bytes!("lmo/obj_000006.ply")),
    (8, include_bytes!("lmo/obj_000008.ply")),
    (9, include_bytes!("lmo/obj_000009.ply")),
    (10, include_bytes!("lmo/obj_000010.ply")),
    (11, include_bytes!("lmo/obj_000011.ply")),
    (12, include_bytes!("lmo/obj_000012.ply")),
];

/// The bundled LM-O models with their `models_info.json` (diameters, symmetries).
pub fn models() -> Result<Vec<ObjectModel>, MeshError> {
    let at = |id: u32| format!("<bundled LM-O>/obj_{id:06}.ply");
    let infos = parse_models_info(INFO, Path::new("<bundled LM-O>/models_info.json"))?;
    PLY.iter()
        .map(|&(id, bytes)| {
            let mesh = parse_ply(bytes).map_err(|m| MeshError::invalid(Path::new(&at(id)), m))?;
            let name = linemod_name(id).unwrap_or("lmo").to_string();
            Ok(ObjectModel::new(id, name, mesh, infos.get(&id).cloned()))
        })
        .collect()
}
