//! Training engine of the coordinate network: an explicit forward and backward pass in
//! pixel-major (NHWC) layout over preallocated buffers, every convolution, transposed
//! convolution and fully connected layer as gemm calls split over the cores, and Adam in place
//! over one flat parameter buffer.
//!
//! Why not candle's autograd for this loop: with our custom conv ops inside the candle graph a
//! step of the default network (64×64, batch 16) still spent ~45% of its time outside the
//! matrix products (NCHW ↔ pixel-major transposes around every gemm, a fresh tensor per op,
//! the concatenation of the skip connections, gradient accumulation, Adam's copies through
//! `Var::set`). Here activations stay pixel-major, so a convolution is `patches · Wᵀ` written
//! straight into the next layer's input, a skip connection is a side-by-side copy of two
//! row-major matrices feeding one gemm, and nothing is allocated after the first step.
//!
//! The engine keeps the master weights in its own layout; [`CoordEngine::import`] and
//! [`CoordEngine::export`] convert from and to the candle `VarMap` used by the rest of ipose
//! (inference, checkpoints), so checkpoints stay `VarMap::save` files and the network is the
//! one of [`crate::nets::coord::net`]. The gradients are tested against candle's autograd on the
//! reference network (tests/nets_ops.rs).

use std::collections::BTreeMap;
use std::path::Path;

use candle_core::{Device, Tensor};
use candle_nn::VarMap;
use rayon::prelude::*;

use crate::nets::common::adam::AdamParams;
use crate::nets::common::ops::{gemm_into, timed, Geom, Mat};
use crate::nets::coord::net::{
    CoordNetConfig, LayerKind, LayerSpec, DEPTH, OUT_CHANNELS as OUT_CH,
};

/// Rows per block of the deterministic parallel reductions.
const REDUCE_ROWS: usize = 1024;
/// Elements per work item of the element-wise passes.
const CHUNK: usize = 1 << 14;

/// How a parameter's candle layout maps to the engine's.
#[derive(Debug, Clone, Copy)]
enum Perm {
    Same,
    /// Convolution `[o][c][ky][kx]` → `[o][ky][kx][c]`.
    Conv {
        c: usize,
        k: usize,
    },
    /// Transposed convolution `[c][o][ky][kx]` → `[c][ky][kx][o]`.
    ConvT {
        o: usize,
        k: usize,
    },
    /// Columns `(ch, pixel)` → `(pixel, ch)` of a `[rows, ch·hw]` matrix.
    Cols {
        ch: usize,
        hw: usize,
    },
    /// Rows `(ch, pixel)` → `(pixel, ch)` of a `[ch·hw, cols]` matrix.
    Rows {
        ch: usize,
        hw: usize,
        cols: usize,
    },
}

impl Perm {
    /// Engine index of candle's flat index `i`.
    fn map(self, i: usize) -> usize {
        match self {
            Perm::Same => i,
            Perm::Conv { c, k } => {
                let (kx, r) = (i % k, i / k);
                let (ky, r) = (r % k, r / k);
                let (ci, o) = (r % c, r / c);
                ((o * k + ky) * k + kx) * c + ci
            }
            Perm::ConvT { o, k } => {
                let (kx, r) = (i % k, i / k);
                let (ky, r) = (r % k, r / k);
                let (oi, ci) = (r % o, r / o);
                ((ci * k + ky) * k + kx) * o + oi
            }
            Perm::Cols { ch, hw } => {
                let (col, row) = (i % (ch * hw), i / (ch * hw));
                let (p, ci) = (col % hw, col / hw);
                row * ch * hw + p * ch + ci
            }
            Perm::Rows { ch, hw, cols } => {
                let (col, row) = (i % cols, i / cols);
                let (p, ci) = (row % hw, row / hw);
                (p * ch + ci) * cols + col
            }
        }
    }
}

/// One parameter tensor inside the flat buffers.
#[derive(Debug, Clone)]
struct Slot {
    name: String,
    shape: Vec<usize>,
    off: usize,
    len: usize,
    perm: Perm,
}

/// Weight and bias offsets of one layer.
#[derive(Debug, Clone, Copy)]
struct Wb {
    w: usize,
    b: usize,
}

/// An encoder convolution: geometry of its input image and patch grid, output channels.
#[derive(Debug, Clone, Copy)]
struct EncLayer {
    g: Geom,
    o: usize,
    p: Wb,
}

/// A decoder transposed convolution: `g` is the geometry of the equivalent convolution of its
/// *output* image (`c` = output channels) whose patch grid is its input; `cd` channels come
/// from the layer below, `cs` from the skip connection.
#[derive(Debug, Clone, Copy)]
struct DecLayer {
    g: Geom,
    cd: usize,
    cs: usize,
    /// The encoder layer of the skip connection.
    skip: usize,
    p: Wb,
}

/// Layer shapes and parameter offsets of one network.
#[derive(Debug, Clone)]
struct Plan {
    in_ch: usize,
    size: usize,
    enc: Vec<EncLayer>,
    /// (inputs, outputs, offsets) of the fully connected layers.
    fc: Vec<(usize, usize, Wb)>,
    dec: Vec<DecLayer>,
    out: Wb,
}

impl Plan {
    fn new(cfg: &CoordNetConfig, in_ch: usize, slots: &[Slot]) -> Self {
        let at = |name: &str| slots.iter().find(|s| s.name == name).expect("slot").off;
        let wb = |p: &str| Wb {
            w: at(&format!("{p}.weight")),
            b: at(&format!("{p}.bias")),
        };
        let layers = cfg.layers(in_ch);
        let geom = |l: &LayerSpec, c: usize, h: usize, gh: usize| Geom {
            c,
            h,
            w: h,
            k: l.kernel,
            s: l.stride,
            p: l.pad,
            gh,
            gw: gh,
        };
        let mut enc = Vec::new();
        let mut fc = Vec::new();
        let mut dec = Vec::new();
        for l in layers.iter().filter(|l| l.name != "out") {
            assert!(
                l.relu,
                "engine: layer {} without ReLU is not supported",
                l.name
            );
            match l.kind {
                LayerKind::Conv => enc.push(EncLayer {
                    g: geom(l, l.in_ch, l.in_size, l.out_size),
                    o: l.out_ch,
                    p: wb(&l.name),
                }),
                LayerKind::Linear => fc.push((l.in_ch, l.out_ch, wb(&l.name))),
                LayerKind::ConvTranspose => {
                    // The skip connection comes after the layer below (see `join_columns`).
                    let skip = l.skip.expect("every decoder layer has a skip connection");
                    let cs = enc[skip].o;
                    dec.push(DecLayer {
                        g: geom(l, l.out_ch, l.out_size, l.in_size),
                        cd: l.in_ch - cs,
                        cs,
                        skip,
                        p: wb(&l.name),
                    })
                }
            }
        }
        let s = cfg.input_size;
        Self {
            in_ch,
            size: s,
            enc,
            fc,
            dec,
            out: wb("out"),
        }
    }

    fn out_in(&self) -> usize {
        self.dec[DEPTH - 1].g.c
    }
}

/// Activations and their gradients for one batch size.
struct Buffers {
    n: usize,
    /// Input `[n·S², C]`.
    x: Vec<f32>,
    /// Encoder patch matrices `[n·P, k²·C]` (kept for the weight gradients).
    enc_cols: Vec<Vec<f32>>,
    /// Encoder outputs after ReLU `[n·P, O]` and their gradients.
    enc: Vec<Vec<f32>>,
    denc: Vec<Vec<f32>>,
    /// Fully connected outputs `[n, width]` and gradients.
    fc: Vec<Vec<f32>>,
    dfc: Vec<Vec<f32>>,
    /// Decoder outputs `[n·P_out, O]` and gradients.
    dec: Vec<Vec<f32>>,
    ddec: Vec<Vec<f32>>,
    /// Decoder inputs `[n·P_in, cd + cs]`: the layer below and the skip connection side by
    /// side (one gemm with the full weight instead of two accumulating ones, which measured
    /// faster on the thin layers), and the scratch for their gradient.
    cat: Vec<Vec<f32>>,
    dcat: Vec<f32>,
    /// Column scratch: decoder columns, or patch gradients of an encoder layer.
    cols: Vec<f32>,
    /// Prediction `[n·S², 3]` and its gradient.
    y: Vec<f32>,
    dy: Vec<f32>,
    /// Partial products of k-split gemms.
    scratch: Vec<f32>,
}

impl Buffers {
    fn new(plan: &Plan, n: usize) -> Self {
        let z = |len: usize| vec![0f32; len];
        let enc_cols = plan
            .enc
            .iter()
            .map(|l| z(n * l.g.pixels() * l.g.patch()))
            .collect();
        let enc: Vec<Vec<f32>> = plan.enc.iter().map(|l| z(n * l.g.pixels() * l.o)).collect();
        let fc: Vec<Vec<f32>> = plan.fc.iter().map(|&(_, o, _)| z(n * o)).collect();
        let dec: Vec<Vec<f32>> = plan
            .dec
            .iter()
            .map(|l| z(n * l.g.h * l.g.w * l.g.c))
            .collect();
        let cols = plan
            .dec
            .iter()
            .map(|l| l.g.pixels() * l.g.patch())
            .chain(plan.enc.iter().map(|l| l.g.pixels() * l.g.patch()))
            .max()
            .unwrap_or(0)
            * n;
        let cat: Vec<Vec<f32>> = plan
            .dec
            .iter()
            .map(|l| z(n * l.g.pixels() * (l.cd + l.cs)))
            .collect();
        let dcat = z(cat.iter().map(Vec::len).max().unwrap_or(0));
        let px = n * plan.size * plan.size;
        Self {
            n,
            x: z(px * plan.in_ch),
            enc_cols,
            denc: enc.clone(),
            enc,
            dfc: fc.clone(),
            fc,
            ddec: dec.clone(),
            dec,
            cat,
            dcat,
            cols: z(cols),
            y: z(px * OUT_CH),
            dy: z(px * OUT_CH),
            scratch: Vec::new(),
        }
    }
}

/// One batch for [`CoordEngine::step`], as flat slices in the layouts of
/// [`crate::nets::coord::train::batch_tensors`].
pub struct Batch<'a> {
    /// `[n, C, S, S]`.
    pub input: &'a [f32],
    /// `[n, K, 3, S, S]`: K symmetric targets per sample.
    pub targets: &'a [f32],
    /// `[n, S, S]`, 1 inside the object.
    pub mask: &'a [f32],
    pub n: usize,
    pub k: usize,
}

/// The training state of one coordinate network: weights, gradients and Adam moments in flat
/// buffers (engine layout), and the activations of the last batch size.
pub struct CoordEngine {
    pub cfg: CoordNetConfig,
    pub in_ch: usize,
    pub adam: AdamParams,
    /// Adam steps taken.
    pub t: u64,
    slots: Vec<Slot>,
    plan: Plan,
    w: Vec<f32>,
    g: Vec<f32>,
    m: Vec<f32>,
    v: Vec<f32>,
    bufs: Option<Buffers>,
}

impl CoordEngine {
    /// An engine holding the parameters of `vm` (see [`crate::nets::coord::net::init_varmap`]).
    pub fn new(
        cfg: &CoordNetConfig,
        in_ch: usize,
        vm: &VarMap,
        adam: AdamParams,
    ) -> candle_core::Result<Self> {
        cfg.validate().map_err(candle_core::Error::Msg)?;
        let b = cfg.bottleneck();
        let flat_ch = cfg.channels[DEPTH - 1];
        let mut slots = Vec::new();
        let mut off = 0;
        for (name, shape, _) in cfg.param_specs(in_ch) {
            let len: usize = shape.iter().product();
            let perm = if name.starts_with("enc") && name.ends_with(".weight") {
                Perm::Conv {
                    c: shape[1],
                    k: shape[2],
                }
            } else if name.starts_with("dec") && name.ends_with(".weight") {
                Perm::ConvT {
                    o: shape[1],
                    k: shape[2],
                }
            } else if name == "fc1.weight" {
                Perm::Cols {
                    ch: flat_ch,
                    hw: b * b,
                }
            } else if name == "fc3.weight" || name == "fc3.bias" {
                Perm::Rows {
                    ch: flat_ch,
                    hw: b * b,
                    cols: if shape.len() > 1 { shape[1] } else { 1 },
                }
            } else {
                Perm::Same
            };
            slots.push(Slot {
                name,
                shape,
                off,
                len,
                perm,
            });
            off += len;
        }
        let plan = Plan::new(cfg, in_ch, &slots);
        let mut e = Self {
            cfg: cfg.clone(),
            in_ch,
            adam,
            t: 0,
            slots,
            plan,
            w: vec![0.0; off],
            g: vec![0.0; off],
            m: vec![0.0; off],
            v: vec![0.0; off],
            bufs: None,
        };
        e.import(vm)?;
        Ok(e)
    }

    /// Number of parameters.
    pub fn num_params(&self) -> usize {
        self.w.len()
    }

    /// Bytes held: parameters, gradients and moments, plus the activation buffers of the
    /// last batch size.
    pub fn memory_bytes(&self) -> usize {
        let f = std::mem::size_of::<f32>();
        let params = 4 * self.w.len() * f;
        let acts = self.bufs.as_ref().map_or(0, |b| {
            let sum = |v: &[Vec<f32>]| v.iter().map(Vec::len).sum::<usize>();
            (b.x.len()
                + sum(&b.enc_cols)
                + sum(&b.enc)
                + sum(&b.denc)
                + sum(&b.fc)
                + sum(&b.dfc)
                + sum(&b.dec)
                + sum(&b.ddec)
                + sum(&b.cat)
                + b.dcat.len()
                + b.cols.len()
                + b.y.len()
                + b.dy.len()
                + b.scratch.len())
                * f
        });
        params + acts
    }

    /// Copies the parameters of `vm` into the engine.
    pub fn import(&mut self, vm: &VarMap) -> candle_core::Result<()> {
        let data = vm.data().lock().unwrap();
        for s in &self.slots {
            let var = data
                .get(&s.name)
                .ok_or_else(|| candle_core::Error::Msg(format!("missing parameter {}", s.name)))?;
            if var.dims() != s.shape.as_slice() {
                candle_core::bail!(
                    "parameter {}: shape {:?}, expected {:?}",
                    s.name,
                    var.dims(),
                    s.shape
                );
            }
            let vals = var.as_tensor().flatten_all()?.to_vec1::<f32>()?;
            scatter(&vals, s, &mut self.w);
        }
        Ok(())
    }

    /// Writes the engine's parameters into `vm` (which must hold the same network).
    pub fn export(&self, vm: &VarMap) -> candle_core::Result<()> {
        let data = vm.data().lock().unwrap();
        for s in &self.slots {
            let var = data
                .get(&s.name)
                .ok_or_else(|| candle_core::Error::Msg(format!("missing parameter {}", s.name)))?;
            let vals = gather(&self.w, s);
            var.set(&Tensor::from_vec(vals, s.shape.as_slice(), &Device::Cpu)?)?;
        }
        Ok(())
    }

    /// The gradients of the last [`CoordEngine::loss_and_grad`] by parameter name, in candle's
    /// layout.
    pub fn gradients(&self) -> BTreeMap<String, Vec<f32>> {
        self.slots
            .iter()
            .map(|s| (s.name.clone(), gather(&self.g, s)))
            .collect()
    }

    /// Forward and backward pass: returns the masked Huber loss (as
    /// [`crate::nets::coord::net::masked_huber`]) and leaves the gradients in the engine.
    pub fn loss_and_grad(&mut self, batch: &Batch, delta: f64) -> candle_core::Result<f64> {
        let s2 = self.plan.size * self.plan.size;
        let (n, k) = (batch.n, batch.k);
        if n == 0
            || k == 0
            || batch.input.len() != n * self.in_ch * s2
            || batch.targets.len() != n * k * OUT_CH * s2
            || batch.mask.len() != n * s2
        {
            candle_core::bail!(
                "coordinate batch: sizes {} / {} / {} do not fit n={n}, K={k}, C={}, S²={s2}",
                batch.input.len(),
                batch.targets.len(),
                batch.mask.len(),
                self.in_ch
            );
        }
        if self.bufs.as_ref().map(|b| b.n) != Some(n) {
            self.bufs = Some(Buffers::new(&self.plan, n));
        }
        let bufs = self.bufs.as_mut().expect("buffers");
        let (plan, w, g) = (&self.plan, &self.w, &mut self.g);
        let loss = crate::util::with_flushed_denormals(|| {
            nchw_to_nhwc(batch.input, n, self.in_ch, s2, &mut bufs.x);
            timed("forward", || forward(plan, w, bufs));
            let loss = timed("loss", || {
                huber_grad(&bufs.y, batch, s2, delta, &mut bufs.dy)
            });
            timed("backward", || backward(plan, w, g, bufs));
            loss
        });
        Ok(loss)
    }

    /// One Adam step with the gradients of the last [`CoordEngine::loss_and_grad`]
    /// (the update of [`crate::nets::common::adam::Adam`], in place).
    pub fn adam_step(&mut self) {
        timed("adam", || {
            crate::util::with_flushed_denormals(|| {
                self.t += 1;
                crate::nets::common::adam::update(
                    &self.adam,
                    self.t,
                    &mut self.w,
                    &mut self.m,
                    &mut self.v,
                    &self.g,
                );
            })
        })
    }

    /// One training step (forward, backward, Adam); returns the loss before the update.
    pub fn step(&mut self, batch: &Batch, delta: f64) -> candle_core::Result<f64> {
        let loss = self.loss_and_grad(batch, delta)?;
        if loss.is_finite() {
            self.adam_step();
        }
        Ok(loss)
    }

    /// The Adam moments (candle layout, keys as [`crate::nets::common::adam::Adam::state_bytes`]) and the
    /// step count as safetensors bytes.
    pub fn optimizer_bytes(&self) -> anyhow::Result<Vec<u8>> {
        let mv: Vec<(Vec<f32>, Vec<f32>)> = self
            .slots
            .iter()
            .map(|s| (gather(&self.m, s), gather(&self.v, s)))
            .collect();
        let entries: Vec<(&str, &[f32], &[f32])> = self
            .slots
            .iter()
            .zip(&mv)
            .map(|(s, (m, v))| (s.name.as_str(), &m[..], &v[..]))
            .collect();
        crate::nets::common::adam::moments_bytes(&entries, self.t)
    }

    /// Restores the state written by [`CoordEngine::optimizer_bytes`] (or by
    /// [`crate::nets::common::adam::Adam::state_bytes`] for the same network).
    pub fn load_optimizer(&mut self, path: &Path) -> anyhow::Result<()> {
        let params: Vec<(&str, usize)> = self
            .slots
            .iter()
            .map(|s| (s.name.as_str(), s.len))
            .collect();
        let (moments, t) = crate::nets::common::adam::load_moments(path, &params)?;
        for (s, (m, v)) in self.slots.iter().zip(moments) {
            scatter(&m, s, &mut self.m);
            scatter(&v, s, &mut self.v);
        }
        self.t = t;
        Ok(())
    }
}

/// Candle-layout values of one slot → engine buffer.
fn scatter(vals: &[f32], s: &Slot, buf: &mut [f32]) {
    let dst = &mut buf[s.off..s.off + s.len];
    for (i, &v) in vals.iter().enumerate() {
        dst[s.perm.map(i)] = v;
    }
}

/// Engine buffer → candle-layout values of one slot.
fn gather(buf: &[f32], s: &Slot) -> Vec<f32> {
    let src = &buf[s.off..s.off + s.len];
    (0..s.len).map(|i| src[s.perm.map(i)]).collect()
}

fn nchw_to_nhwc(x: &[f32], n: usize, c: usize, hw: usize, out: &mut [f32]) {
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

fn forward(plan: &Plan, w: &[f32], b: &mut Buffers) {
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
    let ci = plan.out_in();
    let wo = &w[plan.out.w..plan.out.w + OUT_CH * ci];
    let bo = &w[plan.out.b..plan.out.b + OUT_CH];
    let last = &b.dec[DEPTH - 1];
    b.y.par_chunks_mut(CHUNK * OUT_CH)
        .zip(last.par_chunks(CHUNK * ci))
        .for_each(|(y, a)| {
            for (yp, ap) in y.chunks_exact_mut(OUT_CH).zip(a.chunks_exact(ci)) {
                for j in 0..OUT_CH {
                    let wj = &wo[j * ci..(j + 1) * ci];
                    yp[j] = bo[j] + ap.iter().zip(wj).map(|(a, w)| a * w).sum::<f32>();
                }
            }
        });
}

fn backward(plan: &Plan, w: &[f32], g: &mut [f32], b: &mut Buffers) {
    let n = b.n;
    // 1×1 output convolution.
    {
        let ci = plan.out_in();
        let wo = &w[plan.out.w..plan.out.w + OUT_CH * ci];
        let last = &b.dec[DEPTH - 1];
        let dlast = &mut b.ddec[DEPTH - 1];
        let partial: Vec<Vec<f64>> = dlast
            .par_chunks_mut(REDUCE_ROWS * ci)
            .zip(last.par_chunks(REDUCE_ROWS * ci))
            .zip(b.dy.par_chunks(REDUCE_ROWS * OUT_CH))
            .map(|((da, a), dy)| {
                let mut acc = vec![0f64; OUT_CH * ci + OUT_CH];
                for ((dap, ap), dyp) in da
                    .chunks_exact_mut(ci)
                    .zip(a.chunks_exact(ci))
                    .zip(dy.chunks_exact(OUT_CH))
                {
                    dap.fill(0.0);
                    for j in 0..OUT_CH {
                        let d = dyp[j];
                        if d == 0.0 {
                            continue;
                        }
                        let wj = &wo[j * ci..(j + 1) * ci];
                        for i in 0..ci {
                            dap[i] += d * wj[i];
                            acc[j * ci + i] += (d * ap[i]) as f64;
                        }
                        acc[OUT_CH * ci + j] += d as f64;
                    }
                }
                acc
            })
            .collect();
        let mut tot = vec![0f64; OUT_CH * ci + OUT_CH];
        for p in &partial {
            for (t, v) in tot.iter_mut().zip(p) {
                *t += v;
            }
        }
        for (i, v) in tot[..OUT_CH * ci].iter().enumerate() {
            g[plan.out.w + i] = *v as f32;
        }
        for j in 0..OUT_CH {
            g[plan.out.b + j] = tot[OUT_CH * ci + j] as f32;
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
                (t >= 0 && t as usize % g.s == 0 && (t as usize / g.s) < grid)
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
/// prediction `y [n·S², 3]`.
fn huber_grad(y: &[f32], batch: &Batch, s2: usize, delta: f64, dy: &mut [f32]) -> f64 {
    let (n, k) = (batch.n, batch.k);
    let d = delta as f32;
    let hub = |a: f32| {
        let q = a.min(d);
        q * (a - 0.5 * q)
    };
    let per: Vec<f64> = dy
        .par_chunks_mut(s2 * OUT_CH)
        .zip(y.par_chunks(s2 * OUT_CH))
        .enumerate()
        .map(|(i, (dyi, yi))| {
            let mask = &batch.mask[i * s2..(i + 1) * s2];
            let tg = &batch.targets[i * k * OUT_CH * s2..(i + 1) * k * OUT_CH * s2];
            let mut best = (f64::INFINITY, 0usize);
            for kk in 0..k {
                let t = &tg[kk * OUT_CH * s2..(kk + 1) * OUT_CH * s2];
                let mut sum = 0f64;
                for p in 0..s2 {
                    if mask[p] != 0.0 {
                        let h: f32 = (0..OUT_CH)
                            .map(|c| hub((yi[p * OUT_CH + c] - t[c * s2 + p]).abs()))
                            .sum();
                        sum += (h * mask[p]) as f64;
                    }
                }
                if sum < best.0 {
                    best = (sum, kk);
                }
            }
            let cnt = (mask.iter().map(|&m| m as f64).sum::<f64>() * OUT_CH as f64).max(1.0);
            let t = &tg[best.1 * OUT_CH * s2..(best.1 + 1) * OUT_CH * s2];
            let scale = (1.0 / (cnt * n as f64)) as f32;
            for p in 0..s2 {
                for c in 0..OUT_CH {
                    let e = yi[p * OUT_CH + c] - t[c * s2 + p];
                    dyi[p * OUT_CH + c] = mask[p] * e.clamp(-d, d) * scale;
                }
            }
            best.0 / cnt
        })
        .collect();
    per.iter().sum::<f64>() / n as f64
}
