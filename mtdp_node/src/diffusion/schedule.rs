//! The training noise schedule: betas, cumulative alphas, the forward process `add_noise` and
//! the training target; plus the inference timestep layouts diffusers uses
//! ([`spaced_timesteps`]), shared by the samplers.
//!
//! Everything is computed in f64; tensors handed out are f32 (the networks' dtype).

use candle_core::{DType, Tensor};

use super::{BetaSchedule, PredictionType, ScheduleConfig, TimestepSpacing};
use crate::{Error, Result};

/// Largest beta of the cosine schedule (diffusers' `max_beta`).
const MAX_BETA: f64 = 0.999;

/// The forward (noising) process of a diffusion model.
#[derive(Clone, Debug)]
pub struct NoiseSchedule {
    cfg: ScheduleConfig,
    betas: Vec<f64>,
    alphas_cumprod: Vec<f64>,
    /// `sqrt(alpha_bar_t)` per training timestep, f32, shape (T,).
    sqrt_ab: Tensor,
    /// `sqrt(1 - alpha_bar_t)` per training timestep, f32, shape (T,).
    sqrt_one_minus_ab: Tensor,
}

impl NoiseSchedule {
    /// Builds the schedule described by `cfg` (diffusers' `DDPMScheduler.__init__`).
    pub fn new(cfg: &ScheduleConfig) -> Result<Self> {
        let t = cfg.num_train_timesteps;
        if t == 0 {
            return Err(Error::config("num_train_timesteps must be at least 1"));
        }
        if !(cfg.clip_sample_range > 0.0 && cfg.clip_sample_range.is_finite()) {
            return Err(Error::config(format!(
                "clip_sample_range must be positive, got {}",
                cfg.clip_sample_range
            )));
        }
        let betas: Vec<f64> = match cfg.beta_schedule {
            BetaSchedule::Linear => {
                check_beta_range(cfg)?;
                linspace(cfg.beta_start, cfg.beta_end, t)
            }
            BetaSchedule::ScaledLinear => {
                check_beta_range(cfg)?;
                linspace(cfg.beta_start.sqrt(), cfg.beta_end.sqrt(), t)
                    .into_iter()
                    .map(|b| b * b)
                    .collect()
            }
            BetaSchedule::SquaredcosCapV2 => {
                let alpha_bar = |x: f64| {
                    ((x + 0.008) / 1.008 * std::f64::consts::FRAC_PI_2)
                        .cos()
                        .powi(2)
                };
                (0..t)
                    .map(|i| {
                        let t1 = i as f64 / t as f64;
                        let t2 = (i + 1) as f64 / t as f64;
                        (1.0 - alpha_bar(t2) / alpha_bar(t1)).min(MAX_BETA)
                    })
                    .collect()
            }
        };
        let alphas_cumprod: Vec<f64> = betas
            .iter()
            .scan(1.0f64, |acc, b| {
                *acc *= 1.0 - b;
                Some(*acc)
            })
            .collect();
        let dev = candle_core::Device::Cpu;
        let to_f32 =
            |v: Vec<f64>| -> Result<Tensor> { Ok(Tensor::new(v, &dev)?.to_dtype(DType::F32)?) };
        let sqrt_ab = to_f32(alphas_cumprod.iter().map(|a| a.sqrt()).collect())?;
        let sqrt_one_minus_ab = to_f32(alphas_cumprod.iter().map(|a| (1.0 - a).sqrt()).collect())?;
        Ok(Self {
            cfg: cfg.clone(),
            betas,
            alphas_cumprod,
            sqrt_ab,
            sqrt_one_minus_ab,
        })
    }

    pub fn config(&self) -> &ScheduleConfig {
        &self.cfg
    }

    /// The number of training timesteps T (timesteps are 0..T).
    pub fn num_train_timesteps(&self) -> usize {
        self.cfg.num_train_timesteps
    }

    /// beta_t for t in 0..T.
    pub fn betas(&self) -> &[f64] {
        &self.betas
    }

    /// alpha_bar_t = prod_{s <= t} (1 - beta_s) for t in 0..T.
    pub fn alphas_cumprod(&self) -> &[f64] {
        &self.alphas_cumprod
    }

    /// The forward process: `sqrt(ab_t) * x0 + sqrt(1 - ab_t) * noise`, with one timestep per
    /// batch row. `timesteps` is (B,) of an integer dtype; `x0` and `noise` are (B, ...).
    pub fn add_noise(&self, x0: &Tensor, noise: &Tensor, timesteps: &Tensor) -> Result<Tensor> {
        if x0.shape() != noise.shape() {
            return Err(Error::input(format!(
                "add_noise: sample {:?} and noise {:?} differ in shape",
                x0.dims(),
                noise.dims()
            )));
        }
        let b = x0.dim(0)?;
        if timesteps.dims() != [b] {
            return Err(Error::input(format!(
                "add_noise: expected timesteps of shape ({b},), got {:?}",
                timesteps.dims()
            )));
        }
        let idx = match timesteps.dtype() {
            DType::U8 | DType::U32 | DType::I64 => timesteps.clone(),
            other => {
                return Err(Error::input(format!(
                    "add_noise: timesteps must be an integer tensor, got {other:?}"
                )))
            }
        };
        let tmax = idx.to_dtype(DType::I64)?.to_vec1::<i64>()?;
        let n = self.num_train_timesteps() as i64;
        if let Some(bad) = tmax.iter().find(|&&t| t < 0 || t >= n) {
            return Err(Error::input(format!(
                "add_noise: timestep {bad} outside 0..{n}"
            )));
        }
        let dev = x0.device();
        let mut shape = vec![b];
        shape.resize(x0.rank(), 1);
        let sa = self
            .sqrt_ab
            .to_device(dev)?
            .index_select(&idx.to_device(dev)?, 0)?
            .reshape(shape.as_slice())?
            .to_dtype(x0.dtype())?;
        let s1 = self
            .sqrt_one_minus_ab
            .to_device(dev)?
            .index_select(&idx.to_device(dev)?, 0)?
            .reshape(shape.as_slice())?
            .to_dtype(x0.dtype())?;
        Ok((x0.broadcast_mul(&sa)? + noise.broadcast_mul(&s1)?)?)
    }

    /// What the network learns to predict: the noise (`epsilon`) or the clean sample (`sample`).
    pub fn training_target(&self, x0: &Tensor, noise: &Tensor) -> Tensor {
        match self.cfg.prediction_type {
            PredictionType::Epsilon => noise.clone(),
            PredictionType::Sample => x0.clone(),
        }
    }

    /// alpha_bar at `t`, or `before_start` for `None` (the step after the last timestep).
    pub(crate) fn alpha_bar_or(&self, t: Option<usize>, before_start: f64) -> f64 {
        t.map_or(before_start, |t| self.alphas_cumprod[t])
    }
}

/// Checks the arguments every sampler's `step` receives.
pub(crate) fn check_step_args(
    len: usize,
    step_index: usize,
    model_output: &Tensor,
    sample: &Tensor,
) -> Result<()> {
    if step_index >= len {
        return Err(Error::input(format!(
            "step index {step_index} out of range: the sampler has {len} steps"
        )));
    }
    if model_output.shape() != sample.shape() {
        return Err(Error::input(format!(
            "model output {:?} and sample {:?} differ in shape",
            model_output.dims(),
            sample.dims()
        )));
    }
    Ok(())
}

/// The caller's noise for a stochastic step, checked against the sample's shape.
pub(crate) fn required_noise<'a>(
    noise: Option<&'a Tensor>,
    sample: &Tensor,
    step_index: usize,
) -> Result<&'a Tensor> {
    let n = noise.ok_or_else(|| {
        Error::input(format!(
            "sampler step {step_index} is stochastic and needs noise (see Sampler::needs_noise)"
        ))
    })?;
    if n.shape() != sample.shape() {
        return Err(Error::input(format!(
            "noise {:?} and sample {:?} differ in shape",
            n.dims(),
            sample.dims()
        )));
    }
    Ok(n)
}

fn check_beta_range(cfg: &ScheduleConfig) -> Result<()> {
    let ok = |b: f64| b > 0.0 && b < 1.0;
    if !ok(cfg.beta_start) || !ok(cfg.beta_end) {
        return Err(Error::config(format!(
            "beta_start and beta_end must lie in (0, 1), got {} and {}",
            cfg.beta_start, cfg.beta_end
        )));
    }
    Ok(())
}

/// numpy's `linspace(start, stop, num)` (endpoint included, `start + i * step`, last = stop).
pub(crate) fn linspace(start: f64, stop: f64, num: usize) -> Vec<f64> {
    match num {
        0 => vec![],
        1 => vec![start],
        _ => {
            let step = (stop - start) / (num - 1) as f64;
            let mut v: Vec<f64> = (0..num).map(|i| i as f64 * step + start).collect();
            v[num - 1] = stop;
            v
        }
    }
}

/// numpy's `arange(start, stop, step)` for floats: `ceil((stop - start) / step)` values
/// `start + i * step`.
fn arange(start: f64, stop: f64, step: f64) -> Vec<f64> {
    let len = ((stop - start) / step).ceil().max(0.0) as usize;
    (0..len).map(|i| start + i as f64 * step).collect()
}

/// numpy's `round` (halves to even), as a timestep.
fn round_index(x: f64) -> i64 {
    x.round_ties_even() as i64
}

/// The inference timesteps (descending) that diffusers' `DDPMScheduler` / `DDIMScheduler`
/// `set_timesteps(n)` produces for `spacing` over `t_train` training steps. `steps_offset`
/// applies to `leading` only, as in diffusers.
pub fn spaced_timesteps(
    t_train: usize,
    n: usize,
    spacing: TimestepSpacing,
    steps_offset: usize,
) -> Result<Vec<usize>> {
    if n == 0 || n > t_train {
        return Err(Error::config(format!(
            "num_inference_steps must be in 1..={t_train}, got {n}"
        )));
    }
    let ts: Vec<i64> = match spacing {
        TimestepSpacing::Linspace => linspace(0.0, (t_train - 1) as f64, n)
            .into_iter()
            .rev()
            .map(round_index)
            .collect(),
        TimestepSpacing::Leading => {
            let ratio = t_train / n;
            (0..n)
                .rev()
                .map(|i| (i * ratio + steps_offset) as i64)
                .collect()
        }
        TimestepSpacing::Trailing => {
            // numpy's arange can yield one value too many (a length of n + 1e-15 rounds up),
            // which diffusers turns into timestep -1; the first n values are the intended ones.
            let ratio = t_train as f64 / n as f64;
            arange(t_train as f64, 0.0, -ratio)
                .into_iter()
                .take(n)
                .map(|x| round_index(x) - 1)
                .collect()
        }
    };
    checked_timesteps(ts, t_train)
}

/// DPM-Solver's `linspace` layout: `linspace(0, T-1, n+1).round()[::-1][:-1]`.
pub fn dpm_linspace_timesteps(t_train: usize, n: usize) -> Result<Vec<usize>> {
    if n == 0 || n > t_train {
        return Err(Error::config(format!(
            "num_inference_steps must be in 1..={t_train}, got {n}"
        )));
    }
    let ts: Vec<i64> = linspace(0.0, (t_train - 1) as f64, n + 1)
        .into_iter()
        .rev()
        .take(n)
        .map(round_index)
        .collect();
    checked_timesteps(ts, t_train)
}

fn checked_timesteps(ts: Vec<i64>, t_train: usize) -> Result<Vec<usize>> {
    ts.into_iter()
        .map(|t| {
            usize::try_from(t)
                .ok()
                .filter(|&t| t < t_train)
                .ok_or_else(|| {
                    Error::config(format!(
                        "inference timestep {t} falls outside 0..{t_train} (check steps_offset)"
                    ))
                })
        })
        .collect()
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn trailing_and_linspace_have_n_entries_for_every_n() {
        for t in [10usize, 50, 100, 1000] {
            for n in 1..=t {
                for s in [
                    TimestepSpacing::Leading,
                    TimestepSpacing::Trailing,
                    TimestepSpacing::Linspace,
                ] {
                    let ts = spaced_timesteps(t, n, s, 0).unwrap();
                    assert_eq!(ts.len(), n, "T={t} N={n} {s:?}");
                    assert!(ts.windows(2).all(|w| w[0] >= w[1]), "T={t} N={n} {s:?}");
                }
                assert_eq!(dpm_linspace_timesteps(t, n).unwrap().len(), n);
            }
        }
    }

    #[test]
    fn steps_offset_out_of_range_is_an_error() {
        assert!(spaced_timesteps(100, 10, TimestepSpacing::Leading, 1).is_ok());
        assert!(spaced_timesteps(100, 10, TimestepSpacing::Leading, 10).is_err());
    }

    #[test]
    fn linear_schedules_hit_their_endpoints() {
        let cfg = ScheduleConfig {
            beta_schedule: BetaSchedule::ScaledLinear,
            beta_start: 1e-4,
            beta_end: 0.02,
            num_train_timesteps: 50,
            ..Default::default()
        };
        let s = NoiseSchedule::new(&cfg).unwrap();
        assert!((s.betas()[0] - 1e-4).abs() < 1e-15);
        assert!((s.betas()[49] - 0.02).abs() < 1e-15);
        let cfg = ScheduleConfig {
            beta_schedule: BetaSchedule::Linear,
            ..cfg
        };
        let s = NoiseSchedule::new(&cfg).unwrap();
        assert!((s.betas()[25] - (1e-4 + 25.0 * (0.02 - 1e-4) / 49.0)).abs() < 1e-15);
        let ab: f64 = s.betas().iter().map(|b| 1.0 - b).product();
        assert!((s.alphas_cumprod()[49] - ab).abs() < 1e-15);
    }
}
