//! The policy: an observation window in, an action chunk out.
//!
//! [`Policy`] ties the pieces together: observation encoding (images through the vision
//! encoder, low-dim vectors through the normalizer), the noise network, the sampler and the
//! action un-normalization. The same code computes the training loss ([`Policy::loss`]).

use std::collections::BTreeMap;

use candle_core::Tensor;

use crate::config::PolicyConfig;
use crate::diffusion::SamplerSpec;
use crate::Result;

/// A batch of observation windows.
#[derive(Clone, Debug, Default)]
pub struct ObsBatch {
    /// Per camera name: (B, To, 3, H, W) f32 in [0, 1], H x W the camera's configured size.
    pub images: BTreeMap<String, Tensor>,
    /// Per low-dim key: (B, To, dim) in the raw (unnormalized) units.
    pub low_dim: BTreeMap<String, Tensor>,
}

/// Options of one prediction.
#[derive(Clone, Debug, Default)]
pub struct PredictOptions {
    /// Overrides the checkpoint's sampler.
    pub sampler: Option<SamplerSpec>,
    /// Seed of the initial noise and of stochastic sampler steps.
    pub seed: u64,
    /// The initial trajectory (B, horizon, action_dim) in normalized units; random if `None`.
    pub init_noise: Option<Tensor>,
}

/// What one prediction returns, in action units.
#[derive(Clone, Debug)]
pub struct ActionChunk {
    /// The executed steps [To-1, To-1+Ta): (B, Ta, action_dim).
    pub action: Tensor,
    /// The whole predicted horizon: (B, horizon, action_dim).
    pub action_pred: Tensor,
}

/// A loaded policy, ready to predict.
pub struct Policy {
    cfg: PolicyConfig,
}

impl Policy {
    pub fn config(&self) -> &PolicyConfig {
        &self.cfg
    }

    /// Loads a checkpoint written by `mtdp train` or `mtdp import-dp`.
    pub fn load(_path: &std::path::Path) -> Result<Self> {
        todo!()
    }

    /// Predicts an action chunk for each observation window of the batch.
    pub fn predict(&self, _obs: &ObsBatch, _opts: &PredictOptions) -> Result<ActionChunk> {
        todo!()
    }
}
