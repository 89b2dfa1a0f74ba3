//! Exponential moving average of the weights, as diffusion_policy's `EMAModel`:
//! decay = 1 - (1 + step / inv_gamma)^-power, clamped to [min, max], 0 for the first update.

use std::collections::BTreeMap;

use candle_core::{Tensor, Var};

use crate::Result;

#[derive(serde::Serialize, serde::Deserialize, Clone, Debug, PartialEq)]
#[serde(default)]
pub struct EmaConfig {
    pub power: f64,
    pub inv_gamma: f64,
    pub min_value: f64,
    pub max_value: f64,
    pub update_after_step: u64,
}

impl Default for EmaConfig {
    fn default() -> Self {
        Self {
            power: 0.75,
            inv_gamma: 1.0,
            min_value: 0.0,
            max_value: 0.9999,
            update_after_step: 0,
        }
    }
}

impl EmaConfig {
    /// The decay used at the `optimization_step`-th update (0-based).
    pub fn decay(&self, optimization_step: u64) -> f64 {
        let step = optimization_step.saturating_sub(self.update_after_step + 1);
        if step == 0 {
            return 0.0;
        }
        let v = 1.0 - (1.0 + step as f64 / self.inv_gamma).powf(-self.power);
        v.clamp(self.min_value, self.max_value)
    }
}

/// The averaged copy of a set of variables.
pub struct Ema {
    cfg: EmaConfig,
    pub weights: BTreeMap<String, Tensor>,
    updates: u64,
}

impl Ema {
    pub fn new(vars: &BTreeMap<String, Var>, cfg: EmaConfig) -> Result<Self> {
        let weights = vars
            .iter()
            .map(|(k, v)| Ok((k.clone(), v.as_tensor().detach().copy()?)))
            .collect::<Result<_>>()?;
        Ok(Self {
            cfg,
            weights,
            updates: 0,
        })
    }

    pub fn updates(&self) -> u64 {
        self.updates
    }

    /// Resumes from saved weights and update count.
    pub fn restore(&mut self, weights: BTreeMap<String, Tensor>, updates: u64) {
        self.weights = weights;
        self.updates = updates;
    }

    /// One update towards the current `vars`; returns the decay used.
    pub fn update(&mut self, vars: &BTreeMap<String, Var>) -> Result<f64> {
        let d = self.cfg.decay(self.updates);
        for (k, v) in vars {
            if let Some(e) = self.weights.get_mut(k) {
                *e = ((&*e * d)? + (v.as_tensor().detach() * (1.0 - d))?)?;
            }
        }
        self.updates += 1;
        Ok(d)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn decay_follows_the_reference_warmup() {
        let c = EmaConfig::default();
        assert_eq!(c.decay(0), 0.0);
        assert_eq!(c.decay(1), 0.0);
        assert!((c.decay(2) - (1.0 - 2f64.powf(-0.75))).abs() < 1e-12);
        assert!((c.decay(10_000_000) - 0.9999).abs() < 1e-12);
    }
}
