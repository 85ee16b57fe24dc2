//! Training and evaluation of the instance segmentation network: samples from a BOP dataset
//! (scene images) plus paste-on-background composites, Adam, box and mask AP at IoU 0.5 on
//! held-out images, atomic checkpoints and exact resume.

use std::path::{Path, PathBuf};
use std::sync::Arc;

use anyhow::{bail, Context, Result};
use candle_core::{Device, Tensor};
use image::RgbImage;
use rand::rngs::StdRng;
use rand::{Rng, SeedableRng};
use serde::Serialize;

use crate::base::mask::Mask;
use crate::data::augment::{paste_on_background, Cutout};
use crate::data::bop::BopDataset;
use crate::data::synth::procedural_texture;
pub use crate::eval::detection::{ap50, SegMetrics, SegVal, RECALL_MIN_VISIB};
use crate::nets::common::adam::{Adam, AdamParams};
use crate::nets::common::average::{self, Averaged};
use crate::nets::common::stream::{worker_count, Stream};
use crate::nets::seg::config::{
    colour_input, legacy_seg_paths, net_input, seg_paths, sidecar_takes_depth, SegCheckpointMeta,
    SegConfig,
};
use crate::nets::seg::decode::Instance;
pub use crate::nets::seg::loss::SegSample;
use crate::nets::seg::loss::{losses, SegTarget};
use crate::nets::seg::net::{build, init_varmap, SegNet, StyleMix};
use crate::nets::seg::stream::SegGenerator;

/// Instances with fewer visible pixels are not GT targets.
pub const MIN_INSTANCE_PIXELS: usize = 60;

/// The losses of one training step.
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct SegLosses {
    /// The weighted sum that is minimised.
    pub total: f64,
    /// Centre heatmap focal loss.
    pub heat: f64,
    /// Box size and offset L1.
    pub reg: f64,
    /// Mask binary cross-entropy.
    pub mask: f64,
    /// RoI classifier cross-entropy (0 without one).
    pub cls: f64,
}

impl SegLosses {
    /// All NaN: no step taken yet.
    pub const NONE: Self = Self {
        total: f64::NAN,
        heat: f64::NAN,
        reg: f64::NAN,
        mask: f64::NAN,
        cls: f64::NAN,
    };
}

fn target_of(mask: &Mask, class: usize, w: usize, h: usize) -> Option<SegTarget> {
    let (mw, mh) = (mask.width as f64, mask.height as f64);
    let mut m = vec![false; w * h];
    let (mut x0, mut y0, mut x1, mut y1) = (f32::MAX, f32::MAX, f32::MIN, f32::MIN);
    for y in 0..h {
        for x in 0..w {
            let sx = (((x as f64 + 0.5) * mw / w as f64) as u32).min(mask.width - 1);
            let sy = (((y as f64 + 0.5) * mh / h as f64) as u32).min(mask.height - 1);
            if mask.get(sx, sy) {
                m[y * w + x] = true;
                x0 = x0.min(x as f32);
                y0 = y0.min(y as f32);
                x1 = x1.max(x as f32 + 1.0);
                y1 = y1.max(y as f32 + 1.0);
            }
        }
    }
    (x1 > x0).then_some(SegTarget {
        class,
        bbox: [x0, y0, x1, y1],
        mask: m,
    })
}

/// Prepares the training pool and validation images of a dataset.
pub fn prepare(
    ds: &BopDataset,
    obj_ids: &[u32],
    cfg: &SegConfig,
    seed: u64,
) -> Result<(Vec<SegSample>, Vec<SegVal>)> {
    let (w, h) = (cfg.net.input_width, cfg.net.input_height);
    let mut rng = StdRng::seed_from_u64(seed);
    let mut train = Vec::new();
    let mut val = Vec::new();
    let mut cutouts = Vec::new();
    for s in &ds.scenes {
        let ids = s.image_ids();
        let cut = ((ids.len() as f64) * (1.0 - cfg.train.val_fraction)).ceil() as usize;
        for (pos, &im) in ids.iter().enumerate() {
            let is_val =
                pos >= cut.min(ids.len().saturating_sub(1)).max(1) && cfg.train.val_fraction > 0.0;
            if !is_val && train.len() >= cfg.train.pool_size {
                continue;
            }
            if is_val && val.len() >= cfg.train.val_images {
                continue;
            }
            let frame = s.load_frame(im)?;
            if cfg.net.depth && frame.depth.is_none() {
                bail!(
                    "{}: image {im} has no depth, and the segmentation network takes depth ([net] depth = true)",
                    s.dir.display()
                );
            }
            let mut gts = Vec::new();
            let mut visib = Vec::new();
            for (cls, m, vf) in instances(s, im, |id| obj_ids.iter().position(|&o| o == id))? {
                if !is_val && vf.is_some_and(|v| v > 0.8) {
                    if let Some(c) =
                        Cutout::from_instance(&frame, &m, cls as u32, MIN_INSTANCE_PIXELS)
                    {
                        cutouts.push(c);
                    }
                }
                visib.push(vf.unwrap_or(1.0));
                gts.push((cls, m));
            }
            if is_val {
                val.push(SegVal {
                    rgb: frame.rgb,
                    depth: frame.depth,
                    gts,
                    visib,
                });
            } else {
                let targets = gts
                    .iter()
                    .filter_map(|(c, m)| target_of(m, *c, w, h))
                    .collect();
                let input = net_input(&cfg.net, &frame.rgb, frame.depth.as_deref(), w, h)
                    .with_context(|| format!("{}: image {im}", s.dir.display()))?;
                train.push(SegSample { input, targets });
            }
        }
    }
    if train.is_empty() {
        bail!("no training images in {}", ds.root.display());
    }
    let n_paste = (train.len() as f64 * cfg.train.paste_fraction
        / (1.0 - cfg.train.paste_fraction).max(1e-3))
    .round() as usize;
    let (fw, fh) = ds.scenes[0]
        .load_frame(ds.scenes[0].image_ids()[0])?
        .rgb
        .dimensions();
    // The composites have no depth: a depth network learns from the stream's scenes instead.
    for _ in 0..n_paste.min(4 * cfg.train.pool_size) {
        if cutouts.is_empty() || cfg.net.depth {
            break;
        }
        let bg = procedural_texture(fw, fh, &mut rng);
        let s = paste_on_background(
            bg,
            &cutouts,
            cfg.train.paste_objects,
            (0.7, 1.3),
            MIN_INSTANCE_PIXELS,
            &mut rng,
        );
        let targets = s
            .masks
            .iter()
            .zip(&s.obj_ids)
            .filter_map(|(m, &c)| target_of(m, c as usize, w, h))
            .collect();
        train.push(SegSample {
            input: colour_input(&cfg.net, &s.rgb, w, h),
            targets,
        });
    }
    Ok((train, val))
}

/// The GT instances of image `im` that count as targets: (class, visible mask, visible
/// fraction when `scene_gt_info.json` gives one) of each instance whose object `class_of`
/// maps to a class and whose visible mask has at least [`MIN_INSTANCE_PIXELS`] pixels.
fn instances(
    s: &crate::data::bop::BopScene,
    im: u32,
    class_of: impl Fn(u32) -> Option<usize>,
) -> Result<Vec<(usize, Mask, Option<f64>)>> {
    let mut out = Vec::new();
    for (gi, g) in
        s.gt.get(&im)
            .map(|v| v.as_slice())
            .unwrap_or(&[])
            .iter()
            .enumerate()
    {
        let Some(c) = class_of(g.obj_id) else {
            continue;
        };
        let m = s.load_mask(im, gi, true)?;
        if m.count() >= MIN_INSTANCE_PIXELS {
            out.push((c, m, s.info(im, gi).map(|i| i.visib_fract)));
        }
    }
    Ok(out)
}

/// Every image of a dataset with its GT instances of `obj_ids` (in class order), for held-out
/// validation on another dataset; `max_images` caps the count. The dataset's models must be
/// the same objects (names and diameters within 1%) where it has them.
pub fn val_images(
    ds: &BopDataset,
    models: &[&crate::base::object::ObjectModel],
    max_images: usize,
) -> Result<Vec<SegVal>> {
    if let Ok(theirs) = ds.models() {
        for m in models {
            if let Some(t) = theirs.iter().find(|t| t.id == m.id) {
                let (a, b) = (t.diameter(), m.diameter());
                if (a - b).abs() > 0.01 * a.max(b) {
                    bail!(
                        "{}: object id {} is '{}' (diameter {a:.1} mm), not '{}' ({b:.1} mm)",
                        ds.root.display(),
                        m.id,
                        t.name,
                        m.name
                    );
                }
            }
        }
    }
    let mut out = Vec::new();
    for (si, im) in ds.images().into_iter().take(max_images) {
        let s = &ds.scenes[si];
        let frame = s.load_frame(im)?;
        let (mut gts, mut visib) = (Vec::new(), Vec::new());
        for (c, m, vf) in instances(s, im, |id| models.iter().position(|m| m.id == id))? {
            gts.push((c, m));
            visib.push(vf.unwrap_or(1.0));
        }
        out.push(SegVal {
            rgb: frame.rgb,
            depth: frame.depth,
            gts,
            visib,
        });
    }
    if out.iter().all(|v| v.gts.is_empty()) {
        bail!(
            "{}: no instance of the trained objects to validate on",
            ds.root.display()
        );
    }
    Ok(out)
}

/// Writes into `out` a copy of the segmentation checkpoint set in `dir` (depth input
/// `depth`) whose weights are the uniform mean of its run's snapshots of steps `from_step`
/// to `to_step` (`train.average_from`'s averaging, for any window after the run); the
/// optimiser state and the sidecar are the set's, the sidecar recording the window. The copy
/// is for inference: it has no snapshots of its own to resume from.
pub fn write_averaged_set(
    dir: &Path,
    depth: bool,
    from_step: u64,
    to_step: u64,
    out: &Path,
) -> Result<Averaged> {
    use crate::nets::common::checkpoint::{self, CheckpointSet, StopAfter};
    let paths = seg_paths(dir, depth);
    let mut meta: SegCheckpointMeta = checkpoint::open_set(&paths, |m: &SegCheckpointMeta| m.step)?;
    let (files, info) = average::window(&average::snapshot_dir(&paths.0), from_step, to_step)?;
    let mean = average::mean_of(&files)?;
    // The layout check: the mean must fit the network the sidecar describes.
    let vm = init_varmap(&meta.config.net, meta.obj_ids.len(), 0)?;
    average::set_weights(&vm, &mean)?;
    let weights = checkpoint::varmap_bytes(&vm)?;
    let optim =
        std::fs::read(&paths.2).with_context(|| format!("reading {}", paths.2.display()))?;
    meta.averaged = Some(info);
    let sidecar = serde_json::to_string_pretty(&meta)?.into_bytes();
    let set = CheckpointSet::new(&seg_paths(out, depth));
    checkpoint::write_set(
        &set,
        &[weights, optim, sidecar],
        meta.step,
        StopAfter::Never,
    )?;
    Ok(info)
}

/// Tolerance of [`pool_images_before`]'s floor, so that a share that is a multiple of
/// 1 / batch (0.25 at batch 4) gives the same count every step despite rounding.
const POOL_SHARE_EPS: f64 = 1e-9;

/// Pool images in the batches of steps `0 .. step` at `batch` images per step, `ratio` of them
/// from the pool: ⌊step · batch · ratio⌋, so the pool's share of the images is `ratio` over the
/// run whatever the batch size (0.1 at batch 4: one pool image in the batches of 2.5 steps),
/// not rounded to a whole number per batch. `ratio` is clamped to [0, 1]. A multiple of
/// 1 / batch gives the same count in every batch (0.25 at batch 4: one).
pub fn pool_images_before(step: u64, batch: usize, ratio: f64) -> u64 {
    // With r ≤ 1 the floor is at most step · batch: never more than the batches hold.
    let r = ratio.clamp(0.0, 1.0);
    (step as f64 * batch as f64 * r + POOL_SHARE_EPS).floor() as u64
}

pub struct SegTrainer {
    pub meta: SegCheckpointMeta,
    pub varmap: candle_nn::VarMap,
    pub net: SegNet,
    pub adam: Adam,
    pub pool: Vec<SegSample>,
    pub val: Vec<SegVal>,
    /// Held-out images of another dataset (`--val-dataset`).
    pub ood: Vec<SegVal>,
    gen: Option<Arc<SegGenerator>>,
    stream: Option<Stream<SegGenerator>>,
}

impl SegTrainer {
    pub fn new(
        cfg: SegConfig,
        obj_ids: Vec<u32>,
        names: Vec<String>,
        pool: Vec<SegSample>,
        val: Vec<SegVal>,
        seed: u64,
    ) -> Result<Self> {
        cfg.net.validate().map_err(anyhow::Error::msg)?;
        let varmap = init_varmap(&cfg.net, obj_ids.len(), seed)?;
        let net = build(&cfg.net, obj_ids.len(), &varmap)?;
        let vars = crate::nets::common::adam::named_vars(&varmap);
        let adam = Adam::new(
            vars,
            AdamParams {
                lr: cfg.train.lr,
                ..Default::default()
            },
        );
        let total_steps = cfg.train.steps;
        let meta = SegCheckpointMeta {
            obj_ids,
            names,
            config: cfg,
            step: 0,
            seed,
            history: Vec::new(),
            history_ood: Vec::new(),
            total_steps,
            averaged: None,
        };
        Ok(Self {
            meta,
            varmap,
            net,
            adam,
            pool,
            val,
            ood: Vec::new(),
            gen: None,
            stream: None,
        })
    }

    /// Trains on `gen`'s stream (mixed with the pool at the config's `dataset_ratio`).
    pub fn with_stream(mut self, gen: SegGenerator) -> Self {
        self.gen = Some(Arc::new(gen));
        self
    }

    /// Pool images in the batches of steps `0 .. step`: none without a pool, all of them without
    /// a stream, else the config's `dataset_ratio` of them (see [`pool_images_before`]).
    fn pool_before(&self, step: u64) -> u64 {
        let b = self.meta.config.train.batch_size;
        match (&self.gen, self.pool.is_empty()) {
            (None, _) => step * b as u64,
            (Some(_), true) => 0,
            (Some(_), false) => pool_images_before(step, b, self.meta.config.stream.dataset_ratio),
        }
    }

    /// One step; returns its losses.
    pub fn step(&mut self) -> Result<SegLosses> {
        let t = self.meta.step;
        let mut rng =
            StdRng::seed_from_u64(self.meta.seed ^ t.wrapping_mul(0x9E37_79B9_7F4A_7C15) ^ 0x5E6);
        let b = self.meta.config.train.batch_size;
        // The pool's share of this step's batch, and where in the stream it starts.
        let (p0, p1) = (self.pool_before(t), self.pool_before(t + 1));
        let ns = b - (p1 - p0) as usize;
        let (w, h) = (
            self.meta.config.net.input_width,
            self.meta.config.net.input_height,
        );
        // Stream images t·b − p0 … t·b − p0 + ns − 1 (every stream image once, in order), then
        // pool images drawn by the step's generator.
        let mut samples: Vec<SegSample> = Vec::with_capacity(b);
        if ns > 0 {
            let pos = t * b as u64 - p0;
            if self.stream.as_ref().map(|s| s.position()) != Some(pos) {
                let g = self
                    .gen
                    .clone()
                    .expect("stream images in a batch need a generator");
                let workers = worker_count(self.meta.config.stream.workers);
                self.stream = Some(Stream::start(g, pos, workers));
            }
            let st = self.stream.as_mut().expect("started");
            crate::nets::common::ops::timed("stream", || -> Result<()> {
                for _ in 0..ns {
                    samples.push(st.take()?);
                }
                Ok(())
            })?;
        }
        for _ in ns..b {
            samples.push(self.pool[rng.random_range(0..self.pool.len())].clone());
        }
        let x: Vec<f32> = samples
            .iter()
            .flat_map(|s| s.input.iter().cloned())
            .collect();
        let c = self.meta.config.net.in_channels();
        let x = Tensor::from_vec(x, (b, c, h, w), &Device::Cpu)?;
        let targets: Vec<Vec<SegTarget>> = samples.into_iter().map(|s| s.targets).collect();
        let tc = &self.meta.config.train;
        // Drawn only when on, so that a run without it draws what it drew before.
        let mix = (tc.mixstyle_prob > 0.0 && rng.random::<f64>() < tc.mixstyle_prob)
            .then(|| StyleMix::draw(b, tc.mixstyle_alpha, &mut rng));
        let lt = crate::nets::common::ops::timed("forward", || {
            losses(&self.net, &x, &targets, mix.as_ref(), &mut rng)
        })?;
        let span = if self.meta.total_steps > 0 {
            self.meta.total_steps
        } else {
            tc.steps
        };
        self.adam.params.lr = tc.lr_at(t, span);
        let total = (((&lt.heat + (&lt.reg * tc.reg_weight)?)? + (&lt.mask * tc.mask_weight)?)?
            + (&lt.cls * tc.cls_weight)?)?;
        let sc = |t: &Tensor| -> Result<f64> { Ok(t.to_scalar::<f32>()? as f64) };
        let v = SegLosses {
            total: sc(&total)?,
            heat: sc(&lt.heat)?,
            reg: sc(&lt.reg)?,
            mask: sc(&lt.mask)?,
            cls: sc(&lt.cls)?,
        };
        if !v.total.is_finite() {
            bail!("segmentation training diverged at step {t}");
        }
        let g = crate::nets::common::ops::timed("backward", || total.backward())?;
        self.adam.step(&g)?;
        self.meta.step += 1;
        Ok(v)
    }

    pub fn predict(&self, rgb: &RgbImage, depth: Option<&[f32]>) -> Result<Vec<Instance>> {
        crate::nets::seg::predict::predict(&self.net, &self.meta.config, rgb, depth)
    }

    /// Box and mask AP@0.5 and recall on the held-out images of the training dataset, as
    /// they are (the images training sees are never decoded).
    pub fn validate(&self) -> Result<Option<SegMetrics>> {
        self.validate_on(&self.val, 1.0)
    }

    /// Box and mask AP@0.5 and recall on the other dataset's images (`None` without one),
    /// decoded by the config's `infer_gamma` as at inference.
    pub fn validate_ood(&self) -> Result<Option<SegMetrics>> {
        self.validate_on(&self.ood, self.meta.config.train.infer_gamma)
    }

    fn validate_on(&self, set: &[SegVal], gamma: f32) -> Result<Option<SegMetrics>> {
        if set.is_empty() {
            return Ok(None);
        }
        let preds = set
            .iter()
            .map(|v| {
                crate::nets::seg::predict::predict_decoded(
                    &self.net,
                    &self.meta.config,
                    &v.rgb,
                    v.depth.as_deref(),
                    gamma,
                )
            })
            .collect::<Result<Vec<_>>>()?;
        Ok(Some(ap50(&preds, set, self.meta.obj_ids.len())))
    }

    /// The set this trainer writes in `dir`.
    pub fn paths(&self, dir: &Path) -> (PathBuf, PathBuf, PathBuf) {
        seg_paths(dir, self.meta.config.net.depth)
    }

    /// Whether `dir` holds a set this trainer can resume (its own, or an earlier ipose's
    /// `segnet.*` of the same kind).
    pub fn can_resume(&self, dir: &Path) -> bool {
        self.resume_paths(dir).is_some()
    }

    fn resume_paths(&self, dir: &Path) -> Option<(PathBuf, PathBuf, PathBuf)> {
        let own = self.paths(dir);
        if own.0.exists() {
            return Some(own);
        }
        let old = legacy_seg_paths(dir);
        (old.0.exists() && sidecar_takes_depth(&old.1) == self.meta.config.net.depth).then_some(old)
    }

    /// The folder of this trainer's weight snapshots beside its set in `dir`.
    pub fn snapshot_dir(&self, dir: &Path) -> PathBuf {
        average::snapshot_dir(&self.paths(dir).0)
    }

    /// Writes the current weights as the snapshot of the current step.
    pub fn write_snapshot(&self, dir: &Path) -> Result<PathBuf> {
        average::write_snapshot(&self.varmap, &self.snapshot_dir(dir), self.meta.step)
    }

    /// Replaces the weights by the uniform mean of the snapshots from `from_step` to the
    /// current step, the current weights written as the last snapshot first.
    pub fn average_snapshots(&mut self, dir: &Path, from_step: u64) -> Result<Averaged> {
        let sd = self.snapshot_dir(dir);
        if !average::snapshot_path(&sd, self.meta.step).exists() {
            self.write_snapshot(dir)?;
        }
        let (paths, info) = average::window(&sd, from_step, self.meta.step)?;
        let mean = average::mean_of(&paths)?;
        average::set_weights(&self.varmap, &mean)?;
        self.meta.averaged = Some(info);
        Ok(info)
    }

    pub fn save(&self, dir: &Path) -> Result<()> {
        crate::nets::common::checkpoint::save(
            &self.paths(dir),
            &self.varmap,
            &self.adam,
            &self.meta,
            self.meta.step,
        )
    }

    pub fn resume(&mut self, dir: &Path) -> Result<()> {
        let paths = self.resume_paths(dir).ok_or_else(|| {
            anyhow::anyhow!(
                "no segmentation checkpoint to resume in {} ({})",
                dir.display(),
                self.paths(dir).0.display()
            )
        })?;
        let meta: SegCheckpointMeta =
            crate::nets::common::checkpoint::open_set(&paths, |m: &SegCheckpointMeta| m.step)?;
        let (w, j, o) = paths;
        if meta.config.net != self.meta.config.net || meta.obj_ids != self.meta.obj_ids {
            bail!(
                "{}: checkpoint network or classes differ from the current run",
                j.display()
            );
        }
        // An averaged network's raw weights, which the optimiser state belongs to, are its
        // run's last snapshot.
        let raw = match meta.averaged {
            Some(_) => {
                let p = average::snapshot_path(&self.snapshot_dir(dir), meta.step);
                if !p.exists() {
                    bail!(
                        "{}: the weights are averaged (train.average_from) and the raw weights \
                         of step {} to resume from are missing ({})",
                        j.display(),
                        meta.step,
                        p.display()
                    );
                }
                p
            }
            None => w,
        };
        crate::nets::common::checkpoint::load_weights(&mut self.varmap, &raw)?;
        self.adam.load(&o)?;
        self.meta.step = meta.step;
        self.meta.history = meta.history;
        self.meta.history_ood = meta.history_ood;
        if meta.total_steps > 0 {
            self.meta.total_steps = meta.total_steps;
        }
        self.stream = None;
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::pool_images_before;

    /// Pool images in the batch of each of the first `steps` steps.
    fn per_step(steps: u64, batch: usize, ratio: f64) -> Vec<u64> {
        (0..steps)
            .map(|t| pool_images_before(t + 1, batch, ratio) - pool_images_before(t, batch, ratio))
            .collect()
    }

    #[test]
    fn a_multiple_of_one_over_the_batch_gives_the_same_count_every_step() {
        assert!(per_step(1000, 4, 0.25).iter().all(|&n| n == 1));
        assert!(per_step(1000, 4, 0.75).iter().all(|&n| n == 3));
        assert!(per_step(1000, 4, 0.0).iter().all(|&n| n == 0));
        assert!(per_step(1000, 4, 1.0).iter().all(|&n| n == 4));
        assert!(per_step(1000, 10, 0.3).iter().all(|&n| n == 3));
    }

    #[test]
    fn a_share_below_one_over_the_batch_is_kept_over_the_run() {
        // 0.1 at batch 4 once rounded to no pool image at all.
        let n = per_step(1000, 4, 0.1);
        assert_eq!(n.iter().sum::<u64>(), 400);
        assert!(n.iter().all(|&k| k <= 1));
        // Never more than the batch, and a ratio out of range is clamped.
        assert_eq!(pool_images_before(7, 4, 1.5), 28);
        assert_eq!(pool_images_before(7, 4, -0.5), 0);
        let third: u64 = per_step(999, 4, 1.0 / 3.0).iter().sum();
        assert_eq!(third, 1332);
    }
}
