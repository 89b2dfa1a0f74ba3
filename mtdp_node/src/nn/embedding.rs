//! Sinusoidal embedding of the diffusion timestep (diffusion_policy's `SinusoidalPosEmb`).

use candle_core::{DType, Device, Tensor};

use crate::Result;

/// `[sin(t * f_i), cos(t * f_i)]` with `f_i = exp(-ln(10000) * i / (half - 1))`, `half = dim / 2`.
#[derive(Clone, Debug)]
pub struct SinusoidalPosEmb {
    pub(crate) freqs: Tensor,
    dim: usize,
}

impl SinusoidalPosEmb {
    pub fn new(dim: usize, device: &Device) -> Result<Self> {
        let half = dim / 2;
        let scale = (10000f64).ln() / (half.max(2) - 1) as f64;
        let freqs: Vec<f32> = (0..half)
            .map(|i| (-(i as f64) * scale).exp() as f32)
            .collect();
        Ok(Self {
            freqs: Tensor::from_vec(freqs, (1, half), device)?,
            dim,
        })
    }

    pub fn dim(&self) -> usize {
        self.dim
    }

    /// `t` (B,) of any dtype -> (B, dim) f32.
    pub fn forward(&self, t: &Tensor) -> Result<Tensor> {
        let t = t.to_dtype(DType::F32)?.unsqueeze(1)?;
        let arg = t.broadcast_mul(&self.freqs)?;
        Ok(Tensor::cat(&[arg.sin()?, arg.cos()?], 1)?)
    }
}
