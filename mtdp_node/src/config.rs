//! The policy configuration: one structure that selects the network, the noise schedule, the
//! default sampler, the horizons and the observation layout.
//!
//! It is stored verbatim (JSON) in every checkpoint's metadata, so a checkpoint describes itself.

use serde::{Deserialize, Serialize};

use crate::diffusion::{SamplerSpec, ScheduleConfig};
use crate::model::ModelConfig;
use crate::vision::crop::CenterRounding;
use crate::vision::VisionConfig;
use crate::{Error, Result};

/// One camera of the observation.
#[derive(Serialize, Deserialize, Clone, Debug, PartialEq)]
pub struct CameraSpec {
    /// The observation key (e.g. `image`, `agentview_image`); also the checkpoint's name for it.
    pub name: String,
    /// Height and width the network expects *before* cropping (images are resized to this).
    pub height: usize,
    pub width: usize,
    /// Crop size (random crop in training, center crop in evaluation). `None`: no crop.
    #[serde(default)]
    pub crop: Option<(usize, usize)>,
    /// Resize the (height, width) images to this size before cropping (antialiased bilinear,
    /// as torchvision's `Resize`): imported policies that resize inside their encoder.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub resize: Option<(usize, usize)>,
    /// Whether that resize antialiases (torchvision >= 0.17's default for tensors; earlier
    /// torchvision, which diffusion_policy pins, did not antialias tensors).
    #[serde(default = "yes", skip_serializing_if = "is_true")]
    pub resize_antialias: bool,
    /// How the evaluation center crop rounds an odd margin.
    #[serde(default, skip_serializing_if = "is_floor")]
    pub center_rounding: CenterRounding,
}

fn yes() -> bool {
    true
}

fn is_true(b: &bool) -> bool {
    *b
}

fn is_floor(r: &CenterRounding) -> bool {
    *r == CenterRounding::Floor
}

impl CameraSpec {
    /// A camera of `height` x `width` images, optionally cropped (no resize, crops rounded down).
    pub fn new(
        name: impl Into<String>,
        height: usize,
        width: usize,
        crop: Option<(usize, usize)>,
    ) -> Self {
        Self {
            name: name.into(),
            height,
            width,
            crop,
            resize: None,
            resize_antialias: true,
            center_rounding: CenterRounding::Floor,
        }
    }

    /// The image size the crop is taken from (after the resize, if any).
    pub fn pre_crop_size(&self) -> (usize, usize) {
        self.resize.unwrap_or((self.height, self.width))
    }

    /// The image size the network sees (after resize and crop).
    pub fn network_size(&self) -> (usize, usize) {
        self.crop.unwrap_or_else(|| self.pre_crop_size())
    }
}

/// One low-dimensional observation vector (e.g. `agent_pos`, `robot0_eef_pos`).
#[derive(Serialize, Deserialize, Clone, Debug, PartialEq)]
pub struct LowDimSpec {
    pub name: String,
    pub dim: usize,
}

/// What one observation step holds.
#[derive(Serialize, Deserialize, Clone, Debug, PartialEq, Default)]
pub struct ObsSpec {
    #[serde(default)]
    pub cameras: Vec<CameraSpec>,
    #[serde(default)]
    pub low_dim: Vec<LowDimSpec>,
    /// The image encoder (required when `cameras` is not empty).
    #[serde(default)]
    pub vision: Option<VisionConfig>,
}

impl ObsSpec {
    /// Sum of the low-dim vector sizes.
    pub fn low_dim_total(&self) -> usize {
        self.low_dim.iter().map(|l| l.dim).sum()
    }
    /// Size of one observation step's feature vector as the network sees it.
    pub fn feature_dim(&self) -> usize {
        let cams = match &self.vision {
            Some(v) if !self.cameras.is_empty() => self.cameras.len() * v.feature_dim(),
            _ => 0,
        };
        cams + self.low_dim_total()
    }
    /// Whether any camera is part of the observation.
    pub fn has_images(&self) -> bool {
        !self.cameras.is_empty()
    }
}

/// Everything needed to rebuild a policy (apart from its weights and normalizer statistics).
#[derive(Serialize, Deserialize, Clone, Debug, PartialEq)]
pub struct PolicyConfig {
    /// The noise-prediction network.
    pub model: ModelConfig,
    /// The training noise schedule.
    #[serde(default)]
    pub schedule: ScheduleConfig,
    /// The sampler used at inference unless overridden.
    #[serde(default)]
    pub sampler: SamplerSpec,
    /// Predicted trajectory length.
    pub horizon: usize,
    /// Observation steps the policy is conditioned on (To).
    pub n_obs_steps: usize,
    /// Actions executed per chunk (Ta): steps [start, start+Ta) of the prediction.
    pub n_action_steps: usize,
    /// First executed step of the prediction; default To-1 (diffusion_policy's transformer
    /// convention). diffusion_policy's UNet lowdim policy without `oa_step_convention` uses To.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub action_start: Option<usize>,
    pub action_dim: usize,
    pub obs: ObsSpec,
    /// Free-form name of the task this policy was trained on (e.g. `pusht_lowdim`).
    #[serde(default)]
    pub task: String,
}

impl PolicyConfig {
    /// The first executed step of a predicted trajectory.
    pub fn action_start(&self) -> usize {
        self.action_start
            .unwrap_or(self.n_obs_steps.saturating_sub(1))
    }

    /// Checks that the parts agree with each other; the error names the field.
    pub fn validate(&self) -> Result<()> {
        let fail = |m: String| Err(Error::config(m));
        if self.horizon == 0 || self.n_obs_steps == 0 || self.n_action_steps == 0 {
            return fail("horizon, n_obs_steps and n_action_steps must be positive".into());
        }
        if self.action_start() + self.n_action_steps > self.horizon {
            return fail(format!(
                "action_start + n_action_steps ({} + {}) exceeds horizon ({})",
                self.action_start(),
                self.n_action_steps,
                self.horizon
            ));
        }
        if self.action_dim == 0 {
            return fail("action_dim must be positive".into());
        }
        if self.obs.has_images() && self.obs.vision.is_none() {
            return fail("obs.cameras is set but obs.vision (the image encoder) is missing".into());
        }
        if self.obs.feature_dim() == 0 {
            return fail("the observation is empty: give obs.low_dim and/or obs.cameras".into());
        }
        self.model.validate(self)?;
        Ok(())
    }
}
