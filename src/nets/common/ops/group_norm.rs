//! Group normalisation as one custom op (forward and backward in one pass each).

use candle_core::{CpuStorage, Layout, Result, Shape, Tensor};
use rayon::prelude::*;

use super::{dims4, f32_slice, with_f32};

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
pub(super) fn group_stats(x: &[f32], len: usize, eps: f64) -> Vec<(f64, f64)> {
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
