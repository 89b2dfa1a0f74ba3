//! SpatialSoftmax: feature map -> keypoints (Finn et al., "Deep Spatial Autoencoders"), the
//! pooling head of robomimic's and LeRobot's image encoders.
//!
//! # Structure
//!
//! - [`SpatialSoftmax`] (`nets`): a 1x1 `Conv2d(C, K)` with bias turns the (B, C, h, w) map
//!   into K keypoint maps; each is softmaxed over its h*w positions after dividing by the
//!   temperature (1 for LeRobot and our training; robomimic's `pool.temperature` buffer for
//!   imported diffusion_policy encoders, read from their weights at import); the keypoint is the expected position over the grid
//!   `pos_x = linspace(-1, 1, w)` (columns, left to right) and `pos_y = linspace(-1, 1, h)`
//!   (rows, top to bottom), as numpy's `meshgrid` builds it (a size-1 axis sits at -1). Output
//!   (B, 2K) laid out `[x_0, y_0, x_1, y_1, ...]` (robomimic's / LeRobot's (B, K, 2) flattened).
//! - [`SpatialSoftmaxHead`]: `pool` (the above) then `out` = `Linear(2K, out_dim)` and ReLU.
//!   The ReLU is LeRobot's choice (`DiffusionRgbEncoder`: `relu(out(flatten(pool(x))))`);
//!   robomimic's `VisualCore` has no activation after its linear.
//!
//! Names: `pool.nets.weight` (K, C, 1, 1), `pool.nets.bias` (K), `out.weight` (out_dim, 2K),
//! `out.bias` — LeRobot's `DiffusionRgbEncoder` names, so its checkpoints map by dropping the
//! `backbone.` trunk renaming (see [`super::obs_encoder`]); LeRobot's `pool.pos_grid` buffer is
//! not a parameter here (the grid is rebuilt from the feature map's size).

use candle_core::{DType, Device, Tensor};
use candle_nn::{Init, VarBuilder};

use crate::nn::{softmax_last, Linear};
use crate::{Error, Result};

/// The keypoint layer (`nets` conv + spatial soft-argmax).
#[derive(Clone, Debug)]
pub struct SpatialSoftmax {
    /// (K, C) view of the 1x1 conv weight.
    weight: Tensor,
    bias: Tensor,
    num_kp: usize,
    in_channels: usize,
    temperature: f64,
}

impl SpatialSoftmax {
    /// PyTorch's default `Conv2d` init: weight and bias uniform in +-1/sqrt(C).
    pub fn new(in_channels: usize, num_kp: usize, vb: VarBuilder) -> Result<Self> {
        if in_channels == 0 || num_kp == 0 {
            return Err(Error::config(format!(
                "SpatialSoftmax needs positive channels and keypoints, got {in_channels} and {num_kp}"
            )));
        }
        let bound = 1.0 / (in_channels as f64).sqrt();
        let init = Init::Uniform {
            lo: -bound,
            up: bound,
        };
        let vb = vb.pp("nets");
        let weight = vb.get_with_hints((num_kp, in_channels, 1, 1), "weight", init)?;
        let bias = vb.get_with_hints(num_kp, "bias", init)?;
        Ok(Self {
            weight: weight.reshape((num_kp, in_channels))?,
            bias,
            num_kp,
            in_channels,
            temperature: 1.0,
        })
    }

    /// The same layer with the logits divided by `temperature` before the softmax.
    pub fn with_temperature(mut self, temperature: f64) -> Result<Self> {
        if !(temperature > 0.0 && temperature.is_finite()) {
            return Err(Error::config(format!(
                "SpatialSoftmax temperature must be positive, got {temperature}"
            )));
        }
        self.temperature = temperature;
        Ok(self)
    }

    pub fn num_keypoints(&self) -> usize {
        self.num_kp
    }

    /// (B, C, h, w) -> (B, 2K) keypoints in [-1, 1].
    pub fn forward_t(&self, x: &Tensor, train: bool) -> Result<Tensor> {
        let (b, c, h, w) = x.dims4().map_err(|_| {
            Error::input(format!(
                "SpatialSoftmax expects (B, C, h, w), got {:?}",
                x.shape()
            ))
        })?;
        if c != self.in_channels {
            return Err(Error::input(format!(
                "SpatialSoftmax over {} channels got {:?}",
                self.in_channels,
                x.shape()
            )));
        }
        // 1x1 conv as one matmul: (K, C) x (B, C, hw) -> (B, K, hw).
        let logits = self
            .weight
            .broadcast_matmul(&x.reshape((b, c, h * w))?)?
            .broadcast_add(&self.bias.reshape((self.num_kp, 1))?)?;
        let logits = if self.temperature == 1.0 {
            logits
        } else {
            (logits / self.temperature)?
        };
        let attn = softmax_last(&logits, train)?;
        let grid = pos_grid(h, w, x.dtype(), x.device())?;
        // (B, K, hw) x (hw, 2) -> (B, K, 2) -> (B, 2K)
        let kp = attn.broadcast_matmul(&grid)?;
        Ok(kp.reshape((b, 2 * self.num_kp))?)
    }
}

/// The (h*w, 2) grid of `[x, y]` positions in row-major order of the map.
pub fn pos_grid(h: usize, w: usize, dtype: DType, device: &Device) -> Result<Tensor> {
    Ok(Tensor::from_vec(pos_grid_values(h, w), (h * w, 2), device)?.to_dtype(dtype)?)
}

/// [`pos_grid`]'s values, `[x, y]` per position: `linspace(-1, 1, n)` per axis, a size-1
/// axis at -1.
pub fn pos_grid_values(h: usize, w: usize) -> Vec<f32> {
    let lin = |n: usize, i: usize| -> f32 {
        if n <= 1 {
            -1.0
        } else {
            (-1.0 + 2.0 * i as f64 / (n - 1) as f64) as f32
        }
    };
    let mut data = Vec::with_capacity(h * w * 2);
    for i in 0..h {
        for j in 0..w {
            data.push(lin(w, j));
            data.push(lin(h, i));
        }
    }
    data
}

/// SpatialSoftmax then `Linear(2K, out_dim)` and ReLU (LeRobot's head).
#[derive(Clone, Debug)]
pub struct SpatialSoftmaxHead {
    pool: SpatialSoftmax,
    out: Linear,
}

impl SpatialSoftmaxHead {
    /// `vb` is the encoder's prefix; the head's tensors are `pool.nets.*` and `out.*` under it.
    pub fn new(in_channels: usize, num_kp: usize, out_dim: usize, vb: VarBuilder) -> Result<Self> {
        Self::with_temperature(in_channels, num_kp, out_dim, 1.0, vb)
    }

    /// [`Self::new`] with a softmax temperature other than 1.
    pub fn with_temperature(
        in_channels: usize,
        num_kp: usize,
        out_dim: usize,
        temperature: f64,
        vb: VarBuilder,
    ) -> Result<Self> {
        if out_dim == 0 {
            return Err(Error::config(
                "SpatialSoftmax head: out_dim must be positive",
            ));
        }
        Ok(Self {
            pool: SpatialSoftmax::new(in_channels, num_kp, vb.pp("pool"))?
                .with_temperature(temperature)?,
            out: Linear::new(2 * num_kp, out_dim, vb.pp("out"))?,
        })
    }

    /// (B, C, h, w) -> (B, out_dim).
    pub fn forward_t(&self, x: &Tensor, train: bool) -> Result<Tensor> {
        let kp = self.pool.forward_t(x, train)?;
        Ok(self.out.forward(&kp)?.relu()?)
    }
}
