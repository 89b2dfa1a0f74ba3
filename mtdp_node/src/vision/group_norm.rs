//! `nn.GroupNorm` over (B, C, ...) tensors, with a fused inference kernel.
//!
//! [`GroupNorm::forward`] is composed from differentiable candle ops (training). At inference
//! on the CPU (f32 / f64), [`GroupNorm::forward_t`] runs one custom op that computes each
//! group's mean and variance in f64 (two passes) and writes `relu?(x * scale + shift)` in a
//! third, instead of about ten whole-tensor candle ops (which cost milliseconds on the stem's
//! 64x42x42 map).

use candle_core::{CpuStorage, CustomOp3, DType, Layout, Shape, Tensor, D};
use candle_nn::{Init, VarBuilder};

use crate::{Error, Result};

/// `nn.GroupNorm(groups, channels)` over (B, C, ...) inputs, eps 1e-5, affine.
#[derive(Clone, Debug)]
pub struct GroupNorm {
    pub weight: Tensor,
    pub bias: Tensor,
    pub groups: usize,
    pub eps: f64,
}

impl GroupNorm {
    pub fn new(channels: usize, groups: usize, vb: VarBuilder) -> Result<Self> {
        if groups == 0 || !channels.is_multiple_of(groups) {
            return Err(Error::config(format!(
                "GroupNorm: {groups} groups do not divide {channels} channels"
            )));
        }
        let weight = vb.get_with_hints(channels, "weight", Init::Const(1.0))?;
        let bias = vb.get_with_hints(channels, "bias", Init::Const(0.0))?;
        Ok(Self {
            weight,
            bias,
            groups,
            eps: 1e-5,
        })
    }

    /// The GroupNorm the ResNet uses for `channels` channels: `GroupNorm(C / 16, C)`.
    pub fn for_resnet(channels: usize, vb: VarBuilder) -> Result<Self> {
        Self::new(channels, channels / 16, vb)
    }

    /// GroupNorm, then ReLU when `relu`; the fused kernel unless `train` (or not on the CPU).
    pub fn forward_t(&self, x: &Tensor, relu: bool, train: bool) -> Result<Tensor> {
        if !train
            && x.device().is_cpu()
            && matches!(x.dtype(), DType::F32 | DType::F64)
            && x.dtype() == self.weight.dtype()
            && x.dtype() == self.bias.dtype()
            && x.rank() >= 3
        {
            self.check(x)?;
            let x = x.contiguous()?;
            let op = FusedGroupNorm {
                groups: self.groups,
                eps: self.eps,
                relu,
            };
            return Ok(x.apply_op3_no_bwd(&self.weight, &self.bias, &op)?);
        }
        let y = self.forward(x)?;
        Ok(if relu { y.relu()? } else { y })
    }

    fn check(&self, x: &Tensor) -> Result<()> {
        let dims = x.dims();
        if dims.len() < 3 || dims[1] != self.weight.dim(0)? {
            return Err(Error::input(format!(
                "GroupNorm over {} channels expects (B, {}, ...), got {:?}",
                self.weight.dim(0)?,
                self.weight.dim(0)?,
                x.shape()
            )));
        }
        Ok(())
    }

    /// GroupNorm composed from differentiable ops.
    pub fn forward(&self, x: &Tensor) -> Result<Tensor> {
        let dims = x.dims();
        if dims.len() < 3 {
            return Err(Error::input(format!(
                "GroupNorm expects (B, C, ...), got {:?}",
                x.shape()
            )));
        }
        let (b, c) = (dims[0], dims[1]);
        if c != self.weight.dim(0)? {
            return Err(Error::input(format!(
                "GroupNorm over {} channels got {:?}",
                self.weight.dim(0)?,
                x.shape()
            )));
        }
        let n = x.elem_count() / (b * self.groups);
        let xg = x.reshape((b, self.groups, n))?;
        let mean = (xg.sum_keepdim(D::Minus1)? / n as f64)?;
        let xc = xg.broadcast_sub(&mean)?;
        let var = (xc.sqr()?.sum_keepdim(D::Minus1)? / n as f64)?;
        let y = xc.broadcast_mul(&(var + self.eps)?.sqrt()?.recip()?)?;
        let mut shape = vec![1usize; dims.len()];
        shape[1] = c;
        let w = self.weight.reshape(shape.as_slice())?;
        let bias = self.bias.reshape(shape.as_slice())?;
        Ok(y.reshape(dims)?.broadcast_mul(&w)?.broadcast_add(&bias)?)
    }
}

/// The fused inference kernel: (x, weight, bias) -> relu?(GroupNorm(x)). `x` contiguous.
struct FusedGroupNorm {
    groups: usize,
    eps: f64,
    relu: bool,
}

impl FusedGroupNorm {
    fn run<T: candle_core::WithDType>(
        &self,
        x: &[T],
        lx: &Layout,
        w: &[T],
        lw: &Layout,
        b: &[T],
        lb: &Layout,
    ) -> candle_core::Result<Vec<T>> {
        let dims = lx.dims();
        let (n_batch, c) = (dims[0], dims[1]);
        let hw: usize = dims[2..].iter().product();
        let x = match lx.contiguous_offsets() {
            Some((start, end)) => &x[start..end],
            None => candle_core::bail!("fused group norm: input is not contiguous"),
        };
        let param = |v: &[T], l: &Layout, i: usize| -> f64 {
            v[l.start_offset() + i * l.stride()[0]].to_f64()
        };
        let cpg = c / self.groups;
        let mut out = Vec::with_capacity(x.len());
        for bi in 0..n_batch {
            for g in 0..self.groups {
                let start = (bi * c + g * cpg) * hw;
                let xs = &x[start..start + cpg * hw];
                let n = xs.len() as f64;
                let mean = xs.iter().map(|v| v.to_f64()).sum::<f64>() / n;
                let var = xs
                    .iter()
                    .map(|v| {
                        let d = v.to_f64() - mean;
                        d * d
                    })
                    .sum::<f64>()
                    / n;
                let inv = 1.0 / (var + self.eps).sqrt();
                for ci in 0..cpg {
                    let ch = g * cpg + ci;
                    let scale = param(w, lw, ch) * inv;
                    let shift = param(b, lb, ch) - mean * scale;
                    let (scale, shift) = (T::from_f64(scale), T::from_f64(shift));
                    let zero = T::zero();
                    for v in &xs[ci * hw..(ci + 1) * hw] {
                        let y = *v * scale + shift;
                        out.push(if self.relu && y < zero { zero } else { y });
                    }
                }
            }
        }
        Ok(out)
    }
}

impl CustomOp3 for FusedGroupNorm {
    fn name(&self) -> &'static str {
        "vision-group-norm"
    }

    fn cpu_fwd(
        &self,
        sx: &CpuStorage,
        lx: &Layout,
        sw: &CpuStorage,
        lw: &Layout,
        sb: &CpuStorage,
        lb: &Layout,
    ) -> candle_core::Result<(CpuStorage, Shape)> {
        let shape = lx.shape().clone();
        let c = shape.dims()[1];
        if lw.dims() != [c] || lb.dims() != [c] || !c.is_multiple_of(self.groups) {
            candle_core::bail!("fused group norm: bad parameters for {shape:?}");
        }
        let out = match (sx, sw, sb) {
            (CpuStorage::F32(x), CpuStorage::F32(w), CpuStorage::F32(b)) => {
                CpuStorage::F32(self.run(x, lx, w, lw, b, lb)?)
            }
            (CpuStorage::F64(x), CpuStorage::F64(w), CpuStorage::F64(b)) => {
                CpuStorage::F64(self.run(x, lx, w, lw, b, lb)?)
            }
            _ => candle_core::bail!("fused group norm: only f32 / f64 with matching parameters"),
        };
        Ok((out, shape))
    }
}
