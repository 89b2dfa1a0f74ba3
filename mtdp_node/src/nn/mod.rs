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
        matmul_t(x, &self.weight, self.bias.as_ref())
    }
}

/// `x @ w^T + b` for `x` of any rank >= 2: leading dimensions are folded into one matrix so
/// that a single GEMM runs (candle's broadcast batched matmul is far slower at batch > 1).
pub fn matmul_t(x: &Tensor, w: &Tensor, b: Option<&Tensor>) -> Result<Tensor> {
    let dims = x.dims().to_vec();
    let k = *dims
        .last()
        .ok_or_else(|| crate::Error::input("matmul of a scalar"))?;
    let rows: usize = dims[..dims.len() - 1].iter().product();
    let x2 = if x.is_contiguous() {
        x.reshape((rows, k))?
    } else {
        x.contiguous()?.reshape((rows, k))?
    };
    let mut y = x2.matmul(&w.t()?)?;
    if let Some(b) = b {
        y = y.broadcast_add(b)?;
    }
    let mut out = dims;
    if let Some(last) = out.last_mut() {
        *last = w.dim(0)?;
    }
    Ok(y.reshape(out)?)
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

thread_local! {
    static DROPOUT_RNG: std::cell::RefCell<rand::rngs::StdRng> =
        std::cell::RefCell::new(<rand::rngs::StdRng as rand::SeedableRng>::seed_from_u64(0));
}

/// Seeds the dropout masks drawn on this thread (the trainer seeds it every step, so that
/// training, and resuming it, is reproducible).
pub fn seed_dropout(seed: u64) {
    DROPOUT_RNG
        .with(|r| *r.borrow_mut() = <rand::rngs::StdRng as rand::SeedableRng>::seed_from_u64(seed));
}

/// Dropout, active only while training; masks come from the seeded thread-local RNG.
pub fn dropout(x: &Tensor, p: f64, train: bool) -> Result<Tensor> {
    if !(train && p > 0.0) {
        return Ok(x.clone());
    }
    use rand::Rng;
    let keep = 1.0 - p;
    let n = x.elem_count();
    let mask: Vec<f32> = DROPOUT_RNG.with(|r| {
        let mut r = r.borrow_mut();
        (0..n)
            .map(|_| {
                if r.gen::<f64>() < keep {
                    (1.0 / keep) as f32
                } else {
                    0.0
                }
            })
            .collect()
    });
    let mask = Tensor::from_vec(mask, x.shape(), x.device())?.to_dtype(x.dtype())?;
    Ok((x * mask)?)
}

/// Mish activation, x * tanh(softplus(x)).
pub fn mish(x: &Tensor) -> Result<Tensor> {
    Ok(candle_nn::ops::mish(x)?)
}

/// SiLU activation.
pub fn silu(x: &Tensor) -> Result<Tensor> {
    Ok(candle_nn::Activation::Silu.forward(x)?)
}
