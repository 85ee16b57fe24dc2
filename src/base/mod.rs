//! Base types below the pipeline stages: camera, pose, mesh, object model, mask, detections, the
//! input modality.
//! Every stage uses them; they use no stage.

pub mod camera;
pub mod detection;
pub mod mask;
pub mod mesh;
pub mod modality;
pub mod object;
pub mod pose;
pub mod rle;
