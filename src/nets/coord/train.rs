//! Training of the object-coordinate network: the configuration, the trainer (samples from the
//! stream or a fixed pool, Adam on the masked Huber loss with a warm-up and cosine schedule),
//! validation by the inlier rate (share of mask pixels predicted within 20 mm), atomic
//! checkpoints and an exact resume (inference: [`crate::nets::coord::predict`]). The data it trains on
//! is [`crate::nets::coord::data`]; a whole run is [`crate::nets::coord::run`].

use std::path::Path;
use std::sync::Arc;

use anyhow::{bail, Result};
use candle_core::{Module, Tensor};
use rand::rngs::StdRng;
use rand::{Rng, SeedableRng};

use crate::base::object::ObjectModel;
use crate::nets::common::adam::AdamParams;
pub use crate::nets::coord::config::{
    checkpoint_paths, CoordCheckpointMeta, CoordConfig, TrainConfig, INLIER_MM, MAX_LOSS_SYMMETRIES,
};
use crate::nets::coord::crops::CoordNorm;
pub use crate::nets::coord::crops::MIN_VISIBLE_PIXELS;
pub use crate::nets::coord::data::{
    batch_tensors, build_pool, inlier_rate, loss_symmetries, ood_crops, prepare_pools,
    split_instances, stack_samples, stream_pools, variant_hits, CoordPools, CoordSample, PoolSpec,
    StackedBatch, OCCLUDED_VISIB,
};
use crate::nets::coord::engine::{Batch, CoordEngine};
use crate::nets::coord::net::{build, init_varmap, CoordNet, Modality, SYMMETRY_HEAD_VARIANTS};
use crate::nets::coord::stream::{worker_count, CoordStream, Generator};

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
    /// Reused batch buffers (input, targets, mask, visible-mask target).
    batch: StackedBatch,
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
        // A symmetry head only for an object with exactly one symmetry besides the identity;
        // the checkpoint records the network as built.
        let mut cfg = cfg;
        cfg.net.symmetry_head &= k == SYMMETRY_HEAD_VARIANTS;
        if pool.is_empty() && generator.is_none() {
            bail!("nothing to train on: neither a sample pool nor a stream");
        }
        let in_ch = cfg.net.in_channels(modality);
        let varmap = init_varmap(&cfg.net, in_ch, seed)?;
        let net = build(&cfg.net, in_ch, &varmap)?;
        let t = &cfg.train;
        let mut engine = CoordEngine::new(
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
        engine.visible_weight = t.visible_weight;
        engine.symmetry_weight = t.symmetry_weight;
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
        for buf in [
            &mut self.batch.0,
            &mut self.batch.1,
            &mut self.batch.2,
            &mut self.batch.3,
        ] {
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
        let (inp, tgt, msk, fg) = &self.batch;
        let batch = Batch {
            input: inp,
            targets: tgt,
            mask: msk,
            fg,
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

    /// Share of the held-out crops and of the out-of-domain ones (`--val-dataset`) whose
    /// coordinates, with the symmetry head's turn, name the ground truth's symmetric variant
    /// ([`variant_hits`]); `None` for an object without exactly one symmetry, or no crops.
    pub fn validate_variant(&self) -> Result<(Option<f64>, Option<f64>)> {
        Ok((
            self.variant_accuracy_on(&self.val)?,
            self.variant_accuracy_on(&self.ood)?,
        ))
    }

    fn variant_accuracy_on(&self, set: &[CoordSample]) -> Result<Option<f64>> {
        if self.k != SYMMETRY_HEAD_VARIANTS {
            return Ok(None);
        }
        let ch = self.meta.config.net.symmetry_channel();
        let s = self.meta.config.net.input_size;
        let sums = self.sum_over(set, |pred, samples| {
            Ok(variant_hits(pred, samples, self.k, s, ch)?.unwrap_or((0, 0)))
        })?;
        Ok(sums
            .filter(|&(_, tot)| tot > 0)
            .map(|(h, tot)| h as f64 / tot as f64))
    }

    fn inlier_rate_on(&self, set: &[CoordSample]) -> Result<Option<f64>> {
        let s = self.meta.config.net.input_size;
        let sums = self.sum_over(set, |pred, samples| {
            inlier_rate(pred, samples, &self.meta.norm, self.k, s)
        })?;
        Ok(sums.map(|(inl, tot)| inl as f64 / tot.max(1) as f64))
    }

    /// The sums of `count`'s (hits, total) over `set`'s crops, put through the network 16 at a
    /// time; `None` for no crops.
    fn sum_over(
        &self,
        set: &[CoordSample],
        count: impl Fn(&Tensor, &[&CoordSample]) -> Result<(usize, usize)>,
    ) -> Result<Option<(usize, usize)>> {
        if set.is_empty() {
            return Ok(None);
        }
        self.sync()?;
        let (c, s) = (self.net.in_ch, self.meta.config.net.input_size);
        let (mut hits, mut tot) = (0, 0);
        for chunk in set.chunks(16) {
            let samples: Vec<&CoordSample> = chunk.iter().collect();
            let (x, _, _) = batch_tensors(&samples, c, self.k, s)?;
            let (h, t) = count(&self.net.forward(&x)?, &samples)?;
            hits += h;
            tot += t;
        }
        Ok(Some((hits, tot)))
    }

    /// Writes weights, optimiser state and sidecar (each atomically).
    pub fn save(&self, dir: &Path) -> Result<()> {
        self.sync()?;
        crate::nets::common::checkpoint::save(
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
            crate::nets::common::checkpoint::open_set(&paths, |m: &CoordCheckpointMeta| m.step)?;
        let (w, j, o) = paths;
        if meta.config.net != self.meta.config.net {
            bail!(
                "{}: the checkpoint's network config differs from the current one",
                j.display()
            );
        }
        crate::nets::common::checkpoint::load_weights(&mut self.varmap, &w)?;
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
