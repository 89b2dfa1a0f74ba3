//! DPM-Solver++ 2M: the second-order multistep solver of the diffusion ODE in data (x0)
//! prediction, as diffusers' `DPMSolverMultistepScheduler(algorithm_type="dpmsolver++",
//! solver_order=2, solver_type="midpoint", lower_order_final=True, final_sigmas_type="zero")`.
//!
//! Timesteps: `linspace(0, T-1, N+1).round()[::-1][:-1]` (diffusers' default `linspace`
//! spacing; the sampler's `timestep_spacing` is not used). Noise levels live in
//! `sigma = sqrt((1 - ab) / ab)`, `alpha = 1 / sqrt(1 + sigma^2)`, `sigma_t = sigma * alpha`,
//! `lambda = ln(alpha) - ln(sigma_t)`; the level after the last timestep is sigma = 0, so the
//! last step returns the predicted x0. The first and the last steps are first order (DDIM); the
//! others use the previous step's x0 prediction as well. One deliberate guard: if the previous
//! step had zero length (a repeated timestep, which `linspace` yields for N close to T) the step
//! falls back to first order, where diffusers divides by zero.
//!
//! One deliberate difference from diffusers: with `clip_sample` the x0 prediction is clipped to
//! `[-clip_sample_range, clip_sample_range]`, as DDPM and DDIM do. diffusers' DPM-Solver has no
//! such option, and on diffusion_policy's `squaredcos_cap_v2` schedule its first step divides
//! the predicted noise by sqrt(alpha_bar(99)) ~ 0.006: a trained policy's small noise errors
//! then come out as actions hundreds of times outside the data range (seen through the node:
//! PushT targets of -1300 and 7000 where the table is 0-512). Epsilon and sample predictions
//! are supported.
//!
//! The solver is deterministic (`needs_noise` is always false); the x0 prediction of the
//! previous step is kept between calls and cleared by [`Sampler::reset`] or at step 0.

use candle_core::Tensor;

use super::prediction::Denoiser;
use super::schedule::{check_step_args, dpm_linspace_timesteps};
use super::{NoiseSchedule, Sampler};
use crate::{Error, Result};

/// One step's update, `x_next = a * x + b0 * x0_now + b1 * x0_prev`.
#[derive(Clone, Copy, Debug)]
struct StepCoef {
    /// alpha and sigma_t at the current timestep (for the epsilon -> x0 conversion)
    alpha_s: f64,
    sigma_s: f64,
    /// first order: x_next = a * x + b * x0
    a: f64,
    b: f64,
    /// second order (None where the step is first order): (b0, b1)
    second: Option<(f64, f64)>,
}

/// DPM-Solver++ (2M) over a fixed number of inference steps.
pub struct DpmSolverPP {
    timesteps: Vec<usize>,
    coefs: Vec<StepCoef>,
    denoiser: Denoiser,
    /// (step index, x0 prediction) of the last step taken
    history: Option<(usize, Tensor)>,
}

impl DpmSolverPP {
    /// A DPM-Solver++ 2M sampler taking `n` steps.
    pub fn new(s: &NoiseSchedule, n: usize) -> Result<Self> {
        let cfg = s.config();
        let timesteps = dpm_linspace_timesteps(cfg.num_train_timesteps, n)?;
        let ab = s.alphas_cumprod();
        // noise levels at each timestep, then sigma = 0 after the last one
        let mut sig: Vec<f64> = timesteps
            .iter()
            .map(|&t| ((1.0 - ab[t]) / ab[t]).sqrt())
            .collect();
        sig.push(0.0);
        let alpha: Vec<f64> = sig.iter().map(|s| 1.0 / (s * s + 1.0).sqrt()).collect();
        let sigma_t: Vec<f64> = sig.iter().zip(&alpha).map(|(s, a)| s * a).collect();
        // lambda = ln(alpha / sigma_t) = -ln(sigma); +inf at sigma = 0
        let lambda: Vec<f64> = sig.iter().map(|s| -s.ln()).collect();
        let n = timesteps.len();
        let coefs = (0..n)
            .map(|i| {
                let last = i + 1 == n;
                let (a, b) = if last {
                    // sigma_next = 0: exp(-h) = 0, x_next = x0
                    (0.0, alpha[i + 1])
                } else {
                    let h = lambda[i + 1] - lambda[i];
                    (sigma_t[i + 1] / sigma_t[i], -alpha[i + 1] * (-h).exp_m1())
                };
                let second = if i == 0 || last {
                    None
                } else {
                    let h = lambda[i + 1] - lambda[i];
                    let h0 = lambda[i] - lambda[i - 1];
                    (h > 0.0 && h0 > 0.0 && h.is_finite() && h0.is_finite()).then(|| {
                        // D0 = m0, D1 = (m0 - m1) / r0, r0 = h0 / h; x += b * (D0 + D1 / 2)
                        let k = 0.5 * h / h0;
                        (b * (1.0 + k), -b * k)
                    })
                };
                StepCoef {
                    alpha_s: alpha[i],
                    sigma_s: sigma_t[i],
                    a,
                    b,
                    second,
                }
            })
            .collect();
        Ok(Self {
            timesteps,
            coefs,
            denoiser: Denoiser::new(cfg),
            history: None,
        })
    }
}

impl Sampler for DpmSolverPP {
    fn timesteps(&self) -> &[usize] {
        &self.timesteps
    }

    fn needs_noise(&self, _i: usize) -> bool {
        false
    }

    fn step(
        &mut self,
        model_output: &Tensor,
        i: usize,
        sample: &Tensor,
        _noise: Option<&Tensor>,
    ) -> Result<Tensor> {
        check_step_args(self.timesteps.len(), i, model_output, sample)?;
        if i == 0 {
            self.history = None;
        }
        let c = self.coefs[i];
        let x0 = self
            .denoiser
            .x0(model_output, sample, c.alpha_s, c.sigma_s)?;
        let prev = match (c.second, self.history.take()) {
            (Some((b0, b1)), Some((j, m1))) if j + 1 == i => {
                if m1.shape() != x0.shape() {
                    return Err(Error::input(format!(
                        "DPM-Solver++ step {i}: sample {:?} differs from the previous step's {:?}",
                        x0.dims(),
                        m1.dims()
                    )));
                }
                ((sample.affine(c.a, 0.0)? + x0.affine(b0, 0.0)?)? + m1.affine(b1, 0.0)?)?
            }
            (Some(_), _) => {
                return Err(Error::input(format!(
                    "DPM-Solver++ is multistep: step {i} must follow step {} of the same \
                     trajectory (call reset() and start from step 0)",
                    i - 1
                )))
            }
            (None, _) if c.a == 0.0 => x0.affine(c.b, 0.0)?,
            (None, _) => (sample.affine(c.a, 0.0)? + x0.affine(c.b, 0.0)?)?,
        };
        self.history = Some((i, x0));
        Ok(prev)
    }

    fn reset(&mut self) {
        self.history = None;
    }
}
