//! Vision: the image encoder of image-conditioned policies.
//!
//! - [`conv`]: the ResNet's convolution (im2col + matmul at inference).
//! - [`group_norm`]: GroupNorm (fused kernel at inference).
//! - [`batch_norm`]: BatchNorm in evaluation mode (running statistics folded into one affine
//!   map per channel), for imported policies that kept torchvision's BatchNorm.
//! - [`resnet`]: torchvision ResNet-18 trunk with GroupNorm or BatchNorm (torchvision weight
//!   names).
//! - [`spatial_softmax`]: the SpatialSoftmax keypoint head (robomimic / LeRobot).
//! - [`crop`]: random / center crops and resizing of (N, C, H, W) images (ROS frames are
//!   converted by `msg_bridge::convert`).
//! - [`obs_encoder`]: one observation step (cameras + low-dim) -> one feature vector.

pub mod batch_norm;
pub mod conv;
pub mod crop;
pub mod group_norm;
pub mod obs_encoder;
pub mod resnet;
pub mod spatial_softmax;

pub use obs_encoder::ObsEncoder;
pub use resnet::ResNet18;

use serde::{Deserialize, Serialize};

/// Normalization layers inside the ResNet.
#[derive(Serialize, Deserialize, Clone, Copy, Debug, PartialEq, Eq, Default)]
#[serde(rename_all = "snake_case")]
pub enum VisionNorm {
    /// GroupNorm(C/16, C) in place of every BatchNorm2d (diffusion_policy's choice).
    #[default]
    GroupNorm,
    /// torchvision's BatchNorm2d, evaluated with its running statistics (inference only:
    /// imported LeRobot / diffusion_policy policies trained with BatchNorm).
    BatchNorm,
}

/// How a camera's images in [0, 1] are mapped before the ResNet.
#[derive(Serialize, Deserialize, Clone, Copy, Debug, PartialEq, Eq, Default)]
#[serde(rename_all = "snake_case")]
pub enum ImageNorm {
    /// `2x - 1` (diffusion_policy's image range normalizer; what our training uses).
    #[default]
    Symmetric,
    /// Per channel `x * scale + offset`, from the policy normalizer's entry named after the
    /// camera (3 values each): dataset or ImageNet statistics of an imported policy.
    Normalizer,
}

/// How the ResNet's feature map becomes a vector.
#[derive(Serialize, Deserialize, Clone, Debug, PartialEq, Default)]
#[serde(tag = "type", rename_all = "snake_case")]
pub enum PoolHead {
    /// Global average pool: 512 features (diffusion_policy's image policy with a torchvision trunk).
    #[default]
    GlobalAvg,
    /// SpatialSoftmax keypoints then Linear (robomimic / LeRobot).
    SpatialSoftmax {
        num_keypoints: usize,
        out_dim: usize,
        /// The softmax temperature (robomimic's `pool.temperature`; LeRobot has none: 1).
        #[serde(default = "one", skip_serializing_if = "is_one")]
        temperature: f64,
    },
}

fn one() -> f64 {
    1.0
}

fn is_one(t: &f64) -> bool {
    *t == 1.0
}

/// The image encoder.
#[derive(Serialize, Deserialize, Clone, Debug, PartialEq)]
pub struct VisionConfig {
    #[serde(default)]
    pub norm: VisionNorm,
    #[serde(default)]
    pub pool: PoolHead,
    /// One ResNet shared by all cameras (else one per camera, as diffusion_policy does).
    #[serde(default)]
    pub share_rgb_model: bool,
    /// Channels of the ResNet's stem and first stage (torchvision: 64; the four stages have
    /// width, 2 width, 4 width, 8 width). A narrower trunk (32: a quarter of the FLOPs and
    /// weights) is what a CPU can train; the weight names stay torchvision's.
    #[serde(default = "default_width")]
    pub width: usize,
    /// How images in [0, 1] are mapped before the ResNet.
    #[serde(default, skip_serializing_if = "is_symmetric")]
    pub image_norm: ImageNorm,
}

fn is_symmetric(n: &ImageNorm) -> bool {
    *n == ImageNorm::Symmetric
}

fn default_width() -> usize {
    resnet::RESNET18_WIDTH
}

impl Default for VisionConfig {
    fn default() -> Self {
        Self {
            norm: VisionNorm::default(),
            pool: PoolHead::default(),
            share_rgb_model: false,
            width: default_width(),
            image_norm: ImageNorm::Symmetric,
        }
    }
}

impl VisionConfig {
    /// Channels of the trunk's last feature map (512 for torchvision's ResNet-18).
    pub fn trunk_channels(&self) -> usize {
        8 * self.width
    }

    /// Features one camera contributes to an observation step.
    pub fn feature_dim(&self) -> usize {
        match &self.pool {
            PoolHead::GlobalAvg => self.trunk_channels(),
            PoolHead::SpatialSoftmax { out_dim, .. } => *out_dim,
        }
    }
}
