//! BOP dataset format: reading and writing.
//!
//! Layout of one scene folder (`DATASET/SPLIT/{scene_id:06}/`):
//! `scene_camera.json` (`cam_K` row-major 3×3, `depth_scale`: depth PNG value × depth_scale =
//! mm), `scene_gt.json` (`obj_id`, `cam_R_m2c` row-major, `cam_t_m2c` mm), `scene_gt_info.json`
//! (`bbox_obj`/`bbox_visib` as [x, y, w, h], pixel counts, `visib_fract`), `rgb/` (png or jpg),
//! `depth/` (uint16 png), `mask/` and `mask_visib/` (`{im_id:06}_{gt_id:06}.png`, 0/255).
//! JSON keys are image ids as strings. Every error names the file and what is wrong.

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

use image::{ImageBuffer, Luma, RgbImage};
use serde::{Deserialize, Serialize};
use thiserror::Error;

use super::model_info::{load_models_dir, ObjectModel};
use crate::base::camera::Intrinsics;
pub use crate::base::mask::Mask;
use crate::base::pose::{pose_from_rt, pose_to_rt, Pose, RotationRepairs};
use crate::util::{save_png_atomic, write_atomic};

#[derive(Debug, Error)]
pub enum BopError {
    #[error("{path}: {err}")]
    Io {
        path: PathBuf,
        /// In the message, not a `source`, so that a printed error chain says it once.
        err: std::io::Error,
    },
    #[error("{path}: {msg}")]
    Invalid { path: PathBuf, msg: String },
}

impl BopError {
    fn invalid(path: &Path, msg: impl Into<String>) -> Self {
        BopError::Invalid {
            path: path.to_path_buf(),
            msg: msg.into(),
        }
    }
}

/// One image's camera (`scene_camera.json`).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct SceneCamera {
    #[serde(rename = "cam_K")]
    pub cam_k: [f64; 9],
    /// Depth PNG value × depth_scale = mm. Required when the scene has depth images (never
    /// assumed); NaN when absent in a scene without them.
    #[serde(default = "missing")]
    pub depth_scale: f64,
    #[serde(rename = "cam_R_w2c", default, skip_serializing_if = "Option::is_none")]
    pub cam_r_w2c: Option<[f64; 9]>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub cam_t_w2c: Option<[f64; 3]>,
}

fn missing() -> f64 {
    f64::NAN
}

/// One ground-truth instance (`scene_gt.json`).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct GtInstance {
    pub obj_id: u32,
    #[serde(rename = "cam_R_m2c")]
    pub cam_r_m2c: [f64; 9],
    pub cam_t_m2c: [f64; 3],
}

impl GtInstance {
    pub fn new(obj_id: u32, pose: &Pose) -> Self {
        let (r, t) = pose_to_rt(pose);
        Self {
            obj_id,
            cam_r_m2c: r,
            cam_t_m2c: t,
        }
    }
    pub fn pose(&self) -> Pose {
        pose_from_rt(&self.cam_r_m2c, &self.cam_t_m2c)
    }
}

/// One instance's visibility statistics (`scene_gt_info.json`).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct GtInfo {
    /// [x, y, w, h] of the full (unoccluded) mask; [-1, -1, -1, -1] when empty.
    pub bbox_obj: [i64; 4],
    /// [x, y, w, h] of the visible mask.
    pub bbox_visib: [i64; 4],
    pub px_count_all: u64,
    pub px_count_valid: u64,
    pub px_count_visib: u64,
    pub visib_fract: f64,
}

/// A loaded image with its camera.
#[derive(Debug, Clone)]
pub struct Frame {
    pub k: Intrinsics,
    pub rgb: RgbImage,
    /// Depth in mm (row-major, 0 = missing), if the scene has a depth folder.
    pub depth: Option<Vec<f32>>,
}

fn read_json<T: for<'de> Deserialize<'de>>(path: &Path) -> Result<T, BopError> {
    let text = std::fs::read_to_string(path).map_err(|e| BopError::Io {
        path: path.to_path_buf(),
        err: e,
    })?;
    serde_json::from_str(&text).map_err(|e| BopError::invalid(path, format!("bad JSON: {e}")))
}

fn write_json<T: Serialize>(path: &Path, v: &T) -> Result<(), BopError> {
    let text = serde_json::to_string_pretty(v).expect("serialisable");
    write_atomic(path, text.as_bytes()).map_err(|e| BopError::Io {
        path: path.to_path_buf(),
        err: e,
    })
}

fn keyed<T>(path: &Path, raw: BTreeMap<String, T>) -> Result<BTreeMap<u32, T>, BopError> {
    raw.into_iter()
        .map(|(k, v)| {
            k.parse::<u32>()
                .map(|id| (id, v))
                .map_err(|_| BopError::invalid(path, format!("key '{k}' is not an image id")))
        })
        .collect()
}

/// A depth image: a 16-bit single-channel PNG of `dims` (the colour image's size), as mm
/// (PNG value × `depth_scale`).
pub fn load_depth(path: &Path, depth_scale: f64, dims: (u32, u32)) -> Result<Vec<f32>, BopError> {
    let d16 = match load_image(path)? {
        image::DynamicImage::ImageLuma16(b) => b,
        other => {
            return Err(BopError::invalid(
                path,
                format!(
                    "depth must be a 16-bit single-channel PNG, found {:?}",
                    other.color()
                ),
            ))
        }
    };
    if d16.dimensions() != dims {
        return Err(BopError::invalid(
            path,
            format!(
                "depth is {:?}, colour image is {}×{}",
                d16.dimensions(),
                dims.0,
                dims.1
            ),
        ));
    }
    let s = depth_scale as f32;
    Ok(d16.into_raw().into_iter().map(|v| v as f32 * s).collect())
}

/// Loads an image file, with an error naming the file.
pub fn load_image(path: &Path) -> Result<image::DynamicImage, BopError> {
    let reader = image::ImageReader::open(path)
        .map_err(|e| BopError::Io {
            path: path.to_path_buf(),
            err: e,
        })?
        .with_guessed_format()
        .map_err(|e| BopError::Io {
            path: path.to_path_buf(),
            err: e,
        })?;
    reader
        .decode()
        .map_err(|e| BopError::invalid(path, format!("cannot decode image: {e}")))
}

/// One BOP scene folder.
#[derive(Debug, Clone)]
pub struct BopScene {
    pub dir: PathBuf,
    pub scene_id: u32,
    pub camera: BTreeMap<u32, SceneCamera>,
    pub gt: BTreeMap<u32, Vec<GtInstance>>,
    pub gt_info: Option<BTreeMap<u32, Vec<GtInfo>>>,
    /// The `scene_gt.json` rotations stored with few digits (BOP's published annotations),
    /// re-orthonormalised when a pose is built from them.
    pub rotation_repairs: RotationRepairs,
}

impl BopScene {
    pub fn load(dir: &Path) -> Result<Self, BopError> {
        let scene_id = dir
            .file_name()
            .and_then(|n| n.to_str())
            .and_then(|n| n.parse().ok())
            .ok_or_else(|| BopError::invalid(dir, "scene folder name is not a number"))?;
        let cam_path = dir.join("scene_camera.json");
        let camera: BTreeMap<u32, SceneCamera> = keyed(&cam_path, read_json(&cam_path)?)?;
        let has_depth = dir.join("depth").is_dir();
        for (id, c) in &camera {
            if c.depth_scale.is_nan() && has_depth {
                return Err(BopError::invalid(
                    &cam_path,
                    format!("image {id}: no depth_scale, and the scene has depth images (depth PNG × depth_scale = mm is never assumed)"),
                ));
            }
            if !c.depth_scale.is_nan() && (c.depth_scale.is_infinite() || c.depth_scale <= 0.0) {
                return Err(BopError::invalid(
                    &cam_path,
                    format!("image {id}: depth_scale {} is not positive", c.depth_scale),
                ));
            }
            if !(c.cam_k[0] > 0.0 && c.cam_k[4] > 0.0) {
                return Err(BopError::invalid(
                    &cam_path,
                    format!("image {id}: cam_K has non-positive focal lengths"),
                ));
            }
            if c.cam_k.iter().any(|v| !v.is_finite()) {
                return Err(BopError::invalid(
                    &cam_path,
                    format!("image {id}: cam_K has a non-finite value"),
                ));
            }
        }
        let gt_path = dir.join("scene_gt.json");
        let gt: BTreeMap<u32, Vec<GtInstance>> = if gt_path.exists() {
            keyed(&gt_path, read_json(&gt_path)?)?
        } else {
            BTreeMap::new()
        };
        let mut rotation_repairs = RotationRepairs::default();
        for (id, insts) in &gt {
            for (k, g) in insts.iter().enumerate() {
                let dev = crate::base::pose::check_rotation(&g.cam_r_m2c).map_err(|e| {
                    BopError::invalid(
                        &gt_path,
                        format!("image {id}, instance {k}: cam_R_m2c: {e}"),
                    )
                })?;
                rotation_repairs.record(dev);
                if g.cam_t_m2c.iter().any(|v| !v.is_finite()) || !(g.cam_t_m2c[2] > 0.0) {
                    return Err(BopError::invalid(
                        &gt_path,
                        format!(
                            "image {id}, instance {k}: cam_t_m2c {:?} is not a point in front of the camera (finite, z > 0 mm)",
                            g.cam_t_m2c
                        ),
                    ));
                }
            }
            if !camera.contains_key(id) {
                return Err(BopError::invalid(
                    &gt_path,
                    format!("image {id} has no entry in scene_camera.json"),
                ));
            }
        }
        let info_path = dir.join("scene_gt_info.json");
        let gt_info = if info_path.exists() {
            let m: BTreeMap<u32, Vec<GtInfo>> = keyed(&info_path, read_json(&info_path)?)?;
            for (id, v) in &m {
                let n = gt.get(id).map(|g| g.len()).unwrap_or(0);
                if v.len() != n {
                    return Err(BopError::invalid(
                        &info_path,
                        format!("image {id}: {} entries, scene_gt has {n}", v.len()),
                    ));
                }
                if let Some((k, g)) = v
                    .iter()
                    .enumerate()
                    .find(|(_, g)| !(0.0..=1.0).contains(&g.visib_fract))
                {
                    return Err(BopError::invalid(
                        &info_path,
                        format!(
                            "image {id}, instance {k}: visib_fract {} is not in [0, 1]",
                            g.visib_fract
                        ),
                    ));
                }
            }
            Some(m)
        } else {
            None
        };
        Ok(Self {
            dir: dir.to_path_buf(),
            scene_id,
            camera,
            gt,
            gt_info,
            rotation_repairs,
        })
    }

    pub fn image_ids(&self) -> Vec<u32> {
        self.camera.keys().cloned().collect()
    }

    fn rgb_path(&self, im_id: u32) -> Result<PathBuf, BopError> {
        for ext in ["png", "jpg", "jpeg"] {
            let p = self.dir.join("rgb").join(format!("{im_id:06}.{ext}"));
            if p.exists() {
                return Ok(p);
            }
        }
        let gray = self.dir.join("gray").join(format!("{im_id:06}.tif"));
        if gray.exists() {
            return Ok(gray);
        }
        Err(BopError::invalid(
            &self.dir.join("rgb"),
            format!("no image {im_id:06}.png or .jpg"),
        ))
    }

    /// Loads the colour image and (when present) the depth image in mm.
    pub fn load_frame(&self, im_id: u32) -> Result<Frame, BopError> {
        let cam = self.camera.get(&im_id).ok_or_else(|| {
            BopError::invalid(
                &self.dir.join("scene_camera.json"),
                format!("no image {im_id}"),
            )
        })?;
        let rgb_path = self.rgb_path(im_id)?;
        let rgb = load_image(&rgb_path)?.to_rgb8();
        let (w, h) = rgb.dimensions();
        let k = Intrinsics::from_k(&cam.cam_k, w, h);
        let dpath = self.dir.join("depth").join(format!("{im_id:06}.png"));
        let depth = if dpath.exists() {
            Some(load_depth(&dpath, cam.depth_scale, (w, h))?)
        } else {
            None
        };
        Ok(Frame { k, rgb, depth })
    }

    /// Loads `mask/` (full) or `mask_visib/` (visible) of instance `gt_id` in image `im_id`.
    pub fn load_mask(&self, im_id: u32, gt_id: usize, visib: bool) -> Result<Mask, BopError> {
        let folder = if visib { "mask_visib" } else { "mask" };
        let p = self
            .dir
            .join(folder)
            .join(format!("{im_id:06}_{gt_id:06}.png"));
        let img = load_image(&p)?.to_luma8();
        let (width, height) = img.dimensions();
        // A mask must cover its image pixel for pixel (else everything built on it misaligns).
        let rgb = self.rgb_path(im_id)?;
        let (w, h) =
            image::image_dimensions(&rgb).map_err(|e| BopError::invalid(&rgb, e.to_string()))?;
        if (width, height) != (w, h) {
            return Err(BopError::invalid(
                &p,
                format!(
                    "mask is {width}×{height}, its image {} is {w}×{h}",
                    rgb.display()
                ),
            ));
        }
        Ok(Mask {
            width,
            height,
            data: img.into_raw().into_iter().map(|v| v > 127).collect(),
        })
    }

    pub fn info(&self, im_id: u32, gt_id: usize) -> Option<&GtInfo> {
        self.gt_info.as_ref()?.get(&im_id)?.get(gt_id)
    }
}

/// A BOP dataset split: `ROOT/models/` and `ROOT/SPLIT/{scene:06}/`.
#[derive(Debug, Clone)]
pub struct BopDataset {
    pub root: PathBuf,
    pub split: String,
    pub scenes: Vec<BopScene>,
}

impl BopDataset {
    /// Opens `root/split`; `split` may also be the path of a single scene folder's parent.
    pub fn open(root: &Path, split: &str) -> Result<Self, BopError> {
        let sdir = root.join(split);
        let rd = std::fs::read_dir(&sdir).map_err(|e| BopError::Io {
            path: sdir.clone(),
            err: e,
        })?;
        let mut dirs: Vec<PathBuf> = rd
            .filter_map(|e| e.ok())
            .map(|e| e.path())
            .filter(|p| p.is_dir() && p.join("scene_camera.json").exists())
            .collect();
        dirs.sort();
        if dirs.is_empty() {
            return Err(BopError::invalid(
                &sdir,
                "no scene folders with a scene_camera.json",
            ));
        }
        let scenes = dirs
            .iter()
            .map(|d| BopScene::load(d))
            .collect::<Result<Vec<_>, _>>()?;
        Ok(Self {
            root: root.to_path_buf(),
            split: split.to_string(),
            scenes,
        })
    }

    /// One line per `scene_gt.json` whose rotations were re-orthonormalised (how many, the
    /// worst deviation), for a command to print once.
    pub fn notes(&self) -> Vec<String> {
        self.scenes
            .iter()
            .filter_map(|s| s.rotation_repairs.note(&s.dir.join("scene_gt.json")))
            .collect()
    }

    /// The models under `root/models`.
    pub fn models(&self) -> Result<Vec<ObjectModel>, BopError> {
        let d = self.root.join("models");
        load_models_dir(&d).map_err(|e| BopError::invalid(&d, e.to_string()))
    }

    /// All (scene index, image id) pairs.
    pub fn images(&self) -> Vec<(usize, u32)> {
        self.scenes
            .iter()
            .enumerate()
            .flat_map(|(si, s)| s.image_ids().into_iter().map(move |i| (si, i)))
            .collect()
    }
}

/// Writes one scene folder incrementally; the JSON files are rewritten atomically by
/// [`SceneWriter::flush`], so an interrupted run leaves consistent files.
#[derive(Debug)]
pub struct SceneWriter {
    pub dir: PathBuf,
    camera: BTreeMap<String, SceneCamera>,
    gt: BTreeMap<String, Vec<GtInstance>>,
    info: BTreeMap<String, Vec<GtInfo>>,
}

/// Everything about one written image.
pub struct ImageRecord<'a> {
    pub im_id: u32,
    pub camera: SceneCamera,
    pub rgb: &'a RgbImage,
    /// Depth in mm; written as uint16 = round(depth / depth_scale).
    pub depth: Option<&'a [f32]>,
    pub gt: Vec<GtInstance>,
    pub info: Vec<GtInfo>,
    pub masks: Vec<Mask>,
    pub masks_visib: Vec<Mask>,
}

impl SceneWriter {
    pub fn new(split_dir: &Path, scene_id: u32) -> Result<Self, BopError> {
        let dir = split_dir.join(format!("{scene_id:06}"));
        for sub in ["rgb", "depth", "mask", "mask_visib"] {
            let p = dir.join(sub);
            std::fs::create_dir_all(&p).map_err(|e| BopError::Io { path: p, err: e })?;
        }
        Ok(Self {
            dir,
            camera: BTreeMap::new(),
            gt: BTreeMap::new(),
            info: BTreeMap::new(),
        })
    }

    /// Writes the image files and records the annotations.
    pub fn add(&mut self, rec: ImageRecord) -> Result<(), BopError> {
        Self::write_files(&self.dir, &rec)?;
        self.record(rec);
        Ok(())
    }

    /// Records an image's annotations (its files written by [`SceneWriter::write_files`]).
    pub fn record(&mut self, rec: ImageRecord) {
        let id = rec.im_id.to_string();
        self.camera.insert(id.clone(), rec.camera);
        self.gt.insert(id.clone(), rec.gt);
        self.info.insert(id, rec.info);
    }

    /// Writes an image's PNGs (colour, depth, masks) into scene folder `dir`, atomically each;
    /// needs no lock on the writer, so threads can encode in parallel.
    pub fn write_files(dir: &Path, rec: &ImageRecord) -> Result<(), BopError> {
        let id = rec.im_id;
        let img_err = |p: &Path, e: anyhow::Error| BopError::invalid(p, e.to_string());
        let p = dir.join("rgb").join(format!("{id:06}.png"));
        save_png_atomic(&p, rec.rgb).map_err(|e| img_err(&p, e))?;
        if let Some(d) = rec.depth {
            let (w, h) = rec.rgb.dimensions();
            let s = rec.camera.depth_scale;
            let img: ImageBuffer<Luma<u16>, Vec<u16>> = ImageBuffer::from_fn(w, h, |x, y| {
                let v = d[(y * w + x) as usize] as f64 / s;
                Luma([v.round().clamp(0.0, u16::MAX as f64) as u16])
            });
            let p = dir.join("depth").join(format!("{id:06}.png"));
            save_png_atomic(&p, &img).map_err(|e| img_err(&p, e))?;
        }
        for (g, (m, mv)) in rec.masks.iter().zip(&rec.masks_visib).enumerate() {
            let p = dir.join("mask").join(format!("{id:06}_{g:06}.png"));
            save_png_atomic(&p, &m.to_image()).map_err(|e| img_err(&p, e))?;
            let p = dir.join("mask_visib").join(format!("{id:06}_{g:06}.png"));
            save_png_atomic(&p, &mv.to_image()).map_err(|e| img_err(&p, e))?;
        }
        Ok(())
    }

    /// Writes the three JSON files (atomically).
    pub fn flush(&self) -> Result<(), BopError> {
        write_json(&self.dir.join("scene_camera.json"), &sorted(&self.camera))?;
        write_json(&self.dir.join("scene_gt.json"), &sorted(&self.gt))?;
        write_json(&self.dir.join("scene_gt_info.json"), &sorted(&self.info))
    }
}

/// Re-keys by numeric order (BTreeMap<String> would order "10" before "2").
fn sorted<T: Serialize + Clone>(m: &BTreeMap<String, T>) -> serde_json::Value {
    let mut v: Vec<(u32, &T)> = m.iter().map(|(k, v)| (k.parse().unwrap_or(0), v)).collect();
    v.sort_by_key(|e| e.0);
    let mut obj = serde_json::Map::new();
    for (k, t) in v {
        obj.insert(
            k.to_string(),
            serde_json::to_value(t).expect("serialisable"),
        );
    }
    serde_json::Value::Object(obj)
}
