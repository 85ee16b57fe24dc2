//! Network inputs and targets: the object cut out by its mask (tight box made square with
//! padding, resized to the network size, background zeroed), the target object coordinates
//! (normalised by the model's box) and the loss mask.

use image::RgbImage;
use nalgebra::Point3;

use crate::base::camera::Intrinsics;
use crate::base::mask::Mask;
use crate::base::modality::Modality;
use crate::base::object::ObjectModel;
use crate::base::pose::Pose;
use crate::render::Renderer;

/// RGB normalisation: (v/255 − mean) / std.
pub const RGB_MEAN: f32 = 0.5;
pub const RGB_STD: f32 = 0.25;

/// The square image region a crop samples: crop pixel (i, j) of an S×S crop samples the image
/// at `(x0 + (i + 0.5)·side/S − 0.5, y0 + (j + 0.5)·side/S − 0.5)`.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct CropWindow {
    pub x0: f64,
    pub y0: f64,
    pub side: f64,
}

impl CropWindow {
    /// Tight box of the mask, made square and enlarged by `padding` (fraction of its side).
    pub fn from_mask(mask: &Mask, padding: f64) -> Option<Self> {
        let [x, y, w, h] = mask.bbox();
        if x < 0 {
            return None;
        }
        Some(Self::from_box(
            x as f64, y as f64, w as f64, h as f64, padding,
        ))
    }

    pub fn from_box(x: f64, y: f64, w: f64, h: f64, padding: f64) -> Self {
        let side = w.max(h).max(1.0) * (1.0 + padding);
        let (cx, cy) = (x + w / 2.0, y + h / 2.0);
        Self {
            x0: cx - side / 2.0,
            y0: cy - side / 2.0,
            side,
        }
    }

    /// Image position sampled by crop pixel (i, j).
    #[inline]
    pub fn to_image(&self, i: usize, j: usize, size: usize) -> (f64, f64) {
        let s = self.side / size as f64;
        (
            self.x0 + (i as f64 + 0.5) * s - 0.5,
            self.y0 + (j as f64 + 0.5) * s - 0.5,
        )
    }

    /// Crop pixel (nearest) of image pixel (x, y), if inside.
    #[inline]
    pub fn to_crop(&self, x: f64, y: f64, size: usize) -> Option<(usize, usize)> {
        let s = size as f64 / self.side;
        let i = ((x + 0.5 - self.x0) * s - 0.5).round();
        let j = ((y + 0.5 - self.y0) * s - 0.5).round();
        (i >= 0.0 && j >= 0.0 && i < size as f64 && j < size as f64)
            .then_some((i as usize, j as usize))
    }
}

/// Normalisation of object coordinates by the model's box: `n = (x − min) / size`.
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct CoordNorm {
    pub min: [f32; 3],
    pub size: [f32; 3],
}

impl CoordNorm {
    pub fn of(model: &ObjectModel) -> Self {
        let (m, s) = (model.info.min(), model.info.size());
        Self {
            min: [m.x as f32, m.y as f32, m.z as f32],
            size: [s.x as f32, s.y as f32, s.z as f32],
        }
    }
    #[inline]
    pub fn normalize(&self, p: &[f32; 3]) -> [f32; 3] {
        [0, 1, 2].map(|a| (p[a] - self.min[a]) / self.size[a].max(1e-6))
    }
    #[inline]
    pub fn denormalize(&self, n: &[f32; 3]) -> [f32; 3] {
        [0, 1, 2].map(|a| n[a] * self.size[a] + self.min[a])
    }
}

fn bilinear(rgb: &RgbImage, x: f64, y: f64) -> [f32; 3] {
    let (w, h) = rgb.dimensions();
    let x = x.clamp(0.0, w as f64 - 1.0);
    let y = y.clamp(0.0, h as f64 - 1.0);
    let (x0, y0) = (x.floor() as u32, y.floor() as u32);
    let (x1, y1) = ((x0 + 1).min(w - 1), (y0 + 1).min(h - 1));
    let (fx, fy) = ((x - x0 as f64) as f32, (y - y0 as f64) as f32);
    let p = |xx, yy| rgb.get_pixel(xx, yy).0.map(|v| v as f32);
    let (a, b, c, d) = (p(x0, y0), p(x1, y0), p(x0, y1), p(x1, y1));
    [0, 1, 2].map(|k| {
        (a[k] * (1.0 - fx) + b[k] * fx) * (1.0 - fy) + (c[k] * (1.0 - fx) + d[k] * fx) * fy
    })
}

/// Network input `[C, S, S]` (row-major). With `mask`, pixels outside it are zero (the
/// instance-aware input of iPose); without, the whole window is kept (the `box` ablation).
/// With `mask_plane` (`[net] mask_plane`) nothing is zeroed: the window is kept as it is and
/// one more plane after the image's says which pixels the mask holds (1 inside, 0 outside;
/// all 1 without a mask), so that the network sees the object's own outline beside the mask's.
/// Depth (RGB-D) is `(d − median mask depth) / diameter`, clamped to ±1, 0 where missing.
/// Pixels outside the image are 0 in every plane.
#[allow(clippy::too_many_arguments)]
pub fn make_input(
    rgb: &RgbImage,
    depth: Option<&[f32]>,
    mask: Option<&Mask>,
    win: &CropWindow,
    size: usize,
    modality: Modality,
    diameter: f64,
    mask_plane: bool,
) -> Vec<f32> {
    let c_img = modality.channels();
    let c = c_img + mask_plane as usize;
    let (w, h) = rgb.dimensions();
    let mut out = vec![0f32; c * size * size];
    let d_ref = match (modality, depth, mask) {
        (Modality::Rgbd, Some(d), Some(m)) => median(
            m.pixels()
                .iter()
                .map(|&(x, y)| d[(y * w + x) as usize])
                .filter(|v| *v > 0.0),
        ),
        (Modality::Rgbd, Some(d), None) => {
            let (cx, cy) = (
                (win.x0 + win.side / 2.0) as i64,
                (win.y0 + win.side / 2.0) as i64,
            );
            let r = (win.side / 4.0) as i64;
            let mut vals = Vec::new();
            for y in (cy - r).max(0)..(cy + r).min(h as i64) {
                for x in (cx - r).max(0)..(cx + r).min(w as i64) {
                    vals.push(d[(y as u32 * w + x as u32) as usize]);
                }
            }
            median(vals.into_iter().filter(|v| *v > 0.0))
        }
        _ => None,
    };
    let plane = size * size;
    for j in 0..size {
        for i in 0..size {
            let (x, y) = win.to_image(i, j, size);
            let (xi, yi) = (x.round(), y.round());
            if xi < 0.0 || yi < 0.0 || xi >= w as f64 || yi >= h as f64 {
                continue;
            }
            let (xu, yu) = (xi as u32, yi as u32);
            let o = j * size + i;
            let inside = mask.is_none_or(|m| m.get(xu, yu));
            if mask_plane {
                out[c_img * plane + o] = inside as u8 as f32;
            } else if !inside {
                continue;
            }
            let v = bilinear(rgb, x, y);
            for k in 0..3 {
                out[k * plane + o] = (v[k] / 255.0 - RGB_MEAN) / RGB_STD;
            }
            if modality == Modality::Rgbd {
                if let (Some(d), Some(r)) = (depth, d_ref) {
                    let dv = d[(yu * w + xu) as usize];
                    if dv > 0.0 {
                        out[3 * plane + o] = ((dv - r) / diameter as f32).clamp(-1.0, 1.0);
                    }
                }
            }
        }
    }
    out
}

fn median(it: impl Iterator<Item = f32>) -> Option<f32> {
    let mut v: Vec<f32> = it.collect();
    if v.is_empty() {
        return None;
    }
    let mid = v.len() / 2;
    v.select_nth_unstable_by(mid, |a, b| a.partial_cmp(b).unwrap());
    Some(v[mid])
}

/// True object coordinates (model frame, mm) of the visible pixels of an instance, rendered
/// from its GT pose: `(pixels, coordinates)`.
pub fn gt_coordinates(
    model: &ObjectModel,
    pose: &Pose,
    k: &Intrinsics,
    visib: &Mask,
    r: &mut Renderer,
) -> Vec<((u32, u32), Point3<f64>)> {
    let item = r.render_model(model, pose, k);
    visib
        .pixels()
        .into_iter()
        .filter_map(|(x, y)| r.xyz(&item, x, y).map(|p| ((x, y), p)))
        .collect()
}

/// Target `[3, S, S]` (normalised coordinates) and loss mask `[S, S]` of a crop.
pub fn make_target(
    coords: &[((u32, u32), Point3<f64>)],
    win: &CropWindow,
    size: usize,
    norm: &CoordNorm,
) -> (Vec<f32>, Vec<f32>) {
    let plane = size * size;
    let mut t = vec![0f32; 3 * plane];
    let mut m = vec![0f32; plane];
    // Each crop pixel takes the nearest image pixel; scatter from the image side and fill
    // the crop pixels by nearest lookup so that up- and down-scaling both work.
    let map: std::collections::HashMap<(u32, u32), [f32; 3]> = coords
        .iter()
        .map(|&(px, p)| (px, [p.x as f32, p.y as f32, p.z as f32]))
        .collect();
    for j in 0..size {
        for i in 0..size {
            let (x, y) = win.to_image(i, j, size);
            let (xi, yi) = (x.round(), y.round());
            if xi < 0.0 || yi < 0.0 {
                continue;
            }
            if let Some(p) = map.get(&(xi as u32, yi as u32)) {
                let n = norm.normalize(p);
                let o = j * size + i;
                for a in 0..3 {
                    t[a * plane + o] = n[a];
                }
                m[o] = 1.0;
            }
        }
    }
    (t, m)
}

/// One prepared crop.
#[derive(Debug, Clone)]
pub struct CoordSample {
    /// `[C, S, S]`.
    pub input: Vec<f32>,
    /// `[K, 3, S, S]`: one normalised target per symmetry.
    pub targets: Vec<f32>,
    /// `[S, S]`: 1 where the loss is taken (the object, inside the input mask).
    pub mask: Vec<f32>,
    /// `[S, S]`: the visible-mask target — 1 the object, 0 a pixel of the input mask that is
    /// not the object, −1 outside the input mask (ignored).
    pub fg: Vec<f32>,
}

/// Instances with fewer visible pixels are not used.
pub const MIN_VISIBLE_PIXELS: usize = 40;
