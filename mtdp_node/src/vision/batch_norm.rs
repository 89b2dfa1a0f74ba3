//! `nn.BatchNorm2d` in evaluation mode: `(x - running_mean) / sqrt(running_var + eps) * weight
//! + bias` per channel, folded once into `x * scale + shift`.
//!
//! Only imported policies use it (LeRobot with `use_group_norm: false`, diffusion_policy's
//! shared robomimic encoders): training here uses GroupNorm, so there is no training mode and
//! no update of the running statistics. Weight names are torchvision's: `weight`, `bias`,
//! `running_mean`, `running_var` (`num_batches_tracked` is not needed and not read).

use candle_core::{DType, Tensor};
use candle_nn::VarBuilder;

use crate::{Error, Result};

/// torchvision's default BatchNorm epsilon.
pub const BATCH_NORM_EPS: f64 = 1e-5;

/// A BatchNorm2d with its running statistics folded into one affine map per channel.
#[derive(Clone, Debug)]
pub struct BatchNorm {
    /// (C,) `weight / sqrt(running_var + eps)`.
    scale: Tensor,
    /// (C,) `bias - running_mean * scale`.
    shift: Tensor,
}

impl BatchNorm {
    /// Loads `weight`, `bias`, `running_mean`, `running_var` (each (C,)) from `vb`.
    pub fn new(channels: usize, vb: VarBuilder) -> Result<Self> {
        let get = |name: &str| -> Result<Vec<f64>> {
            let t = vb.get(channels, name)?;
            Ok(t.to_dtype(DType::F64)?.to_vec1::<f64>()?)
        };
        let (w, b, mean, var) = (
            get("weight")?,
            get("bias")?,
            get("running_mean")?,
            get("running_var")?,
        );
        if let Some(v) = var
            .iter()
            .find(|v| v.is_nan() || **v < 0.0 || v.is_infinite())
        {
            return Err(Error::config(format!(
                "BatchNorm `{}`: running_var holds {v}; variances must be finite and >= 0",
                vb.prefix()
            )));
        }
        let scale: Vec<f64> = w
            .iter()
            .zip(&var)
            .map(|(w, v)| w / (v + BATCH_NORM_EPS).sqrt())
            .collect();
        let shift: Vec<f64> = b
            .iter()
            .zip(&mean)
            .zip(&scale)
            .map(|((b, m), s)| b - m * s)
            .collect();
        let dev = vb.device();
        let dtype = vb.dtype();
        Ok(Self {
            scale: Tensor::new(scale, dev)?.to_dtype(dtype)?,
            shift: Tensor::new(shift, dev)?.to_dtype(dtype)?,
        })
    }

    /// (B, C, ...) -> the normalized map, then ReLU when `relu`. `train` is refused: the
    /// running statistics are not updated here.
    pub fn forward_t(&self, x: &Tensor, relu: bool, train: bool) -> Result<Tensor> {
        if train {
            return Err(Error::config(
                "a BatchNorm image encoder serves imported policies only: train with \
                 obs.vision.norm: group_norm",
            ));
        }
        let dims = x.dims();
        let c = self.scale.dim(0)?;
        if dims.len() < 3 || dims[1] != c {
            return Err(Error::input(format!(
                "BatchNorm over {c} channels expects (B, {c}, ...), got {:?}",
                x.shape()
            )));
        }
        let mut shape = vec![1usize; dims.len()];
        shape[1] = c;
        let y = x
            .broadcast_mul(&self.scale.reshape(shape.as_slice())?)?
            .broadcast_add(&self.shift.reshape(shape.as_slice())?)?;
        Ok(if relu { y.relu()? } else { y })
    }
}
