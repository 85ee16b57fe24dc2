//! PLY reading (ascii, binary little- and big-endian) and writing (ascii), the BOP model format.
//!
//! Reads `element vertex` with `x y z` (required), `nx ny nz` (optional), `red green blue`
//! (optional, uchar 0–255 or float 0–1; `alpha` ignored) and `element face` with a
//! `vertex_indices` (or `vertex_index`) list; polygons are fan-triangulated. Other elements
//! and properties are skipped.

use std::io::Write;
use std::path::Path;

use nalgebra::{Point3, Vector3};

use super::mesh_error::MeshError;
use crate::base::mesh::Mesh;

#[derive(Debug, Clone, Copy, PartialEq)]
enum Scalar {
    I8,
    U8,
    I16,
    U16,
    I32,
    U32,
    F32,
    F64,
}

impl Scalar {
    fn parse(s: &str) -> Option<Scalar> {
        Some(match s {
            "char" | "int8" => Scalar::I8,
            "uchar" | "uint8" => Scalar::U8,
            "short" | "int16" => Scalar::I16,
            "ushort" | "uint16" => Scalar::U16,
            "int" | "int32" => Scalar::I32,
            "uint" | "uint32" => Scalar::U32,
            "float" | "float32" => Scalar::F32,
            "double" | "float64" => Scalar::F64,
            _ => return None,
        })
    }
    fn size(self) -> usize {
        match self {
            Scalar::I8 | Scalar::U8 => 1,
            Scalar::I16 | Scalar::U16 => 2,
            Scalar::I32 | Scalar::U32 | Scalar::F32 => 4,
            Scalar::F64 => 8,
        }
    }
    fn is_float(self) -> bool {
        matches!(self, Scalar::F32 | Scalar::F64)
    }
}

#[derive(Debug, Clone)]
struct Property {
    name: String,
    /// `Some(count type)` for list properties.
    list: Option<Scalar>,
    ty: Scalar,
}

#[derive(Debug, Clone)]
struct Element {
    name: String,
    count: usize,
    props: Vec<Property>,
}

#[derive(Debug, Clone, Copy, PartialEq)]
enum Format {
    Ascii,
    BinLe,
    BinBe,
}

/// Reads a PLY mesh; every error names the file and the problem.
pub fn read_ply(path: &Path) -> Result<Mesh, MeshError> {
    let bytes = std::fs::read(path).map_err(|e| MeshError::Io {
        path: path.to_path_buf(),
        err: e,
    })?;
    parse_ply(&bytes).map_err(|m| MeshError::invalid(path, m))
}

/// Parses PLY bytes (see [`read_ply`]).
pub fn parse_ply(bytes: &[u8]) -> Result<Mesh, String> {
    let (format, elements, body_start) = parse_header(bytes)?;
    let body = &bytes[body_start..];
    // Every element instance takes at least this many bytes of the body (a value and a
    // separator per property in ASCII, the scalar sizes in binary; a list at least its count),
    // so counts the file cannot hold are rejected before anything is allocated or looped.
    let mut need = 0u128;
    for el in &elements {
        let per: usize = el
            .props
            .iter()
            .map(|p| match format {
                Format::Ascii => 2,
                _ => p.list.unwrap_or(p.ty).size(),
            })
            .sum();
        if per == 0 && el.count > 0 {
            return Err(format!(
                "element '{}' declares {} instances but no properties",
                el.name, el.count
            ));
        }
        need += el.count as u128 * per as u128;
    }
    if need > body.len() as u128 + 1 {
        return Err(format!(
            "the file ends early: its header declares at least {need} bytes of data, the file holds {}",
            body.len()
        ));
    }
    let mut reader: Box<dyn ValueReader + '_> = match format {
        Format::Ascii => Box::new(AsciiReader::new(body)?),
        Format::BinLe => Box::new(BinReader {
            data: body,
            pos: 0,
            le: true,
        }),
        Format::BinBe => Box::new(BinReader {
            data: body,
            pos: 0,
            le: false,
        }),
    };
    let mut vertices = Vec::new();
    let mut normals = Vec::new();
    let mut colors = Vec::new();
    let mut faces: Vec<[u32; 3]> = Vec::new();
    let mut have_normals = false;
    let mut have_colors = false;
    let mut seen_vertex = false;
    for el in &elements {
        match el.name.as_str() {
            "vertex" => {
                seen_vertex = true;
                let find = |n: &str| {
                    el.props
                        .iter()
                        .position(|p| p.name == n && p.list.is_none())
                };
                let (ix, iy, iz) = match (find("x"), find("y"), find("z")) {
                    (Some(a), Some(b), Some(c)) => (a, b, c),
                    _ => return Err("element 'vertex' lacks one of the properties x, y, z".into()),
                };
                let nidx = match (find("nx"), find("ny"), find("nz")) {
                    (Some(a), Some(b), Some(c)) => Some((a, b, c)),
                    _ => None,
                };
                let cidx = match (find("red"), find("green"), find("blue")) {
                    (Some(a), Some(b), Some(c)) => Some((a, b, c)),
                    _ => None,
                };
                have_normals = nidx.is_some();
                have_colors = cidx.is_some();
                if el.props.iter().any(|p| p.list.is_some()) {
                    return Err("list properties in element 'vertex' are not supported".into());
                }
                let mut vals = vec![0.0f64; el.props.len()];
                vertices.reserve(el.count);
                for vi in 0..el.count {
                    for (k, p) in el.props.iter().enumerate() {
                        vals[k] = reader
                            .scalar(p.ty)
                            .map_err(|e| format!("vertex {vi}, property {}: {e}", p.name))?;
                    }
                    vertices.push(Point3::new(vals[ix], vals[iy], vals[iz]));
                    if let Some((a, b, c)) = nidx {
                        normals.push(Vector3::new(vals[a], vals[b], vals[c]));
                    }
                    if let Some((a, b, c)) = cidx {
                        let s = if el.props[a].ty.is_float() {
                            1.0
                        } else {
                            1.0 / 255.0
                        };
                        colors.push([
                            (vals[a] * s) as f32,
                            (vals[b] * s) as f32,
                            (vals[c] * s) as f32,
                        ]);
                    }
                }
            }
            "face" => {
                let li = el
                    .props
                    .iter()
                    .position(|p| {
                        p.list.is_some() && (p.name == "vertex_indices" || p.name == "vertex_index")
                    })
                    .ok_or("element 'face' lacks a 'vertex_indices' list property")?;
                faces.reserve(el.count);
                let mut poly = Vec::with_capacity(8);
                for fi in 0..el.count {
                    for (k, p) in el.props.iter().enumerate() {
                        if let Some(ct) = p.list {
                            let n = reader.scalar(ct).map_err(|e| format!("face {fi}: {e}"))?;
                            if !(0.0..=1e6).contains(&n) {
                                return Err(format!("face {fi}: bad list length {n}"));
                            }
                            poly.clear();
                            for _ in 0..n as usize {
                                let v =
                                    reader.scalar(p.ty).map_err(|e| format!("face {fi}: {e}"))?;
                                if k == li {
                                    if v < 0.0 {
                                        return Err(format!("face {fi}: negative vertex index"));
                                    }
                                    poly.push(v as u32);
                                }
                            }
                            if k == li {
                                if poly.len() < 3 {
                                    return Err(format!("face {fi} has {} vertices", poly.len()));
                                }
                                for j in 1..poly.len() - 1 {
                                    faces.push([poly[0], poly[j], poly[j + 1]]);
                                }
                            }
                        } else {
                            reader.scalar(p.ty).map_err(|e| format!("face {fi}: {e}"))?;
                        }
                    }
                }
            }
            _ => {
                for i in 0..el.count {
                    for p in &el.props {
                        if let Some(ct) = p.list {
                            let n = reader
                                .scalar(ct)
                                .map_err(|e| format!("{} {i}: {e}", el.name))?;
                            for _ in 0..n.max(0.0) as usize {
                                reader
                                    .scalar(p.ty)
                                    .map_err(|e| format!("{} {i}: {e}", el.name))?;
                            }
                        } else {
                            reader
                                .scalar(p.ty)
                                .map_err(|e| format!("{} {i}: {e}", el.name))?;
                        }
                    }
                }
            }
        }
        reader.end_element();
    }
    if !seen_vertex {
        return Err("no 'vertex' element".into());
    }
    Mesh::new(
        vertices,
        faces,
        if have_colors { Some(colors) } else { None },
        if have_normals { Some(normals) } else { None },
    )
}

fn parse_header(bytes: &[u8]) -> Result<(Format, Vec<Element>, usize), String> {
    if !bytes.starts_with(b"ply") {
        return Err("not a PLY file (missing 'ply' magic)".into());
    }
    let end_tag = b"end_header";
    let pos = bytes
        .windows(end_tag.len())
        .position(|w| w == end_tag)
        .ok_or("PLY header has no 'end_header'")?;
    let mut body = pos + end_tag.len();
    // The header ends at the line break after end_header (\n or \r\n).
    while body < bytes.len() && (bytes[body] == b'\r' || bytes[body] == b' ') {
        body += 1;
    }
    if body < bytes.len() && bytes[body] == b'\n' {
        body += 1;
    }
    let header = std::str::from_utf8(&bytes[..pos]).map_err(|_| "PLY header is not text")?;
    let mut format = None;
    let mut elements: Vec<Element> = Vec::new();
    for (ln, line) in header.lines().enumerate().skip(1) {
        let toks: Vec<&str> = line.split_whitespace().collect();
        match toks.first().copied() {
            None | Some("comment") | Some("obj_info") => {}
            Some("format") => {
                format = Some(match toks.get(1).copied() {
                    Some("ascii") => Format::Ascii,
                    Some("binary_little_endian") => Format::BinLe,
                    Some("binary_big_endian") => Format::BinBe,
                    other => {
                        return Err(format!("header line {}: unknown format {other:?}", ln + 1))
                    }
                })
            }
            Some("element") => {
                let (Some(name), Some(count)) = (toks.get(1), toks.get(2)) else {
                    return Err(format!("header line {}: malformed element", ln + 1));
                };
                let count = count
                    .parse()
                    .map_err(|_| format!("header line {}: bad element count", ln + 1))?;
                elements.push(Element {
                    name: name.to_string(),
                    count,
                    props: Vec::new(),
                });
            }
            Some("property") => {
                let el = elements
                    .last_mut()
                    .ok_or(format!("header line {}: property before element", ln + 1))?;
                let bad = || format!("header line {}: malformed property '{line}'", ln + 1);
                if toks.get(1) == Some(&"list") {
                    let ct = toks.get(2).and_then(|s| Scalar::parse(s)).ok_or_else(bad)?;
                    let ty = toks.get(3).and_then(|s| Scalar::parse(s)).ok_or_else(bad)?;
                    let name = toks.get(4).ok_or_else(bad)?;
                    el.props.push(Property {
                        name: name.to_string(),
                        list: Some(ct),
                        ty,
                    });
                } else {
                    let ty = toks.get(1).and_then(|s| Scalar::parse(s)).ok_or_else(bad)?;
                    let name = toks.get(2).ok_or_else(bad)?;
                    el.props.push(Property {
                        name: name.to_string(),
                        list: None,
                        ty,
                    });
                }
            }
            Some(other) => {
                return Err(format!("header line {}: unknown keyword '{other}'", ln + 1))
            }
        }
    }
    let format = format.ok_or("PLY header has no 'format' line")?;
    Ok((format, elements, body))
}

trait ValueReader {
    fn scalar(&mut self, ty: Scalar) -> Result<f64, String>;
    fn end_element(&mut self) {}
}

struct BinReader<'a> {
    data: &'a [u8],
    pos: usize,
    le: bool,
}

impl ValueReader for BinReader<'_> {
    #[inline]
    fn scalar(&mut self, ty: Scalar) -> Result<f64, String> {
        let n = ty.size();
        if self.pos + n > self.data.len() {
            return Err("file ends early (truncated binary body)".into());
        }
        let b = &self.data[self.pos..self.pos + n];
        self.pos += n;
        let mut a8 = [0u8; 8];
        a8[..n].copy_from_slice(b);
        if !self.le {
            a8[..n].reverse();
        }
        Ok(match ty {
            Scalar::I8 => a8[0] as i8 as f64,
            Scalar::U8 => a8[0] as f64,
            Scalar::I16 => i16::from_le_bytes([a8[0], a8[1]]) as f64,
            Scalar::U16 => u16::from_le_bytes([a8[0], a8[1]]) as f64,
            Scalar::I32 => i32::from_le_bytes([a8[0], a8[1], a8[2], a8[3]]) as f64,
            Scalar::U32 => u32::from_le_bytes([a8[0], a8[1], a8[2], a8[3]]) as f64,
            Scalar::F32 => f32::from_le_bytes([a8[0], a8[1], a8[2], a8[3]]) as f64,
            Scalar::F64 => f64::from_le_bytes(a8),
        })
    }
}

struct AsciiReader<'a> {
    toks: std::str::SplitAsciiWhitespace<'a>,
}

impl<'a> AsciiReader<'a> {
    fn new(body: &'a [u8]) -> Result<Self, String> {
        let s = std::str::from_utf8(body).map_err(|_| "ascii PLY body is not text".to_string())?;
        Ok(Self {
            toks: s.split_ascii_whitespace(),
        })
    }
}

impl ValueReader for AsciiReader<'_> {
    #[inline]
    fn scalar(&mut self, ty: Scalar) -> Result<f64, String> {
        let t = self.toks.next().ok_or("file ends early (missing values)")?;
        let v: f64 = t.parse().map_err(|_| format!("'{t}' is not a number"))?;
        if !ty.is_float() && v.fract() != 0.0 {
            return Err(format!("'{t}' is not an integer"));
        }
        Ok(v)
    }
}

/// Writes an ascii PLY with normals and uchar vertex colours, atomically.
pub fn write_ply(path: &Path, mesh: &Mesh) -> Result<(), MeshError> {
    let mut out = Vec::with_capacity(mesh.vertices.len() * 64 + mesh.faces.len() * 24);
    let w = &mut out;
    let _ = writeln!(w, "ply\nformat ascii 1.0\ncomment written by ipose");
    let _ = writeln!(w, "element vertex {}", mesh.vertices.len());
    for p in ["x", "y", "z", "nx", "ny", "nz"] {
        let _ = writeln!(w, "property float {p}");
    }
    for p in ["red", "green", "blue"] {
        let _ = writeln!(w, "property uchar {p}");
    }
    let _ = writeln!(w, "element face {}", mesh.faces.len());
    let _ = writeln!(w, "property list uchar int vertex_indices\nend_header");
    for i in 0..mesh.vertices.len() {
        let (v, n, c) = (mesh.vertices[i], mesh.normals[i], mesh.colors[i]);
        let q = |x: f32| (x.clamp(0.0, 1.0) * 255.0).round() as u8;
        let _ = writeln!(
            w,
            "{} {} {} {} {} {} {} {} {}",
            v.x as f32,
            v.y as f32,
            v.z as f32,
            n.x as f32,
            n.y as f32,
            n.z as f32,
            q(c[0]),
            q(c[1]),
            q(c[2])
        );
    }
    for f in &mesh.faces {
        let _ = writeln!(w, "3 {} {} {}", f[0], f[1], f[2]);
    }
    crate::util::write_atomic(path, &out).map_err(|e| MeshError::Io {
        path: path.to_path_buf(),
        err: e,
    })
}
