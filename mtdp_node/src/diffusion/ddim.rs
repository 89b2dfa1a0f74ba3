//! ddim sampler (skeleton).

use candle_core::Tensor;

use super::{NoiseSchedule, Sampler};
use crate::Result;

pub struct Ddim {}

impl Ddim {
    pub fn new(
        _s: &NoiseSchedule,
        _n: usize,
        _spacing: super::TimestepSpacing,
        _eta: f64,
    ) -> Result<Self> {
        todo!()
    }
}

impl Sampler for Ddim {
    fn timesteps(&self) -> &[usize] {
        todo!()
    }
    fn needs_noise(&self, _i: usize) -> bool {
        todo!()
    }
    fn step(&mut self, _m: &Tensor, _i: usize, _s: &Tensor, _n: Option<&Tensor>) -> Result<Tensor> {
        todo!()
    }
}
