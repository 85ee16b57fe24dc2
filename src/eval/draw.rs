//! Minimal raster drawing for overlays and plots: lines, projected boxes, outlines, bars and
//! a 3×5 pixel font for numbers.

use image::{Rgb, RgbImage};
use nalgebra::Point3;

use crate::base::camera::Intrinsics;
use crate::base::object::ObjectModel;
use crate::base::pose::Pose;
use crate::render::Renderer;

pub fn line(img: &mut RgbImage, a: (f64, f64), b: (f64, f64), c: Rgb<u8>) {
    let (w, h) = (img.width() as i64, img.height() as i64);
    let n = ((b.0 - a.0).abs().max((b.1 - a.1).abs()).ceil() as usize).clamp(1, 4000);
    for i in 0..=n {
        let t = i as f64 / n as f64;
        let (x, y) = (
            (a.0 + (b.0 - a.0) * t).round() as i64,
            (a.1 + (b.1 - a.1) * t).round() as i64,
        );
        if x >= 0 && y >= 0 && x < w && y < h {
            img.put_pixel(x as u32, y as u32, c);
        }
    }
}

/// The model's 3D bounding box projected under `pose`.
pub fn box3d(img: &mut RgbImage, m: &ObjectModel, pose: &Pose, k: &Intrinsics, c: Rgb<u8>) {
    let (mn, sz) = (m.info.min(), m.info.size());
    let corner = |i: usize| {
        Point3::new(
            mn.x + sz.x * (i & 1) as f64,
            mn.y + sz.y * ((i >> 1) & 1) as f64,
            mn.z + sz.z * ((i >> 2) & 1) as f64,
        )
    };
    let pts: Vec<Option<(f64, f64)>> = (0..8)
        .map(|i| k.project(&(pose * corner(i))).map(|p| (p.x, p.y)))
        .collect();
    for a in 0..8usize {
        for bit in [1usize, 2, 4] {
            let b = a | bit;
            if b != a {
                if let (Some(p), Some(q)) = (pts[a], pts[b]) {
                    line(img, p, q, c);
                }
            }
        }
    }
}

/// The model's axes under `pose` (x red, y green, z blue), from the model origin, each
/// `length` mm long.
pub fn axes(img: &mut RgbImage, pose: &Pose, k: &Intrinsics, length: f64) {
    let o = k.project(&(pose * Point3::origin()));
    for (i, c) in [[230u8, 40, 40], [40, 200, 40], [50, 90, 255]]
        .into_iter()
        .enumerate()
    {
        let mut e = Point3::origin();
        e[i] = length;
        if let (Some(a), Some(b)) = (o, k.project(&(pose * e))) {
            for d in [-1.0, 0.0, 1.0] {
                line(img, (a.x + d * 0.5, a.y), (b.x + d * 0.5, b.y), Rgb(c));
            }
        }
    }
}

/// The silhouette outline of the model rendered under `pose`.
pub fn outline(
    img: &mut RgbImage,
    m: &ObjectModel,
    pose: &Pose,
    k: &Intrinsics,
    c: Rgb<u8>,
    r: &mut Renderer,
) {
    r.render_model(m, pose, k);
    let Some((x0, y0, x1, y1)) = r.touched() else {
        return;
    };
    for y in y0..y1 {
        for x in x0..x1 {
            if r.label(x, y) == 0 {
                continue;
            }
            let edge = [(-1i64, 0i64), (1, 0), (0, -1), (0, 1)]
                .iter()
                .any(|(dx, dy)| {
                    let (xx, yy) = (x as i64 + dx, y as i64 + dy);
                    xx < 0 || yy < 0 || r.label(xx as u32, yy as u32) == 0
                });
            if edge && x < img.width() && y < img.height() {
                img.put_pixel(x, y, c);
            }
        }
    }
}

const FONT: [[u8; 5]; 12] = [
    [0b111, 0b101, 0b101, 0b101, 0b111],
    [0b010, 0b110, 0b010, 0b010, 0b111],
    [0b111, 0b001, 0b111, 0b100, 0b111],
    [0b111, 0b001, 0b111, 0b001, 0b111],
    [0b101, 0b101, 0b111, 0b001, 0b001],
    [0b111, 0b100, 0b111, 0b001, 0b111],
    [0b111, 0b100, 0b111, 0b101, 0b111],
    [0b111, 0b001, 0b010, 0b010, 0b010],
    [0b111, 0b101, 0b111, 0b101, 0b111],
    [0b111, 0b101, 0b111, 0b001, 0b111],
    [0b000, 0b000, 0b000, 0b000, 0b010], // '.'
    [0b101, 0b001, 0b010, 0b100, 0b101], // '%'
];

/// Draws digits, '.' and '%' at (x, y), `scale` pixels per font pixel.
pub fn text(img: &mut RgbImage, s: &str, x: u32, y: u32, scale: u32, c: Rgb<u8>) {
    let mut cx = x;
    for ch in s.chars() {
        let g = match ch {
            '0'..='9' => FONT[ch as usize - '0' as usize],
            '.' => FONT[10],
            '%' => FONT[11],
            _ => {
                cx += 4 * scale;
                continue;
            }
        };
        for (row, bits) in g.iter().enumerate() {
            for col in 0..3 {
                if bits >> (2 - col) & 1 == 1 {
                    for dy in 0..scale {
                        for dx in 0..scale {
                            let (px, py) = (cx + col * scale + dx, y + row as u32 * scale + dy);
                            if px < img.width() && py < img.height() {
                                img.put_pixel(px, py, c);
                            }
                        }
                    }
                }
            }
        }
        cx += 4 * scale;
    }
}

/// A bar chart of values in [0, 1] (one group of bars per bin, one colour per series), with
/// percentages above the bars and the bin's lower edge (in %) below.
pub fn bar_chart(series: &[Vec<Option<f64>>], bin_labels: &[String]) -> RgbImage {
    let colors = [
        Rgb([40, 110, 220]),
        Rgb([230, 120, 30]),
        Rgb([40, 170, 80]),
        Rgb([200, 40, 60]),
    ];
    let (w, h) = (120 + 110 * bin_labels.len() as u32, 360u32);
    let mut img = RgbImage::from_pixel(w, h, Rgb([255, 255, 255]));
    let (x0, y0, y1) = (60u32, 40u32, 300u32);
    for g in 0..=4 {
        let y = y1 - (y1 - y0) * g / 4;
        line(
            &mut img,
            (x0 as f64, y as f64),
            ((w - 20) as f64, y as f64),
            Rgb([220, 220, 220]),
        );
        text(
            &mut img,
            &format!("{}", g * 25),
            10,
            y - 7,
            3,
            Rgb([80, 80, 80]),
        );
    }
    let nb = series.len().max(1) as u32;
    let bw = 80 / nb;
    for (bi, label) in bin_labels.iter().enumerate() {
        let gx = x0 + 20 + 110 * bi as u32;
        for (si, s) in series.iter().enumerate() {
            if let Some(Some(v)) = s.get(bi) {
                let top = y1 - ((y1 - y0) as f64 * v.clamp(0.0, 1.0)) as u32;
                let bx = gx + bw * si as u32;
                for y in top..y1 {
                    for x in bx..bx + bw - 4 {
                        img.put_pixel(x, y, colors[si % colors.len()]);
                    }
                }
                text(
                    &mut img,
                    &format!("{:.0}", v * 100.0),
                    bx,
                    top.saturating_sub(14),
                    2,
                    Rgb([0, 0, 0]),
                );
            }
        }
        text(&mut img, label, gx, y1 + 12, 3, Rgb([0, 0, 0]));
    }
    img
}
