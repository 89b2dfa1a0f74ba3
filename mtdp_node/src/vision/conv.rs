//! The bias-free 2-D convolution of the ResNet: im2col + matmul on the CPU.
//!
//! Inference on the CPU (f32 / f64) runs as one `im2col` (a custom op that writes the
//! (C·k·k, B·H_out·W_out) patch matrix, rows in the (c, kh, kw) order of a PyTorch weight) and
//! one matmul with the weight viewed as (C_out, C·k·k): no weight repacking per call (candle
//! 0.11's CPU conv2d repacks the whole kernel on every call, which dominated a batch-1 forward)
//! and the weight is read once per batch (the deep layers are bound by reading their weights).
//! For B > 1 the output is a (B, C_out, H, W) view of the (C_out, B, H, W) result (the next
//! GroupNorm makes it contiguous).
//!
//! Training uses the same two steps: the matmul's backward is candle's, the im2col's is a
//! col2im (scatter-add of the patch gradients), several times faster than candle 0.11's conv2d
//! backward (a transposed conv). Other devices and dtypes fall back to candle's `conv2d`.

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

    /// (B, C_in, H, W) -> (B, C_out, H_out, W_out); differentiable only with `train`.
    pub fn forward_t(&self, x: &Tensor, train: bool) -> Result<Tensor> {
        let (c_out, c_in, k, _) = self.weight.dims4()?;
        if x.device().is_cpu()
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
            // (C_in k k, B H_out W_out); in training its backward is col2im.
            let col = if train {
                x.apply_op1(op)?
            } else {
                x.apply_op1_no_bwd(&op)?
            };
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
#[derive(Clone, Copy, Debug)]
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

    fn bwd(
        &self,
        arg: &Tensor,
        _res: &Tensor,
        grad_res: &Tensor,
    ) -> candle_core::Result<Option<Tensor>> {
        let (b, c, h, w) = arg.dims4()?;
        let op = Col2Im {
            im2col: *self,
            dims: (b, c, h, w),
        };
        Ok(Some(grad_res.contiguous()?.apply_op1_no_bwd(&op)?))
    }
}

/// The adjoint of [`Im2Col`]: (C·k·k, B·H_out·W_out) -> (B, C, H, W), summing every patch
/// entry back onto the pixel it came from (the gradient of the patch extraction).
struct Col2Im {
    im2col: Im2Col,
    dims: (usize, usize, usize, usize),
}

impl Col2Im {
    fn run<T: candle_core::WithDType>(
        &self,
        src: &[T],
        layout: &Layout,
    ) -> candle_core::Result<Vec<T>> {
        let (b, c, h, w) = self.dims;
        let Im2Col {
            k,
            stride: s,
            padding,
        } = self.im2col;
        let p = padding as isize;
        let (h_out, w_out) = self.im2col.out_hw(h, w)?;
        let m = h_out * w_out;
        let cols = b * m;
        let src = match layout.contiguous_offsets() {
            Some((start, end)) if end - start == c * k * k * cols => &src[start..end],
            _ => candle_core::bail!(
                "col2im: expected a contiguous ({}, {cols}) input",
                c * k * k
            ),
        };
        let mut dst = vec![T::zero(); b * c * h * w];
        for bi in 0..b {
            for ci in 0..c {
                let img = &mut dst[(bi * c + ci) * h * w..(bi * c + ci + 1) * h * w];
                for kh in 0..k {
                    for kw in 0..k {
                        let row = (ci * k + kh) * k + kw;
                        let start = row * cols + bi * m;
                        let g = &src[start..start + m];
                        for oy in 0..h_out {
                            let iy = (oy * s + kh) as isize - p;
                            if iy < 0 || iy >= h as isize {
                                continue;
                            }
                            let img_row = &mut img[iy as usize * w..(iy as usize + 1) * w];
                            for ox in 0..w_out {
                                let ix = (ox * s + kw) as isize - p;
                                if ix >= 0 && ix < w as isize {
                                    img_row[ix as usize] += g[oy * w_out + ox];
                                }
                            }
                        }
                    }
                }
            }
        }
        Ok(dst)
    }
}

impl CustomOp1 for Col2Im {
    fn name(&self) -> &'static str {
        "vision-col2im"
    }

    fn cpu_fwd(
        &self,
        storage: &CpuStorage,
        layout: &Layout,
    ) -> candle_core::Result<(CpuStorage, Shape)> {
        let shape = Shape::from(self.dims);
        match storage {
            CpuStorage::F32(v) => Ok((CpuStorage::F32(self.run(v, layout)?), shape)),
            CpuStorage::F64(v) => Ok((CpuStorage::F64(self.run(v, layout)?), shape)),
            _ => candle_core::bail!("col2im: only f32 and f64 are supported"),
        }
    }
}
