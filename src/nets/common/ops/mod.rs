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

mod gemm;
mod group_norm;
mod im2col;

use gemm::matmul_inner;
pub(crate) use gemm::{gemm_into, Mat};
pub use group_norm::group_norm;
pub(crate) use im2col::Geom;
use im2col::{col2im_batch_inner, im2col_batch_inner, transpose_batch_inner};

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

pub(super) fn dims4(l: &Layout, what: &str) -> Result<(usize, usize, usize, usize)> {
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
