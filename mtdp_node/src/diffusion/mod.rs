//! Diffusion: noise schedules and the reverse-process samplers.
//!
//! A [`NoiseSchedule`] holds the training-time forward process (betas, cumulative alphas,
//! `add_noise`). A [`Sampler`] walks the reverse process for inference; it is chosen by name
//! and number of steps ([`SamplerSpec`]) and built by [`make_sampler`].
//!
//! The numbers follow diffusers (the library diffusion_policy uses) with one deliberate
//! difference: DDIM steps to the previous timestep *of its own schedule*, so any number of
//! steps and any spacing gives a consistent trajectory (diffusers uses `t - T/N`).

pub mod ddim;
pub mod ddpm;
pub mod dpmpp;
mod prediction;
pub mod schedule;

use candle_core::Tensor;
use serde::{Deserialize, Serialize};

use crate::Result;
pub use schedule::NoiseSchedule;

/// How betas are laid out over the training timesteps.
#[derive(Serialize, Deserialize, Clone, Copy, Debug, PartialEq, Eq, Default)]
#[serde(rename_all = "snake_case")]
pub enum BetaSchedule {
    /// Linear from `beta_start` to `beta_end`.
    Linear,
    /// Linear in sqrt(beta) (Stable Diffusion's schedule).
    ScaledLinear,
    /// Glide / iDDPM cosine schedule, betas capped at 0.999 (diffusion_policy's default).
    #[default]
    SquaredcosCapV2,
}

/// What the network predicts.
#[derive(Serialize, Deserialize, Clone, Copy, Debug, PartialEq, Eq, Default)]
#[serde(rename_all = "snake_case")]
pub enum PredictionType {
    /// The added noise (diffusion_policy's default).
    #[default]
    Epsilon,
    /// The clean sample x0.
    Sample,
}

/// How inference timesteps are spread over the training timesteps (diffusers' names).
#[derive(Serialize, Deserialize, Clone, Copy, Debug, PartialEq, Eq, Default)]
#[serde(rename_all = "snake_case")]
pub enum TimestepSpacing {
    #[default]
    Leading,
    Trailing,
    Linspace,
}

/// The training noise schedule: diffusers' `DDPMScheduler` arguments as diffusion_policy sets them.
#[derive(Serialize, Deserialize, Clone, Debug, PartialEq)]
#[serde(default)]
pub struct ScheduleConfig {
    pub num_train_timesteps: usize,
    pub beta_start: f64,
    pub beta_end: f64,
    pub beta_schedule: BetaSchedule,
    pub clip_sample: bool,
    pub clip_sample_range: f64,
    pub prediction_type: PredictionType,
    /// DDIM: use alpha_bar = 1 as the "previous" value at the last step.
    pub set_alpha_to_one: bool,
    pub steps_offset: usize,
}

impl Default for ScheduleConfig {
    fn default() -> Self {
        Self {
            num_train_timesteps: 100,
            beta_start: 1e-4,
            beta_end: 0.02,
            beta_schedule: BetaSchedule::SquaredcosCapV2,
            clip_sample: true,
            clip_sample_range: 1.0,
            prediction_type: PredictionType::Epsilon,
            set_alpha_to_one: true,
            steps_offset: 0,
        }
    }
}

/// Which reverse-process sampler.
#[derive(Serialize, Deserialize, Clone, Copy, Debug, PartialEq, Eq, Default)]
#[serde(rename_all = "snake_case")]
pub enum SamplerKind {
    /// Ancestral DDPM with `fixed_small` variance.
    #[default]
    Ddpm,
    /// DDIM (eta = 0 is deterministic).
    Ddim,
    /// DPM-Solver++ 2M (multistep, second order).
    Dpmpp,
}

impl SamplerKind {
    /// The name [`std::str::FromStr`] reads (and configs and parameters use).
    pub fn name(self) -> &'static str {
        match self {
            Self::Ddpm => "ddpm",
            Self::Ddim => "ddim",
            Self::Dpmpp => "dpmpp",
        }
    }
}

impl TimestepSpacing {
    /// The name [`std::str::FromStr`] reads.
    pub fn name(self) -> &'static str {
        match self {
            Self::Leading => "leading",
            Self::Trailing => "trailing",
            Self::Linspace => "linspace",
        }
    }
}

impl std::str::FromStr for SamplerKind {
    type Err = crate::Error;
    fn from_str(s: &str) -> Result<Self> {
        match s.to_ascii_lowercase().as_str() {
            "ddpm" => Ok(Self::Ddpm),
            "ddim" => Ok(Self::Ddim),
            "dpmpp" | "dpm++" | "dpmsolver++" | "dpmpp2m" => Ok(Self::Dpmpp),
            _ => Err(crate::Error::Unknown {
                kind: "sampler",
                name: s.to_string(),
                expected: "ddpm, ddim, dpmpp".into(),
            }),
        }
    }
}

impl std::str::FromStr for TimestepSpacing {
    type Err = crate::Error;
    fn from_str(s: &str) -> Result<Self> {
        match s.to_ascii_lowercase().as_str() {
            "leading" => Ok(Self::Leading),
            "trailing" => Ok(Self::Trailing),
            "linspace" => Ok(Self::Linspace),
            _ => Err(crate::Error::Unknown {
                kind: "timestep spacing",
                name: s.to_string(),
                expected: "leading, trailing, linspace".into(),
            }),
        }
    }
}

/// A sampler chosen by name and number of steps.
#[derive(Serialize, Deserialize, Clone, Debug, PartialEq)]
#[serde(default)]
pub struct SamplerSpec {
    pub kind: SamplerKind,
    pub num_inference_steps: usize,
    pub timestep_spacing: TimestepSpacing,
    /// DDIM only: 0 = deterministic.
    pub eta: f64,
}

impl Default for SamplerSpec {
    fn default() -> Self {
        Self {
            kind: SamplerKind::Ddpm,
            num_inference_steps: 100,
            timestep_spacing: TimestepSpacing::Leading,
            eta: 0.0,
        }
    }
}

/// One reverse-process sampler, set up for a fixed number of steps.
///
/// The caller runs the loop: for `i in 0..timesteps().len()`, evaluate the network at
/// `(sample, timesteps()[i])` and call `step`. Stochastic steps take their noise from the
/// caller (`needs_noise`), so a seeded RNG, or a recorded noise sequence, makes runs reproducible.
pub trait Sampler: Send {
    /// The training timesteps visited, in order (descending).
    fn timesteps(&self) -> &[usize];
    /// Whether step `i` draws fresh Gaussian noise (DDPM for t > 0, DDIM with eta > 0).
    fn needs_noise(&self, step_index: usize) -> bool;
    /// One reverse step from `sample` at `timesteps()[step_index]` given the network output.
    fn step(
        &mut self,
        model_output: &Tensor,
        step_index: usize,
        sample: &Tensor,
        noise: Option<&Tensor>,
    ) -> Result<Tensor>;
    /// Clears multistep state so the sampler can start a new trajectory.
    fn reset(&mut self) {}
}

/// Builds the sampler named by `spec` over `schedule`.
pub fn make_sampler(schedule: &NoiseSchedule, spec: &SamplerSpec) -> Result<Box<dyn Sampler>> {
    let n = spec.num_inference_steps;
    let t = schedule.config().num_train_timesteps;
    if n == 0 || n > t {
        return Err(crate::Error::config(format!(
            "num_inference_steps must be in 1..={t}, got {n}"
        )));
    }
    Ok(match spec.kind {
        SamplerKind::Ddpm => Box::new(ddpm::Ddpm::new(schedule, n, spec.timestep_spacing)?),
        SamplerKind::Ddim => Box::new(ddim::Ddim::new(
            schedule,
            n,
            spec.timestep_spacing,
            spec.eta,
        )?),
        SamplerKind::Dpmpp => Box::new(dpmpp::DpmSolverPP::new(schedule, n)?),
    })
}
