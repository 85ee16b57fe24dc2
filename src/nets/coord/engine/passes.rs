//! The engine's passes: forward and backward of the encoder-decoder over pixel-major
//! buffers, the column joins of the skip connections, im2col/col2im into preallocated
//! buffers, and the masked Huber loss's gradient.

use rayon::prelude::*;

use super::*;

/// Candle-layout values of one slot → engine buffer.
pub(super) fn scatter(vals: &[f32], s: &Slot, buf: &mut [f32]) {
    let dst = &mut buf[s.off..s.off + s.len];
    for (i, &v) in vals.iter().enumerate() {
        dst[s.perm.map(i)] = v;
    }
}

/// Engine buffer → candle-layout values of one slot.
pub(super) fn gather(buf: &[f32], s: &Slot) -> Vec<f32> {
    let src = &buf[s.off..s.off + s.len];
    (0..s.len).map(|i| src[s.perm.map(i)]).collect()
}

pub(super) fn nchw_to_nhwc(x: &[f32], n: usize, c: usize, hw: usize, out: &mut [f32]) {
    out.par_chunks_mut(hw * c)
        .zip(x.par_chunks(hw * c))
        .for_each(|(o, i)| {
            for ch in 0..c {
                for p in 0..hw {
                    o[p * c + ch] = i[ch * hw + p];
                }
            }
        });
    debug_assert_eq!(out.len(), n * hw * c);
}

pub(super) fn forward(plan: &Plan, w: &[f32], b: &mut Buffers) {
    let n = b.n;
    // Encoder.
    for (i, l) in plan.enc.iter().enumerate() {
        let (head, tail) = b.enc.split_at_mut(i);
        let input: &[f32] = if i == 0 { &b.x } else { &head[i - 1] };
        let cols = &mut b.enc_cols[i];
        timed("im2col", || im2col(input, n, &l.g, cols));
        let (np, kk) = (n * l.g.pixels(), l.g.patch());
        let out = &mut tail[0];
        gemm_into(
            out,
            Mat::n(cols, np, kk),
            Mat::t(&w[l.p.w..l.p.w + l.o * kk], l.o, kk),
            false,
            &mut b.scratch,
        );
        bias_relu(out, &w[l.p.b..l.p.b + l.o]);
    }
    // Fully connected layers (the NHWC flattening matches the engine layout of fc1/fc3).
    for (i, &(a, o, p)) in plan.fc.iter().enumerate() {
        let (head, tail) = b.fc.split_at_mut(i);
        let input: &[f32] = if i == 0 {
            &b.enc[DEPTH - 1]
        } else {
            &head[i - 1]
        };
        let out = &mut tail[0];
        gemm_into(
            out,
            Mat::n(input, n, a),
            Mat::t(&w[p.w..p.w + o * a], o, a),
            false,
            &mut b.scratch,
        );
        bias_relu(out, &w[p.b..p.b + o]);
    }
    // Decoder: columns = [below | skip] · W, then the transposed scatter as a gather.
    for (i, l) in plan.dec.iter().enumerate() {
        let (dhead, dtail) = b.dec.split_at_mut(i);
        let below: &[f32] = if i == 0 { &b.fc[2] } else { &dhead[i - 1] };
        let skip: &[f32] = &b.enc[l.skip];
        let (np, kk, ct) = (n * l.g.pixels(), l.g.patch(), l.cd + l.cs);
        let cat = &mut b.cat[i];
        join_columns(below, l.cd, skip, l.cs, cat);
        let cols = &mut b.cols[..np * kk];
        gemm_into(
            cols,
            Mat::n(cat, np, ct),
            Mat::n(&w[l.p.w..l.p.w + ct * kk], ct, kk),
            false,
            &mut b.scratch,
        );
        let out = &mut dtail[0];
        let bias = &w[l.p.b..l.p.b + l.g.c];
        timed("col2im", || {
            col2im(cols, n, &l.g, out, Col2Im::BiasRelu(bias))
        });
    }
    // 1×1 output convolution.
    let (ci, oc) = (plan.out_in(), plan.oc);
    let wo = &w[plan.out.w..plan.out.w + oc * ci];
    let bo = &w[plan.out.b..plan.out.b + oc];
    let last = &b.dec[DEPTH - 1];
    b.y.par_chunks_mut(CHUNK * oc)
        .zip(last.par_chunks(CHUNK * ci))
        .for_each(|(y, a)| {
            for (yp, ap) in y.chunks_exact_mut(oc).zip(a.chunks_exact(ci)) {
                for j in 0..oc {
                    let wj = &wo[j * ci..(j + 1) * ci];
                    yp[j] = bo[j] + ap.iter().zip(wj).map(|(a, w)| a * w).sum::<f32>();
                }
            }
        });
}

pub(super) fn backward(plan: &Plan, w: &[f32], g: &mut [f32], b: &mut Buffers) {
    let n = b.n;
    // 1×1 output convolution.
    {
        let (ci, oc) = (plan.out_in(), plan.oc);
        let wo = &w[plan.out.w..plan.out.w + oc * ci];
        let last = &b.dec[DEPTH - 1];
        let dlast = &mut b.ddec[DEPTH - 1];
        let partial: Vec<Vec<f64>> = dlast
            .par_chunks_mut(REDUCE_ROWS * ci)
            .zip(last.par_chunks(REDUCE_ROWS * ci))
            .zip(b.dy.par_chunks(REDUCE_ROWS * oc))
            .map(|((da, a), dy)| {
                let mut acc = vec![0f64; oc * ci + oc];
                for ((dap, ap), dyp) in da
                    .chunks_exact_mut(ci)
                    .zip(a.chunks_exact(ci))
                    .zip(dy.chunks_exact(oc))
                {
                    dap.fill(0.0);
                    for j in 0..oc {
                        let d = dyp[j];
                        if d == 0.0 {
                            continue;
                        }
                        let wj = &wo[j * ci..(j + 1) * ci];
                        for i in 0..ci {
                            dap[i] += d * wj[i];
                            acc[j * ci + i] += (d * ap[i]) as f64;
                        }
                        acc[oc * ci + j] += d as f64;
                    }
                }
                acc
            })
            .collect();
        let mut tot = vec![0f64; oc * ci + oc];
        for p in &partial {
            for (t, v) in tot.iter_mut().zip(p) {
                *t += v;
            }
        }
        for (i, v) in tot[..oc * ci].iter().enumerate() {
            g[plan.out.w + i] = *v as f32;
        }
        for j in 0..oc {
            g[plan.out.b + j] = tot[oc * ci + j] as f32;
        }
    }
    // Decoder, last layer first.
    for (i, l) in plan.dec.iter().enumerate().rev() {
        let (np, kk) = (n * l.g.pixels(), l.g.patch());
        relu_grad_bias(&mut b.ddec[i], &b.dec[i], &mut g[l.p.b..l.p.b + l.g.c]);
        let dcols = &mut b.cols[..np * kk];
        timed("im2col", || im2col(&b.ddec[i], n, &l.g, dcols));
        let ct = l.cd + l.cs;
        gemm_into(
            &mut g[l.p.w..l.p.w + ct * kk],
            Mat::t(&b.cat[i], np, ct),
            Mat::n(dcols, np, kk),
            false,
            &mut b.scratch,
        );
        let dcat = &mut b.dcat[..np * ct];
        gemm_into(
            dcat,
            Mat::n(dcols, np, kk),
            Mat::t(&w[l.p.w..l.p.w + ct * kk], ct, kk),
            false,
            &mut b.scratch,
        );
        let dbelow: &mut [f32] = if i == 0 {
            &mut b.dfc[2]
        } else {
            &mut b.ddec[i - 1]
        };
        // The skip part is the first gradient contribution to that encoder output (the rest
        // comes below).
        split_columns(dcat, l.cd, dbelow, l.cs, &mut b.denc[l.skip]);
    }
    // Fully connected layers.
    for (i, &(a, o, p)) in plan.fc.iter().enumerate().rev() {
        relu_grad_bias(&mut b.dfc[i], &b.fc[i], &mut g[p.b..p.b + o]);
        let input: &[f32] = if i == 0 {
            &b.enc[DEPTH - 1]
        } else {
            &b.fc[i - 1]
        };
        gemm_into(
            &mut g[p.w..p.w + o * a],
            Mat::t(&b.dfc[i], n, o),
            Mat::n(input, n, a),
            false,
            &mut b.scratch,
        );
        let (dhead, dtail) = b.dfc.split_at_mut(i);
        let (dinput, acc): (&mut [f32], bool) = if i == 0 {
            (&mut b.denc[DEPTH - 1], true)
        } else {
            (&mut dhead[i - 1], false)
        };
        gemm_into(
            dinput,
            Mat::n(&dtail[0], n, o),
            Mat::n(&w[p.w..p.w + o * a], o, a),
            acc,
            &mut b.scratch,
        );
    }
    // Encoder, last layer first.
    for (i, l) in plan.enc.iter().enumerate().rev() {
        let (np, kk) = (n * l.g.pixels(), l.g.patch());
        let (dhead, dtail) = b.denc.split_at_mut(i);
        let dz = &mut dtail[0];
        relu_grad_bias(dz, &b.enc[i], &mut g[l.p.b..l.p.b + l.o]);
        gemm_into(
            &mut g[l.p.w..l.p.w + l.o * kk],
            Mat::t(dz, np, l.o),
            Mat::n(&b.enc_cols[i], np, kk),
            false,
            &mut b.scratch,
        );
        if i > 0 {
            let dcols = &mut b.cols[..np * kk];
            gemm_into(
                dcols,
                Mat::n(dz, np, l.o),
                Mat::n(&w[l.p.w..l.p.w + l.o * kk], l.o, kk),
                false,
                &mut b.scratch,
            );
            let dinput = &mut dhead[i - 1];
            timed("col2im", || col2im(dcols, n, &l.g, dinput, Col2Im::Add));
        }
    }
}

/// `out[row] = [a[row] (ca values) | b[row] (cb values)]`.
fn join_columns(a: &[f32], ca: usize, b: &[f32], cb: usize, out: &mut [f32]) {
    let rows = CHUNK / (ca + cb) + 1;
    out.par_chunks_mut(rows * (ca + cb))
        .zip(a.par_chunks(rows * ca))
        .zip(b.par_chunks(rows * cb))
        .for_each(|((o, a), b)| {
            for ((or, ar), br) in o
                .chunks_exact_mut(ca + cb)
                .zip(a.chunks_exact(ca))
                .zip(b.chunks_exact(cb))
            {
                or[..ca].copy_from_slice(ar);
                or[ca..].copy_from_slice(br);
            }
        });
}

/// Inverse of [`join_columns`].
fn split_columns(x: &[f32], ca: usize, a: &mut [f32], cb: usize, b: &mut [f32]) {
    let rows = CHUNK / (ca + cb) + 1;
    x.par_chunks(rows * (ca + cb))
        .zip(a.par_chunks_mut(rows * ca))
        .zip(b.par_chunks_mut(rows * cb))
        .for_each(|((xr, a), b)| {
            for ((x, ar), br) in xr
                .chunks_exact(ca + cb)
                .zip(a.chunks_exact_mut(ca))
                .zip(b.chunks_exact_mut(cb))
            {
                ar.copy_from_slice(&x[..ca]);
                br.copy_from_slice(&x[ca..]);
            }
        });
}

/// `x[row, c] = max(x + b[c], 0)`.
fn bias_relu(x: &mut [f32], b: &[f32]) {
    let c = b.len();
    x.par_chunks_mut(CHUNK / c * c + c).for_each(|blk| {
        for row in blk.chunks_exact_mut(c) {
            for (v, bv) in row.iter_mut().zip(b) {
                *v = (*v + bv).max(0.0);
            }
        }
    });
}

/// `dz = dy · [y > 0]` in place and the bias gradient `gb[c] = Σ_rows dz[row, c]`
/// (deterministic: fixed row blocks summed in order).
fn relu_grad_bias(dy: &mut [f32], y: &[f32], gb: &mut [f32]) {
    let c = gb.len();
    let partial: Vec<Vec<f32>> = dy
        .par_chunks_mut(REDUCE_ROWS * c)
        .zip(y.par_chunks(REDUCE_ROWS * c))
        .map(|(d, yv)| {
            let mut acc = vec![0f32; c];
            for (dr, yr) in d.chunks_exact_mut(c).zip(yv.chunks_exact(c)) {
                for ((dv, yv), a) in dr.iter_mut().zip(yr).zip(acc.iter_mut()) {
                    if *yv <= 0.0 {
                        *dv = 0.0;
                    }
                    *a += *dv;
                }
            }
            acc
        })
        .collect();
    gb.fill(0.0);
    for p in &partial {
        for (t, v) in gb.iter_mut().zip(p) {
            *t += v;
        }
    }
}

/// Pixel-major patch matrix: `cols[(img, gy, gx), (ky, kx, ch)] = x[img, gy·s+ky−p,
/// gx·s+kx−p, ch]` (0 outside the image).
fn im2col(x: &[f32], n: usize, g: &Geom, cols: &mut [f32]) {
    let (c, kk) = (g.c, g.patch());
    let per = g.pixels() * kk;
    cols[..n * per]
        .par_chunks_mut(per)
        .zip(x.par_chunks(g.image()))
        .for_each(|(cimg, ximg)| {
            for gy in 0..g.gh {
                for gx in 0..g.gw {
                    let row = &mut cimg[(gy * g.gw + gx) * kk..(gy * g.gw + gx + 1) * kk];
                    for ky in 0..g.k {
                        let iy = (gy * g.s + ky) as isize - g.p as isize;
                        for kx in 0..g.k {
                            let ix = (gx * g.s + kx) as isize - g.p as isize;
                            let dst = &mut row[(ky * g.k + kx) * c..(ky * g.k + kx + 1) * c];
                            if iy < 0 || ix < 0 || iy >= g.h as isize || ix >= g.w as isize {
                                dst.fill(0.0);
                            } else {
                                let o = (iy as usize * g.w + ix as usize) * c;
                                dst.copy_from_slice(&ximg[o..o + c]);
                            }
                        }
                    }
                }
            }
        });
}

/// What [`col2im`] does with the sum of the patches covering a pixel.
#[derive(Clone, Copy)]
enum Col2Im<'a> {
    /// `x += Σ`.
    Add,
    /// `x = relu(b + Σ)`.
    BiasRelu(&'a [f32]),
}

/// Adjoint of [`im2col`], computed as a gather per pixel (so images and pixels are
/// independent and the result does not depend on the thread count).
fn col2im(cols: &[f32], n: usize, g: &Geom, x: &mut [f32], mode: Col2Im) {
    let (c, kk) = (g.c, g.patch());
    let per = g.pixels() * kk;
    // Patch positions (grid index, kernel tap) covering image coordinate `i` along one axis.
    let taps = |i: usize, grid: usize| -> Vec<(usize, usize)> {
        (0..g.k)
            .filter_map(|k| {
                let t = (i + g.p) as isize - k as isize;
                (t >= 0 && (t as usize).is_multiple_of(g.s) && (t as usize / g.s) < grid)
                    .then(|| (t as usize / g.s, k))
            })
            .collect()
    };
    let ty: Vec<Vec<(usize, usize)>> = (0..g.h).map(|y| taps(y, g.gh)).collect();
    let tx: Vec<Vec<(usize, usize)>> = (0..g.w).map(|x| taps(x, g.gw)).collect();
    x[..n * g.image()]
        .par_chunks_mut(g.image())
        .zip(cols.par_chunks(per))
        .for_each(|(ximg, cimg)| {
            for y in 0..g.h {
                for xx in 0..g.w {
                    let px = &mut ximg[(y * g.w + xx) * c..(y * g.w + xx + 1) * c];
                    if let Col2Im::BiasRelu(b) = mode {
                        px.copy_from_slice(b);
                    }
                    for &(gy, ky) in &ty[y] {
                        for &(gx, kx) in &tx[xx] {
                            let o = (gy * g.gw + gx) * kk + (ky * g.k + kx) * c;
                            for (d, s) in px.iter_mut().zip(&cimg[o..o + c]) {
                                *d += s;
                            }
                        }
                    }
                    if let Col2Im::BiasRelu(_) = mode {
                        px.iter_mut().for_each(|v| *v = v.max(0.0));
                    }
                }
            }
        });
}

/// Masked Huber loss with the minimum over symmetric targets (as
/// [`crate::nets::coord::net::masked_huber`]) and its gradient with respect to the pixel-major
/// prediction `y [n·S², oc]`; with a visible-mask channel plus its weight times its binary
/// cross-entropy (as [`crate::nets::coord::net::masked_bce`]), with a symmetry channel plus its
/// weight times its binary cross-entropy against the variant the minimum chose (as
/// [`crate::nets::coord::net::symmetry_bce`]).
pub(super) fn huber_grad(
    y: &[f32],
    batch: &Batch,
    s2: usize,
    delta: f64,
    heads: &Heads,
    dy: &mut [f32],
) -> f64 {
    let (n, k, oc) = (batch.n, batch.k, heads.oc);
    let d = delta as f32;
    let hub = |a: f32| {
        let q = a.min(d);
        q * (a - 0.5 * q)
    };
    let per: Vec<f64> = dy
        .par_chunks_mut(s2 * oc)
        .zip(y.par_chunks(s2 * oc))
        .enumerate()
        .map(|(i, (dyi, yi))| {
            let mask = &batch.mask[i * s2..(i + 1) * s2];
            let tg = &batch.targets[i * k * OUT_CHANNELS * s2..(i + 1) * k * OUT_CHANNELS * s2];
            let mut best = (f64::INFINITY, 0usize);
            for kk in 0..k {
                let t = &tg[kk * OUT_CHANNELS * s2..(kk + 1) * OUT_CHANNELS * s2];
                let mut sum = 0f64;
                for p in 0..s2 {
                    if mask[p] != 0.0 {
                        let h: f32 = (0..OUT_CHANNELS)
                            .map(|c| hub((yi[p * oc + c] - t[c * s2 + p]).abs()))
                            .sum();
                        sum += (h * mask[p]) as f64;
                    }
                }
                if sum < best.0 {
                    best = (sum, kk);
                }
            }
            let cnt = (mask.iter().map(|&m| m as f64).sum::<f64>() * OUT_CHANNELS as f64).max(1.0);
            let t = &tg[best.1 * OUT_CHANNELS * s2..(best.1 + 1) * OUT_CHANNELS * s2];
            let scale = (1.0 / (cnt * n as f64)) as f32;
            for p in 0..s2 {
                for c in 0..OUT_CHANNELS {
                    let e = yi[p * oc + c] - t[c * s2 + p];
                    dyi[p * oc + c] = mask[p] * e.clamp(-d, d) * scale;
                }
            }
            let mut loss = best.0 / cnt;
            if let Some((ch, weight)) = heads.visible {
                // Binary cross-entropy of the visible-mask logit on the counted pixels
                // (`fg ≥ 0`), as `net::masked_bce`.
                let fg = &batch.fg[i * s2..(i + 1) * s2];
                let cnt = fg.iter().filter(|&&f| f >= 0.0).count().max(1) as f64;
                let scale = (weight / (cnt * n as f64)) as f32;
                let mut bce = 0f64;
                for (p, &f) in fg.iter().enumerate() {
                    let o = p * oc + ch;
                    if f < 0.0 {
                        dyi[o] = 0.0;
                        continue;
                    }
                    let (l, g) = bce_and_grad(yi[o], f.min(1.0));
                    bce += l as f64;
                    dyi[o] = g * scale;
                }
                loss += weight * bce / cnt;
            }
            if let Some((ch, weight)) = heads.symmetry {
                // Binary cross-entropy of the symmetry logit on the mask's pixels against the
                // variant the minimum chose, as `net::symmetry_bce`.
                let t = (best.1 == 1) as u8 as f32;
                let cnt = mask.iter().map(|&m| m as f64).sum::<f64>().max(1.0);
                let scale = (weight / (cnt * n as f64)) as f32;
                let mut bce = 0f64;
                for (p, &m) in mask.iter().enumerate() {
                    let o = p * oc + ch;
                    let (l, g) = bce_and_grad(yi[o], t);
                    bce += (m * l) as f64;
                    dyi[o] = m * g * scale;
                }
                loss += weight * bce / cnt;
            }
            loss
        })
        .collect();
    per.iter().sum::<f64>() / n as f64
}

/// Binary cross-entropy of logit `z` against target `t` (written stably as
/// `max(z, 0) − t·z + log(1 + e^−|z|)`) and its derivative `σ(z) − t`.
fn bce_and_grad(z: f32, t: f32) -> (f32, f32) {
    (
        z.max(0.0) - t * z + (-z.abs()).exp().ln_1p(),
        1.0 / (1.0 + (-z).exp()) - t,
    )
}

/// The output layout and loss weights of the heads beside the coordinates.
pub(super) struct Heads {
    /// Output channels per pixel.
    pub oc: usize,
    /// (channel, weight) of the visible-mask logit.
    pub visible: Option<(usize, f64)>,
    /// (channel, weight) of the symmetry logit.
    pub symmetry: Option<(usize, f64)>,
}
