//! [`ChunkPredictor`] on the real [`Policy`]: flat observation windows to candle tensors, the
//! chunk back to a flat `Vec<f32>` of `n_action_steps x action_dim`.

use anyhow::Context as _;
use candle_core::{Device, Tensor};

use super::worker::{ChunkPredictor, ChunkRequest, ObsWindow};
use crate::policy::{ObsBatch, Policy, PredictOptions};

/// The loaded policy; each request brings the sampler and the number of executed steps.
pub struct PolicyPredictor {
    policy: Policy,
    device: Device,
}

impl PolicyPredictor {
    pub fn new(policy: Policy) -> Self {
        Self {
            policy,
            device: Device::Cpu,
        }
    }
}

impl ChunkPredictor for PolicyPredictor {
    fn predict(&mut self, obs: &ObsWindow, req: &ChunkRequest) -> anyhow::Result<Vec<f32>> {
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
            sampler: Some(req.sampler.clone()),
            seed: req.seed,
            init_noise: None,
            step_noises: None,
        };
        let chunk = self.policy.predict(&batch, &opts)?;
        // steps [start, start + Ta) of the predicted horizon (start: To - 1, or To for
        // diffusion_policy's UNet lowdim convention)
        let pred = chunk.action_pred.squeeze(0)?;
        let actions = pred.narrow(0, cfg.action_start(), req.n_action_steps)?;
        Ok(actions.flatten_all()?.to_vec1::<f32>()?)
    }
}
