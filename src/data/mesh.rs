//! Reading meshes: PLY (see [`super::ply`]) or Wavefront OBJ, by extension. The mesh type
//! itself is [`crate::base::mesh`].

use std::path::Path;

use nalgebra::{Point3, Vector3};

pub use crate::base::mesh::{Aabb, Mesh};

pub use super::mesh_error::MeshError;

impl Mesh {
    /// Loads a PLY or OBJ file (by extension).
    pub fn load(path: &Path) -> Result<Mesh, MeshError> {
        let ext = path
            .extension()
            .and_then(|e| e.to_str())
            .unwrap_or("")
            .to_ascii_lowercase();
        match ext.as_str() {
            "ply" => super::ply::read_ply(path),
            "obj" => load_obj(path),
            _ => Err(MeshError::invalid(
                path,
                "unknown mesh format (expected .ply or .obj)",
            )),
        }
    }
}

/// Loads a Wavefront OBJ (via tobj), triangulated; all its objects merged into one mesh.
pub fn load_obj(path: &Path) -> Result<Mesh, MeshError> {
    let opts = tobj::LoadOptions {
        triangulate: true,
        single_index: true,
        ..Default::default()
    };
    let (models, _) =
        tobj::load_obj(path, &opts).map_err(|e| MeshError::invalid(path, format!("OBJ: {e}")))?;
    let mut vertices = Vec::new();
    let mut faces = Vec::new();
    let mut colors = Vec::new();
    let mut normals = Vec::new();
    let mut have_normals = true;
    for m in &models {
        let mesh = &m.mesh;
        let base = vertices.len() as u32;
        let nv = mesh.positions.len() / 3;
        for i in 0..nv {
            vertices.push(Point3::new(
                mesh.positions[3 * i] as f64,
                mesh.positions[3 * i + 1] as f64,
                mesh.positions[3 * i + 2] as f64,
            ));
            if mesh.vertex_color.len() == 3 * nv {
                colors.push([
                    mesh.vertex_color[3 * i],
                    mesh.vertex_color[3 * i + 1],
                    mesh.vertex_color[3 * i + 2],
                ]);
            } else {
                colors.push([0.7, 0.7, 0.7]);
            }
            if mesh.normals.len() == 3 * nv {
                normals.push(Vector3::new(
                    mesh.normals[3 * i] as f64,
                    mesh.normals[3 * i + 1] as f64,
                    mesh.normals[3 * i + 2] as f64,
                ));
            } else {
                have_normals = false;
            }
        }
        for f in mesh.indices.chunks_exact(3) {
            faces.push([base + f[0], base + f[1], base + f[2]]);
        }
    }
    Mesh::new(
        vertices,
        faces,
        Some(colors),
        if have_normals { Some(normals) } else { None },
    )
    .map_err(|m| MeshError::invalid(path, m))
}
