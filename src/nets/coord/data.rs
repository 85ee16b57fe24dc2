//! Training and validation data of the coordinate network: samples, the fixed pool of
//! dataset crops, the stream's validation sets, out-of-domain crops, batching and the inlier
//! rate.

use std::sync::Arc;

use anyhow::{bail, Result};
use candle_core::{Device, Tensor};
use nalgebra::Point3;
use rand::rngs::StdRng;
use rand::{Rng, SeedableRng};

use crate::base::modality::Modality;
use crate::base::object::ObjectModel;
use crate::base::pose::Pose;
use crate::data::augment::{index_instances, load_instance, occlude, InstanceRef, OcclusionParams};
use crate::data::bop::BopDataset;
use crate::nets::coord::config::{CoordConfig, INLIER_MM, MAX_LOSS_SYMMETRIES};
use crate::nets::coord::crops::MIN_VISIBLE_PIXELS;
use crate::nets::coord::crops::{gt_coordinates, make_input, make_target, CoordNorm, CropWindow};
use crate::nets::coord::net::{symmetry_says_turned, SYMMETRY_HEAD_VARIANTS};
use crate::nets::coord::stream::Generator;
use crate::render::Renderer;

pub use crate::nets::coord::crops::CoordSample;

/// Symmetry transforms used by the loss (identity first).
pub fn loss_symmetries(model: &ObjectModel) -> Result<Vec<Pose>> {
    let all = model
        .info
        .symmetry_transforms()
        .map_err(|e| anyhow::anyhow!("object {}: {e}", model.name))?;
    if all.len() <= MAX_LOSS_SYMMETRIES {
        return Ok(all);
    }
    let step = all.len().div_ceil(MAX_LOSS_SYMMETRIES);
    Ok(all.into_iter().step_by(step).collect())
}

/// Splits the instances of one object into training and validation (the last
/// `val_fraction` of each scene's images).
pub fn split_instances(
    ds: &BopDataset,
    insts: &[InstanceRef],
    val_fraction: f64,
) -> (Vec<InstanceRef>, Vec<InstanceRef>) {
    let (mut tr, mut va) = (Vec::new(), Vec::new());
    for i in insts {
        let ids = ds.scenes[i.scene].image_ids();
        let cut = ((ids.len() as f64) * (1.0 - val_fraction)).ceil() as usize;
        let pos = ids.iter().position(|&x| x == i.im_id).unwrap_or(0);
        if pos >= cut.min(ids.len().saturating_sub(1)).max(1) && val_fraction > 0.0 {
            va.push(i.clone());
        } else {
            tr.push(i.clone());
        }
    }
    (tr, va)
}

/// Everything a pool needs to know.
pub struct PoolSpec<'a> {
    pub ds: &'a BopDataset,
    pub models: &'a [ObjectModel],
    pub model: &'a ObjectModel,
    pub index: &'a [InstanceRef],
    pub modality: Modality,
    pub size: usize,
    pub padding: f64,
    /// The input's mask as a plane, the crop not cut (`[net] mask_plane`).
    pub mask_plane: bool,
    pub syms: &'a [Pose],
    pub norm: CoordNorm,
}

impl<'a> PoolSpec<'a> {
    /// The crops of `model` as `cfg` takes them (network size, crop padding).
    pub fn new(
        ds: &'a BopDataset,
        models: &'a [ObjectModel],
        model: &'a ObjectModel,
        index: &'a [InstanceRef],
        modality: Modality,
        cfg: &CoordConfig,
        syms: &'a [Pose],
    ) -> Self {
        Self {
            ds,
            models,
            model,
            index,
            modality,
            size: cfg.net.input_size,
            padding: cfg.train.crop_padding,
            mask_plane: cfg.net.mask_plane,
            syms,
            norm: CoordNorm::of(model),
        }
    }
}

/// Prepares `n` crops cycling over `insts`, each augmented with probability `aug_prob`.
pub fn build_pool(
    spec: &PoolSpec,
    insts: &[InstanceRef],
    n: usize,
    aug_prob: f64,
    seed: u64,
) -> Result<Vec<CoordSample>> {
    let mut rng = StdRng::seed_from_u64(seed);
    let mut r = Renderer::new();
    let mut out = Vec::with_capacity(n);
    let usable: Vec<&InstanceRef> = insts
        .iter()
        .filter(|i| {
            i.px_count_all == 0
                || (i.px_count_all as f64 * i.visib_fract) as usize >= MIN_VISIBLE_PIXELS
        })
        .collect();
    if usable.is_empty() {
        bail!(
            "no instance of '{}' with at least {MIN_VISIBLE_PIXELS} visible pixels",
            spec.model.name
        );
    }
    let params = OcclusionParams::default();
    let mut k = 0usize;
    let mut misses = 0usize;
    while out.len() < n {
        let inst = usable[k % usable.len()];
        k += 1;
        let mut s = load_instance(spec.ds, inst)?;
        if aug_prob > 0.0 && rng.random::<f64>() < aug_prob {
            occlude(
                &mut s,
                inst,
                spec.ds,
                spec.index,
                spec.models,
                &params,
                &mut r,
                &mut rng,
            )?;
        }
        if s.mask_visib.count() < MIN_VISIBLE_PIXELS {
            misses += 1;
            if misses > 10 * n + 100 {
                bail!(
                    "could not prepare crops of '{}': masks too small",
                    spec.model.name
                );
            }
            continue;
        }
        let Some(win) = CropWindow::from_mask(&s.mask_visib, spec.padding) else {
            continue;
        };
        let input = make_input(
            &s.frame.rgb,
            s.frame.depth.as_deref(),
            Some(&s.mask_visib),
            &win,
            spec.size,
            spec.modality,
            spec.model.diameter(),
            spec.mask_plane,
        );
        let coords = gt_coordinates(spec.model, &inst.pose, &s.frame.k, &s.mask_visib, &mut r);
        let mut targets = Vec::with_capacity(spec.syms.len() * 3 * spec.size * spec.size);
        let mut mask = Vec::new();
        for sym in spec.syms {
            let inv = sym.inverse();
            let c: Vec<((u32, u32), Point3<f64>)> =
                coords.iter().map(|&(px, p)| (px, inv * p)).collect();
            let (t, m) = make_target(&c, &win, spec.size, &spec.norm);
            targets.extend(t);
            mask = m;
        }
        // The input mask is the visible mask itself: every pixel of it is the object.
        let fg = mask
            .iter()
            .map(|&m| if m > 0.5 { 1.0 } else { -1.0 })
            .collect();
        out.push(CoordSample {
            input,
            targets,
            mask,
            fg,
        });
    }
    Ok(out)
}

/// Appends the samples' inputs, targets and masks to `(input, targets, mask)`, sample after
/// sample (the layouts of [`batch_tensors`]).
pub fn stack_samples(samples: &[&CoordSample], out: &mut StackedBatch) {
    for smp in samples {
        out.0.extend_from_slice(&smp.input);
        out.1.extend_from_slice(&smp.targets);
        out.2.extend_from_slice(&smp.mask);
        out.3.extend_from_slice(&smp.fg);
    }
}

/// Stacked inputs, targets, masks and visible-mask targets of a batch ([`stack_samples`]).
pub type StackedBatch = (Vec<f32>, Vec<f32>, Vec<f32>, Vec<f32>);

/// Stacks samples into `(input [B,C,S,S], targets [B,K,3,S,S], mask [B,1,S,S])`.
pub fn batch_tensors(
    samples: &[&CoordSample],
    c: usize,
    k: usize,
    s: usize,
) -> Result<(Tensor, Tensor, Tensor)> {
    let b = samples.len();
    let mut flat = Default::default();
    stack_samples(samples, &mut flat);
    let (inp, tgt, msk, _) = flat;
    Ok((
        Tensor::from_vec(inp, (b, c, s, s), &Device::Cpu)?,
        Tensor::from_vec(tgt, (b, k, 3, s, s), &Device::Cpu)?,
        Tensor::from_vec(msk, (b, 1, s, s), &Device::Cpu)?,
    ))
}

/// Inlier rate (share of mask pixels within [`INLIER_MM`]) of predictions `[B,O,S,S]` (the
/// coordinates in channels 0–2) against the best symmetric target per sample.
pub fn inlier_rate(
    pred: &Tensor,
    samples: &[&CoordSample],
    norm: &CoordNorm,
    k: usize,
    s: usize,
) -> Result<(usize, usize)> {
    let oc = pred.dim(1)?;
    let p = pred.flatten_all()?.to_vec1::<f32>()?;
    let plane = s * s;
    let (mut inl, mut tot) = (0usize, 0usize);
    for (bi, smp) in samples.iter().enumerate() {
        let pb = &p[bi * oc * plane..(bi + 1) * oc * plane];
        let n = smp.mask.iter().filter(|&&m| m > 0.5).count();
        let mut best = 0usize;
        for kk in 0..k {
            let t = &smp.targets[kk * 3 * plane..(kk + 1) * 3 * plane];
            let mut c = 0usize;
            for o in 0..plane {
                if smp.mask[o] > 0.5 {
                    let pm = norm.denormalize(&[pb[o], pb[plane + o], pb[2 * plane + o]]);
                    let tm = norm.denormalize(&[t[o], t[plane + o], t[2 * plane + o]]);
                    let d2: f32 = (0..3).map(|a| (pm[a] - tm[a]).powi(2)).sum();
                    c += (d2 < INLIER_MM * INLIER_MM) as usize;
                }
            }
            best = best.max(c);
        }
        inl += best;
        tot += n;
    }
    Ok((inl, tot))
}

/// Symmetric variant hits of predictions `[B,O,S,S]` for an object with
/// [`SYMMETRY_HEAD_VARIANTS`] targets: a crop is a hit when its coordinates, turned by the
/// symmetry where the symmetry head (channel `symmetry`; none: never turned) says so over the
/// mask ([`symmetry_says_turned`], as stage 2 decides), are nearer (masked L1) the identity target
/// than the symmetric one, i.e. name the ground truth's variant. Returns (hits, crops with a
/// mask pixel); `None` for another number of targets.
pub fn variant_hits(
    pred: &Tensor,
    samples: &[&CoordSample],
    k: usize,
    s: usize,
    symmetry: Option<usize>,
) -> Result<Option<(usize, usize)>> {
    if k != SYMMETRY_HEAD_VARIANTS {
        return Ok(None);
    }
    let oc = pred.dim(1)?;
    let p = pred.flatten_all()?.to_vec1::<f32>()?;
    let plane = s * s;
    let (mut hits, mut tot) = (0usize, 0usize);
    for (bi, smp) in samples.iter().enumerate() {
        let pb = &p[bi * oc * plane..(bi + 1) * oc * plane];
        let on: Vec<usize> = (0..plane).filter(|&o| smp.mask[o] > 0.5).collect();
        if on.is_empty() {
            continue;
        }
        let dist = |kk: usize| -> f64 {
            let t = &smp.targets[kk * 3 * plane..(kk + 1) * 3 * plane];
            on.iter()
                .map(|&o| {
                    (0..3)
                        .map(|c| (pb[c * plane + o] - t[c * plane + o]).abs() as f64)
                        .sum::<f64>()
                })
                .sum()
        };
        let nearer_turned = dist(1) < dist(0);
        let turned = symmetry.is_some_and(|c| {
            let sum = on.iter().map(|&o| pb[c * plane + o] as f64).sum::<f64>();
            symmetry_says_turned(sum, on.len())
        });
        hits += (nearer_turned == turned) as usize;
        tot += 1;
    }
    Ok(Some((hits, tot)))
}

/// Prepared crops of one object: training pool, held-out validation crops (as they are, and
/// the same instances with the object-centric occlusion applied) and the number K of
/// symmetric targets per crop.
pub struct CoordPools {
    /// The fixed training pool (empty when training on a stream).
    pub train: Vec<CoordSample>,
    /// The sample stream's generator (training draws from it instead of the pool).
    pub stream: Option<Arc<Generator>>,
    pub val: Vec<CoordSample>,
    pub val_occluded: Vec<CoordSample>,
    /// Out-of-domain validation crops (another dataset; see [`ood_crops`]) and its occluded
    /// instances.
    pub ood: Vec<CoordSample>,
    pub ood_occluded: Vec<CoordSample>,
    pub k: usize,
}

/// Prepares the crops of an object from a dataset.
pub fn prepare_pools(
    ds: &BopDataset,
    models: &[ObjectModel],
    model: &ObjectModel,
    modality: Modality,
    cfg: &CoordConfig,
    seed: u64,
) -> Result<CoordPools> {
    let index = index_instances(ds, models);
    let mine: Vec<InstanceRef> = index
        .iter()
        .filter(|i| i.obj_id == model.id)
        .cloned()
        .collect();
    if mine.is_empty() {
        bail!("no instances of '{}' in {}", model.name, ds.root.display());
    }
    let (tr, va) = split_instances(ds, &mine, cfg.train.val_fraction);
    let syms = loss_symmetries(model)?;
    let spec = PoolSpec::new(ds, models, model, &index, modality, cfg, &syms);
    let prob = cfg.train.occlusion_prob();
    let pool = build_pool(
        &spec,
        if tr.is_empty() { &mine } else { &tr },
        cfg.train.pool_size,
        prob,
        seed,
    )?;
    let n_val = cfg.train.val_size.min(va.len());
    let (val, val_occluded) = if va.is_empty() {
        (Vec::new(), Vec::new())
    } else {
        let occ = if cfg.train.val_occluded {
            build_pool(&spec, &va, n_val, 1.0, seed ^ 2)?
        } else {
            Vec::new()
        };
        (build_pool(&spec, &va, n_val, 0.0, seed ^ 1)?, occ)
    };
    Ok(CoordPools {
        train: pool,
        stream: None,
        val,
        val_occluded,
        ood: Vec::new(),
        ood_occluded: Vec::new(),
        k: syms.len(),
    })
}

/// Validation crops from the stream's held-out seed domain: `n` clean and `n` occluded.
pub fn stream_pools(gen: Arc<Generator>, n: usize) -> Result<CoordPools> {
    let val = (0..n as u64)
        .map(|i| gen.validation_sample(i, false))
        .collect::<Result<Vec<_>>>()?;
    let val_occluded = (0..n as u64)
        .map(|i| gen.validation_sample(i, true))
        .collect::<Result<Vec<_>>>()?;
    let k = val
        .first()
        .map(|s| s.targets.len() / s.mask.len() / 3)
        .unwrap_or(1);
    Ok(CoordPools {
        train: Vec::new(),
        stream: Some(gen),
        val,
        val_occluded,
        ood: Vec::new(),
        ood_occluded: Vec::new(),
        k,
    })
}

/// Visible fraction under which a validation instance counts as occluded.
pub const OCCLUDED_VISIB: f64 = 0.8;

/// Out-of-domain validation crops of `model` from another dataset (cropped by their GT
/// visible masks, as the `gt` segmentation source does): every usable instance once, and the
/// subset less than [`OCCLUDED_VISIB`] visible. The dataset's models must use the same ids.
pub fn ood_crops(
    ds: &BopDataset,
    model: &ObjectModel,
    modality: Modality,
    cfg: &CoordConfig,
) -> Result<(Vec<CoordSample>, Vec<CoordSample>)> {
    let models = ds.models()?;
    if let Some(other) = models.iter().find(|m| m.id == model.id) {
        let generic = |n: &str| n.starts_with("obj_");
        let names_differ =
            other.name != model.name && !generic(&other.name) && !generic(&model.name);
        let rel = (other.diameter() - model.diameter()).abs() / model.diameter().max(1e-9);
        if names_differ || rel > 0.05 {
            bail!(
                "validation dataset {}: object id {} is '{}' (diameter {:.1} mm) there, not '{}' ({:.1} mm)",
                ds.root.display(),
                model.id,
                other.name,
                other.diameter(),
                model.name,
                model.diameter()
            );
        }
    }
    let index = index_instances(ds, &models);
    let usable: Vec<InstanceRef> = index
        .iter()
        .filter(|i| {
            i.obj_id == model.id
                && (i.px_count_all as f64 * i.visib_fract) as usize >= MIN_VISIBLE_PIXELS
        })
        .cloned()
        .collect();
    if usable.is_empty() {
        bail!(
            "validation dataset {}: no instance of '{}' (id {}) with at least {MIN_VISIBLE_PIXELS} visible pixels",
            ds.root.display(),
            model.name,
            model.id
        );
    }
    let syms = loss_symmetries(model)?;
    let spec = PoolSpec::new(ds, &models, model, &index, modality, cfg, &syms);
    let all = build_pool(&spec, &usable, usable.len(), 0.0, 0)?;
    let occ: Vec<InstanceRef> = usable
        .iter()
        .filter(|i| i.visib_fract < OCCLUDED_VISIB)
        .cloned()
        .collect();
    let occluded = if occ.is_empty() {
        Vec::new()
    } else {
        build_pool(&spec, &occ, occ.len(), 0.0, 0)?
    };
    Ok((all, occluded))
}
