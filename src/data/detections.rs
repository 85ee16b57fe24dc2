//! Detections exchanged with other tools, in the format of the BOP default detections
//! (`bop23_default_detections_for_task4` and later): a JSON list of
//! `{scene_id, image_id, category_id, score, bbox: [x, y, w, h], segmentation: COCO RLE,
//! time}`, `category_id` being the BOP object id and `time` the image's detection time in
//! seconds. Read with every entry checked (an error names the file and the entry); written
//! atomically, masks as compressed RLE strings.

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

use serde::{Deserialize, Serialize};
use thiserror::Error;

use crate::base::mask::Mask;
use crate::base::rle::RleJson;

#[derive(Debug, Error)]
pub enum DetectionsError {
    #[error("{path}: {err}")]
    Io {
        path: PathBuf,
        /// In the message, not a `source`, so that a printed error chain says it once.
        err: std::io::Error,
    },
    #[error("{path}: {msg}")]
    Invalid { path: PathBuf, msg: String },
}

/// One entry of a detections file.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct DetectionRecord {
    pub scene_id: u32,
    pub image_id: u32,
    /// BOP object id.
    pub category_id: u32,
    pub score: f64,
    /// `[x, y, w, h]` in pixels.
    pub bbox: [f64; 4],
    /// The instance mask; when absent the box is used as the mask.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub segmentation: Option<RleJson>,
    /// Detection time of the whole image, seconds (`-1` or absent: unknown).
    #[serde(default = "unknown_time")]
    pub time: f64,
}

fn unknown_time() -> f64 {
    -1.0
}

/// A decoded detection.
#[derive(Debug, Clone)]
pub struct ExternalDetection {
    pub obj_id: u32,
    pub score: f64,
    /// `[x0, y0, x1, y1]` in pixels.
    pub bbox: [f32; 4],
    pub mask: Mask,
}

/// A detection as [`DetectionSet`] holds it: the mask as its checked run lengths, decoded one
/// image at a time by [`DetectionSet::image`] (a file of 24 000 detections decoded at once
/// would take 7 GB at 640×480).
#[derive(Debug, Clone)]
pub struct StoredDetection {
    pub obj_id: u32,
    pub score: f64,
    /// `[x0, y0, x1, y1]` in pixels.
    pub bbox: [f32; 4],
    /// The mask's run lengths (they cover its size); `None` for a box-only entry.
    pub rle: Option<crate::base::rle::Rle>,
}

/// A detections file, checked and grouped by `(scene_id, image_id)`.
#[derive(Debug, Clone)]
pub struct DetectionSet {
    pub path: PathBuf,
    pub by_image: BTreeMap<(u32, u32), Vec<StoredDetection>>,
}

impl DetectionRecord {
    /// An entry for a detection with mask `mask`.
    pub fn new(
        scene_id: u32,
        image_id: u32,
        obj_id: u32,
        score: f64,
        mask: &Mask,
        time: f64,
    ) -> Self {
        let [x, y, w, h] = mask.bbox();
        Self {
            scene_id,
            image_id,
            category_id: obj_id,
            score,
            bbox: if x < 0 {
                [0.0; 4]
            } else {
                [x as f64, y as f64, w as f64, h as f64]
            },
            segmentation: Some(RleJson::from_mask(mask)),
            time,
        }
    }
}

impl DetectionSet {
    /// Reads a detections file and checks every entry (finite score and box, run lengths that
    /// cover their mask); the masks are decoded by [`Self::image`].
    pub fn load(path: &Path) -> Result<Self, DetectionsError> {
        let text = std::fs::read_to_string(path).map_err(|e| DetectionsError::Io {
            path: path.to_path_buf(),
            err: e,
        })?;
        let bad = |msg: String| DetectionsError::Invalid {
            path: path.to_path_buf(),
            msg,
        };
        let recs: Vec<DetectionRecord> = serde_json::from_str(&text)
            .map_err(|e| bad(format!("not a BOP detections list: {e}")))?;
        let mut by_image: BTreeMap<(u32, u32), Vec<StoredDetection>> = BTreeMap::new();
        for (i, r) in recs.iter().enumerate() {
            let what = format!(
                "entry {i} (scene {}, image {}, object {})",
                r.scene_id, r.image_id, r.category_id
            );
            if !r.score.is_finite() || r.bbox.iter().any(|v| !v.is_finite()) {
                return Err(bad(format!("{what}: score and bbox must be finite")));
            }
            if r.bbox[2] < 0.0 || r.bbox[3] < 0.0 {
                return Err(bad(format!("{what}: bbox has a negative size")));
            }
            let rle = match &r.segmentation {
                Some(s) => Some(s.to_rle().map_err(|e| bad(format!("{what}: {e}")))?),
                None => None,
            };
            let [x, y, w, h] = r.bbox;
            by_image
                .entry((r.scene_id, r.image_id))
                .or_default()
                .push(StoredDetection {
                    obj_id: r.category_id,
                    score: r.score,
                    bbox: [x as f32, y as f32, (x + w) as f32, (y + h) as f32],
                    rle,
                });
        }
        Ok(Self {
            path: path.to_path_buf(),
            by_image,
        })
    }

    /// The detections of one image, masks at `width × height` (a box-only entry becomes its
    /// box); a mask of another size is an error naming the file.
    pub fn image(
        &self,
        scene_id: u32,
        image_id: u32,
        width: u32,
        height: u32,
    ) -> Result<Vec<ExternalDetection>, DetectionsError> {
        let Some(v) = self.by_image.get(&(scene_id, image_id)) else {
            return Ok(Vec::new());
        };
        v.iter()
            .map(|d| {
                let mask = match &d.rle {
                    Some(r) if r.width != 0 || r.height != 0 => {
                        if r.width != width || r.height != height {
                            return Err(DetectionsError::Invalid {
                                path: self.path.clone(),
                                msg: format!(
                                    "scene {scene_id}, image {image_id}: a mask of {}×{} for an image of {width}×{height}",
                                    r.width, r.height
                                ),
                            });
                        }
                        crate::base::rle::decode(r).map_err(|e| DetectionsError::Invalid {
                            path: self.path.clone(),
                            msg: format!("scene {scene_id}, image {image_id}: {e}"),
                        })?
                    }
                    // A box-only entry (or an empty size): its box as the mask.
                    _ => {
                        let mut m = Mask::new(width, height);
                        let b = d.bbox;
                        m.fill_rect(
                            b[0].max(0.0) as i64,
                            b[1].max(0.0) as i64,
                            b[2].ceil() as i64,
                            b[3].ceil() as i64,
                        );
                        m
                    }
                };
                Ok(ExternalDetection {
                    obj_id: d.obj_id,
                    score: d.score,
                    bbox: d.bbox,
                    mask,
                })
            })
            .collect()
    }
}

/// Writes a detections file atomically.
pub fn write_detections(path: &Path, recs: &[DetectionRecord]) -> Result<(), DetectionsError> {
    let text = serde_json::to_string(recs).map_err(|e| DetectionsError::Invalid {
        path: path.to_path_buf(),
        msg: e.to_string(),
    })?;
    crate::util::write_atomic(path, text.as_bytes()).map_err(|e| DetectionsError::Io {
        path: path.to_path_buf(),
        err: e,
    })
}
