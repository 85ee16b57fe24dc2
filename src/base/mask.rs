//! Binary instance masks.

use image::{GrayImage, ImageBuffer, Luma};

/// Intersection over union of two row-major masks of the same size; 0 when both are empty
/// (an empty detection matches nothing). The one IoU of the crate.
pub fn iou(a: &[bool], b: &[bool]) -> f64 {
    debug_assert_eq!(a.len(), b.len(), "masks of different sizes");
    let (mut i, mut u) = (0usize, 0usize);
    for (x, y) in a.iter().zip(b) {
        i += (*x && *y) as usize;
        u += (*x || *y) as usize;
    }
    if u == 0 {
        0.0
    } else {
        i as f64 / u as f64
    }
}

/// A binary mask with its image size.
#[derive(Debug, Clone, PartialEq)]
pub struct Mask {
    pub width: u32,
    pub height: u32,
    pub data: Vec<bool>,
}

impl Mask {
    pub fn new(width: u32, height: u32) -> Self {
        Self {
            width,
            height,
            data: vec![false; (width * height) as usize],
        }
    }
    /// Sets the pixels `x0 ≤ x < x1`, `y0 ≤ y < y1`, clipped to the mask.
    pub fn fill_rect(&mut self, x0: i64, y0: i64, x1: i64, y1: i64) {
        let (w, h) = (self.width as i64, self.height as i64);
        for y in y0.max(0)..y1.min(h) {
            for x in x0.max(0)..x1.min(w) {
                self.data[(y * w + x) as usize] = true;
            }
        }
    }
    pub fn count(&self) -> usize {
        self.data.iter().filter(|&&b| b).count()
    }
    #[inline]
    pub fn get(&self, x: u32, y: u32) -> bool {
        self.data[(y * self.width + x) as usize]
    }
    /// Pixels set, row-major order.
    pub fn pixels(&self) -> Vec<(u32, u32)> {
        let w = self.width;
        self.data
            .iter()
            .enumerate()
            .filter(|(_, &b)| b)
            .map(|(i, _)| (i as u32 % w, i as u32 / w))
            .collect()
    }
    /// BOP bbox [x, y, w, h] or [-1, -1, -1, -1].
    pub fn bbox(&self) -> [i64; 4] {
        let (mut x0, mut y0, mut x1, mut y1) = (i64::MAX, i64::MAX, -1i64, -1i64);
        for (i, &b) in self.data.iter().enumerate() {
            if b {
                let (x, y) = (
                    (i as u32 % self.width) as i64,
                    (i as u32 / self.width) as i64,
                );
                x0 = x0.min(x);
                y0 = y0.min(y);
                x1 = x1.max(x);
                y1 = y1.max(y);
            }
        }
        if x1 < 0 {
            [-1, -1, -1, -1]
        } else {
            [x0, y0, x1 - x0 + 1, y1 - y0 + 1]
        }
    }
    /// Intersection over union with another mask of the same size (see [`iou`]).
    pub fn iou(&self, other: &Mask) -> f64 {
        iou(&self.data, &other.data)
    }
    pub fn to_image(&self) -> GrayImage {
        ImageBuffer::from_fn(self.width, self.height, |x, y| {
            Luma([if self.get(x, y) { 255 } else { 0 }])
        })
    }
}
