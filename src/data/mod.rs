//! Data: meshes (PLY/OBJ), model metadata (BOP `models_info.json`), built-in procedural objects.

pub mod appearance;
pub mod augment;
pub mod bop;
pub mod builtin;
pub mod detections;
pub mod lmo;
pub mod mesh;
pub mod mesh_error;
pub mod model_info;
pub mod models;
pub mod ply;
pub mod synth;
pub mod synth_look;

pub use crate::base::mesh::Mesh;
pub use crate::base::object::{ModelInfo, ObjectModel};
pub use mesh::MeshError;
