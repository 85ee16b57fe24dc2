//! The pipeline's pluggable sources (the rows of the ablation) and how stage 1's masks are
//! assigned to GT instances for the evaluation.

use anyhow::{bail, Result};
use serde::{Deserialize, Serialize};

use crate::base::mask::Mask;
use crate::base::modality::Modality;
use crate::geometry::rgbd_pose::RgbdStages;
use crate::nets::seg::decode::Instance;

#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Serialize, Deserialize, clap::ValueEnum)]
#[serde(rename_all = "lowercase")]
pub enum SegSource {
    Gt,
    Box,
    Net,
    /// Masks from a BOP detections file ([`Pipeline::use_detections`]).
    Detections,
}

#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Serialize, Deserialize, clap::ValueEnum)]
#[serde(rename_all = "lowercase")]
pub enum CoordSource {
    Gt,
    Net,
}

/// RGB-D pose stages of the ablation.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Serialize, Deserialize, clap::ValueEnum)]
#[serde(rename_all = "lowercase")]
pub enum Stages {
    Ransac,
    Icp,
    Refine,
}

impl Stages {
    pub fn rgbd(self) -> RgbdStages {
        match self {
            Stages::Ransac => RgbdStages {
                icp: false,
                refine: false,
            },
            Stages::Icp => RgbdStages {
                icp: true,
                refine: false,
            },
            Stages::Refine => RgbdStages {
                icp: true,
                refine: true,
            },
        }
    }
    pub fn label(self) -> &'static str {
        match self {
            Stages::Ransac => "ransac",
            Stages::Icp => "+icp",
            Stages::Refine => "+refine",
        }
    }
}

impl SegSource {
    pub fn parse(s: &str) -> Option<Self> {
        match s {
            "gt" => Some(Self::Gt),
            "box" => Some(Self::Box),
            "net" => Some(Self::Net),
            "detections" => Some(Self::Detections),
            _ => None,
        }
    }
    pub fn name(self) -> &'static str {
        match self {
            Self::Gt => "gt",
            Self::Box => "box",
            Self::Net => "net",
            Self::Detections => "detections",
        }
    }
    /// Whether the masks come from a detector (assigned to GT instances by mask IoU).
    pub fn is_detector(self) -> bool {
        matches!(self, Self::Net | Self::Detections)
    }
}

impl CoordSource {
    pub fn parse(s: &str) -> Option<Self> {
        match s {
            "gt" => Some(Self::Gt),
            "net" => Some(Self::Net),
            _ => None,
        }
    }
    pub fn name(self) -> &'static str {
        match self {
            Self::Gt => "gt",
            Self::Net => "net",
        }
    }
}

/// One pipeline configuration (a row of the ablation).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Serialize, Deserialize)]
pub struct Variant {
    pub seg: SegSource,
    pub coords: CoordSource,
    pub modality: Modality,
    /// RGB-D only.
    pub stages: Stages,
}

impl Variant {
    pub fn label(&self) -> String {
        match self.modality {
            Modality::Rgb => format!("RGB seg={} coords={}", self.seg.name(), self.coords.name()),
            Modality::Rgbd => format!(
                "RGB-D seg={} coords={} {}",
                self.seg.name(),
                self.coords.name(),
                self.stages.label()
            ),
        }
    }
}

pub use crate::base::detection::MATCH_IOU;

/// Stage 1 for one GT instance: its mask under `seg` — the visible mask (`gt`), its box
/// (`box`), or the best-overlapping detection of its object (`net`, `None` when no detection
/// overlaps by [`MATCH_IOU`]), with that detection's index in `detections`.
pub fn instance_mask(
    seg: SegSource,
    detections: Option<&[(u32, Instance)]>,
    obj_id: u32,
    visib: &Mask,
    bbox_visib: [i64; 4],
) -> Result<Option<(Mask, Option<usize>)>> {
    match (seg, detections) {
        (s, Some(d)) if s.is_detector() => {
            Ok(match_detection(d, obj_id, visib, MATCH_IOU).map(|(m, _, i)| (m, Some(i))))
        }
        (s, None) if s.is_detector() => bail!(
            "segmentation source '{}' needs the frame's detections",
            s.name()
        ),
        _ => source_mask(seg, visib, bbox_visib).map(|m| Some((m, None))),
    }
}

/// The seed of the pose of detection `index` of an image whose seed is `image_seed`: the
/// evaluation and `ipose predict` draw the same hypotheses for the same detection.
pub fn detection_seed(image_seed: u64, index: usize) -> u64 {
    image_seed ^ (index as u64).wrapping_mul(0x9E37_79B9_7F4A_7C15)
}

/// The mask of a segmentation source for one GT instance.
pub fn source_mask(seg: SegSource, visib: &Mask, bbox_visib: [i64; 4]) -> Result<Mask> {
    match seg {
        SegSource::Gt => Ok(visib.clone()),
        SegSource::Box => {
            let mut m = Mask::new(visib.width, visib.height);
            let [x, y, w, h] = bbox_visib;
            if x >= 0 {
                m.fill_rect(x, y, x + w, y + h);
            }
            Ok(m)
        }
        SegSource::Net | SegSource::Detections => bail!(
            "segmentation source '{}' takes its masks from Pipeline::detections, not from the GT",
            seg.name()
        ),
    }
}

/// The detection of `obj_id` that best overlaps the GT visible mask (mask IoU ≥ `min_iou`), as
/// a mask with its IoU and its index: how a `net` segmentation is assigned to a GT instance
/// for scoring.
pub fn match_detection(
    dets: &[(u32, Instance)],
    obj_id: u32,
    visib: &Mask,
    min_iou: f64,
) -> Option<(Mask, f64, usize)> {
    let mut best: Option<(f64, usize)> = None;
    for (i, (id, d)) in dets.iter().enumerate() {
        if *id != obj_id || d.mask.len() != visib.data.len() {
            continue;
        }
        let iou = crate::base::mask::iou(&d.mask, &visib.data);
        if iou >= min_iou && best.map(|b| iou > b.0).unwrap_or(true) {
            best = Some((iou, i));
        }
    }
    best.map(|(iou, i)| {
        (
            Mask {
                width: visib.width,
                height: visib.height,
                data: dets[i].1.mask.clone(),
            },
            iou,
            i,
        )
    })
}
