//! Training the second look: its stream of labelled crops, the trainer and its run.

use std::path::{Path, PathBuf};
use std::sync::Arc;
use std::time::Instant;

use anyhow::{anyhow, bail, Context, Result};
use candle_core::{Device, Module, Tensor};
use candle_nn::VarMap;
use rand::rngs::StdRng;
use rand::Rng;
use serde::{Deserialize, Serialize};

use super::config::ClsConfig;
use super::mined::MinedCrops;
use super::net::{init_varmap, ClsNet};
use crate::base::camera::Intrinsics;
use crate::base::modality::Modality;
use crate::base::object::ObjectModel;
use crate::data::synth::Backgrounds;
use crate::nets::common::adam::{named_vars, Adam, AdamParams};
use crate::nets::common::budget::{Budget, BudgetClock, StopReason};
use crate::nets::common::checkpoint;
use crate::nets::common::schedule::{scheduled_lr, LrSchedule};
use crate::nets::common::stream::{sub_rng, worker_count, SampleSource, Stream};
use crate::nets::coord::crops::{RGB_MEAN, RGB_STD};
use crate::nets::coord::data::loss_symmetries;
use crate::nets::coord::stream::{Generator, GeneratorSpec};

/// The second look reads colour only: the RGB-D detector meets its goals without it, and a
/// depth plane would be normalised by the diameter of a class not yet decided.
pub const MODALITY: Modality = Modality::Rgb;
/// Seed domain of the training samples.
const CLS_SALT: u64 = 0xC1A5_5EED;
/// Seed domain of the held-out validation samples.
const CLS_VAL_SALT: u64 = 0xC1A5_7A11;
/// Each object's crop generator is seeded `seed ^ (object + 1) · this`.
const OBJECT_SEED_MIX: u64 = 0xA076_1D64_78BD_642F;
/// Side (photo pixels) of the region a background crop is cut from.
const BACKGROUND_SIDE_PX: [f64; 2] = [32.0, 256.0];
/// Ellipses in a background crop's blob mask.
const BACKGROUND_BLOBS: [usize; 2] = [1, 3];
/// A blob ellipse's semi-axes, as a fraction of the crop side.
const BLOB_RADIUS: [f64; 2] = [0.12, 0.42];
/// A blob ellipse's centre lies within ± this fraction of the crop side of its middle.
const BLOB_SHIFT: f64 = 0.2;
/// Steps whose losses make the report's first and last loss.
const LOSS_WINDOW: usize = 50;
/// Crops per forward pass of the validation.
const VAL_CHUNK: usize = 64;

/// The checkpoint set of the second look in `dir`: (weights, sidecar, optimiser state).
pub fn checkpoint_paths(dir: &Path) -> (PathBuf, PathBuf, PathBuf) {
    let base = format!("clsnet_{}", MODALITY.name());
    (
        dir.join(format!("{base}.safetensors")),
        dir.join(format!("{base}.json")),
        dir.join(format!("{base}.optim.safetensors")),
    )
}

/// One labelled crop: `[3, S, S]` (normalised as the coordinate networks' input) and its
/// class (an object's index, or the number of objects for background).
#[derive(Debug, Clone)]
pub struct ClsSample {
    pub input: Vec<f32>,
    pub label: u32,
}

/// The second look's stream: a crop of a random object from that object's coordinate
/// generator, or a background crop. Sample `i` depends only on the seed and `i`.
pub struct ClsSource {
    gens: Vec<Generator>,
    backgrounds: Backgrounds,
    /// Mined hard negatives ([`super::mined`]): inputs `[3, S, S]`, drawn for
    /// `mined_share` of the background samples; empty without them.
    negatives: Vec<Vec<f32>>,
    mined_share: f64,
    /// Mined positives (input, class), drawn for `mined_positive_share` of the object
    /// samples; empty without them.
    positives: Vec<(Vec<f32>, u32)>,
    mined_positive_share: f64,
    size: usize,
    background_share: f64,
    seed: u64,
    queue: usize,
}

impl ClsSource {
    /// One generator per model of `models` (in order: class `c` is `models[c]`), each drawing
    /// its scenes among all of them, through camera `k`.
    pub fn new(
        cfg: &ClsConfig,
        models: &[ObjectModel],
        k: Intrinsics,
        backgrounds: Backgrounds,
        seed: u64,
    ) -> Result<Self> {
        cfg.validate().map_err(|e| anyhow!("config: {e}"))?;
        if models.len() < 2 {
            bail!(
                "the second look tells objects apart: it needs at least 2 models, got {}",
                models.len()
            );
        }
        let gens = models
            .iter()
            .enumerate()
            .map(|(c, m)| {
                Generator::new(GeneratorSpec {
                    cfg: cfg.stream.clone(),
                    modality: MODALITY,
                    size: cfg.net.input_size,
                    padding: cfg.train.crop_padding,
                    mask_plane: false,
                    occlusion_prob: cfg.train.occlusion_prob,
                    seed: seed ^ (c as u64 + 1).wrapping_mul(OBJECT_SEED_MIX),
                    k,
                    models,
                    target: m,
                    syms: loss_symmetries(m)?,
                    backgrounds: backgrounds.clone(),
                    dataset: None,
                    detections: None,
                })
                .with_context(|| format!("the crop stream of '{}'", m.name))
            })
            .collect::<Result<Vec<_>>>()?;
        Ok(Self {
            gens,
            backgrounds,
            negatives: Vec::new(),
            mined_share: cfg.train.mined_share,
            positives: Vec::new(),
            mined_positive_share: cfg.train.mined_positive_share,
            size: cfg.net.input_size,
            background_share: cfg.train.background_share,
            seed,
            queue: cfg.stream.queue,
        })
    }

    /// The source with `negatives` as the background class's hard negatives (each an input
    /// `[3, S, S]` of this source's side, [`super::mined::mine_detections`]).
    pub fn with_negatives(mut self, negatives: Vec<Vec<f32>>) -> Result<Self> {
        let len = 3 * self.size * self.size;
        if let Some(bad) = negatives.iter().position(|x| x.len() != len) {
            bail!(
                "mined negative {bad} has {} values, the second look's {n}×{n} input {len}",
                negatives[bad].len(),
                n = self.size
            );
        }
        self.negatives = negatives;
        Ok(self)
    }

    /// The source with `positives` (input `[3, S, S]`, class index) among the object samples.
    pub fn with_positives(mut self, positives: Vec<(Vec<f32>, u32)>) -> Result<Self> {
        let len = 3 * self.size * self.size;
        if let Some(bad) = positives
            .iter()
            .position(|(x, c)| x.len() != len || *c as usize >= self.gens.len())
        {
            bail!(
                "mined positive {bad}: {} values of class {}, the second look's input has {len} and {} objects",
                positives[bad].0.len(),
                positives[bad].1,
                self.gens.len()
            );
        }
        self.positives = positives;
        Ok(self)
    }

    /// Objects (the background class is this index).
    pub fn objects(&self) -> usize {
        self.gens.len()
    }

    /// Training sample `i`.
    pub fn sample(&self, i: u64) -> Result<ClsSample> {
        self.draw(i, false)
    }

    /// Held-out validation sample `i` (a seed domain training never draws from; the object
    /// crops of odd `i` are occluded).
    pub fn validation_sample(&self, i: u64) -> Result<ClsSample> {
        self.draw(i, true)
    }

    fn draw(&self, i: u64, val: bool) -> Result<ClsSample> {
        let mut rng = sub_rng(self.seed, i, if val { CLS_VAL_SALT } else { CLS_SALT });
        if rng.random::<f64>() < self.background_share {
            return Ok(self.background(&mut rng, val));
        }
        if !val && !self.positives.is_empty() && rng.random::<f64>() < self.mined_positive_share {
            let (x, c) = &self.positives[rng.random_range(0..self.positives.len())];
            return Ok(ClsSample {
                input: x.clone(),
                label: *c,
            });
        }
        let c = rng.random_range(0..self.gens.len());
        let s = if val {
            self.gens[c].validation_sample(i, i % 2 == 1)?
        } else {
            self.gens[c].sample(i)?
        };
        Ok(ClsSample {
            input: s.input,
            label: c as u32,
        })
    }

    /// A background crop: for `mined_share` of them (with mined negatives; never in the
    /// held-out `val` crops, as the mined ones are training crops) a mined one, mirrored left
    /// to right half of the time; else a photo patch (a procedural texture without photos)
    /// cut by a blob of 1–3 random ellipses, as a detection on clutter is cut by its mask.
    fn background(&self, rng: &mut StdRng, val: bool) -> ClsSample {
        let n = self.size;
        let label = self.gens.len() as u32;
        if !val && !self.negatives.is_empty() && rng.random::<f64>() < self.mined_share {
            let x = &self.negatives[rng.random_range(0..self.negatives.len())];
            let input = if rng.random::<bool>() {
                mirror(x, n)
            } else {
                x.clone()
            };
            return ClsSample { input, label };
        }
        let side = rng.random_range(BACKGROUND_SIDE_PX[0]..=BACKGROUND_SIDE_PX[1]);
        let patch = self.backgrounds.sample_patch(n, side, rng);
        let mask = blob_mask(n, rng);
        let plane = n * n;
        let mut input = vec![0f32; 3 * plane];
        for (o, (&inside, px)) in mask.iter().zip(&patch).enumerate() {
            if inside {
                for k in 0..3 {
                    input[k * plane + o] = (px[k] - RGB_MEAN) / RGB_STD;
                }
            }
        }
        ClsSample { input, label }
    }
}

/// `x` (`[C, n, n]`, row-major) mirrored left to right.
pub fn mirror(x: &[f32], n: usize) -> Vec<f32> {
    let mut out = Vec::with_capacity(x.len());
    for row in x.chunks(n) {
        out.extend(row.iter().rev());
    }
    out
}

/// An `n × n` mask: the union of 1–3 random ellipses around the middle (never empty: the
/// middle pixel's ellipse is the first one's centre).
pub fn blob_mask(n: usize, rng: &mut StdRng) -> Vec<bool> {
    let mut m = vec![false; n * n];
    let blobs = rng.random_range(BACKGROUND_BLOBS[0]..=BACKGROUND_BLOBS[1]);
    let nf = n as f64;
    for _ in 0..blobs {
        let cx = nf * (0.5 + rng.random_range(-BLOB_SHIFT..=BLOB_SHIFT));
        let cy = nf * (0.5 + rng.random_range(-BLOB_SHIFT..=BLOB_SHIFT));
        let a = nf * rng.random_range(BLOB_RADIUS[0]..=BLOB_RADIUS[1]);
        let b = nf * rng.random_range(BLOB_RADIUS[0]..=BLOB_RADIUS[1]);
        let th = rng.random_range(0.0..std::f64::consts::PI);
        let (s, c) = th.sin_cos();
        for y in 0..n {
            for x in 0..n {
                let (dx, dy) = (x as f64 + 0.5 - cx, y as f64 + 0.5 - cy);
                let (u, v) = (dx * c + dy * s, -dx * s + dy * c);
                if (u / a).powi(2) + (v / b).powi(2) <= 1.0 {
                    m[y * n + x] = true;
                }
            }
        }
    }
    m
}

impl SampleSource for ClsSource {
    type Sample = ClsSample;
    fn make(&self, i: u64) -> Result<ClsSample> {
        self.sample(i)
    }
    fn queue_len(&self) -> usize {
        self.queue
    }
}

/// The sidecar of a checkpoint: what the network is and how far it trained.
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct ClsMeta {
    pub config: ClsConfig,
    /// The object of each class (the last class, background, has none).
    pub obj_ids: Vec<u32>,
    pub objects: Vec<String>,
    pub seed: u64,
    pub step: u64,
    /// The schedule's span (the run's estimated end step).
    pub total_steps: u64,
    /// Share of the held-out crops classified right at the last validation.
    pub val_accuracy: Option<f64>,
    /// The same per class (objects, then background).
    pub val_class_accuracy: Vec<Option<f64>>,
    /// The hard negatives it trained with, if any.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub mined: Option<MinedInfo>,
}

/// Where a second look's mined negatives came from ([`super::mined`]).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct MinedInfo {
    /// The BOP dataset and split of the training images.
    pub dataset: String,
    /// The detections file.
    pub detections: String,
    /// Detections looked at, those on the background, and the negatives kept.
    pub detections_seen: usize,
    pub on_background: usize,
    pub negatives: usize,
    /// Detections that match an instance of one of the objects, kept as positives.
    #[serde(default)]
    pub positives: usize,
}

/// What a run did.
#[derive(Debug, Clone, Serialize)]
pub struct ClsReport {
    pub steps: u64,
    pub seconds: f64,
    pub stop: StopReason,
    /// Mean cross-entropy of the first and the last [`LOSS_WINDOW`] steps.
    pub first_loss: f64,
    pub last_loss: f64,
    pub val_accuracy: f64,
    pub val_class_accuracy: Vec<Option<f64>>,
    pub objects: Vec<String>,
    pub note: Option<String>,
}

/// Progress after a step.
#[derive(Debug, Clone, Copy)]
pub struct ClsProgress {
    pub step: u64,
    pub total: u64,
    pub loss: f64,
    pub val: Option<f64>,
    pub seconds_left: Option<f64>,
}

/// The trainer: network, optimiser, stream and held-out crops.
pub struct ClsTrainer {
    pub meta: ClsMeta,
    vm: VarMap,
    net: ClsNet,
    adam: Adam,
    stream: Stream<ClsSource>,
    val: Vec<ClsSample>,
}

impl ClsTrainer {
    pub fn new(
        cfg: &ClsConfig,
        models: &[ObjectModel],
        k: Intrinsics,
        backgrounds: Backgrounds,
        seed: u64,
    ) -> Result<Self> {
        Self::with_mined(cfg, models, k, backgrounds, seed, None)
    }

    /// [`Self::new`] with crops mined from the detector's own detections ([`super::mined`]):
    /// its negatives for `[train] mined_share` of the background samples, its positives for
    /// `mined_positive_share` of the object samples, and their record.
    pub fn with_mined(
        cfg: &ClsConfig,
        models: &[ObjectModel],
        k: Intrinsics,
        backgrounds: Backgrounds,
        seed: u64,
        mined: Option<(MinedCrops, MinedInfo)>,
    ) -> Result<Self> {
        let mut src = ClsSource::new(cfg, models, k, backgrounds, seed)?;
        let info = match mined {
            Some((m, info)) => {
                src = src
                    .with_negatives(m.negatives)?
                    .with_positives(m.positives)?;
                Some(info)
            }
            None => None,
        };
        let src = Arc::new(src);
        let classes = src.objects() + 1;
        let in_ch = MODALITY.channels();
        let vm = init_varmap(&cfg.net, in_ch, classes, seed)?;
        let net = ClsNet::from_varmap(&cfg.net, in_ch, classes, &vm)?;
        let t = &cfg.train;
        let adam = Adam::new(
            named_vars(&vm),
            AdamParams {
                lr: t.lr,
                ..Default::default()
            },
        );
        let val = (0..t.val_size as u64)
            .map(|i| src.validation_sample(i))
            .collect::<Result<Vec<_>>>()?;
        let stream = Stream::start(src, 0, worker_count(cfg.stream.workers));
        Ok(Self {
            meta: ClsMeta {
                config: cfg.clone(),
                obj_ids: models.iter().map(|m| m.id).collect(),
                objects: models.iter().map(|m| m.name.clone()).collect(),
                seed,
                step: 0,
                total_steps: t.steps,
                val_accuracy: None,
                val_class_accuracy: Vec::new(),
                mined: info,
            },
            vm,
            net,
            adam,
            stream,
            val,
        })
    }

    /// Classes (objects plus background).
    pub fn classes(&self) -> usize {
        self.meta.obj_ids.len() + 1
    }

    /// One step on the next batch of the stream at the scheduled rate for a run of `total`
    /// steps; the batch's mean cross-entropy.
    pub fn step(&mut self, total: u64) -> Result<f64> {
        let t = &self.meta.config.train;
        let lr = scheduled_lr(
            t.lr,
            LrSchedule::Cosine,
            t.warmup_steps,
            t.min_lr_factor,
            self.meta.step,
            total,
        );
        let batch = (0..t.batch_size)
            .map(|_| self.stream.take())
            .collect::<Result<Vec<_>>>()?;
        let c = self.classes();
        let w = 1.0 / batch.len() as f32;
        let mut onehot = vec![0f32; batch.len() * c];
        for (i, smp) in batch.iter().enumerate() {
            onehot[i * c + smp.label as usize] = w;
        }
        let onehot = Tensor::from_vec(onehot, (batch.len(), c), &Device::Cpu)?;
        let logits = self.net.forward(&self.inputs(&batch)?)?;
        let lsm = candle_nn::ops::log_softmax(&logits, 1)?;
        let loss = (lsm * onehot)?.sum_all()?.neg()?;
        let v = loss.to_scalar::<f32>()? as f64;
        if !v.is_finite() {
            bail!(
                "the second look's loss is {v} at step {}: lower [train] lr",
                self.meta.step
            );
        }
        self.adam.params.lr = lr;
        let grads = loss.backward()?;
        self.adam.step(&grads)?;
        self.meta.step += 1;
        Ok(v)
    }

    /// The crops of `samples` as one `[N, 3, S, S]` input.
    fn inputs(&self, samples: &[ClsSample]) -> Result<Tensor> {
        let s = self.meta.config.net.input_size;
        let mut x = Vec::with_capacity(samples.len() * 3 * s * s);
        for smp in samples {
            x.extend_from_slice(&smp.input);
        }
        Ok(Tensor::from_vec(
            x,
            (samples.len(), MODALITY.channels(), s, s),
            &Device::Cpu,
        )?)
    }

    /// Share of the held-out crops classified right, overall and per class (objects, then
    /// background; `None` for a class without crops).
    pub fn validate(&self) -> Result<(f64, Vec<Option<f64>>)> {
        let c = self.classes();
        let (mut right, mut seen) = (vec![0usize; c], vec![0usize; c]);
        for chunk in self.val.chunks(VAL_CHUNK) {
            let logits = self.net.forward(&self.inputs(chunk)?)?.to_vec2::<f32>()?;
            for (row, s) in logits.iter().zip(chunk) {
                let best = argmax(row);
                seen[s.label as usize] += 1;
                right[s.label as usize] += (best == s.label as usize) as usize;
            }
        }
        let acc = right.iter().sum::<usize>() as f64 / seen.iter().sum::<usize>().max(1) as f64;
        let per = right
            .iter()
            .zip(&seen)
            .map(|(&r, &n)| (n > 0).then(|| r as f64 / n as f64))
            .collect();
        Ok((acc, per))
    }

    /// Writes the checkpoint set into `dir` (atomically, [`checkpoint::save`]).
    pub fn save(&self, dir: &Path) -> Result<()> {
        checkpoint::save(
            &checkpoint_paths(dir),
            &self.vm,
            &self.adam,
            &self.meta,
            self.meta.step,
        )
    }
}

/// Index of the largest value (the first of equals).
pub fn argmax(v: &[f32]) -> usize {
    let mut best = 0;
    for (i, &x) in v.iter().enumerate() {
        if x > v[best] {
            best = i;
        }
    }
    best
}

/// Trains until the budget is spent, validating every `val_every` steps and at the end, and
/// saves the checkpoint set into `dir` after each validation.
pub fn run(
    tr: &mut ClsTrainer,
    budget: Budget,
    dir: &Path,
    progress: &mut dyn FnMut(&ClsProgress),
) -> Result<ClsReport> {
    let t0 = Instant::now();
    let mut clock = BudgetClock::new(budget, tr.meta.step);
    let val_every = tr.meta.config.train.val_every;
    let mut losses = Vec::new();
    let mut val = None;
    let stop = loop {
        let loss = tr.step(clock.end_step().max(tr.meta.step + 1))?;
        losses.push(loss);
        let spent = t0.elapsed().as_secs_f64();
        let (stop, total) = clock.advance(tr.meta.step, spent);
        tr.meta.total_steps = total;
        if stop.is_some() || tr.meta.step.is_multiple_of(val_every) {
            let (acc, per) = tr.validate()?;
            tr.meta.val_accuracy = Some(acc);
            tr.meta.val_class_accuracy = per;
            val = Some(acc);
            tr.save(dir)?;
        }
        progress(&ClsProgress {
            step: tr.meta.step,
            total,
            loss,
            val,
            seconds_left: clock.seconds_left(spent),
        });
        if let Some(s) = stop {
            break s;
        }
    };
    let mean = |v: &[f64]| v.iter().sum::<f64>() / v.len().max(1) as f64;
    let w = LOSS_WINDOW.min(losses.len());
    let seconds = t0.elapsed().as_secs_f64();
    Ok(ClsReport {
        steps: tr.meta.step,
        seconds,
        stop,
        first_loss: mean(&losses[..w]),
        last_loss: mean(&losses[losses.len() - w..]),
        val_accuracy: tr.meta.val_accuracy.unwrap_or(0.0),
        val_class_accuracy: tr.meta.val_class_accuracy.clone(),
        objects: tr.meta.objects.clone(),
        note: clock.early_end_note(stop, tr.meta.step, seconds),
    })
}
