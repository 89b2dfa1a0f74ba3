//! The conversion every sampler makes at every step: the network's output read as the clean
//! sample x0 (clipped to `[-clip_sample_range, clip_sample_range]` when the schedule clips) and,
//! where a sampler needs it, as the noise it implies.
//!
//! With `x_t = alpha * x0 + sigma * eps` (alpha = sqrt(ab_t), sigma = sqrt(1 - ab_t)), an
//! epsilon prediction gives `x0 = (x_t - sigma * eps) / alpha` and a sample prediction
//! `eps = (x_t - alpha * x0) / sigma`. The noise comes from the *unclipped* x0 (diffusers'
//! `use_clipped_model_output = False`).

use candle_core::Tensor;

use super::{PredictionType, ScheduleConfig};
use crate::Result;

/// What the network predicts and whether its x0 is clipped.
#[derive(Clone, Copy, Debug, PartialEq)]
pub(crate) struct Denoiser {
    prediction: PredictionType,
    clip: Option<f64>,
}

impl Denoiser {
    pub(crate) fn new(cfg: &ScheduleConfig) -> Self {
        Self {
            prediction: cfg.prediction_type,
            clip: cfg.clip_sample.then_some(cfg.clip_sample_range),
        }
    }

    /// The (clipped) x0 of `model_output` at noisy `sample`.
    pub(crate) fn x0(
        &self,
        model_output: &Tensor,
        sample: &Tensor,
        alpha: f64,
        sigma: f64,
    ) -> Result<Tensor> {
        let x0 = match self.prediction {
            PredictionType::Epsilon => {
                (sample.affine(1.0 / alpha, 0.0)? - model_output.affine(sigma / alpha, 0.0)?)?
            }
            PredictionType::Sample => model_output.clone(),
        };
        self.clipped(x0)
    }

    /// The (clipped) x0 and the noise of `model_output` at noisy `sample`.
    pub(crate) fn x0_and_eps(
        &self,
        model_output: &Tensor,
        sample: &Tensor,
        alpha: f64,
        sigma: f64,
    ) -> Result<(Tensor, Tensor)> {
        match self.prediction {
            PredictionType::Epsilon => Ok((
                self.x0(model_output, sample, alpha, sigma)?,
                model_output.clone(),
            )),
            PredictionType::Sample => {
                let eps = (sample.affine(1.0 / sigma, 0.0)?
                    - model_output.affine(alpha / sigma, 0.0)?)?;
                Ok((self.clipped(model_output.clone())?, eps))
            }
        }
    }

    fn clipped(&self, x0: Tensor) -> Result<Tensor> {
        Ok(match self.clip {
            Some(r) => x0.clamp(-r, r)?,
            None => x0,
        })
    }
}
