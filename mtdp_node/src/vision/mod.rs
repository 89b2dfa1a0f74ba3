//! Vision: the image encoder of image-conditioned policies.
//!
//! (skeleton: the lead defines the config; the ResNet-18, heads, crops and the observation
//! encoder are filled in by the vision work.)

use serde::{Deserialize, Serialize};

/// Normalization layers inside the ResNet.
#[derive(Serialize, Deserialize, Clone, Copy, Debug, PartialEq, Eq, Default)]
#[serde(rename_all = "snake_case")]
pub enum VisionNorm {
    /// GroupNorm(C/16, C) in place of every BatchNorm2d (diffusion_policy's choice).
    #[default]
    GroupNorm,
}

/// How the ResNet's feature map becomes a vector.
#[derive(Serialize, Deserialize, Clone, Debug, PartialEq)]
#[serde(tag = "type", rename_all = "snake_case")]
pub enum PoolHead {
    /// Global average pool: 512 features (diffusion_policy's image policy with a torchvision trunk).
    GlobalAvg,
    /// SpatialSoftmax keypoints then Linear (robomimic / LeRobot).
    SpatialSoftmax {
        num_keypoints: usize,
        out_dim: usize,
    },
}

impl Default for PoolHead {
    fn default() -> Self {
        PoolHead::GlobalAvg
    }
}

/// The image encoder.
#[derive(Serialize, Deserialize, Clone, Debug, PartialEq, Default)]
pub struct VisionConfig {
    #[serde(default)]
    pub norm: VisionNorm,
    #[serde(default)]
    pub pool: PoolHead,
    /// One ResNet shared by all cameras (else one per camera, as diffusion_policy does).
    #[serde(default)]
    pub share_rgb_model: bool,
}

impl VisionConfig {
    /// Features one camera contributes to an observation step.
    pub fn feature_dim(&self) -> usize {
        match &self.pool {
            PoolHead::GlobalAvg => 512,
            PoolHead::SpatialSoftmax { out_dim, .. } => *out_dim,
        }
    }
}
