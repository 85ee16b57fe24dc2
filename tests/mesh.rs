//! Mesh loading: PLY (ascii, binary), OBJ, models_info, built-in objects, bad input.

use std::path::PathBuf;

use ipose::data::builtin::builtin_models;
use ipose::data::model_info::{load_models_dir, load_models_info};
use ipose::data::ply::{parse_ply, write_ply};
use ipose::data::{Mesh, MeshError};

fn tmp(name: &str) -> PathBuf {
    let d = std::env::temp_dir().join(format!("ipose-test-{}-{name}", std::process::id()));
    std::fs::create_dir_all(&d).unwrap();
    d
}

#[test]
fn builtin_objects_are_distinct_sized_and_coloured() {
    let ms = builtin_models();
    assert!(ms.len() >= 4);
    for m in &ms {
        let d = m.diameter();
        assert!((60.0..=250.0).contains(&d), "{}: diameter {d}", m.name);
        assert!(m.mesh.faces.len() >= 2000 && m.mesh.faces.len() <= 20000);
        let c0 = m.mesh.colors[0];
        assert!(m
            .mesh
            .colors
            .iter()
            .any(|c| (c[0] - c0[0]).abs() + (c[1] - c0[1]).abs() > 0.2));
        // Box-centred.
        let bb = m.mesh.aabb();
        assert!(bb.center().coords.norm() < 1e-6);
        // Outward normals: normal · (v − centroid) mostly positive.
        let out = m
            .mesh
            .vertices
            .iter()
            .zip(&m.mesh.normals)
            .filter(|(v, n)| v.coords.dot(n) > 0.0)
            .count();
        assert!(out as f64 > 0.9 * m.mesh.vertices.len() as f64);
        assert!(m.scoring_mesh.faces.len() <= 1000 && m.scoring_mesh.faces.len() > 200);
    }
    let names: std::collections::HashSet<_> = ms.iter().map(|m| m.name.clone()).collect();
    assert_eq!(names.len(), ms.len());
}

#[test]
fn ply_round_trip() {
    let m = &builtin_models()[2].mesh;
    let p = tmp("rt").join("m.ply");
    write_ply(&p, m).unwrap();
    let back = Mesh::load(&p).unwrap();
    assert_eq!(back.vertices.len(), m.vertices.len());
    assert_eq!(back.faces, m.faces);
    let err = back
        .vertices
        .iter()
        .zip(&m.vertices)
        .map(|(a, b)| (a - b).norm())
        .fold(0.0, f64::max);
    assert!(err < 1e-3, "{err}");
    let cerr = back
        .colors
        .iter()
        .zip(&m.colors)
        .map(|(a, b)| (a[0] - b[0]).abs())
        .fold(0.0, f32::max);
    assert!(cerr <= 0.5 / 255.0 + 1e-6);
}

#[test]
fn binary_and_ascii_ply_and_quads() {
    // Binary little-endian with a quad face and an extra element.
    let mut b = b"ply\nformat binary_little_endian 1.0\nelement vertex 4\nproperty float x\nproperty float y\nproperty float z\nelement face 1\nproperty list uchar int vertex_indices\nelement edge 1\nproperty int a\nend_header\n".to_vec();
    for v in [
        [0f32, 0.0, 0.0],
        [1.0, 0.0, 0.0],
        [1.0, 1.0, 0.0],
        [0.0, 1.0, 0.0],
    ] {
        for c in v {
            b.extend_from_slice(&c.to_le_bytes());
        }
    }
    b.push(4);
    for i in [0i32, 1, 2, 3] {
        b.extend_from_slice(&i.to_le_bytes());
    }
    b.extend_from_slice(&7i32.to_le_bytes());
    let m = parse_ply(&b).unwrap();
    assert_eq!(m.faces, vec![[0, 1, 2], [0, 2, 3]]);
    assert!((m.normals[0].z - 1.0).abs() < 1e-9);
    // Truncated body.
    let e = parse_ply(&b[..b.len() - 30]).unwrap_err();
    assert!(e.contains("ends early"), "{e}");
}

#[test]
fn bad_ply_files_give_errors_naming_file_and_problem() {
    let d = tmp("bad");
    let cases: [(&str, &str, &str); 7] = [
        ("huge.ply", "ply\nformat binary_little_endian 1.0\nelement vertex 4000000000\nproperty float x\nproperty float y\nproperty float z\nend_header\n0000", "declares at least 48000000000 bytes"),
        ("empty_el.ply", "ply\nformat ascii 1.0\nelement vertex 1\nproperty float x\nproperty float y\nproperty float z\nelement junk 4000000000\nend_header\n0 0 0\n", "no properties"),
        ("noz.ply", "ply\nformat ascii 1.0\nelement vertex 1\nproperty float x\nproperty float y\nend_header\n1 2\n", "x, y, z"),
        ("idx.ply", "ply\nformat ascii 1.0\nelement vertex 3\nproperty float x\nproperty float y\nproperty float z\nelement face 1\nproperty list uchar int vertex_indices\nend_header\n0 0 0\n1 0 0\n0 1 0\n3 0 1 9\n", "indexes past"),
        ("short.ply", "ply\nformat ascii 1.0\nelement vertex 3\nproperty float x\nproperty float y\nproperty float z\nend_header\n0 0 0\n1 0\n", "ends early"),
        ("junk.ply", "not a ply", "magic"),
        ("nan.ply", "ply\nformat ascii 1.0\nelement vertex 3\nproperty float x\nproperty float y\nproperty float z\nelement face 1\nproperty list uchar int vertex_indices\nend_header\n0 0 nan\n1 0 0\n0 1 0\n3 0 1 2\n", "not finite"),
    ];
    for (name, text, want) in cases {
        let p = d.join(name);
        std::fs::write(&p, text).unwrap();
        let e = Mesh::load(&p).unwrap_err();
        let msg = e.to_string();
        assert!(msg.contains(name) && msg.contains(want), "{name}: {msg}");
    }
    assert!(matches!(
        Mesh::load(&d.join("missing.ply")).unwrap_err(),
        MeshError::Io { .. }
    ));
}

#[test]
fn obj_loads_via_tobj() {
    let p = tmp("obj").join("tri.obj");
    std::fs::write(
        &p,
        "v 0 0 0\nv 10 0 0\nv 0 10 0\nv 0 0 10\nf 1 2 3\nf 1 3 4\n",
    )
    .unwrap();
    let m = Mesh::load(&p).unwrap();
    assert_eq!(m.faces.len(), 2);
    assert_eq!(m.vertices.len(), 4);
}

#[test]
fn lmo_models_load_with_info() {
    let Some(dir) = ipose::util::shared_or_skip("lmo/models") else {
        return;
    };
    let models = load_models_dir(&dir).unwrap();
    assert_eq!(models.len(), 8);
    let names: Vec<_> = models.iter().map(|m| m.name.as_str()).collect();
    assert_eq!(
        names,
        [
            "ape",
            "can",
            "cat",
            "driller",
            "duck",
            "eggbox",
            "glue",
            "holepuncher"
        ]
    );
    for m in &models {
        // models_info diameters agree with the meshes (within 1%).
        let d = m.mesh.diameter();
        assert!(
            (d - m.info.diameter).abs() < 0.01 * m.info.diameter,
            "{}: {d} vs {}",
            m.name,
            m.info.diameter
        );
    }
    let eggbox = &models[5];
    assert!(eggbox.info.is_symmetric());
    assert_eq!(eggbox.info.symmetry_transforms().unwrap().len(), 2);
    // Binary PLY of models_eval.
    let ev = Mesh::load(&dir.parent().unwrap().join("models_eval/obj_000001.ply")).unwrap();
    assert_eq!(ev.vertices.len(), 2825);
    assert!((ev.diameter() - 102.099).abs() < 2.0);
    let info = load_models_info(&dir.parent().unwrap().join("models_info.json")).unwrap();
    assert_eq!(info.len(), 8);
}
