//! AdamW with diffusion_policy's parameter groups, and global-norm gradient clipping.
//!
//! Weight decay applies to the weights of linear, attention and convolution layers (tensors of
//! rank >= 2) and not to biases, normalisation parameters (rank 1) or learned position
//! embeddings (`pos_emb`, `cond_pos_emb`) — the groups diffusion_policy's transformer builds.

use std::collections::BTreeMap;

use candle_core::backprop::GradStore;
use candle_core::{Tensor, Var};

use crate::{Error, Result};

/// AdamW hyper-parameters (PyTorch's names and defaults except the transformer betas).
#[derive(serde::Serialize, serde::Deserialize, Clone, Debug, PartialEq)]
#[serde(default)]
pub struct AdamWConfig {
    pub lr: f64,
    pub betas: (f64, f64),
    pub eps: f64,
    pub weight_decay: f64,
    /// Clip the global gradient norm to this value (none if absent).
    pub grad_clip: Option<f64>,
}

impl Default for AdamWConfig {
    fn default() -> Self {
        Self {
            lr: 1e-4,
            betas: (0.9, 0.95),
            eps: 1e-8,
            weight_decay: 1e-3,
            grad_clip: None,
        }
    }
}

/// Whether `name` (a parameter of shape `dims`) is weight-decayed.
pub fn decays(name: &str, dims: &[usize]) -> bool {
    dims.len() >= 2 && !name.ends_with("pos_emb")
}

struct Slot {
    var: Var,
    m: Tensor,
    v: Tensor,
    decay: bool,
}

/// AdamW over named variables.
pub struct AdamW {
    cfg: AdamWConfig,
    slots: BTreeMap<String, Slot>,
    step: u64,
}

impl AdamW {
    pub fn new(vars: BTreeMap<String, Var>, cfg: AdamWConfig) -> Result<Self> {
        let slots = vars
            .into_iter()
            .map(|(name, var)| {
                let m = var.as_tensor().zeros_like()?;
                let v = var.as_tensor().zeros_like()?;
                let decay = decays(&name, var.dims());
                Ok((name, Slot { var, m, v, decay }))
            })
            .collect::<Result<_>>()?;
        Ok(Self {
            cfg,
            slots,
            step: 0,
        })
    }

    pub fn steps_taken(&self) -> u64 {
        self.step
    }

    /// Names of the weight-decayed and of the not-decayed parameters.
    pub fn groups(&self) -> (Vec<&str>, Vec<&str>) {
        let (d, n): (Vec<_>, Vec<_>) = self.slots.iter().partition(|(_, s)| s.decay);
        (
            d.into_iter().map(|(k, _)| k.as_str()).collect(),
            n.into_iter().map(|(k, _)| k.as_str()).collect(),
        )
    }

    /// The global L2 norm of the gradients.
    pub fn grad_norm(&self, grads: &GradStore) -> Result<f64> {
        let mut sq = 0f64;
        for s in self.slots.values() {
            if let Some(g) = grads.get(s.var.as_tensor()) {
                sq += g.sqr()?.sum_all()?.to_scalar::<f32>()? as f64;
            }
        }
        Ok(sq.sqrt())
    }

    /// One update at learning rate `lr`; returns the gradient norm before clipping.
    pub fn step(&mut self, grads: &GradStore, lr: f64) -> Result<f64> {
        let norm = self.grad_norm(grads)?;
        if !norm.is_finite() {
            return Err(Error::input(format!(
                "gradient norm is {norm}: the loss diverged (lower the learning rate)"
            )));
        }
        let clip = match self.cfg.grad_clip {
            Some(c) if norm > c => c / (norm + 1e-6),
            _ => 1.0,
        };
        self.step += 1;
        let (b1, b2) = self.cfg.betas;
        let bc1 = 1.0 - b1.powi(self.step as i32);
        let bc2 = 1.0 - b2.powi(self.step as i32);
        for s in self.slots.values_mut() {
            let Some(g) = grads.get(s.var.as_tensor()) else {
                continue;
            };
            let g = if clip != 1.0 { (g * clip)? } else { g.clone() };
            s.m = ((&s.m * b1)? + (&g * (1.0 - b1))?)?;
            s.v = ((&s.v * b2)? + (g.sqr()? * (1.0 - b2))?)?;
            let mut p = s.var.as_tensor().clone();
            if s.decay && self.cfg.weight_decay > 0.0 {
                p = (&p * (1.0 - lr * self.cfg.weight_decay))?;
            }
            let update = ((&s.m / bc1)? / ((&s.v / bc2)?.sqrt()? + self.cfg.eps)?)?;
            s.var.set(&(p - (update * lr)?)?)?;
        }
        Ok(norm)
    }

    /// Moment tensors for a resumable state: `adam.m.<name>`, `adam.v.<name>`.
    pub fn state_tensors(&self) -> Result<BTreeMap<String, Tensor>> {
        let mut out = BTreeMap::new();
        for (k, s) in &self.slots {
            out.insert(format!("adam.m.{k}"), s.m.copy()?);
            out.insert(format!("adam.v.{k}"), s.v.copy()?);
        }
        Ok(out)
    }

    /// Restores the moments and the step count written by [`Self::state_tensors`].
    pub fn load_state(
        &mut self,
        t: &std::collections::HashMap<String, Tensor>,
        step: u64,
    ) -> Result<()> {
        for (k, s) in self.slots.iter_mut() {
            let get = |p: &str| {
                t.get(&format!("adam.{p}.{k}")).cloned().ok_or_else(|| {
                    Error::config(format!(
                        "resume state has no optimizer moment `adam.{p}.{k}`"
                    ))
                })
            };
            s.m = get("m")?;
            s.v = get("v")?;
        }
        self.step = step;
        Ok(())
    }
}
