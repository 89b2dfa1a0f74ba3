//! AdamW and the EMA of the weights, fused over the flat parameter buffer: one pass per step
//! over parameters, gradients and both moments, with diffusion_policy's decay groups (see
//! [`crate::train::optim::decays`]) and global-norm clipping. The same arithmetic as
//! [`crate::train::optim::AdamW`] and [`crate::train::ema::Ema`] on candle tensors.

use std::ops::Range;

use super::params::Layout;
use crate::train::ema::EmaConfig;
use crate::train::optim::{decays, AdamWConfig};
use crate::{Error, Result};

/// AdamW over a flat buffer.
#[derive(Clone, Debug)]
pub struct FlatAdamW {
    cfg: AdamWConfig,
    /// Ranges of the buffer that are weight-decayed.
    decayed: Vec<Range<usize>>,
    pub m: Vec<f32>,
    pub v: Vec<f32>,
    pub step: u64,
}

impl FlatAdamW {
    pub fn new(layout: &Layout, cfg: AdamWConfig) -> Self {
        let decayed = layout
            .slots()
            .iter()
            .filter(|s| decays(&s.name, &s.shape))
            .map(|s| s.range.clone())
            .collect();
        Self {
            cfg,
            decayed,
            m: vec![0.0; layout.len()],
            v: vec![0.0; layout.len()],
            step: 0,
        }
    }

    /// One update at learning rate `lr`; returns the gradient norm before clipping. A
    /// non-finite norm is an error and leaves everything unchanged.
    pub fn step(&mut self, p: &mut [f32], g: &[f32], lr: f64) -> Result<f64> {
        let norm = g
            .iter()
            .map(|&x| (x as f64) * (x as f64))
            .sum::<f64>()
            .sqrt();
        if !norm.is_finite() {
            return Err(Error::input(format!(
                "gradient norm is {norm}: the loss diverged (lower the learning rate)"
            )));
        }
        let clip = match self.cfg.grad_clip {
            Some(c) if norm > c => (c / (norm + 1e-6)) as f32,
            _ => 1.0,
        };
        self.step += 1;
        let (b1, b2) = self.cfg.betas;
        let bc1 = (1.0 - b1.powi(self.step as i32)) as f32;
        let bc2 = (1.0 - b2.powi(self.step as i32)) as f32;
        let (b1, b2) = (b1 as f32, b2 as f32);
        let (lr32, eps) = (lr as f32, self.cfg.eps as f32);
        let wd = (1.0 - lr * self.cfg.weight_decay) as f32;
        let total = p.len();
        let c = AdamConsts {
            clip,
            b1,
            b2,
            bc1,
            bc2,
            lr: lr32,
            eps,
            wd,
        };
        let mut update = |r: Range<usize>, decay: bool| {
            adam_update(
                c,
                decay,
                &mut p[r.clone()],
                &g[r.clone()],
                &mut self.m[r.clone()],
                &mut self.v[r],
            );
        };
        let mut at = 0;
        let decay_on = self.cfg.weight_decay > 0.0;
        for r in self.decayed.clone() {
            if r.start > at {
                update(at..r.start, false);
            }
            update(r.clone(), decay_on);
            at = r.end;
        }
        if at < total {
            update(at..total, false);
        }
        Ok(norm)
    }
}

/// The per-step constants of an AdamW update.
#[derive(Clone, Copy, Debug)]
pub struct AdamConsts {
    clip: f32,
    b1: f32,
    b2: f32,
    bc1: f32,
    bc2: f32,
    lr: f32,
    eps: f32,
    wd: f32,
}

crate::engine::math::vectorized!(
    adam_update(c: AdamConsts, decay: bool, p: &mut [f32], g: &[f32], m: &mut [f32], v: &mut [f32]) {
        for (((p, &g), m), v) in p.iter_mut().zip(g).zip(m.iter_mut()).zip(v.iter_mut()) {
            let g = g * c.clip;
            *m = *m * c.b1 + g * (1.0 - c.b1);
            *v = *v * c.b2 + g * g * (1.0 - c.b2);
            if decay {
                *p *= c.wd;
            }
            let u = (*m / c.bc1) / ((*v / c.bc2).sqrt() + c.eps);
            *p -= u * c.lr;
        }
    }
);

crate::engine::math::vectorized!(
    ema_update(a: f32, b: f32, e: &mut [f32], p: &[f32]) {
        for (e, &x) in e.iter_mut().zip(p) {
            *e = *e * a + x * b;
        }
    }
);

/// The EMA of a flat buffer (diffusion_policy's `EMAModel` schedule, [`EmaConfig::decay`]).
#[derive(Clone, Debug)]
pub struct FlatEma {
    cfg: EmaConfig,
    pub weights: Vec<f32>,
    pub updates: u64,
}

impl FlatEma {
    pub fn new(p: &[f32], cfg: EmaConfig) -> Self {
        Self {
            cfg,
            weights: p.to_vec(),
            updates: 0,
        }
    }

    /// One update towards `p`; returns the decay used.
    pub fn update(&mut self, p: &[f32]) -> f64 {
        let d = self.cfg.decay(self.updates);
        let (a, b) = (d as f32, (1.0 - d) as f32);
        ema_update(a, b, &mut self.weights, p);
        self.updates += 1;
        d
    }
}
