//! DDIM sampling (diffusers' `DDIMScheduler`, with one deliberate difference).
//!
//! The timesteps are exactly diffusers' for every spacing (`leading` with `steps_offset`,
//! `trailing`, `linspace`). The previous timestep of step `i` is the sampler's own next timestep
//! (`timesteps[i + 1]`; after the last one alpha_bar is 1 if `set_alpha_to_one`, else
//! `alphas_cumprod[0]`), where diffusers uses `t - T // N`. The two agree exactly whenever the
//! gaps of the schedule equal `T // N` (leading spacing, or trailing with N dividing T); elsewhere
//! diffusers steps to timesteps the schedule does not hold, and this sampler does not.
//!
//! `eta = 0` is deterministic. With `eta > 0` the step adds `eta * sqrt(var_t) * noise`, noise from
//! the caller, `var_t = (1 - ab_prev) / (1 - ab_t) * (1 - ab_t / ab_prev)`. The predicted x0 is
//! clipped when `clip_sample`; the noise direction uses the unclipped prediction (diffusers'
//! `use_clipped_model_output = False`). Coefficients are computed once, in f64.

use candle_core::Tensor;

use super::prediction::Denoiser;
use super::schedule::{check_step_args, required_noise, spaced_timesteps};
use super::{NoiseSchedule, Sampler, TimestepSpacing};
use crate::{Error, Result};

#[derive(Clone, Copy, Debug)]
struct StepCoef {
    sqrt_ab: f64,
    sqrt_one_minus_ab: f64,
    sqrt_ab_prev: f64,
    /// sqrt(1 - ab_prev - std^2): weight of the predicted noise
    dir: f64,
    /// eta * sqrt(var_t)
    std: f64,
}

/// DDIM sampler over a fixed number of inference steps.
pub struct Ddim {
    timesteps: Vec<usize>,
    coefs: Vec<StepCoef>,
    denoiser: Denoiser,
    stochastic: bool,
}

impl Ddim {
    /// A DDIM sampler taking `n` steps laid out by `spacing`; `eta` >= 0 scales the noise.
    pub fn new(s: &NoiseSchedule, n: usize, spacing: TimestepSpacing, eta: f64) -> Result<Self> {
        if !(eta >= 0.0 && eta.is_finite()) {
            return Err(Error::config(format!(
                "DDIM eta must be a finite number >= 0, got {eta}"
            )));
        }
        let cfg = s.config();
        let timesteps = spaced_timesteps(cfg.num_train_timesteps, n, spacing, cfg.steps_offset)?;
        let ab = s.alphas_cumprod();
        let final_ab = if cfg.set_alpha_to_one { 1.0 } else { ab[0] };
        let coefs = timesteps
            .iter()
            .enumerate()
            .map(|(i, &t)| {
                let ab_t = ab[t];
                let ab_prev = s.alpha_bar_or(timesteps.get(i + 1).copied(), final_ab);
                let variance = (1.0 - ab_prev) / (1.0 - ab_t) * (1.0 - ab_t / ab_prev);
                let std = eta * variance.max(0.0).sqrt();
                StepCoef {
                    sqrt_ab: ab_t.sqrt(),
                    sqrt_one_minus_ab: (1.0 - ab_t).sqrt(),
                    sqrt_ab_prev: ab_prev.sqrt(),
                    dir: (1.0 - ab_prev - std * std).max(0.0).sqrt(),
                    std,
                }
            })
            .collect();
        Ok(Self {
            timesteps,
            coefs,
            denoiser: Denoiser::new(cfg),
            stochastic: eta > 0.0,
        })
    }
}

impl Sampler for Ddim {
    fn timesteps(&self) -> &[usize] {
        &self.timesteps
    }

    fn needs_noise(&self, i: usize) -> bool {
        self.stochastic && i < self.timesteps.len()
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
        let (x0, eps) =
            self.denoiser
                .x0_and_eps(model_output, sample, c.sqrt_ab, c.sqrt_one_minus_ab)?;
        let prev = (x0.affine(c.sqrt_ab_prev, 0.0)? + eps.affine(c.dir, 0.0)?)?;
        if !self.stochastic {
            return Ok(prev);
        }
        let noise = required_noise(noise, sample, i)?;
        Ok((prev + noise.affine(c.std, 0.0)?)?)
    }
}
