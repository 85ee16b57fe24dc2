//! The patch matrices of the convolutions: transposed im2col and its adjoint col2im over
//! a whole batch (specialised for 1×1, 3×3 and 4×4 kernels), and a blocked batch
//! transpose.

use rayon::prelude::*;

/// Geometry of an image `[c, h, w]` and its patch matrix for a convolution with kernel `k`,
/// stride `s`, padding `p` whose output grid is `gh × gw`: one row per output pixel, `c·k²`
/// columns.
#[derive(Debug, Clone, Copy)]
pub(crate) struct Geom {
    pub c: usize,
    pub h: usize,
    pub w: usize,
    pub k: usize,
    pub s: usize,
    pub p: usize,
    pub gh: usize,
    pub gw: usize,
}

impl Geom {
    /// Patch length K = c·k².
    pub fn patch(&self) -> usize {
        self.c * self.k * self.k
    }
    /// Output pixels P = gh·gw.
    pub fn pixels(&self) -> usize {
        self.gh * self.gw
    }
    pub fn image(&self) -> usize {
        self.c * self.h * self.w
    }
}

/// `cols[(gy·gw + gx)·K + (c·k + ky)·k + kx] = img[c, gy·s + ky − p, gx·s + kx − p]` (0 outside).
pub(super) fn im2col_t(img: &[f32], g: &Geom, cols: &mut [f32]) {
    match g.k {
        1 => im2col_k::<1>(img, g, cols),
        3 => im2col_k::<3>(img, g, cols),
        4 => im2col_k::<4>(img, g, cols),
        _ => im2col_any(img, g, cols),
    }
}

/// Kernel-size-specialised im2col: interior patches copy `K` contiguous values per row.
pub(super) fn im2col_k<const K: usize>(img: &[f32], g: &Geom, cols: &mut [f32]) {
    let (s, p) = (g.s as isize, g.p as isize);
    let kk = g.patch();
    let (h, w) = (g.h as isize, g.w as isize);
    for gy in 0..g.gh {
        let by = gy as isize * s - p;
        for gx in 0..g.gw {
            let bx = gx as isize * s - p;
            let row = &mut cols[(gy * g.gw + gx) * kk..(gy * g.gw + gx + 1) * kk];
            let inside_x = bx >= 0 && bx + K as isize <= w;
            for c in 0..g.c {
                let plane = &img[c * g.h * g.w..(c + 1) * g.h * g.w];
                for ky in 0..K {
                    let iy = by + ky as isize;
                    let dst: &mut [f32; K] = (&mut row[(c * K + ky) * K..(c * K + ky + 1) * K])
                        .try_into()
                        .unwrap();
                    if iy < 0 || iy >= h {
                        *dst = [0.0; K];
                    } else if inside_x {
                        let o = iy as usize * g.w + bx as usize;
                        dst.copy_from_slice(&plane[o..o + K]);
                    } else {
                        let line = &plane[iy as usize * g.w..(iy as usize + 1) * g.w];
                        for (kx, d) in dst.iter_mut().enumerate() {
                            let ix = bx + kx as isize;
                            *d = if ix >= 0 && ix < w {
                                line[ix as usize]
                            } else {
                                0.0
                            };
                        }
                    }
                }
            }
        }
    }
}

pub(super) fn im2col_any(img: &[f32], g: &Geom, cols: &mut [f32]) {
    let (k, s, p) = (g.k, g.s as isize, g.p as isize);
    let kk = g.patch();
    for gy in 0..g.gh {
        for gx in 0..g.gw {
            let row = &mut cols[(gy * g.gw + gx) * kk..(gy * g.gw + gx + 1) * kk];
            let (by, bx) = (gy as isize * s - p, gx as isize * s - p);
            let mut o = 0;
            for c in 0..g.c {
                let plane = &img[c * g.h * g.w..(c + 1) * g.h * g.w];
                for ky in 0..k {
                    let iy = by + ky as isize;
                    for kx in 0..k {
                        let ix = bx + kx as isize;
                        row[o] = if iy >= 0 && iy < g.h as isize && ix >= 0 && ix < g.w as isize {
                            plane[iy as usize * g.w + ix as usize]
                        } else {
                            0.0
                        };
                        o += 1;
                    }
                }
            }
        }
    }
}

/// Adjoint of [`im2col_t`]: `img` (zeroed first) accumulates the patches.
pub(super) fn col2im_t(cols: &[f32], g: &Geom, img: &mut [f32]) {
    img.fill(0.0);
    match g.k {
        1 => col2im_k::<1>(cols, g, img),
        3 => col2im_k::<3>(cols, g, img),
        4 => col2im_k::<4>(cols, g, img),
        _ => col2im_any(cols, g, img),
    }
}

pub(super) fn col2im_k<const K: usize>(cols: &[f32], g: &Geom, img: &mut [f32]) {
    let (s, p) = (g.s as isize, g.p as isize);
    let kk = g.patch();
    let (h, w) = (g.h as isize, g.w as isize);
    for gy in 0..g.gh {
        let by = gy as isize * s - p;
        for gx in 0..g.gw {
            let bx = gx as isize * s - p;
            let row = &cols[(gy * g.gw + gx) * kk..(gy * g.gw + gx + 1) * kk];
            let inside_x = bx >= 0 && bx + K as isize <= w;
            for c in 0..g.c {
                let plane = &mut img[c * g.h * g.w..(c + 1) * g.h * g.w];
                for ky in 0..K {
                    let iy = by + ky as isize;
                    if iy < 0 || iy >= h {
                        continue;
                    }
                    let src: &[f32; K] = (&row[(c * K + ky) * K..(c * K + ky + 1) * K])
                        .try_into()
                        .unwrap();
                    if inside_x {
                        let o = iy as usize * g.w + bx as usize;
                        let dst: &mut [f32; K] = (&mut plane[o..o + K]).try_into().unwrap();
                        for kx in 0..K {
                            dst[kx] += src[kx];
                        }
                    } else {
                        let line = &mut plane[iy as usize * g.w..(iy as usize + 1) * g.w];
                        for (kx, v) in src.iter().enumerate() {
                            let ix = bx + kx as isize;
                            if ix >= 0 && ix < w {
                                line[ix as usize] += v;
                            }
                        }
                    }
                }
            }
        }
    }
}

pub(super) fn col2im_any(cols: &[f32], g: &Geom, img: &mut [f32]) {
    let (k, s, p) = (g.k, g.s as isize, g.p as isize);
    let kk = g.patch();
    for gy in 0..g.gh {
        for gx in 0..g.gw {
            let row = &cols[(gy * g.gw + gx) * kk..(gy * g.gw + gx + 1) * kk];
            let (by, bx) = (gy as isize * s - p, gx as isize * s - p);
            let mut o = 0;
            for c in 0..g.c {
                let plane = &mut img[c * g.h * g.w..(c + 1) * g.h * g.w];
                for ky in 0..k {
                    let iy = by + ky as isize;
                    for kx in 0..k {
                        let ix = bx + kx as isize;
                        if iy >= 0 && iy < g.h as isize && ix >= 0 && ix < g.w as isize {
                            plane[iy as usize * g.w + ix as usize] += row[o];
                        }
                        o += 1;
                    }
                }
            }
        }
    }
}

/// Batch patch matrix `[N·P, K]`.
pub(super) fn im2col_batch_inner(x: &[f32], n: usize, g: &Geom) -> Vec<f32> {
    let csz = g.pixels() * g.patch();
    let mut cols = vec![0f32; n * csz];
    cols.par_chunks_mut(csz)
        .enumerate()
        .for_each(|(i, c)| im2col_t(&x[i * g.image()..(i + 1) * g.image()], g, c));
    cols
}

/// Batch adjoint: `[N·P, K]` → images `[N, c, h, w]`.
pub(super) fn col2im_batch_inner(cols: &[f32], n: usize, g: &Geom) -> Vec<f32> {
    let csz = g.pixels() * g.patch();
    let mut img = vec![0f32; n * g.image()];
    img.par_chunks_mut(g.image())
        .enumerate()
        .for_each(|(i, o)| col2im_t(&cols[i * csz..(i + 1) * csz], g, o));
    img
}

/// Per-image `[rows, cols]` → `[cols, rows]` (cache-blocked, parallel over images).
pub(super) fn transpose_batch_inner(x: &[f32], rows: usize, cols: usize) -> Vec<f32> {
    const B: usize = 32;
    let mut out = vec![0f32; x.len()];
    out.par_chunks_mut(rows * cols)
        .zip(x.par_chunks(rows * cols))
        .for_each(|(o, i)| {
            for r0 in (0..rows).step_by(B) {
                for c0 in (0..cols).step_by(B) {
                    for r in r0..(r0 + B).min(rows) {
                        for c in c0..(c0 + B).min(cols) {
                            o[c * rows + r] = i[r * cols + c];
                        }
                    }
                }
            }
        });
    out
}
