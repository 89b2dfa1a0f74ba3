//! dpmpp sampler (skeleton).

use candle_core::Tensor;

use super::{NoiseSchedule, Sampler};
use crate::Result;

pub struct DpmSolverPP {}

impl DpmSolverPP {
    pub fn new(_s: &NoiseSchedule, _n: usize) -> Result<Self> {
        todo!()
    }
}

impl Sampler for DpmSolverPP {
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
