//! The input modality of the networks and the pose stage: colour, or colour and depth.

use serde::{Deserialize, Serialize};

/// Input modality: 3 channels (RGB) or 4 (RGB + depth normalised per crop).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Serialize, Deserialize, clap::ValueEnum)]
#[serde(rename_all = "lowercase")]
pub enum Modality {
    Rgb,
    Rgbd,
}

impl Modality {
    pub fn channels(self) -> usize {
        match self {
            Modality::Rgb => 3,
            Modality::Rgbd => 4,
        }
    }
    pub fn name(self) -> &'static str {
        match self {
            Modality::Rgb => "rgb",
            Modality::Rgbd => "rgbd",
        }
    }
    pub fn parse(s: &str) -> Option<Self> {
        match s {
            "rgb" => Some(Modality::Rgb),
            "rgbd" => Some(Modality::Rgbd),
            _ => None,
        }
    }
}
