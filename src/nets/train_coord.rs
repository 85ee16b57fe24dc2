//! Training of the object-coordinate network: the configuration, the trainer (samples from the
//! stream or a fixed pool, Adam on the masked Huber loss with a warm-up and cosine schedule),
//! validation by the inlier rate (share of mask pixels predicted within 20 mm), atomic
//! checkpoints, an exact resume, and the predictor used for inference. The data it trains on
//! is [`super::coord_data`]; a whole run is [`super::coord_run`].

use std::path::{Path, PathBuf};
use std::sync::Arc;

use anyhow::{bail, Result};
use candle_core::Module;
use rand::rngs::StdRng;
use rand::{Rng, SeedableRng};
use serde::{Deserialize, Serialize};

use super::adam::AdamParams;
pub use super::coord_data::{
    batch_tensors, build_pool, inlier_rate, loss_symmetries, ood_crops, prepare_pools,
    split_instances, stack_samples, stream_pools, CoordPools, CoordSample, PoolSpec,
    OCCLUDED_VISIB,
};
use super::coordnet::{build, init_varmap, CoordNet, CoordNetConfig, Modality};
use super::crops::CoordNorm;
use super::engine::{Batch, CoordEngine};
use super::stream::{worker_count, CoordStream, Generator, StreamConfig};
use crate::base::object::ObjectModel;

/// Inlier distance of the paper's coordinate metric (mm).
pub const INLIER_MM: f32 = 20.0;
/// Instances with fewer visible pixels are not used.
pub const MIN_VISIBLE_PIXELS: usize = 40;
/// Continuous symmetries are discretised to at most this many targets for the loss.
pub const MAX_LOSS_SYMMETRIES: usize = 36;

/// Optimisation and data settings (the `[train]` table of `configs/coordnet.toml`).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct TrainConfig {
    pub batch_size: usize,
    pub steps: u64,
    pub lr: f64,
    pub beta1: f64,
    pub beta2: f64,
    pub eps: f64,
    /// Huber threshold in normalised coordinate units.
    pub huber_delta: f64,
    /// Crop padding (fraction of the box side).
    pub crop_padding: f64,
    /// Training crops prepared up front (instances × augmentations).
    pub pool_size: usize,
    pub val_size: usize,
    /// Also validate on the held-out crops with the object-centric occlusion applied.
    pub val_occluded: bool,
    /// Object-centric occlusion augmentation (turn off with `--no-augment`).
    pub augment: bool,
    /// Share of training crops that get occluders.
    pub augment_prob: f64,
    pub val_every: u64,
    pub save_every: u64,
    /// Share of images held out for validation (the last ones of each scene).
    pub val_fraction: f64,
    /// Learning-rate schedule after the warm-up.
    pub lr_schedule: LrSchedule,
    /// Steps of linear warm-up from 0 to `lr`.
    pub warmup_steps: u64,
    /// The cosine schedule ends at `lr × min_lr_factor`.
    pub min_lr_factor: f64,
}

/// Learning-rate schedules.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum LrSchedule {
    Constant,
    /// Cosine decay from `lr` to `lr × min_lr_factor` over the run's steps.
    Cosine,
}

/// Learning rate of step `t` (0-based) of a run of `total` steps: a linear warm-up from 0 to
/// `lr` over `warmup` steps, then `schedule` (cosine: down to `lr × min_factor` at `total`).
pub fn scheduled_lr(
    lr: f64,
    schedule: LrSchedule,
    warmup: u64,
    min_factor: f64,
    t: u64,
    total: u64,
) -> f64 {
    if t < warmup {
        return lr * (t + 1) as f64 / warmup as f64;
    }
    match schedule {
        LrSchedule::Constant => lr,
        LrSchedule::Cosine => {
            let span = total.saturating_sub(warmup).max(1) as f64;
            let f = ((t - warmup) as f64 / span).min(1.0);
            let lo = lr * min_factor;
            lo + 0.5 * (lr - lo) * (1.0 + (std::f64::consts::PI * f).cos())
        }
    }
}

impl TrainConfig {
    /// Learning rate of step `t` (0-based) of a run of `total` steps.
    pub fn lr_at(&self, t: u64, total: u64) -> f64 {
        scheduled_lr(
            self.lr,
            self.lr_schedule,
            self.warmup_steps,
            self.min_lr_factor,
            t,
            total,
        )
    }

    /// Probability that a training sample gets the object-centric occlusion (0 when off).
    pub fn occlusion_prob(&self) -> f64 {
        if self.augment {
            self.augment_prob
        } else {
            0.0
        }
    }

    /// Checks the values a run depends on; the error names the key.
    pub fn validate(&self) -> std::result::Result<(), String> {
        let pos = [
            ("batch_size", self.batch_size as u64),
            ("val_every", self.val_every),
            ("save_every", self.save_every),
            ("pool_size", self.pool_size as u64),
        ];
        for (k, v) in pos {
            if v == 0 {
                return Err(format!("train.{k} = 0: needs at least 1"));
            }
        }
        if !(self.lr > 0.0 && self.lr.is_finite()) {
            return Err(format!("train.lr = {}: needs a positive number", self.lr));
        }
        if !(0.0..=1.0).contains(&self.min_lr_factor) {
            return Err(format!(
                "train.min_lr_factor = {}: needs 0 ≤ f ≤ 1",
                self.min_lr_factor
            ));
        }
        if !(0.0..1.0).contains(&self.val_fraction) || !(0.0..=1.0).contains(&self.augment_prob) {
            return Err(
                "train.val_fraction needs 0 ≤ f < 1 and train.augment_prob 0 ≤ p ≤ 1".into(),
            );
        }
        if !(self.huber_delta > 0.0) || !(self.crop_padding >= 0.0) {
            return Err("train.huber_delta must be > 0 and train.crop_padding ≥ 0".into());
        }
        Ok(())
    }
}

impl Default for TrainConfig {
    fn default() -> Self {
        Self {
            batch_size: 16,
            steps: 1000,
            lr: 1e-3,
            beta1: 0.9,
            beta2: 0.999,
            eps: 1e-8,
            huber_delta: 0.05,
            crop_padding: 0.15,
            pool_size: 512,
            val_size: 64,
            val_occluded: true,
            augment: true,
            augment_prob: 0.6,
            val_every: 100,
            save_every: 250,
            val_fraction: 0.2,
            lr_schedule: LrSchedule::Cosine,
            warmup_steps: 100,
            min_lr_factor: 0.05,
        }
    }
}

/// `configs/coordnet.toml`.
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct CoordConfig {
    pub net: CoordNetConfig,
    pub train: TrainConfig,
    pub stream: StreamConfig,
}

impl CoordConfig {
    pub fn validate(&self) -> std::result::Result<(), String> {
        self.net.validate()?;
        self.train.validate()?;
        self.stream.validate()
    }
}

/// Sidecar of a checkpoint: what is needed to rebuild and resume.
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct CoordCheckpointMeta {
    pub object: String,
    pub obj_id: u32,
    pub modality: Modality,
    pub config: CoordConfig,
    pub norm: CoordNorm,
    pub diameter: f64,
    pub step: u64,
    pub seed: u64,
    /// (step, train loss, validation inlier rate)
    pub history: Vec<(u64, f64, Option<f64>)>,
    /// (step, inlier rate on the occluded held-out crops)
    #[serde(default)]
    pub history_occluded: Vec<(u64, f64)>,
    /// (step, inlier rate on the out-of-domain validation set, and on its occluded instances)
    #[serde(default)]
    pub history_ood: Vec<(u64, Option<f64>, Option<f64>)>,
    /// Steps of the run the learning-rate schedule spans.
    #[serde(default)]
    pub total_steps: u64,
}

/// Checkpoint file paths for an object and modality under `dir`.
pub fn checkpoint_paths(
    dir: &Path,
    object: &str,
    modality: Modality,
) -> (PathBuf, PathBuf, PathBuf) {
    let base = format!("{object}_{}", modality.name());
    (
        dir.join(format!("{base}.safetensors")),
        dir.join(format!("{base}.json")),
        dir.join(format!("{base}.optim.safetensors")),
    )
}

/// A trainer for one object and modality. The [`CoordEngine`] holds the master weights and
/// Adam state; `varmap`/`net` (the candle network used for inference and checkpoints) are
/// brought up to date by [`CoordTrainer::sync`], which validation and saving call.
pub struct CoordTrainer {
    pub meta: CoordCheckpointMeta,
    pub varmap: candle_nn::VarMap,
    pub net: CoordNet,
    pub engine: CoordEngine,
    pub pool: Vec<CoordSample>,
    pub generator: Option<Arc<Generator>>,
    /// The running stream (started at the current step on first use).
    stream: Option<CoordStream>,
    /// Seconds the trainer waited for the stream.
    pub stream_wait_s: f64,
    pub val: Vec<CoordSample>,
    pub val_occluded: Vec<CoordSample>,
    pub ood: Vec<CoordSample>,
    pub ood_occluded: Vec<CoordSample>,
    pub k: usize,
    /// Reused batch buffers (input, targets, mask).
    batch: (Vec<f32>, Vec<f32>, Vec<f32>),
    /// Whether `varmap` holds the engine's current weights.
    synced: std::cell::Cell<bool>,
}

impl CoordTrainer {
    pub fn new(
        cfg: CoordConfig,
        model: &ObjectModel,
        modality: Modality,
        pools: CoordPools,
        seed: u64,
    ) -> Result<Self> {
        let CoordPools {
            train: pool,
            stream: generator,
            val,
            val_occluded,
            ood,
            ood_occluded,
            k,
        } = pools;
        cfg.validate().map_err(|e| anyhow::anyhow!("config: {e}"))?;
        if pool.is_empty() && generator.is_none() {
            bail!("nothing to train on: neither a sample pool nor a stream");
        }
        let in_ch = modality.channels();
        let varmap = init_varmap(&cfg.net, in_ch, seed)?;
        let net = build(&cfg.net, in_ch, &varmap)?;
        let t = &cfg.train;
        let engine = CoordEngine::new(
            &cfg.net,
            in_ch,
            &varmap,
            AdamParams {
                lr: t.lr,
                beta1: t.beta1,
                beta2: t.beta2,
                eps: t.eps,
            },
        )?;
        let meta = CoordCheckpointMeta {
            object: model.name.clone(),
            obj_id: model.id,
            modality,
            norm: CoordNorm::of(model),
            diameter: model.diameter(),
            step: 0,
            seed,
            history: Vec::new(),
            history_occluded: Vec::new(),
            history_ood: Vec::new(),
            total_steps: cfg.train.steps,
            config: cfg,
        };
        Ok(Self {
            meta,
            varmap,
            net,
            engine,
            pool,
            generator,
            stream: None,
            stream_wait_s: 0.0,
            val,
            val_occluded,
            ood,
            ood_occluded,
            k,
            batch: Default::default(),
            synced: std::cell::Cell::new(true),
        })
    }

    /// Batch indices of step `t`: a function of the seed and the step only (exact resume).
    pub fn batch_indices(&self, t: u64) -> Vec<usize> {
        let mut rng = StdRng::seed_from_u64(
            self.meta.seed ^ t.wrapping_mul(0x9E37_79B9_7F4A_7C15) ^ 0xC0FFEE,
        );
        (0..self.meta.config.train.batch_size)
            .map(|_| rng.random_range(0..self.pool.len()))
            .collect()
    }

    /// One optimisation step; returns the loss. On a stream, step `t` trains on samples
    /// `t·B … t·B + B − 1` (so a resumed run continues the same stream).
    pub fn step(&mut self) -> Result<f64> {
        let t = self.meta.step;
        let bs = self.meta.config.train.batch_size;
        for buf in [&mut self.batch.0, &mut self.batch.1, &mut self.batch.2] {
            buf.clear();
        }
        let n = if let Some(g) = &self.generator {
            let start = t * bs as u64;
            if self.stream.as_ref().map(|s| s.position()) != Some(start) {
                let w = worker_count(self.meta.config.stream.workers);
                self.stream = Some(CoordStream::start(g.clone(), start, w));
            }
            let st = self.stream.as_mut().expect("started");
            let tw = std::time::Instant::now();
            let drawn: Vec<CoordSample> = (0..bs).map(|_| st.take()).collect::<Result<_>>()?;
            self.stream_wait_s += tw.elapsed().as_secs_f64();
            let refs: Vec<&CoordSample> = drawn.iter().collect();
            stack_samples(&refs, &mut self.batch);
            bs
        } else {
            let idx = self.batch_indices(t);
            let samples: Vec<&CoordSample> = idx.iter().map(|&i| &self.pool[i]).collect();
            stack_samples(&samples, &mut self.batch);
            idx.len()
        };
        self.engine.adam.lr = self.meta.config.train.lr_at(t, self.meta.total_steps);
        let (inp, tgt, msk) = &self.batch;
        let batch = Batch {
            input: inp,
            targets: tgt,
            mask: msk,
            n,
            k: self.k,
        };
        let lv = self
            .engine
            .step(&batch, self.meta.config.train.huber_delta)?;
        if !lv.is_finite() {
            bail!("training diverged at step {t}: loss is {lv}");
        }
        self.meta.step += 1;
        self.synced.set(false);
        Ok(lv)
    }

    /// Copies the engine's weights into `varmap` (and so into `net`) if a step changed them.
    pub fn sync(&self) -> Result<()> {
        if !self.synced.get() {
            self.engine.export(&self.varmap)?;
            self.synced.set(true);
        }
        Ok(())
    }

    /// Validation inlier rate over the held-out crops.
    pub fn validate(&self) -> Result<Option<f64>> {
        self.inlier_rate_on(&self.val)
    }

    /// Inlier rate over the held-out crops with occluders pasted in.
    pub fn validate_occluded(&self) -> Result<Option<f64>> {
        self.inlier_rate_on(&self.val_occluded)
    }

    /// Inlier rates on the out-of-domain validation set and on its occluded instances.
    pub fn validate_ood(&self) -> Result<(Option<f64>, Option<f64>)> {
        Ok((
            self.inlier_rate_on(&self.ood)?,
            self.inlier_rate_on(&self.ood_occluded)?,
        ))
    }

    fn inlier_rate_on(&self, set: &[CoordSample]) -> Result<Option<f64>> {
        if set.is_empty() {
            return Ok(None);
        }
        self.sync()?;
        let (c, s) = (self.net.in_ch, self.meta.config.net.input_size);
        let (mut inl, mut tot) = (0, 0);
        for chunk in set.chunks(16) {
            let samples: Vec<&CoordSample> = chunk.iter().collect();
            let (x, _, _) = batch_tensors(&samples, c, self.k, s)?;
            let pred = self.net.forward(&x)?;
            let (a, b) = inlier_rate(&pred, &samples, &self.meta.norm, self.k, s)?;
            inl += a;
            tot += b;
        }
        Ok(Some(inl as f64 / tot.max(1) as f64))
    }

    /// Writes weights, optimiser state and sidecar (each atomically).
    pub fn save(&self, dir: &Path) -> Result<()> {
        self.sync()?;
        super::checkpoint::save(
            &checkpoint_paths(dir, &self.meta.object, self.meta.modality),
            &self.varmap,
            &self.engine,
            &self.meta,
            self.meta.step,
        )
    }

    /// Restores weights, optimiser state and step from a checkpoint written by [`save`].
    pub fn resume(&mut self, dir: &Path) -> Result<()> {
        let paths = checkpoint_paths(dir, &self.meta.object, self.meta.modality);
        let meta: CoordCheckpointMeta =
            super::checkpoint::open_set(&paths, |m: &CoordCheckpointMeta| m.step)?;
        let (w, j, o) = paths;
        if meta.config.net != self.meta.config.net {
            bail!(
                "{}: the checkpoint's network config differs from the current one",
                j.display()
            );
        }
        super::checkpoint::load_weights(&mut self.varmap, &w)?;
        self.engine.import(&self.varmap)?;
        self.synced.set(true);
        self.engine.load_optimizer(&o)?;
        self.meta.step = meta.step;
        self.meta.history = meta.history;
        self.meta.history_occluded = meta.history_occluded;
        self.meta.history_ood = meta.history_ood;
        if meta.total_steps > 0 {
            self.meta.total_steps = meta.total_steps;
        }
        // The stream restarts at the resumed step.
        self.stream = None;
        Ok(())
    }
}

