//! The bias-free 2-D convolution of the ResNet, with a fast inference path.
//!
//! Inference on the CPU (f32 / f64) runs as one `im2col` (a custom op that writes the
//! (C·k·k, B·H_out·W_out) patch matrix, rows in the (c, kh, kw) order of a PyTorch weight) and
//! one matmul with the weight viewed as (C_out, C·k·k): no weight repacking per call (candle
//! 0.11's CPU conv2d repacks the whole kernel on every call, which dominated a batch-1 forward)
//! and the weight is read once per batch (the deep layers are bound by reading their weights).
//! For B > 1 the output is a (B, C_out, H, W) view of the (C_out, B, H, W) result (the next
//! GroupNorm makes it contiguous). Training, and any other device or dtype, use candle's `conv2d`, which has a
//! backward pass.

use candle_core::{CpuStorage, CustomOp1, DType, Layout, Shape, Tensor};
use candle_nn::{Init, VarBuilder};

use crate::Result;

/// A bias-free `nn.Conv2d` (`weight` (C_out, C_in, k, k)), square kernel, stride and padding.
#[derive(Clone, Debug)]
pub struct Conv2d {
    pub weight: Tensor,
    pub stride: usize,
    pub padding: usize,
}

impl Conv2d {
    /// Kaiming-normal (fan-out, ReLU gain) weight, as torchvision's ResNet init.
    pub fn new(
        c_in: usize,
        c_out: usize,
        kernel: usize,
        stride: usize,
        padding: usize,
        vb: VarBuilder,
    ) -> Result<Self> {
        let fan_out = (c_out * kernel * kernel) as f64;
        let init = Init::Randn {
            mean: 0.0,
            stdev: (2.0 / fan_out).sqrt(),
        };
        let weight = vb.get_with_hints((c_out, c_in, kernel, kernel), "weight", init)?;
        Ok(Self {
            weight,
            stride,
            padding,
        })
    }

    /// (B, C_in, H, W) -> (B, C_out, H_out, W_out).
    pub fn forward_t(&self, x: &Tensor, train: bool) -> Result<Tensor> {
        let (c_out, c_in, k, _) = self.weight.dims4()?;
        if !train
            && x.device().is_cpu()
            && matches!(x.dtype(), DType::F32 | DType::F64)
            && x.dtype() == self.weight.dtype()
            && self.weight.is_contiguous()
        {
            let (b, _, _, _) = x.dims4()?;
            let op = Im2Col {
                k,
                stride: self.stride,
                padding: self.padding,
            };
            let (h_out, w_out) = op.out_size(x)?;
            let col = x.apply_op1_no_bwd(&op)?; // (C_in k k, B H_out W_out)
            let w = self.weight.reshape((c_out, c_in * k * k))?;
            // One matmul for the whole batch: the weight is read once.
            let y = w.matmul(&col)?; // (C_out, B H_out W_out)
            return Ok(if b == 1 {
                y.reshape((1, c_out, h_out, w_out))?
            } else {
                y.reshape((c_out, b, h_out, w_out))?.transpose(0, 1)?
            });
        }
        if train && self.stride > 1 {
            // candle 0.11's conv2d backward derives the transposed conv's output padding from the
            // height alone and fails when height and width leave different remainders: append
            // zero rows / columns that no window reads (the output is unchanged).
            let (_, _, h, w) = x.dims4()?;
            let rem = |n: usize| (n + 2 * self.padding).saturating_sub(k) % self.stride;
            let (rh, rw) = (rem(h), rem(w));
            if rh != rw {
                let r = rh.max(rw);
                let x = x
                    .pad_with_zeros(2, 0, r - rh)?
                    .pad_with_zeros(3, 0, r - rw)?;
                return Ok(x.conv2d(&self.weight, self.padding, self.stride, 1, 1)?);
            }
        }
        Ok(x.conv2d(&self.weight, self.padding, self.stride, 1, 1)?)
    }
}

/// Patch extraction: (B, C, H, W) -> (C·k·k, B·H_out·W_out), rows ordered (c, kh, kw), columns
/// (b, y, x); zero padding. Reads any strided layout.
struct Im2Col {
    k: usize,
    stride: usize,
    padding: usize,
}

impl Im2Col {
    fn out_size(&self, x: &Tensor) -> Result<(usize, usize)> {
        let (_, _, h, w) = x.dims4()?;
        Ok(self.out_hw(h, w)?)
    }

    fn out_hw(&self, h: usize, w: usize) -> candle_core::Result<(usize, usize)> {
        let (hp, wp) = (h + 2 * self.padding, w + 2 * self.padding);
        if hp < self.k || wp < self.k || self.stride == 0 {
            candle_core::bail!(
                "conv2d: kernel {} does not fit a {h}x{w} input with padding {}",
                self.k,
                self.padding
            );
        }
        Ok((
            (hp - self.k) / self.stride + 1,
            (wp - self.k) / self.stride + 1,
        ))
    }

    fn run<T: Copy + Default>(
        &self,
        src: &[T],
        layout: &Layout,
    ) -> candle_core::Result<(Vec<T>, Shape)> {
        let dims = layout.dims();
        let [b, c, h, w] = [dims[0], dims[1], dims[2], dims[3]];
        let st = layout.stride();
        let off = layout.start_offset();
        let (h_out, w_out) = self.out_hw(h, w)?;
        let (k, s, p) = (self.k, self.stride, self.padding as isize);
        let rows = c * k * k;
        let m = h_out * w_out;
        let cols = b * m;
        let mut dst = vec![T::default(); rows * cols];
        for bi in 0..b {
            for ci in 0..c {
                let base = off + bi * st[0] + ci * st[1];
                for kh in 0..k {
                    for kw in 0..k {
                        let row = (ci * k + kh) * k + kw;
                        let start = row * cols + bi * m;
                        let out = &mut dst[start..start + m];
                        for oy in 0..h_out {
                            let iy = (oy * s + kh) as isize - p;
                            if iy < 0 || iy >= h as isize {
                                continue; // stays zero
                            }
                            let src_row = base + iy as usize * st[2];
                            let out_row = &mut out[oy * w_out..(oy + 1) * w_out];
                            for (ox, o) in out_row.iter_mut().enumerate() {
                                let ix = (ox * s + kw) as isize - p;
                                if ix >= 0 && ix < w as isize {
                                    *o = src[src_row + ix as usize * st[3]];
                                }
                            }
                        }
                    }
                }
            }
        }
        Ok((dst, Shape::from((rows, cols))))
    }
}

impl CustomOp1 for Im2Col {
    fn name(&self) -> &'static str {
        "vision-im2col"
    }

    fn cpu_fwd(
        &self,
        storage: &CpuStorage,
        layout: &Layout,
    ) -> candle_core::Result<(CpuStorage, Shape)> {
        if layout.dims().len() != 4 {
            candle_core::bail!("im2col expects (B, C, H, W), got {:?}", layout.shape());
        }
        match storage {
            CpuStorage::F32(v) => {
                let (d, s) = self.run(v, layout)?;
                Ok((CpuStorage::F32(d), s))
            }
            CpuStorage::F64(v) => {
                let (d, s) = self.run(v, layout)?;
                Ok((CpuStorage::F64(d), s))
            }
            _ => candle_core::bail!("im2col: only f32 and f64 are supported"),
        }
    }
}
