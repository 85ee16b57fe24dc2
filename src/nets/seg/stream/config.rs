//! Settings of the segmentation stream.

use serde::{Deserialize, Serialize};

use crate::data::appearance::{AppearanceConfig, DepthSensorConfig};
use crate::nets::common::look::{
    check_power, check_range, check_shade_gamma, check_view, LightRanges, DEFAULT_ALBEDO_JITTER,
};

use super::MAX_SENSOR_DEPTH_MM;

/// Default albedo power range of the segmentation stream: from sRGB-encoded (≈ 1/2.2) to
/// sRGB-decoded (2.2) colours, the two ways renderers and cameras commonly differ.
pub const SEG_ALBEDO_GAMMA: [f32; 2] = [0.4545, 2.2];
/// Most random distractor shapes (`distractor_shapes`; each is a mesh held in memory).
pub const MAX_DISTRACTOR_SHAPES: usize = 1024;
/// Settings of the segmentation stream (`[stream]` of `configs/segnet.toml`). Lengths in mm,
/// angles in degrees.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct SegStreamConfig {
    /// Train on the stream (`false`: only the dataset images and the fixed composites).
    pub enabled: bool,
    /// Generator threads (0 = one per two cores, at least one).
    pub workers: usize,
    /// Images generated ahead of the trainer.
    pub queue: usize,
    /// Share of the training images taken from the dataset's own images (when it has any),
    /// over the run: ⌊step · batch · ratio⌋ by any step (`nets::seg::train::pool_images_before`),
    /// so a share below 1 / batch still gives some. In [0, 1].
    pub dataset_ratio: f64,
    /// Target objects per image (inclusive range).
    pub objects: [usize; 2],
    /// Non-target distractor shapes per image (inclusive range).
    pub distractors: [usize; 2],
    /// Share of the distractors that wear a patch of a background photo (projected along
    /// the shape's dominant normal axis, at a random scale) instead of one flat colour:
    /// clutter as real scenes have it, textured like the backgrounds the targets stand on.
    pub distractor_photo_prob: f64,
    /// Random shapes added to the distractors (`data::builtin::random_shape`: superellipsoids
    /// from sharp-ridged to box-like, tapered, bent, bumped, 24–240 mm across), drawn once
    /// from the seed; the distractors of an image are picked among them and the built-in
    /// shapes' variants alike. 0: the built-in shapes only. Real clutter is not four shapes.
    pub distractor_shapes: usize,
    /// Share of pasted (objects over a photo) images; the rest are tabletop scenes.
    pub paste_prob: f64,
    /// Share of tabletop images where one object gets object-centric occluders.
    pub occlusion_prob: f64,
    /// Camera distance to the scene (tabletop: to the point looked at; pasted: each object's
    /// depth), drawn log-uniformly so that every apparent size is equally likely. The default
    /// is LM-O's test range (346–1500 mm, the BOP toolkit's dataset parameters).
    pub distance_mm: [f64; 2],
    pub elevation_deg: [f64; 2],
    /// In-plane camera roll: ±this.
    pub roll_deg: f64,
    /// Focal length factor (scale augmentation).
    pub focal_jitter: [f64; 2],
    /// Principal point shift: ± this fraction of the image size (crop augmentation).
    pub center_shift: f64,
    /// Instances with fewer pixels at network resolution are not targets.
    pub min_pixels: usize,
    pub lights: [usize; 2],
    pub ambient: [f32; 2],
    pub light_intensity: [f32; 2],
    pub light_tint: f32,
    pub specular: [f32; 2],
    pub albedo_jitter: f32,
    pub albedo_gamma: [f32; 2],
    /// Share of the images whose directional lights cast shadows (shadow maps of the objects:
    /// on the table and on each other, soft-edged at a random filter width); the rest are
    /// lit as if nothing stood in the way. Real tabletops have them; 0 draws nothing, so the
    /// stream is what it was without the key.
    pub shadow_prob: f64,
    /// The tone curve of the rendered pixels (objects, distractors, table): each image's
    /// shaded colours raised to a power drawn log-uniformly from this range
    /// (`look::ShadeTone`). A camera, and a renderer that writes sRGB, encode the light for
    /// display (≈ 1/2.2); ipose's renderer writes it as it is (1). `[1, 1]` draws nothing.
    pub shade_gamma: [f32; 2],
    /// The decoding of the photos (the background, a photo-textured table, the photo
    /// patches of distractors): each image's photo values raised to a power drawn
    /// log-uniformly from this range (`look::PhotoTone`). A photo is encoded for display
    /// while ipose renders linear light; a network whose input is decoded at inference
    /// (`[train] infer_gamma`) sees the photo decoded too, so training shows it both ways.
    /// `[1, 1]` draws nothing.
    pub photo_gamma: [f32; 2],
    pub appearance: AppearanceConfig,
    /// Depth images (for a network with depth input): the share of images where what lies
    /// beyond the objects and the table has a depth (a floor below the table, a wall behind
    /// pasted objects); in the others it is missing, as where a sensor sees nothing in range.
    pub far_depth_prob: f64,
    /// Drop of the floor below the table (mm), when it has a depth.
    pub floor_drop_mm: [f64; 2],
    /// The depth sensor model of the coordinate stream (noise, quantisation, dropouts).
    pub depth_sensor: DepthSensorConfig,
    /// Per image, the sensor's noise and dropout probabilities are scaled by a factor drawn
    /// from this range: from a clean depth (0) to the full model (1), so that no sensor's
    /// artefact (a ring of missing pixels around every object) becomes what marks an object.
    pub sensor_strength: [f64; 2],
    /// Depth images: the share of images whose colour planes are blanked (mid grey), so that
    /// the network learns to find objects by their shape alone, which no renderer changes.
    pub rgb_dropout: f64,
}

impl Default for SegStreamConfig {
    fn default() -> Self {
        let l = LightRanges::default();
        Self {
            enabled: true,
            workers: 0,
            queue: 16,
            dataset_ratio: 0.25,
            objects: [1, 8],
            distractors: [0, 3],
            distractor_photo_prob: 0.0,
            distractor_shapes: 0,
            paste_prob: 0.3,
            occlusion_prob: 0.5,
            distance_mm: [350.0, 1500.0],
            elevation_deg: [10.0, 80.0],
            roll_deg: 25.0,
            focal_jitter: [0.8, 1.25],
            center_shift: 0.1,
            min_pixels: 12,
            lights: l.lights,
            ambient: l.ambient,
            light_intensity: l.light_intensity,
            light_tint: l.light_tint,
            specular: l.specular,
            albedo_jitter: DEFAULT_ALBEDO_JITTER,
            albedo_gamma: SEG_ALBEDO_GAMMA,
            shadow_prob: 0.0,
            shade_gamma: [1.0, 1.0],
            photo_gamma: [1.0, 1.0],
            appearance: AppearanceConfig::default(),
            far_depth_prob: 0.5,
            floor_drop_mm: [0.0, 900.0],
            depth_sensor: DepthSensorConfig::default(),
            rgb_dropout: 0.2,
            sensor_strength: [0.0, 1.0],
        }
    }
}

impl SegStreamConfig {
    /// Checks every range; the error names the key.
    pub fn validate(&self) -> Result<(), String> {
        check_view(
            self.distance_mm,
            self.elevation_deg,
            self.roll_deg,
            self.albedo_gamma,
        )?;
        self.light_ranges().validate()?;
        check_shade_gamma(self.shade_gamma)?;
        check_power("photo_gamma", self.photo_gamma)?;
        self.appearance.validate()?;
        check_range("focal_jitter", self.focal_jitter, 0.2, 5.0)?;
        if self.objects[0] == 0 || self.objects[0] > self.objects[1] || self.objects[1] > 32 {
            return Err(format!(
                "stream.objects = {:?}: needs 1 ≤ min ≤ max ≤ 32",
                self.objects
            ));
        }
        if self.distractors[0] > self.distractors[1] || self.distractors[1] > 32 {
            return Err(format!(
                "stream.distractors = {:?}: needs min ≤ max ≤ 32",
                self.distractors
            ));
        }
        if self.distractor_shapes > MAX_DISTRACTOR_SHAPES {
            return Err(format!(
                "stream.distractor_shapes = {}: needs at most {MAX_DISTRACTOR_SHAPES}",
                self.distractor_shapes
            ));
        }
        for (name, p) in [
            ("dataset_ratio", self.dataset_ratio),
            ("paste_prob", self.paste_prob),
            ("distractor_photo_prob", self.distractor_photo_prob),
            ("occlusion_prob", self.occlusion_prob),
            ("shadow_prob", self.shadow_prob),
            ("center_shift", self.center_shift),
            ("far_depth_prob", self.far_depth_prob),
            ("rgb_dropout", self.rgb_dropout),
        ] {
            if !(0.0..=1.0).contains(&p) {
                return Err(format!("stream.{name} = {p}: needs 0 ≤ value ≤ 1"));
            }
        }
        check_range(
            "floor_drop_mm",
            self.floor_drop_mm,
            0.0,
            MAX_SENSOR_DEPTH_MM,
        )?;
        check_range("sensor_strength", self.sensor_strength, 0.0, 1.0)?;
        self.depth_sensor.validate()?;
        Ok(())
    }

    /// The lighting ranges of this config.
    pub(super) fn light_ranges(&self) -> LightRanges {
        LightRanges {
            lights: self.lights,
            ambient: self.ambient,
            light_intensity: self.light_intensity,
            light_tint: self.light_tint,
            specular: self.specular,
        }
    }
}
