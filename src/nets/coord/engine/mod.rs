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

mod passes;

use passes::{backward, forward, gather, huber_grad, nchw_to_nhwc, scatter, Heads};

use crate::nets::common::adam::AdamParams;
use crate::nets::common::checkpoint::OptimizerState;
use crate::nets::common::ops::{gemm_into, timed, Geom, Mat};
use crate::nets::coord::net::{
    CoordNetConfig, LayerKind, LayerSpec, DEPTH, OUT_CHANNELS, SYMMETRY_HEAD_VARIANTS,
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
    /// Output channels (3 coordinates, the visible-mask logit and the symmetry logit when
    /// there are).
    oc: usize,
    visible: Option<usize>,
    symmetry: Option<usize>,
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
            oc: cfg.out_channels(),
            visible: cfg.visible_channel(),
            symmetry: cfg.symmetry_channel(),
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
    /// Prediction `[n·S², O]` and its gradient.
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
            y: z(px * plan.oc),
            dy: z(px * plan.oc),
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
    /// `[n, S, S]`, the visible-mask target: 1 the object, 0 not the object, negative
    /// ignored (outside the input mask). Read only by a network with a visible-mask head
    /// (may be empty otherwise).
    pub fg: &'a [f32],
    pub n: usize,
    pub k: usize,
}

/// The training state of one coordinate network: weights, gradients and Adam moments in flat
/// buffers (engine layout), and the activations of the last batch size.
pub struct CoordEngine {
    pub cfg: CoordNetConfig,
    pub in_ch: usize,
    pub adam: AdamParams,
    /// Weight of the visible-mask loss beside the Huber loss (`[train] visible_weight`).
    pub visible_weight: f64,
    /// Weight of the symmetry head's loss (`[train] symmetry_weight`).
    pub symmetry_weight: f64,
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
            visible_weight: crate::nets::coord::config::DEFAULT_VISIBLE_WEIGHT,
            symmetry_weight: crate::nets::coord::config::DEFAULT_SYMMETRY_WEIGHT,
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
    /// [`crate::nets::coord::net::masked_huber`]), plus `visible_weight` times the
    /// visible-mask loss ([`crate::nets::coord::net::masked_bce`]) for a network with that
    /// head, plus `symmetry_weight` times the symmetry head's
    /// ([`crate::nets::coord::net::symmetry_bce`]) for a network with that one, and leaves the
    /// gradients in the engine.
    pub fn loss_and_grad(&mut self, batch: &Batch, delta: f64) -> candle_core::Result<f64> {
        let s2 = self.plan.size * self.plan.size;
        let (n, k) = (batch.n, batch.k);
        if n == 0
            || k == 0
            || batch.input.len() != n * self.in_ch * s2
            || batch.targets.len() != n * k * OUT_CHANNELS * s2
            || batch.mask.len() != n * s2
            || (self.plan.visible.is_some() && batch.fg.len() != n * s2)
        {
            candle_core::bail!(
                "coordinate batch: sizes {} / {} / {} do not fit n={n}, K={k}, C={}, S²={s2}",
                batch.input.len(),
                batch.targets.len(),
                batch.mask.len(),
                self.in_ch
            );
        }
        if self.plan.symmetry.is_some() && k != SYMMETRY_HEAD_VARIANTS {
            candle_core::bail!(
                "coordinate batch: a symmetry head needs {SYMMETRY_HEAD_VARIANTS} symmetric targets, got {k}"
            );
        }
        if self.bufs.as_ref().map(|b| b.n) != Some(n) {
            self.bufs = Some(Buffers::new(&self.plan, n));
        }
        let bufs = self.bufs.as_mut().expect("buffers");
        let (plan, w, g) = (&self.plan, &self.w, &mut self.g);
        let heads = Heads {
            oc: plan.oc,
            visible: plan.visible.map(|c| (c, self.visible_weight)),
            symmetry: plan.symmetry.map(|c| (c, self.symmetry_weight)),
        };
        let loss = crate::util::with_flushed_denormals(|| {
            nchw_to_nhwc(batch.input, n, self.in_ch, s2, &mut bufs.x);
            timed("forward", || forward(plan, w, bufs));
            let loss = timed("loss", || {
                huber_grad(&bufs.y, batch, s2, delta, &heads, &mut bufs.dy)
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

impl OptimizerState for CoordEngine {
    fn state_bytes(&self) -> anyhow::Result<Vec<u8>> {
        self.optimizer_bytes()
    }
}
