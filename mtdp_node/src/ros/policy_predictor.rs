//! [`ChunkPredictor`] on the real [`Policy`]: flat observation windows to candle tensors, the
//! chunk back to a flat `Vec<f32>` of `n_action_steps x action_dim`.

use anyhow::Context as _;
use candle_core::{Device, Tensor};

use super::worker::{ChunkPredictor, ObsWindow};
use crate::diffusion::SamplerSpec;
use crate::policy::{ObsBatch, Policy, PredictOptions};

/// The loaded policy with the node's sampler choice and the number of executed steps.
pub struct PolicyPredictor {
    policy: Policy,
    sampler: SamplerSpec,
    n_action_steps: usize,
    device: Device,
}

impl PolicyPredictor {
    pub fn new(policy: Policy, sampler: SamplerSpec, n_action_steps: usize) -> Self {
        Self {
            policy,
            sampler,
            n_action_steps,
            device: Device::Cpu,
        }
    }
}

impl ChunkPredictor for PolicyPredictor {
    fn predict(&mut self, obs: &ObsWindow, seed: u64) -> anyhow::Result<Vec<f32>> {
        let cfg = self.policy.config();
        let to = cfg.n_obs_steps;
        let mut batch = ObsBatch::default();
        for (cam, data) in cfg.obs.cameras.iter().zip(&obs.images) {
            let t = Tensor::from_slice(data, (1, to, 3, cam.height, cam.width), &self.device)
                .with_context(|| format!("camera `{}` window", cam.name))?;
            batch.images.insert(cam.name.clone(), t);
        }
        let total = cfg.obs.low_dim_total();
        let mut off = 0;
        for ld in &cfg.obs.low_dim {
            // the proprio vector is the concatenation of the low-dim keys, in config order
            let full = Tensor::from_slice(&obs.low_dim, (1, to, total), &self.device)?;
            batch
                .low_dim
                .insert(ld.name.clone(), full.narrow(2, off, ld.dim)?.contiguous()?);
            off += ld.dim;
        }
        let opts = PredictOptions {
            sampler: Some(self.sampler.clone()),
            seed,
            init_noise: None,
        };
        let chunk = self.policy.predict(&batch, &opts)?;
        // steps [To-1, To-1+Ta') of the predicted horizon
        let pred = chunk.action_pred.squeeze(0)?;
        let actions = pred.narrow(0, to - 1, self.n_action_steps)?;
        Ok(actions.flatten_all()?.to_vec1::<f32>()?)
    }
}
