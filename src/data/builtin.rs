//! Built-in procedural objects, so that every command runs with no files at all.
//!
//! Each is a deformed superellipsoid (exponent, taper, bend and Gaussian bumps break its
//! symmetries) with a vertex-colour pattern that varies around the object, centred on its 3D
//! bounding box like the BOP models, with +z up when it stands on a table (base at `min_z`).

use nalgebra::{Point3, Vector3};

use super::mesh::Mesh;
use super::model_info::ObjectModel;

/// Latitude rings (pole to pole) of the built-in meshes.
const LAT_RINGS: usize = 50;
/// Vertices per ring.
const LON_SEGMENTS: usize = 64;

struct Shape<'a> {
    name: &'static str,
    /// Semi-axes (mm).
    axes: [f64; 3],
    /// Superellipsoid exponent (2 = ellipsoid, larger = boxier).
    exponent: f64,
    /// Relative shrink of x and y towards +z.
    taper: f64,
    /// z offset per mm² of x (bends the object).
    bend: f64,
    /// (direction, amplitude mm, angular width).
    bumps: &'a [([f64; 3], f64, f64)],
    /// Base hue and hue spread of the colour pattern.
    hue: (f32, f32),
}

const SHAPES: [Shape<'static>; 4] = [
    Shape {
        name: "pebble",
        axes: [38.0, 28.0, 24.0],
        exponent: 2.2,
        taper: 0.15,
        bend: 0.0,
        bumps: &[
            ([1.0, 0.5, 0.4], 9.0, 0.35),
            ([-0.3, -1.0, 0.6], 6.0, 0.3),
            ([0.0, 0.2, 1.0], 5.0, 0.4),
        ],
        hue: (0.02, 0.12),
    },
    Shape {
        name: "block",
        axes: [72.0, 40.0, 30.0],
        exponent: 6.0,
        taper: 0.2,
        bend: 0.0,
        bumps: &[
            ([0.7, 0.7, 0.0], -14.0, 0.35),
            ([-1.0, 0.0, 0.6], 10.0, 0.3),
            ([0.2, -0.5, 1.0], 8.0, 0.3),
        ],
        hue: (0.58, 0.15),
    },
    Shape {
        name: "bottle",
        axes: [34.0, 30.0, 95.0],
        exponent: 2.6,
        taper: 0.55,
        bend: 0.0,
        bumps: &[([1.0, 0.0, 0.3], 16.0, 0.25), ([0.0, -1.0, -0.5], 7.0, 0.3)],
        hue: (0.30, 0.18),
    },
    Shape {
        name: "horn",
        axes: [110.0, 28.0, 26.0],
        exponent: 2.4,
        taper: 0.0,
        bend: 0.0035,
        bumps: &[
            ([1.0, 0.0, 0.0], -20.0, 0.3),
            ([-0.6, 0.8, 0.3], 9.0, 0.25),
            ([0.1, 0.0, 1.0], 6.0, 0.3),
        ],
        hue: (0.80, 0.2),
    },
];

/// Names of the built-in objects, in id order (ids start at 1).
pub fn builtin_names() -> Vec<&'static str> {
    SHAPES.iter().map(|s| s.name).collect()
}

/// The built-in objects as models with ids 1..=4.
pub fn builtin_models() -> Vec<ObjectModel> {
    SHAPES
        .iter()
        .enumerate()
        .map(|(i, s)| {
            ObjectModel::new(
                i as u32 + 1,
                s.name,
                build(s, LAT_RINGS, LON_SEGMENTS),
                None,
            )
        })
        .collect()
}

/// One built-in object by name.
pub fn builtin_model(name: &str) -> Option<ObjectModel> {
    builtin_models().into_iter().find(|m| m.name == name)
}

/// A built-in object tessellated with `rings` latitude rings of `segments` vertices
/// (about `2·rings·segments` triangles), for benchmarks at a chosen mesh size.
pub fn builtin_model_detailed(name: &str, rings: usize, segments: usize) -> Option<ObjectModel> {
    let (i, s) = SHAPES.iter().enumerate().find(|(_, s)| s.name == name)?;
    Some(ObjectModel::new(
        i as u32 + 1,
        s.name,
        build(s, rings.max(3), segments.max(3)),
        None,
    ))
}

/// Latitude rings of a random shape's mesh (clutter seen at network resolution needs no more).
const RANDOM_LAT_RINGS: usize = 24;
/// Vertices per ring of a random shape's mesh.
const RANDOM_LON_SEGMENTS: usize = 32;
/// Range of a random shape's semi-axes (mm), drawn log-uniformly and independently: from a
/// cap to a shoebox, the sizes of what stands on a desk.
pub const RANDOM_SHAPE_AXES_MM: [f64; 2] = [12.0, 120.0];
/// Range of a random shape's superellipsoid exponent, log-uniform: 1.2 is nearly an
/// octahedron (sharp ridges), 2 an ellipsoid, 12 a box with rounded edges.
const RANDOM_SHAPE_EXPONENT: [f64; 2] = [1.2, 12.0];
/// Most bumps (or dents) on a random shape.
const RANDOM_SHAPE_BUMPS: usize = 4;

/// A random shape, for clutter: a superellipsoid with semi-axes from
/// [`RANDOM_SHAPE_AXES_MM`], an exponent from sharp-ridged through ellipsoid to box-like, a
/// taper, a bend and up to [`RANDOM_SHAPE_BUMPS`] bumps or dents, centred on its bounding box,
/// in mm, with the built-in shapes' colour pattern (a stream recolours it). Deterministic in
/// `rng`.
pub fn random_shape(rng: &mut impl rand::Rng) -> Mesh {
    let axes = [0; 3].map(|_| log_uniform(rng, RANDOM_SHAPE_AXES_MM));
    let exponent = log_uniform(rng, RANDOM_SHAPE_EXPONENT);
    let mean_axis = (axes[0] + axes[1] + axes[2]) / 3.0;
    let n_bumps = rng.random_range(0..=RANDOM_SHAPE_BUMPS);
    let bumps: Vec<([f64; 3], f64, f64)> = (0..n_bumps)
        .map(|_| {
            let dir = [0; 3].map(|_| rng.random_range(-1.0..1.0f64));
            let dir = if dir.iter().map(|v| v * v).sum::<f64>() < 1e-6 {
                [0.0, 0.0, 1.0]
            } else {
                dir
            };
            let amp = rng.random_range(-0.35..0.35) * mean_axis;
            (dir, amp, rng.random_range(0.2..0.5))
        })
        .collect();
    let shape = Shape {
        name: "random",
        axes,
        exponent,
        taper: rng.random_range(0.0..0.7),
        // z offset per mm² of x: up to 40% of the x semi-axis at its end.
        bend: rng.random_range(-0.4..0.4) / axes[0],
        bumps: &bumps,
        hue: (rng.random::<f32>(), rng.random_range(0.0..0.3)),
    };
    build(&shape, RANDOM_LAT_RINGS, RANDOM_LON_SEGMENTS)
}

fn log_uniform<R: rand::Rng + ?Sized>(rng: &mut R, [lo, hi]: [f64; 2]) -> f64 {
    (lo.ln() + rng.random::<f64>() * (hi / lo).ln()).exp()
}

fn hsv(h: f32, s: f32, v: f32) -> [f32; 3] {
    let h = h.rem_euclid(1.0) * 6.0;
    let i = h.floor() as i32;
    let f = h - i as f32;
    let (p, q, t) = (v * (1.0 - s), v * (1.0 - s * f), v * (1.0 - s * (1.0 - f)));
    match i % 6 {
        0 => [v, t, p],
        1 => [q, v, p],
        2 => [p, v, t],
        3 => [p, q, v],
        4 => [t, p, v],
        _ => [v, p, q],
    }
}

fn build(s: &Shape, lat_rings: usize, lon_segments: usize) -> Mesh {
    let mut verts = Vec::new();
    let mut colors = Vec::new();
    let push = |d: Vector3<f64>, verts: &mut Vec<Point3<f64>>, colors: &mut Vec<[f32; 3]>| {
        let p = s.exponent;
        let r = (d.x.abs().powf(p) + d.y.abs().powf(p) + d.z.abs().powf(p)).powf(-1.0 / p);
        let mut q = Vector3::new(
            d.x * r * s.axes[0],
            d.y * r * s.axes[1],
            d.z * r * s.axes[2],
        );
        for (dir, amp, w) in s.bumps {
            let c = Vector3::from(*dir).normalize();
            let g = (-(d - c).norm_squared() / (w * w)).exp();
            q += d * (amp * g);
        }
        let zf = (q.z / s.axes[2]).clamp(-1.5, 1.5);
        let shrink = 1.0 - s.taper * (zf + 1.0) / 2.0;
        q.x *= shrink;
        q.y *= shrink;
        q.z += s.bend * q.x * q.x;
        verts.push(Point3::from(q));
        // Colour: hue varies around and along the object; stripes and a spot break symmetry.
        let phi = d.y.atan2(d.x) as f32;
        let th = d.z.clamp(-1.0, 1.0).acos() as f32;
        let hue =
            s.hue.0 + s.hue.1 * (phi.sin() + 0.6 * (2.0 * th).cos() + 0.3 * (3.0 * phi + th).sin());
        let stripe = 0.55 + 0.45 * ((5.0 * th + 2.0 * phi).sin() > 0.0) as i32 as f32;
        let spot =
            (-(d - Vector3::new(0.0, -0.7, 0.7).normalize()).norm_squared() / 0.08).exp() as f32;
        let mut c = hsv(
            hue,
            0.75 - 0.5 * spot,
            stripe * (1.0 - 0.3 * spot) + 0.3 * spot,
        );
        if d.x > 0.85 {
            c = [c[0] * 0.5, c[1] * 0.5, c[2] * 0.5 + 0.4];
        }
        colors.push(c);
    };
    push(Vector3::new(0.0, 0.0, 1.0), &mut verts, &mut colors);
    for i in 1..lat_rings {
        let th = std::f64::consts::PI * i as f64 / lat_rings as f64;
        for j in 0..lon_segments {
            let ph = std::f64::consts::TAU * j as f64 / lon_segments as f64;
            push(
                Vector3::new(th.sin() * ph.cos(), th.sin() * ph.sin(), th.cos()),
                &mut verts,
                &mut colors,
            );
        }
    }
    push(Vector3::new(0.0, 0.0, -1.0), &mut verts, &mut colors);
    let bottom = (verts.len() - 1) as u32;
    let ring = |i: usize, j: usize| (1 + (i - 1) * lon_segments + j % lon_segments) as u32;
    let mut faces = Vec::new();
    for j in 0..lon_segments {
        faces.push([0, ring(1, j), ring(1, j + 1)]);
        faces.push([bottom, ring(lat_rings - 1, j + 1), ring(lat_rings - 1, j)]);
    }
    for i in 1..lat_rings - 1 {
        for j in 0..lon_segments {
            let (a, b, c, d) = (
                ring(i, j),
                ring(i, j + 1),
                ring(i + 1, j),
                ring(i + 1, j + 1),
            );
            faces.push([a, c, b]);
            faces.push([b, c, d]);
        }
    }
    // Centre on the bounding box.
    let mut mn = Vector3::repeat(f64::INFINITY);
    let mut mx = Vector3::repeat(f64::NEG_INFINITY);
    for v in &verts {
        mn = mn.inf(&v.coords);
        mx = mx.sup(&v.coords);
    }
    let c = (mn + mx) / 2.0;
    for v in verts.iter_mut() {
        v.coords -= c;
    }
    // Orient faces outwards (positive signed volume).
    let vol: f64 = faces
        .iter()
        .map(|f: &[u32; 3]| {
            let [a, b, c] = f.map(|i| verts[i as usize].coords);
            a.dot(&b.cross(&c))
        })
        .sum();
    if vol < 0.0 {
        for f in faces.iter_mut() {
            f.swap(1, 2);
        }
    }
    Mesh::new(verts, faces, Some(colors), None).expect("built-in mesh is valid")
}
