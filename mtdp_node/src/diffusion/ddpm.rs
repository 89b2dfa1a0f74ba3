//! ddpm sampler (skeleton).

use candle_core::Tensor;

use super::{NoiseSchedule, Sampler};
use crate::Result;

pub struct Ddpm {}

impl Ddpm {
    pub fn new(_s: &NoiseSchedule, _n: usize, _spacing: super::TimestepSpacing) -> Result<Self> {
        todo!()
    }
}

impl Sampler for Ddpm {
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
