//! Layers shared by the networks, named like their PyTorch counterparts so that
//! `state_dict` keys map one-to-one onto [`candle_nn::VarBuilder`] paths.
//!
//! Fused CPU kernels (softmax, layer norm) have no backward pass in candle; every layer here
//! takes a `train` flag and uses the differentiable composed form while training.

pub mod attention;
pub mod embedding;
pub mod modulation;
pub mod transformer;

use candle_core::{Module, Tensor, D};
use candle_nn::{Init, VarBuilder};

use crate::Result;

/// Initialisation used by diffusion_policy's transformers: N(0, 0.02) weights, zero biases.
pub const DP_INIT: Init = Init::Randn {
    mean: 0.0,
    stdev: 0.02,
};

/// A `nn.Linear` (weight (out, in), bias (out)).
#[derive(Clone, Debug)]
pub struct Linear {
    pub weight: Tensor,
    pub bias: Option<Tensor>,
}

impl Linear {
    /// Linear with PyTorch's default init (kaiming-uniform), as `nn.Linear`.
    pub fn new(in_dim: usize, out_dim: usize, vb: VarBuilder) -> Result<Self> {
        let l = candle_nn::linear(in_dim, out_dim, vb)?;
        Ok(Self {
            weight: l.weight().clone(),
            bias: l.bias().cloned(),
        })
    }

    /// Linear with an explicit weight init and zero bias.
    pub fn with_init(in_dim: usize, out_dim: usize, init: Init, vb: VarBuilder) -> Result<Self> {
        let weight = vb.get_with_hints((out_dim, in_dim), "weight", init)?;
        let bias = vb.get_with_hints(out_dim, "bias", Init::Const(0.0))?;
        Ok(Self {
            weight,
            bias: Some(bias),
        })
    }

    /// Linear whose weight and bias start at zero (adaLN-Zero, final layers).
    pub fn zeros(in_dim: usize, out_dim: usize, vb: VarBuilder) -> Result<Self> {
        Self::with_init(in_dim, out_dim, Init::Const(0.0), vb)
    }

    pub fn forward(&self, x: &Tensor) -> Result<Tensor> {
        let y = match x.rank() {
            2 => x.matmul(&self.weight.t()?)?,
            _ => x.broadcast_matmul(&self.weight.t()?)?,
        };
        Ok(match &self.bias {
            Some(b) => y.broadcast_add(b)?,
            None => y,
        })
    }
}

/// A `nn.LayerNorm` over the last dimension.
#[derive(Clone, Debug)]
pub struct LayerNorm {
    pub weight: Option<Tensor>,
    pub bias: Option<Tensor>,
    pub eps: f64,
    dim: usize,
}

impl LayerNorm {
    /// Affine LayerNorm (`weight`, `bias`), eps 1e-5.
    pub fn new(dim: usize, vb: VarBuilder) -> Result<Self> {
        let weight = vb.get_with_hints(dim, "weight", Init::Const(1.0))?;
        let bias = vb.get_with_hints(dim, "bias", Init::Const(0.0))?;
        Ok(Self {
            weight: Some(weight),
            bias: Some(bias),
            eps: 1e-5,
            dim,
        })
    }

    /// LayerNorm without affine parameters (DiT's `elementwise_affine=False`, eps 1e-6).
    pub fn no_affine(dim: usize, eps: f64) -> Self {
        Self {
            weight: None,
            bias: None,
            eps,
            dim,
        }
    }

    pub fn forward_t(&self, x: &Tensor, train: bool) -> Result<Tensor> {
        if !train && x.is_contiguous() {
            if let (Some(w), Some(b)) = (&self.weight, &self.bias) {
                return Ok(candle_nn::ops::layer_norm(x, w, b, self.eps as f32)?);
            }
        }
        let mean = (x.sum_keepdim(D::Minus1)? / self.dim as f64)?;
        let xc = x.broadcast_sub(&mean)?;
        let var = (xc.sqr()?.sum_keepdim(D::Minus1)? / self.dim as f64)?;
        let mut y = xc.broadcast_div(&(var + self.eps)?.sqrt()?)?;
        if let Some(w) = &self.weight {
            y = y.broadcast_mul(w)?;
        }
        if let Some(b) = &self.bias {
            y = y.broadcast_add(b)?;
        }
        Ok(y)
    }
}

/// Softmax over the last dimension: fused when not training.
pub fn softmax_last(x: &Tensor, train: bool) -> Result<Tensor> {
    Ok(if train {
        candle_nn::ops::softmax(x, D::Minus1)?
    } else {
        candle_nn::ops::softmax_last_dim(&x.contiguous()?)?
    })
}

/// Dropout, active only while training.
pub fn dropout(x: &Tensor, p: f64, train: bool) -> Result<Tensor> {
    if train && p > 0.0 {
        Ok(candle_nn::ops::dropout(x, p as f32)?)
    } else {
        Ok(x.clone())
    }
}

/// Mish activation, x * tanh(softplus(x)).
pub fn mish(x: &Tensor) -> Result<Tensor> {
    Ok(candle_nn::ops::mish(x)?)
}

/// SiLU activation.
pub fn silu(x: &Tensor) -> Result<Tensor> {
    Ok(candle_nn::Activation::Silu.forward(x)?)
}
