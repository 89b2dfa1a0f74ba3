//! Ancestral DDPM sampling (diffusers' `DDPMScheduler` with diffusion_policy's settings).
//!
//! `fixed_small` variance `beta~_t = (1 - ab_prev) / (1 - ab_t) * beta_t` (clamped at 1e-20),
//! optional clipping of the predicted x0, epsilon or sample prediction. With fewer inference
//! steps than training steps the previous timestep is the next entry of the timestep list and
//! `beta_t = 1 - ab_t / ab_prev`, exactly as diffusers' `previous_timestep`. Noise is added
//! whenever `t > 0`; all per-step coefficients are computed once, in f64, at construction.

use candle_core::Tensor;

use super::prediction::Denoiser;
use super::schedule::{check_step_args, required_noise, spaced_timesteps};
use super::{NoiseSchedule, Sampler, TimestepSpacing};
use crate::Result;

/// Per-step coefficients of the DDPM posterior mean and standard deviation.
#[derive(Clone, Copy, Debug)]
struct StepCoef {
    /// sqrt(ab_t)
    alpha: f64,
    /// sqrt(1 - ab_t)
    sigma: f64,
    /// weight of the predicted x0 in the posterior mean
    c_x0: f64,
    /// weight of x_t in the posterior mean
    c_xt: f64,
    /// posterior standard deviation
    std: f64,
    /// whether noise is added (t > 0)
    noisy: bool,
}

/// DDPM sampler over a fixed number of inference steps.
pub struct Ddpm {
    timesteps: Vec<usize>,
    coefs: Vec<StepCoef>,
    denoiser: Denoiser,
}

impl Ddpm {
    /// A DDPM sampler taking `n` steps laid out by `spacing`.
    pub fn new(s: &NoiseSchedule, n: usize, spacing: TimestepSpacing) -> Result<Self> {
        let cfg = s.config();
        let timesteps = spaced_timesteps(cfg.num_train_timesteps, n, spacing, cfg.steps_offset)?;
        let ab = s.alphas_cumprod();
        let coefs = timesteps
            .iter()
            .enumerate()
            .map(|(i, &t)| {
                let ab_t = ab[t];
                let ab_prev = s.alpha_bar_or(timesteps.get(i + 1).copied(), 1.0);
                let beta_prod_t = 1.0 - ab_t;
                let beta_prod_prev = 1.0 - ab_prev;
                let cur_alpha = ab_t / ab_prev;
                let cur_beta = 1.0 - cur_alpha;
                let variance = (beta_prod_prev / beta_prod_t * cur_beta).max(1e-20);
                StepCoef {
                    alpha: ab_t.sqrt(),
                    sigma: beta_prod_t.sqrt(),
                    c_x0: ab_prev.sqrt() * cur_beta / beta_prod_t,
                    c_xt: cur_alpha.sqrt() * beta_prod_prev / beta_prod_t,
                    std: variance.sqrt(),
                    noisy: t > 0,
                }
            })
            .collect();
        Ok(Self {
            timesteps,
            coefs,
            denoiser: Denoiser::new(cfg),
        })
    }
}

impl Sampler for Ddpm {
    fn timesteps(&self) -> &[usize] {
        &self.timesteps
    }

    fn needs_noise(&self, i: usize) -> bool {
        self.coefs.get(i).is_some_and(|c| c.noisy)
    }

    fn step(
        &mut self,
        model_output: &Tensor,
        i: usize,
        sample: &Tensor,
        noise: Option<&Tensor>,
    ) -> Result<Tensor> {
        check_step_args(self.timesteps.len(), i, model_output, sample)?;
        let c = self.coefs[i];
        let x0 = self.denoiser.x0(model_output, sample, c.alpha, c.sigma)?;
        let mean = (x0.affine(c.c_x0, 0.0)? + sample.affine(c.c_xt, 0.0)?)?;
        if !c.noisy {
            return Ok(mean);
        }
        let noise = required_noise(noise, sample, i)?;
        Ok((mean + noise.affine(c.std, 0.0)?)?)
    }
}
