//! Fast CPU convolution and transposed convolution as candle custom ops.
//!
//! candle 0.11's own CPU conv kernels (and every conv2d backward, which runs its transposed
//! convolution) are direct loops. These ops lower every convolution, its transpose and both
//! gradients to *one* gemm over the whole batch: a transposed im2col stacks the patches of all
//! images into an `[N·P, K]` matrix (contiguous per image, built in parallel), so even the 2×2
//! and 4×4 bottleneck layers give the gemm kernel tall matrices, and weight gradients reduce
//! over all N·P rows inside that gemm. Layout NCHW f32; gradients are exact (tested against
//! candle's reference ops and finite differences).
//!
//! * [`conv2d`]: `x [N,C,H,W] ⊛ w [O,C,k,k]` (stride, padding) → `[N,O,Ho,Wo]`.
//! * [`conv_transpose2d`]: `x [N,C,H,W]`, `w [C,O,k,k]` → `[N,O,(H−1)s−2p+k, …]`.
//! * [`bias_act`]: `relu(x + b)` with `b [C]` broadcast over N, H, W (optionally no relu).

use candle_core::{CpuStorage, CustomOp2, Layout, Result, Shape, Tensor};
use rayon::prelude::*;

/// Per-op wall-time accounting (for `cargo bench --bench coordnet`): (name, ns, calls).
pub static PROFILE: std::sync::Mutex<Vec<(&'static str, u128, u64)>> =
    std::sync::Mutex::new(Vec::new());

/// The [`PROFILE`] table per step (`steps` steps recorded), one line per entry.
pub fn profile_report(steps: u64) -> String {
    let steps = steps.max(1);
    PROFILE
        .lock()
        .unwrap()
        .iter()
        .map(|(n, ns, c)| {
            format!(
                "  {n:<10} {:>8.2} ms/step ({} calls/step)\n",
                *ns as f64 / 1e6 / steps as f64,
                c / steps
            )
        })
        .collect()
}

/// Times `f` under `name` in [`PROFILE`].
pub fn timed<T>(name: &'static str, f: impl FnOnce() -> T) -> T {
    let t = std::time::Instant::now();
    let r = f();
    let ns = t.elapsed().as_nanos();
    let mut p = PROFILE.lock().unwrap();
    match p.iter_mut().find(|e| e.0 == name) {
        Some(e) => {
            e.1 += ns;
            e.2 += 1;
        }
        None => p.push((name, ns, 1)),
    }
    r
}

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
fn im2col_t(img: &[f32], g: &Geom, cols: &mut [f32]) {
    match g.k {
        1 => im2col_k::<1>(img, g, cols),
        3 => im2col_k::<3>(img, g, cols),
        4 => im2col_k::<4>(img, g, cols),
        _ => im2col_any(img, g, cols),
    }
}

/// Kernel-size-specialised im2col: interior patches copy `K` contiguous values per row.
fn im2col_k<const K: usize>(img: &[f32], g: &Geom, cols: &mut [f32]) {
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

fn im2col_any(img: &[f32], g: &Geom, cols: &mut [f32]) {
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
fn col2im_t(cols: &[f32], g: &Geom, img: &mut [f32]) {
    img.fill(0.0);
    match g.k {
        1 => col2im_k::<1>(cols, g, img),
        3 => col2im_k::<3>(cols, g, img),
        4 => col2im_k::<4>(cols, g, img),
        _ => col2im_any(cols, g, img),
    }
}

fn col2im_k<const K: usize>(cols: &[f32], g: &Geom, img: &mut [f32]) {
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

fn col2im_any(cols: &[f32], g: &Geom, img: &mut [f32]) {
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
fn im2col_batch_inner(x: &[f32], n: usize, g: &Geom) -> Vec<f32> {
    let csz = g.pixels() * g.patch();
    let mut cols = vec![0f32; n * csz];
    cols.par_chunks_mut(csz)
        .enumerate()
        .for_each(|(i, c)| im2col_t(&x[i * g.image()..(i + 1) * g.image()], g, c));
    cols
}

/// Batch adjoint: `[N·P, K]` → images `[N, c, h, w]`.
fn col2im_batch_inner(cols: &[f32], n: usize, g: &Geom) -> Vec<f32> {
    let csz = g.pixels() * g.patch();
    let mut img = vec![0f32; n * g.image()];
    img.par_chunks_mut(g.image())
        .enumerate()
        .for_each(|(i, o)| col2im_t(&cols[i * csz..(i + 1) * csz], g, o));
    img
}

/// Per-image `[rows, cols]` → `[cols, rows]` (cache-blocked, parallel over images).
fn transpose_batch_inner(x: &[f32], rows: usize, cols: usize) -> Vec<f32> {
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

/// A row-major `rows × cols` operand, used as is or transposed.
#[derive(Clone, Copy)]
pub(crate) struct Mat<'a> {
    pub data: &'a [f32],
    pub rows: usize,
    pub cols: usize,
    pub t: bool,
}

impl<'a> Mat<'a> {
    pub fn n(data: &'a [f32], rows: usize, cols: usize) -> Self {
        Self {
            data,
            rows,
            cols,
            t: false,
        }
    }
    pub fn t(data: &'a [f32], rows: usize, cols: usize) -> Self {
        Self {
            data,
            rows,
            cols,
            t: true,
        }
    }
    /// Logical shape and (row stride, column stride) of op(self).
    pub fn view(&self) -> (usize, usize, isize, isize) {
        if self.t {
            (self.cols, self.rows, 1, self.cols as isize)
        } else {
            (self.rows, self.cols, self.cols as isize, 1)
        }
    }
}

/// `op(a) · op(b)` into a new row-major matrix (see [`gemm_into`]).
fn matmul_inner(a: Mat, b: Mat) -> Vec<f32> {
    let (m, n) = (a.view().0, b.view().1);
    let mut c = vec![0f32; m * n];
    gemm_split(&mut c, a, b, false, &mut Vec::new());
    c
}

pub(crate) fn f32_slice<'a>(s: &'a CpuStorage, l: &Layout, what: &str) -> Result<&'a [f32]> {
    let data = match s {
        CpuStorage::F32(v) => v.as_slice(),
        _ => candle_core::bail!("{what}: only f32 is supported"),
    };
    match l.contiguous_offsets() {
        Some((a, b)) => Ok(&data[a..b]),
        None => candle_core::bail!("{what}: input must be contiguous"),
    }
}

/// Runs `f` on a tensor's contiguous f32 CPU data without copying it.
pub(crate) fn with_f32<T>(
    t: &Tensor,
    what: &str,
    f: impl FnOnce(&[f32]) -> Result<T>,
) -> Result<T> {
    let t = t.contiguous()?;
    let (st, l) = t.storage_and_layout();
    match &*st {
        candle_core::Storage::Cpu(cpu) => f(f32_slice(cpu, l, what)?),
        _ => candle_core::bail!("{what}: only the CPU device is supported"),
    }
}

fn dims4(l: &Layout, what: &str) -> Result<(usize, usize, usize, usize)> {
    l.shape()
        .dims4()
        .map_err(|e| candle_core::Error::Msg(format!("{what}: {e}")))
}

fn out_size(i: usize, k: usize, s: usize, p: usize) -> usize {
    (i + 2 * p - k) / s + 1
}

/// 2D convolution (cross-correlation, as candle/PyTorch), square kernel.
#[derive(Debug, Clone, Copy)]
pub struct Conv2d {
    pub stride: usize,
    pub padding: usize,
}

impl CustomOp2 for Conv2d {
    fn name(&self) -> &'static str {
        "ipose-conv2d"
    }

    fn cpu_fwd(
        &self,
        s1: &CpuStorage,
        l1: &Layout,
        s2: &CpuStorage,
        l2: &Layout,
    ) -> Result<(CpuStorage, Shape)> {
        let x = f32_slice(s1, l1, "conv2d input")?;
        let w = f32_slice(s2, l2, "conv2d weight")?;
        let (n, c, h, wd) = dims4(l1, "conv2d input")?;
        let (o, c2, k, k2) = dims4(l2, "conv2d weight")?;
        if c != c2 || k != k2 {
            candle_core::bail!("conv2d: input has {c} channels, weight {:?}", l2.shape());
        }
        if h + 2 * self.padding < k || wd + 2 * self.padding < k || self.stride == 0 {
            candle_core::bail!("conv2d: input {h}×{wd} smaller than kernel {k} (or zero stride)");
        }
        let (ho, wo) = (
            out_size(h, k, self.stride, self.padding),
            out_size(wd, k, self.stride, self.padding),
        );
        let g = Geom {
            c,
            h,
            w: wd,
            k,
            s: self.stride,
            p: self.padding,
            gh: ho,
            gw: wo,
        };
        let np = n * g.pixels();
        let cols = im2col_batch(x, n, &g);
        // Yᵀ [N·P, O] = cols [N·P, K] · Wᵀ, then per image [P, O] → [O, P].
        let yt = matmul(Mat::n(&cols, np, g.patch()), Mat::t(w, o, g.patch()));
        let y = transpose_batch(&yt, g.pixels(), o);
        Ok((CpuStorage::F32(y), Shape::from((n, o, ho, wo))))
    }

    fn bwd(
        &self,
        x: &Tensor,
        w: &Tensor,
        _res: &Tensor,
        gy: &Tensor,
    ) -> Result<(Option<Tensor>, Option<Tensor>)> {
        let gy = gy.contiguous()?;
        let (n, c, h, wd) = x.dims4()?;
        let (o, _, k, _) = w.dims4()?;
        let (_, _, ho, wo) = gy.dims4()?;
        let g = Geom {
            c,
            h,
            w: wd,
            k,
            s: self.stride,
            p: self.padding,
            gh: ho,
            gw: wo,
        };
        let np = n * g.pixels();
        let (gx, gw) = with_f32(&gy, "conv2d grad", |gy| {
            // gyᵀ once for both gradients.
            let gyt = transpose_batch(gy, o, g.pixels());
            // cols [N·P, K] = gyᵀ [N·P, O] · W [O, K]  →  gx
            let gx = with_f32(w, "conv2d weight", |w| {
                Ok(col2im_batch(
                    &matmul(Mat::n(&gyt, np, o), Mat::n(w, o, g.patch())),
                    n,
                    &g,
                ))
            })?;
            // gW [O, K] = (gyᵀ)ᵀ [O, N·P] · im2col(x) [N·P, K]
            let gw = with_f32(x, "conv2d input", |x| {
                let cols = im2col_batch(x, n, &g);
                Ok(matmul(Mat::t(&gyt, np, o), Mat::n(&cols, np, g.patch())))
            })?;
            Ok((gx, gw))
        })?;
        Ok((
            Some(Tensor::from_vec(gx, (n, c, h, wd), x.device())?),
            Some(Tensor::from_vec(gw, (o, c, k, k), w.device())?),
        ))
    }
}

/// 2D transposed convolution, square kernel, weight `[C_in, C_out, k, k]` (candle/PyTorch).
#[derive(Debug, Clone, Copy)]
pub struct ConvTranspose2d {
    pub stride: usize,
    pub padding: usize,
}

impl CustomOp2 for ConvTranspose2d {
    fn name(&self) -> &'static str {
        "ipose-conv-transpose2d"
    }

    fn cpu_fwd(
        &self,
        s1: &CpuStorage,
        l1: &Layout,
        s2: &CpuStorage,
        l2: &Layout,
    ) -> Result<(CpuStorage, Shape)> {
        let x = f32_slice(s1, l1, "conv_transpose2d input")?;
        let w = f32_slice(s2, l2, "conv_transpose2d weight")?;
        let (n, c, h, wd) = dims4(l1, "conv_transpose2d input")?;
        let (c2, o, k, _) = dims4(l2, "conv_transpose2d weight")?;
        if c != c2 {
            candle_core::bail!(
                "conv_transpose2d: input has {c} channels, weight {:?}",
                l2.shape()
            );
        }
        if h == 0 || wd == 0 || (h - 1) * self.stride + k <= 2 * self.padding || self.stride == 0 {
            candle_core::bail!("conv_transpose2d: empty output");
        }
        let ho = (h - 1) * self.stride + k - 2 * self.padding;
        let wo = (wd - 1) * self.stride + k - 2 * self.padding;
        // The adjoint of a convolution of the output image whose grid is the input.
        let g = Geom {
            c: o,
            h: ho,
            w: wo,
            k,
            s: self.stride,
            p: self.padding,
            gh: h,
            gw: wd,
        };
        let np = n * g.pixels();
        let xt = transpose_batch(x, c, g.pixels());
        // cols [N·HW, O·k²] = xᵀ [N·HW, C] · W [C, O·k²]
        let cols = matmul(Mat::n(&xt, np, c), Mat::n(w, c, g.patch()));
        let y = col2im_batch(&cols, n, &g);
        Ok((CpuStorage::F32(y), Shape::from((n, o, ho, wo))))
    }

    fn bwd(
        &self,
        x: &Tensor,
        w: &Tensor,
        _res: &Tensor,
        gy: &Tensor,
    ) -> Result<(Option<Tensor>, Option<Tensor>)> {
        let gy = gy.contiguous()?;
        let (n, c, h, wd) = x.dims4()?;
        let (_, o, k, _) = w.dims4()?;
        let (_, _, ho, wo) = gy.dims4()?;
        let g = Geom {
            c: o,
            h: ho,
            w: wo,
            k,
            s: self.stride,
            p: self.padding,
            gh: h,
            gw: wd,
        };
        let np = n * g.pixels();
        let (gx, gw) = with_f32(&gy, "conv_transpose2d grad", |gy| {
            // im2col(gy) once for both gradients.
            let cols = im2col_batch(gy, n, &g);
            // gxᵀ [N·HW, C] = cols · Wᵀ
            let gx = with_f32(w, "conv_transpose2d weight", |w| {
                Ok(transpose_batch(
                    &matmul(Mat::n(&cols, np, g.patch()), Mat::t(w, c, g.patch())),
                    g.pixels(),
                    c,
                ))
            })?;
            // gW [C, O·k²] = (xᵀ)ᵀ [C, N·HW] · cols
            let gw = with_f32(x, "conv_transpose2d input", |x| {
                let xt = transpose_batch(x, c, g.pixels());
                Ok(matmul(Mat::t(&xt, np, c), Mat::n(&cols, np, g.patch())))
            })?;
            Ok((gx, gw))
        })?;
        Ok((
            Some(Tensor::from_vec(gx, (n, c, h, wd), x.device())?),
            Some(Tensor::from_vec(gw, (c, o, k, k), w.device())?),
        ))
    }
}

/// `relu(x + b)` (or `x + b` when `relu` is false) with `b [C]` broadcast over `[N, C, H, W]`.
#[derive(Debug, Clone, Copy)]
pub struct BiasAct {
    pub relu: bool,
}

impl CustomOp2 for BiasAct {
    fn name(&self) -> &'static str {
        "ipose-bias-act"
    }

    fn cpu_fwd(
        &self,
        s1: &CpuStorage,
        l1: &Layout,
        s2: &CpuStorage,
        l2: &Layout,
    ) -> Result<(CpuStorage, Shape)> {
        let x = f32_slice(s1, l1, "bias input")?;
        let b = f32_slice(s2, l2, "bias")?;
        let (_, c, h, w) = dims4(l1, "bias input")?;
        if b.len() != c {
            candle_core::bail!("bias has {} values for {c} channels", b.len());
        }
        let hw = h * w;
        let mut y = x.to_vec();
        y.par_chunks_mut(c * hw).for_each(|img| {
            for (ch, plane) in img.chunks_mut(hw).enumerate() {
                let bv = b[ch];
                if self.relu {
                    plane.iter_mut().for_each(|v| *v = (*v + bv).max(0.0));
                } else {
                    plane.iter_mut().for_each(|v| *v += bv);
                }
            }
        });
        Ok((CpuStorage::F32(y), l1.shape().clone()))
    }

    fn bwd(
        &self,
        _x: &Tensor,
        _b: &Tensor,
        res: &Tensor,
        gy: &Tensor,
    ) -> Result<(Option<Tensor>, Option<Tensor>)> {
        let gy = gy.contiguous()?;
        let gx = if self.relu {
            gy.apply_op2_no_bwd(res, &ReluMask)?
        } else {
            gy
        };
        let gb = gx.apply_op1_no_bwd(&ChannelSum)?;
        Ok((Some(gx), Some(gb)))
    }
}

/// `[N, C, H, W] → [C]`: sum over batch and pixels (candle's generic reduction over
/// non-trailing dims is slow).
struct ChannelSum;

impl candle_core::CustomOp1 for ChannelSum {
    fn name(&self) -> &'static str {
        "ipose-channel-sum"
    }

    fn cpu_fwd(&self, s: &CpuStorage, l: &Layout) -> Result<(CpuStorage, Shape)> {
        let x = f32_slice(s, l, "channel sum")?;
        let (n, c, h, w) = dims4(l, "channel sum")?;
        let hw = h * w;
        let mut out = vec![0f64; c];
        for i in 0..n {
            for (ch, o) in out.iter_mut().enumerate() {
                let base = (i * c + ch) * hw;
                *o += x[base..base + hw].iter().map(|&v| v as f64).sum::<f64>();
            }
        }
        Ok((
            CpuStorage::F32(out.into_iter().map(|v| v as f32).collect()),
            Shape::from(c),
        ))
    }
}

/// `(gy, y) → gy · [y > 0]`.
struct ReluMask;

impl CustomOp2 for ReluMask {
    fn name(&self) -> &'static str {
        "ipose-relu-mask"
    }

    fn cpu_fwd(
        &self,
        s1: &CpuStorage,
        l1: &Layout,
        s2: &CpuStorage,
        l2: &Layout,
    ) -> Result<(CpuStorage, Shape)> {
        let g = f32_slice(s1, l1, "relu grad")?;
        let y = f32_slice(s2, l2, "relu output")?;
        let out: Vec<f32> = g
            .iter()
            .zip(y)
            .map(|(g, y)| if *y > 0.0 { *g } else { 0.0 })
            .collect();
        Ok((CpuStorage::F32(out), l1.shape().clone()))
    }
}

/// Convolution with the fast op (inputs made contiguous).
pub fn conv2d(x: &Tensor, w: &Tensor, stride: usize, padding: usize) -> Result<Tensor> {
    x.contiguous()?
        .apply_op2(&w.contiguous()?, Conv2d { stride, padding })
}

/// Transposed convolution with the fast op.
pub fn conv_transpose2d(x: &Tensor, w: &Tensor, stride: usize, padding: usize) -> Result<Tensor> {
    x.contiguous()?
        .apply_op2(&w.contiguous()?, ConvTranspose2d { stride, padding })
}

/// Fused per-channel bias and optional ReLU.
pub fn bias_act(x: &Tensor, b: &Tensor, relu: bool) -> Result<Tensor> {
    x.contiguous()?
        .apply_op2(&b.contiguous()?, BiasAct { relu })
}

fn im2col_batch(x: &[f32], n: usize, g: &Geom) -> Vec<f32> {
    timed("im2col", || im2col_batch_inner(x, n, g))
}
fn col2im_batch(cols: &[f32], n: usize, g: &Geom) -> Vec<f32> {
    timed("col2im", || col2im_batch_inner(cols, n, g))
}
fn transpose_batch(x: &[f32], rows: usize, cols: usize) -> Vec<f32> {
    timed("transpose", || transpose_batch_inner(x, rows, cols))
}
fn matmul(a: Mat, b: Mat) -> Vec<f32> {
    timed("gemm", || matmul_inner(a, b))
}

/// Raw single-threaded gemm: `dst[m×n] (+)= A·B` with `A(i,l) = a[i·ars + l·acs]`,
/// `B(l,j) = b[l·brs + j·bcs]` and `dst(i,j) = dst[i·drs + j]`.
///
/// # Safety
/// Every addressed element of `a`, `b` and `dst` must be in bounds, and `dst` must not be
/// written concurrently by anyone else in the addressed region.
#[allow(clippy::too_many_arguments)]
unsafe fn gemm_raw(
    (m, n, k): (usize, usize, usize),
    dst: *mut f32,
    drs: isize,
    acc: bool,
    (a, ars, acs): (*const f32, isize, isize),
    (b, brs, bcs): (*const f32, isize, isize),
) {
    gemm::gemm(
        m,
        n,
        k,
        dst,
        1,
        drs,
        acc,
        a,
        acs,
        ars,
        b,
        bcs,
        brs,
        if acc { 1.0 } else { 0.0 },
        1.0,
        false,
        false,
        false,
        gemm::Parallelism::None,
    )
}

/// `dst = op(a)·op(b)` (or `dst += …` with `acc`), `dst` row-major. The work is split over the
/// rayon threads along its largest dimension: rows, columns, or the inner dimension (partial
/// products in `scratch`, summed in a fixed order), each part a single-threaded gemm. Row and
/// column parts compute every output element with the same sequence of operations whatever
/// the split, and the inner-dimension parts are fixed by `k` alone, so the result is
/// bit-identical for any number of threads. This
/// beats the gemm crate's own threading on the skinny products of small layers and weight
/// gradients (measured on a 64×512 weight gradient over 16k pixels: 120 GFLOP/s with its
/// threading, 160–200 with two single-threaded halves of the inner dimension).
pub(crate) fn gemm_into(dst: &mut [f32], a: Mat, b: Mat, acc: bool, scratch: &mut Vec<f32>) {
    timed("gemm", || gemm_split(dst, a, b, acc, scratch))
}

/// Below this many multiply-adds a gemm runs on one thread.
const SPLIT_MIN_WORK: usize = 1 << 18;
/// A gemm whose inner dimension dominates is cut into at most this many parts along it.
const K_SPLIT_PARTS: usize = 8;
/// Least inner-dimension length of one part.
const K_SPLIT_MIN: usize = 256;
/// Elements per work item of the final sum of a k-split gemm.
const SUM_CHUNK: usize = 1 << 14;

fn gemm_split(dst: &mut [f32], a: Mat, b: Mat, acc: bool, scratch: &mut Vec<f32>) {
    let (m, k, ars, acs) = a.view();
    let (k2, n, brs, bcs) = b.view();
    assert_eq!(k, k2, "gemm inner dimensions");
    assert!(a.data.len() >= a.rows * a.cols && b.data.len() >= b.rows * b.cols);
    assert_eq!(dst.len(), m * n, "gemm output size");
    let (pa, pb) = (a.data.as_ptr() as usize, b.data.as_ptr() as usize);
    let pd = dst.as_mut_ptr() as usize;
    let threads = rayon::current_num_threads();
    let k_split = k > m && k > n && m * n * k >= SPLIT_MIN_WORK;
    if m * n * k < SPLIT_MIN_WORK || (threads == 1 && !k_split) {
        // SAFETY: shapes and lengths asserted above; `dst` is borrowed mutably.
        unsafe {
            gemm_raw(
                (m, n, k),
                pd as *mut f32,
                n as isize,
                acc,
                (pa as *const f32, ars, acs),
                (pb as *const f32, brs, bcs),
            )
        };
        return;
    }
    let f = |x: usize| x as *const f32;
    if k_split {
        // The number of parts depends on k only, never on the thread count, so the partial
        // sums (and the rounding) are the same on any machine.
        let parts = K_SPLIT_PARTS.min(k.div_ceil(K_SPLIT_MIN));
        let step = k.div_ceil(parts);
        scratch.resize(scratch.len().max((parts - 1) * m * n), 0.0);
        let ps = scratch.as_mut_ptr() as usize;
        (0..parts).into_par_iter().for_each(|t| {
            let (k0, k1) = (t * step, ((t + 1) * step).min(k));
            if k0 >= k1 {
                // SAFETY: part t ≥ 1 owns its scratch block; zero it so the sum is right.
                if t > 0 {
                    unsafe {
                        std::slice::from_raw_parts_mut((ps as *mut f32).add((t - 1) * m * n), m * n)
                            .fill(0.0)
                    };
                }
                return;
            }
            let (out, add) = if t == 0 {
                (pd as *mut f32, acc)
            } else {
                // SAFETY: scratch holds (parts − 1)·m·n elements.
                (unsafe { (ps as *mut f32).add((t - 1) * m * n) }, false)
            };
            // SAFETY: part t reads columns k0..k1 of A and rows k0..k1 of B (in bounds) and
            // writes its own output block.
            unsafe {
                gemm_raw(
                    (m, n, k1 - k0),
                    out,
                    n as isize,
                    add,
                    (f(pa).offset(k0 as isize * acs), ars, acs),
                    (f(pb).offset(k0 as isize * brs), brs, bcs),
                )
            };
        });
        let sc = &scratch[..(parts - 1) * m * n];
        dst.par_chunks_mut(SUM_CHUNK)
            .enumerate()
            .for_each(|(ci, d)| {
                let o = ci * SUM_CHUNK;
                for p in 0..parts - 1 {
                    let s = &sc[p * m * n + o..p * m * n + o + d.len()];
                    for (dv, sv) in d.iter_mut().zip(s) {
                        *dv += sv;
                    }
                }
            });
    } else if m >= n {
        let step = m.div_ceil(threads);
        (0..threads).into_par_iter().for_each(|t| {
            let (r0, r1) = (t * step, ((t + 1) * step).min(m));
            if r0 >= r1 {
                return;
            }
            // SAFETY: part t writes rows r0..r1 of dst only and reads rows r0..r1 of A.
            unsafe {
                gemm_raw(
                    (r1 - r0, n, k),
                    (pd as *mut f32).add(r0 * n),
                    n as isize,
                    acc,
                    (f(pa).offset(r0 as isize * ars), ars, acs),
                    (f(pb), brs, bcs),
                )
            };
        });
    } else {
        let step = n.div_ceil(threads).div_ceil(16) * 16;
        (0..threads).into_par_iter().for_each(|t| {
            let (c0, c1) = (t * step, ((t + 1) * step).min(n));
            if c0 >= c1 {
                return;
            }
            // SAFETY: part t writes columns c0..c1 of dst only and reads columns c0..c1 of B.
            unsafe {
                gemm_raw(
                    (m, c1 - c0, k),
                    (pd as *mut f32).add(c0),
                    n as isize,
                    acc,
                    (f(pa), ars, acs),
                    (f(pb).offset(c0 as isize * bcs), brs, bcs),
                )
            };
        });
    }
}

/// Group normalisation with a per-channel scale and shift, forward and backward in one pass
/// each (candle's composition of a dozen tensor ops cost more than the convolutions around
/// it). Statistics in f64; each (image, group) is independent, so the result does not depend
/// on the thread count.
#[derive(Debug, Clone, Copy)]
struct GroupNorm {
    groups: usize,
    eps: f64,
}

/// Per (image, group): mean and 1/σ over `len` values.
fn group_stats(x: &[f32], len: usize, eps: f64) -> Vec<(f64, f64)> {
    x.par_chunks(len)
        .map(|g| {
            let mean = g.iter().map(|&v| v as f64).sum::<f64>() / len as f64;
            let var = g.iter().map(|&v| (v as f64 - mean).powi(2)).sum::<f64>() / len as f64;
            (mean, 1.0 / (var + eps).sqrt())
        })
        .collect()
}

impl candle_core::CustomOp3 for GroupNorm {
    fn name(&self) -> &'static str {
        "ipose-group-norm"
    }

    fn cpu_fwd(
        &self,
        s1: &CpuStorage,
        l1: &Layout,
        s2: &CpuStorage,
        l2: &Layout,
        s3: &CpuStorage,
        l3: &Layout,
    ) -> Result<(CpuStorage, Shape)> {
        let x = f32_slice(s1, l1, "group norm input")?;
        let gamma = f32_slice(s2, l2, "group norm gamma")?;
        let beta = f32_slice(s3, l3, "group norm beta")?;
        let (_, c, h, w) = dims4(l1, "group norm input")?;
        let g = self.groups;
        if g == 0 || c % g != 0 || gamma.len() != c || beta.len() != c {
            candle_core::bail!(
                "group norm: {c} channels, {g} groups, {} scales",
                gamma.len()
            );
        }
        let hw = h * w;
        let len = c / g * hw;
        let stats = group_stats(x, len, self.eps);
        let mut y = vec![0f32; x.len()];
        y.par_chunks_mut(len)
            .zip(x.par_chunks(len))
            .enumerate()
            .for_each(|(gi, (yg, xg))| {
                let (mean, inv) = stats[gi];
                let c0 = (gi % g) * (c / g);
                for (k, (yp, xp)) in yg.chunks_mut(hw).zip(xg.chunks(hw)).enumerate() {
                    let (a, b) = (gamma[c0 + k] as f64 * inv, beta[c0 + k] as f64);
                    for (yv, &xv) in yp.iter_mut().zip(xp) {
                        *yv = ((xv as f64 - mean) * a + b) as f32;
                    }
                }
            });
        Ok((CpuStorage::F32(y), l1.shape().clone()))
    }

    fn bwd(
        &self,
        x: &Tensor,
        gamma: &Tensor,
        _beta: &Tensor,
        _res: &Tensor,
        gy: &Tensor,
    ) -> Result<(Option<Tensor>, Option<Tensor>, Option<Tensor>)> {
        let (n, c, h, w) = x.dims4()?;
        let g = self.groups;
        let hw = h * w;
        let len = c / g * hw;
        let gy = gy.contiguous()?;
        let (gx, gg, gb) = with_f32(x, "group norm input", |xs| {
            with_f32(gamma, "group norm gamma", |gam| {
                with_f32(&gy, "group norm gradient", |dy| {
                    let stats = group_stats(xs, len, self.eps);
                    // Per (image, group): dx, and per-channel partial sums for dγ, dβ.
                    let parts: Vec<(Vec<f32>, Vec<f64>, Vec<f64>)> = (0..n * g)
                        .into_par_iter()
                        .map(|gi| {
                            let (mean, inv) = stats[gi];
                            let c0 = (gi % g) * (c / g);
                            let xg = &xs[gi * len..(gi + 1) * len];
                            let dg = &dy[gi * len..(gi + 1) * len];
                            let (mut s1, mut s2) = (0f64, 0f64);
                            let mut dgam = vec![0f64; c / g];
                            let mut dbet = vec![0f64; c / g];
                            for k in 0..c / g {
                                let gm = gam[c0 + k] as f64;
                                for i in k * hw..(k + 1) * hw {
                                    let xh = (xg[i] as f64 - mean) * inv;
                                    let d = dg[i] as f64;
                                    dgam[k] += d * xh;
                                    dbet[k] += d;
                                    s1 += d * gm;
                                    s2 += d * gm * xh;
                                }
                            }
                            let (m1, m2) = (s1 / len as f64, s2 / len as f64);
                            let mut dx = vec![0f32; len];
                            for k in 0..c / g {
                                let gm = gam[c0 + k] as f64;
                                for i in k * hw..(k + 1) * hw {
                                    let xh = (xg[i] as f64 - mean) * inv;
                                    dx[i] = ((dg[i] as f64 * gm - m1 - xh * m2) * inv) as f32;
                                }
                            }
                            (dx, dgam, dbet)
                        })
                        .collect();
                    let mut gx = Vec::with_capacity(xs.len());
                    let (mut gg, mut gb) = (vec![0f64; c], vec![0f64; c]);
                    for (gi, (dx, dgam, dbet)) in parts.into_iter().enumerate() {
                        gx.extend(dx);
                        let c0 = (gi % g) * (c / g);
                        for k in 0..c / g {
                            gg[c0 + k] += dgam[k];
                            gb[c0 + k] += dbet[k];
                        }
                    }
                    Ok((gx, gg, gb))
                })
            })
        })?;
        let to = |v: Vec<f64>| -> Result<Tensor> {
            Tensor::from_vec(
                v.into_iter().map(|x| x as f32).collect::<Vec<_>>(),
                c,
                x.device(),
            )
        };
        Ok((
            Some(Tensor::from_vec(gx, (n, c, h, w), x.device())?),
            Some(to(gg)?),
            Some(to(gb)?),
        ))
    }
}

/// Group normalisation of `[N, C, H, W]` over `groups` groups of channels, then
/// `gamma[c] · x̂ + beta[c]`.
pub fn group_norm(
    x: &Tensor,
    gamma: &Tensor,
    beta: &Tensor,
    groups: usize,
    eps: f64,
) -> Result<Tensor> {
    x.contiguous()?.apply_op3(
        &gamma.contiguous()?,
        &beta.contiguous()?,
        GroupNorm { groups, eps },
    )
}
