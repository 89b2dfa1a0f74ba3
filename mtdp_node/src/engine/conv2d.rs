//! 2-D convolutions on the engine (the ResNet trunk's `Conv2d`: any square kernel, stride and
//! zero padding, with or without bias) as one im2col GEMM over a batch, with the backward.
//!
//! Activations are channel-last, `(n, h, w, c)` row-major (a row of `c` values per pixel), so
//! one tap of a window is `c` contiguous values and the im2col matrix is built from row copies
//! (a whole kernel row at a time where the stride is 1); the GEMMs, the weight repacking and
//! the bias are [`super::im2col`]'s. Where the GEMM can read the im2col matrix from the
//! images as it packs them ([`Im2col::implicit`]: the bf16 path on AVX-512 BF16, channels a
//! multiple of 16), the forward and the weight gradient do so, and the tape keeps a copy of
//! the input (a ninth of the matrix for 3 x 3) instead of the matrix.

use std::ops::Range;

use super::gemm::conv::{self as implicit, Im2col};
use super::gemm::Isa;
use super::im2col::{self, Shape};
use super::params::Layout;
use crate::{Error, Result};

/// A `Conv2d(c_in, c_out, k, stride, pad)` over weights in the flat buffer.
#[derive(Clone, Debug)]
pub struct Conv2d {
    w: Range<usize>,
    b: Option<Range<usize>>,
    pub c_in: usize,
    pub c_out: usize,
    k: usize,
    stride: usize,
    pad: usize,
    /// The weights never change ([`Self::freeze`]): a tape's repacked copy is reused.
    frozen: bool,
}

/// What the forward keeps for the backward: the im2col matrix (or, when `implicit`, the
/// input itself), the repacked weights and the input size.
#[derive(Clone, Debug, Default)]
pub struct Conv2dTape {
    col: Vec<f32>,
    implicit: bool,
    w: Vec<f32>,
    n: usize,
    h: usize,
    wd: usize,
}

/// The backward's scratch, shared by every convolution of a network.
#[derive(Clone, Debug, Default)]
pub struct Conv2dScratch {
    dcol: Vec<f32>,
    dw: Vec<f32>,
}

impl Conv2dTape {
    /// The batch of the last forward.
    pub fn batch(&self) -> usize {
        self.n
    }
}

impl Conv2d {
    /// `<prefix>.weight` (c_out, c_in, k, k), and `<prefix>.bias` (c_out) when `bias`.
    pub fn new(
        l: &Layout,
        prefix: &str,
        (c_in, c_out, k): (usize, usize, usize),
        stride: usize,
        pad: usize,
        bias: bool,
    ) -> Result<Self> {
        if k == 0 || stride == 0 || c_in == 0 || c_out == 0 {
            return Err(Error::config(format!(
                "fast engine: convolution `{prefix}` has kernel {k}, stride {stride}, \
                 channels {c_in} -> {c_out}"
            )));
        }
        Ok(Self {
            w: l.range(&format!("{prefix}.weight"), &[c_out, c_in, k, k])?,
            b: if bias {
                Some(l.range(&format!("{prefix}.bias"), &[c_out])?)
            } else {
                None
            },
            c_in,
            c_out,
            k,
            stride,
            pad,
            frozen: false,
        })
    }

    /// Declares the weights fixed (inference): each tape repacks them once, on its first
    /// forward, instead of on every forward. A tape must then only ever see one parameter
    /// buffer.
    pub fn freeze(&mut self) {
        self.frozen = true;
    }

    /// Output size for an `h x w` input.
    pub fn out_size(&self, h: usize, w: usize) -> (usize, usize) {
        let f = |n: usize| (n + 2 * self.pad).saturating_sub(self.k) / self.stride + 1;
        (f(h), f(w))
    }

    /// Width of an im2col row.
    fn col_width(&self) -> usize {
        self.k * self.k * self.c_in
    }

    /// `(c_out, c_in, taps)` of the weights.
    fn dims(&self) -> (usize, usize, usize) {
        (self.c_out, self.c_in, self.k * self.k)
    }

    /// For output coordinate `o` along one axis of length `len`: the first input index of
    /// the window (may be negative) and the taps `lo..hi` that fall inside the input.
    #[inline]
    fn taps(&self, o: usize, len: usize) -> (isize, usize, usize) {
        let start = (o * self.stride) as isize - self.pad as isize;
        let lo = (-start).max(0) as usize;
        let hi = ((len as isize - start).max(0) as usize).min(self.k);
        (start, lo, hi.max(lo))
    }

    /// The im2col matrix of `x` (n, h, w, c_in) into `col` (n * ho * wo, k * k * c_in).
    fn im2col(&self, x: &[f32], n: usize, h: usize, w: usize, col: &mut Vec<f32>) {
        let (ci, k) = (self.c_in, self.k);
        let (ho, wo) = self.out_size(h, w);
        let cw = self.col_width();
        col.resize(n * ho * wo * cw, 0.0);
        for bi in 0..n {
            let xs = &x[bi * h * w * ci..(bi + 1) * h * w * ci];
            for oy in 0..ho {
                let (sy, ylo, yhi) = self.taps(oy, h);
                for ox in 0..wo {
                    let (sx, xlo, xhi) = self.taps(ox, w);
                    let r = (bi * ho + oy) * wo + ox;
                    let dst = &mut col[r * cw..(r + 1) * cw];
                    for ky in 0..k {
                        let row = &mut dst[ky * k * ci..(ky + 1) * k * ci];
                        if ky < ylo || ky >= yhi {
                            row.fill(0.0);
                            continue;
                        }
                        let iy = (sy + ky as isize) as usize;
                        row[..xlo * ci].fill(0.0);
                        row[xhi * ci..].fill(0.0);
                        if xhi > xlo {
                            let ix0 = (sx + xlo as isize) as usize;
                            if self.stride == 1 {
                                let s = (iy * w + ix0) * ci;
                                row[xlo * ci..xhi * ci]
                                    .copy_from_slice(&xs[s..s + (xhi - xlo) * ci]);
                            } else {
                                for kx in xlo..xhi {
                                    let s = (iy * w + (sx + kx as isize) as usize) * ci;
                                    row[kx * ci..(kx + 1) * ci].copy_from_slice(&xs[s..s + ci]);
                                }
                            }
                        }
                    }
                }
            }
        }
    }

    /// Adds the im2col gradient `dcol` into `dx` (n, h, w, c_in).
    fn col2im(&self, dcol: &[f32], n: usize, h: usize, w: usize, dx: &mut [f32]) {
        let (ci, k) = (self.c_in, self.k);
        let (ho, wo) = self.out_size(h, w);
        let cw = self.col_width();
        for bi in 0..n {
            let xs = &mut dx[bi * h * w * ci..(bi + 1) * h * w * ci];
            for oy in 0..ho {
                let (sy, ylo, yhi) = self.taps(oy, h);
                for ox in 0..wo {
                    let (sx, xlo, xhi) = self.taps(ox, w);
                    let r = (bi * ho + oy) * wo + ox;
                    let src = &dcol[r * cw..(r + 1) * cw];
                    for ky in ylo..yhi {
                        let iy = (sy + ky as isize) as usize;
                        for kx in xlo..xhi {
                            let s = (iy * w + (sx + kx as isize) as usize) * ci;
                            let d = &src[(ky * k + kx) * ci..(ky * k + kx + 1) * ci];
                            xs[s..s + ci].iter_mut().zip(d).for_each(|(a, v)| *a += v);
                        }
                    }
                }
            }
        }
    }

    /// `y` (n, ho, wo, c_out) from `x` (n, h, w, c_in); keeps what the backward needs.
    #[allow(clippy::too_many_arguments)]
    pub fn forward(
        &self,
        isa: Isa,
        p: &[f32],
        x: &[f32],
        (n, h, w): (usize, usize, usize),
        y: &mut [f32],
        tape: &mut Conv2dTape,
    ) {
        let sh = self.shape(n, h, w);
        (tape.n, tape.h, tape.wd) = (n, h, w);
        let g = self.geometry(n, h, w);
        tape.implicit = g.implicit(isa);
        if tape.implicit {
            tape.col.clear();
            tape.col.extend_from_slice(&x[..g.input_len()]);
        } else {
            self.im2col(x, n, h, w, &mut tape.col);
        }
        if !(self.frozen && tape.w.len() == sh.n * sh.cw) {
            im2col::repack(&p[self.w.clone()], self.dims(), &mut tape.w);
        }
        let y = &mut y[..sh.rows * sh.n];
        if tape.implicit {
            implicit::col_times_wt(isa, &g, &tape.col, &tape.w, sh.n, y, false);
        } else {
            im2col::forward(isa, sh, &tape.col, &tape.w, y);
        }
        if let Some(b) = &self.b {
            im2col::add_bias(y, &p[b.clone()]);
        }
    }

    /// From `dy` (n, ho, wo, c_out): adds the weight (and bias) gradients into `g` and, when
    /// `dx` is given, writes (or adds, with `acc_dx`) the input gradient (n, h, w, c_in).
    #[allow(clippy::too_many_arguments)]
    pub fn backward(
        &self,
        isa: Isa,
        tape: &Conv2dTape,
        dy: &[f32],
        dx: Option<&mut [f32]>,
        acc_dx: bool,
        g: &mut [f32],
        s: &mut Conv2dScratch,
    ) {
        let (n, h, w) = (tape.n, tape.h, tape.wd);
        let sh = self.shape(n, h, w);
        let dy = &dy[..sh.rows * sh.n];
        if let Some(b) = &self.b {
            im2col::bias_grad(dy, &mut g[b.clone()]);
        }
        if !tape.implicit {
            let dcol = dx.is_some().then_some(&mut s.dcol);
            im2col::backward(isa, sh, dy, (&tape.col, &tape.w), &mut s.dw, dcol);
            im2col::unpack_add(&s.dw, self.dims(), &mut g[self.w.clone()]);
            if let Some(dx) = dx {
                let dx = &mut dx[..n * h * w * self.c_in];
                if !acc_dx {
                    dx.fill(0.0);
                }
                self.col2im(&s.dcol, n, h, w, dx);
            }
            return;
        }
        let geom = self.geometry(n, h, w);
        s.dw.resize(sh.n * sh.cw, 0.0);
        implicit::dyt_times_col(isa, &geom, dy, sh.n, &tape.col, &mut s.dw, false);
        im2col::unpack_add(&s.dw, self.dims(), &mut g[self.w.clone()]);
        let Some(dx) = dx else { return };
        let dx = &mut dx[..n * h * w * self.c_in];
        if let Some(back) = self.transposed(n, h, w).filter(|b| b.implicit(isa)) {
            // stride 1: dx is the convolution of dy with the kernel flipped and its input and
            // output channels swapped, over `k - 1 - pad` zeros
            im2col::flip_transpose(&tape.w, self.dims(), &mut s.dw);
            implicit::col_times_wt(isa, &back, dy, &s.dw, self.c_in, dx, acc_dx);
        } else {
            im2col::col_grad(isa, sh, dy, &tape.w, &mut s.dcol);
            if !acc_dx {
                dx.fill(0.0);
            }
            self.col2im(&s.dcol, n, h, w, dx);
        }
    }

    /// For a stride-1 convolution, the im2col matrix of its output (`n` images of `h x w`
    /// input) whose product with the weights of [`im2col::flip_transpose`] is the input gradient.
    fn transposed(&self, n: usize, h: usize, w: usize) -> Option<Im2col> {
        if self.stride != 1 || self.pad >= self.k {
            return None;
        }
        let (ho, wo) = self.out_size(h, w);
        let pad = self.k - 1 - self.pad;
        let g = Im2col {
            n,
            h: ho,
            w: wo,
            c: self.c_out,
            kh: self.k,
            kw: self.k,
            stride: 1,
            pad_h: pad,
            pad_w: pad,
        };
        (g.out_size() == (h, w)).then_some(g)
    }

    /// The im2col matrix of `n` images of `h x w`.
    fn geometry(&self, n: usize, h: usize, w: usize) -> Im2col {
        Im2col {
            n,
            h,
            w,
            c: self.c_in,
            kh: self.k,
            kw: self.k,
            stride: self.stride,
            pad_h: self.pad,
            pad_w: self.pad,
        }
    }

    /// The GEMM of one forward over `n` images of `h x w`.
    fn shape(&self, n: usize, h: usize, w: usize) -> Shape {
        let (ho, wo) = self.out_size(h, w);
        Shape {
            rows: n * ho * wo,
            n: self.c_out,
            cw: self.col_width(),
        }
    }

    /// Multiply-adds of one forward over `n` images of `h x w`.
    pub fn macs(&self, n: usize, h: usize, w: usize) -> f64 {
        let s = self.shape(n, h, w);
        (s.rows * s.n * s.cw) as f64
    }
}
