//! Triangle meshes in millimetres, with optional vertex colours and normals (reading and
//! writing them is `data::mesh` and `data::ply`).

use nalgebra::{Point3, Vector3};

/// Number of directions used to find extreme points when computing the diameter of a large mesh.
const DIAMETER_DIRECTIONS: usize = 600;
/// Meshes with at most this many vertices get the exact O(n²) diameter.
const DIAMETER_EXACT_LIMIT: usize = 3000;

/// A triangle mesh. Invariants: every face index is `< vertices.len()`; `colors` and `normals`
/// have one entry per vertex (colours in [0, 1], normals unit length or zero).
#[derive(Debug, Clone)]
pub struct Mesh {
    pub vertices: Vec<Point3<f64>>,
    pub faces: Vec<[u32; 3]>,
    pub colors: Vec<[f32; 3]>,
    pub normals: Vec<Vector3<f64>>,
}

/// Axis-aligned bounding box (mm).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Aabb {
    pub min: Point3<f64>,
    pub max: Point3<f64>,
}

impl Aabb {
    pub fn size(&self) -> Vector3<f64> {
        self.max - self.min
    }
    pub fn center(&self) -> Point3<f64> {
        nalgebra::center(&self.min, &self.max)
    }
}

impl Mesh {
    /// Builds a mesh, validating indices, filling in grey colours and computing normals when
    /// absent.
    pub fn new(
        vertices: Vec<Point3<f64>>,
        faces: Vec<[u32; 3]>,
        colors: Option<Vec<[f32; 3]>>,
        normals: Option<Vec<Vector3<f64>>>,
    ) -> Result<Self, String> {
        let n = vertices.len();
        if n == 0 {
            return Err("mesh has no vertices".into());
        }
        if faces.is_empty() {
            return Err("mesh has no faces".into());
        }
        if let Some(f) = faces.iter().find(|f| f.iter().any(|&i| i as usize >= n)) {
            return Err(format!("face {f:?} indexes past the {n} vertices"));
        }
        if vertices
            .iter()
            .any(|v| !v.coords.iter().all(|c| c.is_finite()))
        {
            return Err("a vertex coordinate is not finite".into());
        }
        let colors = match colors {
            Some(c) if c.len() == n => c,
            Some(c) => return Err(format!("{} colours for {n} vertices", c.len())),
            None => vec![[0.7, 0.7, 0.7]; n],
        };
        let mut mesh = Mesh {
            vertices,
            faces,
            colors,
            normals: Vec::new(),
        };
        mesh.normals = match normals {
            Some(nr) if nr.len() == n && nr.iter().all(|v| v.iter().all(|c| c.is_finite())) => nr
                .into_iter()
                .map(|v| v.try_normalize(1e-12).unwrap_or_else(Vector3::zeros))
                .collect(),
            _ => mesh.compute_vertex_normals(),
        };
        Ok(mesh)
    }

    /// Area-weighted vertex normals from the faces (outward for counter-clockwise faces).
    pub fn compute_vertex_normals(&self) -> Vec<Vector3<f64>> {
        let mut acc = vec![Vector3::zeros(); self.vertices.len()];
        for f in &self.faces {
            let [a, b, c] = f.map(|i| self.vertices[i as usize]);
            let n = (b - a).cross(&(c - a));
            for &i in f {
                acc[i as usize] += n;
            }
        }
        acc.into_iter()
            .map(|v| v.try_normalize(1e-12).unwrap_or_else(Vector3::zeros))
            .collect()
    }

    pub fn aabb(&self) -> Aabb {
        let mut min = Point3::new(f64::INFINITY, f64::INFINITY, f64::INFINITY);
        let mut max = Point3::new(f64::NEG_INFINITY, f64::NEG_INFINITY, f64::NEG_INFINITY);
        for v in &self.vertices {
            for a in 0..3 {
                min[a] = min[a].min(v[a]);
                max[a] = max[a].max(v[a]);
            }
        }
        Aabb { min, max }
    }

    /// Largest distance between two vertices (mm). Exact for small meshes; for large ones the
    /// search runs over the extreme vertices along many directions, which contain the diameter's
    /// endpoints up to a tiny angular gap.
    pub fn diameter(&self) -> f64 {
        let cand: Vec<Point3<f64>> = if self.vertices.len() <= DIAMETER_EXACT_LIMIT {
            self.vertices.clone()
        } else {
            let mut ids = std::collections::BTreeSet::new();
            let golden = std::f64::consts::PI * (3.0 - 5f64.sqrt());
            for k in 0..DIAMETER_DIRECTIONS {
                let y = 1.0 - 2.0 * (k as f64 + 0.5) / DIAMETER_DIRECTIONS as f64;
                let r = (1.0 - y * y).sqrt();
                let d = Vector3::new(
                    r * (golden * k as f64).cos(),
                    y,
                    r * (golden * k as f64).sin(),
                );
                let (mut imin, mut imax) = (0, 0);
                let (mut vmin, mut vmax) = (f64::INFINITY, f64::NEG_INFINITY);
                for (i, v) in self.vertices.iter().enumerate() {
                    let p = v.coords.dot(&d);
                    if p < vmin {
                        vmin = p;
                        imin = i;
                    }
                    if p > vmax {
                        vmax = p;
                        imax = i;
                    }
                }
                ids.insert(imin);
                ids.insert(imax);
            }
            ids.into_iter().map(|i| self.vertices[i]).collect()
        };
        let mut best = 0.0f64;
        for i in 0..cand.len() {
            for j in i + 1..cand.len() {
                best = best.max((cand[i] - cand[j]).norm_squared());
            }
        }
        best.sqrt()
    }

    /// Share of directed edges whose reverse edge also exists exactly once: 1 for a closed,
    /// consistently oriented surface. Back-face culling is safe when this is close to 1 (and
    /// the faces point outwards, see [`Mesh::signed_volume`]).
    pub fn orientation_consistency(&self) -> f64 {
        use std::collections::HashMap;
        let mut edges: HashMap<(u32, u32), u32> = HashMap::with_capacity(self.faces.len() * 3);
        for f in &self.faces {
            for (a, b) in [(f[0], f[1]), (f[1], f[2]), (f[2], f[0])] {
                *edges.entry((a, b)).or_insert(0) += 1;
            }
        }
        let good = edges
            .iter()
            .filter(|(&(a, b), &n)| n == 1 && edges.get(&(b, a)) == Some(&1))
            .count();
        good as f64 / edges.len().max(1) as f64
    }

    /// Signed volume (mm³): positive when faces are counter-clockwise seen from outside.
    pub fn signed_volume(&self) -> f64 {
        self.faces
            .iter()
            .map(|f| {
                let [a, b, c] = f.map(|i| self.vertices[i as usize].coords);
                a.dot(&b.cross(&c)) / 6.0
            })
            .sum()
    }

    /// Total surface area (mm²).
    pub fn area(&self) -> f64 {
        self.faces
            .iter()
            .map(|f| {
                let [a, b, c] = f.map(|i| self.vertices[i as usize]);
                (b - a).cross(&(c - a)).norm() * 0.5
            })
            .sum()
    }

    /// A coarser mesh by vertex clustering on a regular grid, for fast render-based scoring.
    /// The cell size is searched so that the result has at most about `target_faces` faces.
    pub fn decimated(&self, target_faces: usize) -> Mesh {
        if self.faces.len() <= target_faces {
            return self.clone();
        }
        let bb = self.aabb();
        let ext = bb.size().max().max(1e-9);
        let mut cells = 64usize;
        loop {
            let m = self.cluster(&bb, ext / cells as f64);
            if m.faces.len() <= target_faces || cells <= 4 {
                return m;
            }
            cells = cells * 4 / 5;
        }
    }

    fn cluster(&self, bb: &Aabb, cell: f64) -> Mesh {
        use std::collections::HashMap;
        let key = |p: &Point3<f64>| {
            let q = (p - bb.min) / cell;
            (q.x as i32, q.y as i32, q.z as i32)
        };
        let mut map: HashMap<(i32, i32, i32), u32> = HashMap::new();
        // Per cell: the sums of positions, colours and normals, and the vertex count.
        type CellSums = (Vector3<f64>, [f32; 3], Vector3<f64>, f64);
        let mut acc: Vec<CellSums> = Vec::new();
        let mut remap = vec![0u32; self.vertices.len()];
        for (i, v) in self.vertices.iter().enumerate() {
            let id = *map.entry(key(v)).or_insert_with(|| {
                acc.push((Vector3::zeros(), [0.0; 3], Vector3::zeros(), 0.0));
                (acc.len() - 1) as u32
            });
            let a = &mut acc[id as usize];
            a.0 += v.coords;
            for c in 0..3 {
                a.1[c] += self.colors[i][c];
            }
            a.2 += self.normals[i];
            a.3 += 1.0;
            remap[i] = id;
        }
        let vertices = acc.iter().map(|a| Point3::from(a.0 / a.3)).collect();
        let colors = acc.iter().map(|a| a.1.map(|c| c / a.3 as f32)).collect();
        let normals = acc
            .iter()
            .map(|a| a.2.try_normalize(1e-12).unwrap_or_else(Vector3::zeros))
            .collect();
        let mut seen = std::collections::HashSet::new();
        let mut faces = Vec::new();
        for f in &self.faces {
            let g = f.map(|i| remap[i as usize]);
            if g[0] != g[1] && g[1] != g[2] && g[0] != g[2] {
                let mut k = g;
                k.sort_unstable();
                if seen.insert(k) {
                    faces.push(g);
                }
            }
        }
        Mesh {
            vertices,
            faces,
            colors,
            normals,
        }
    }

    /// Vertices and normals, subsampled to at most `max_points` by a fixed stride (ICP targets).
    pub fn sample_points(&self, max_points: usize) -> (Vec<Point3<f64>>, Vec<Vector3<f64>>) {
        let stride = self.vertices.len().div_ceil(max_points.max(1)).max(1);
        let pts = self.vertices.iter().step_by(stride).cloned().collect();
        let nrm = self.normals.iter().step_by(stride).cloned().collect();
        (pts, nrm)
    }
}
