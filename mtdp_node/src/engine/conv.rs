//! 1-D convolutions on the engine: `Conv1d` (any kernel, stride, zero padding) and the
//! UNet's `ConvTranspose1d(k 4, stride 2, pad 1)`, both as one im2col GEMM over a batch, with
//! their backward passes.
//!
//! Activations are channel-last, `(b, t, c)` row-major (a row per time step), so a window of
//! `k` consecutive time steps is `k * c` contiguous values: the im2col matrix is built from
//! row copies, and the weights are repacked once per step into the matching `(out, k, in)`
//! order (PyTorch stores `(out, in, k)`; transposed convolutions `(in, out, k)`). The GEMMs and
//! the bias are [`super::im2col`]'s. As in [`super::conv2d`], where the GEMM can read the
//! im2col matrix from the input ([`Im2col::implicit`]) the forward and the weight gradient
//! do so (the tape keeps the input), and a stride-1 convolution's input gradient is the
//! implicit convolution of the output gradient with the flipped weights.

use std::ops::Range;

use super::gemm::conv::{self as implicit, Im2col};
use super::gemm::Isa;
use super::im2col::{self, Shape};
use super::params::Layout;
use crate::{Error, Result};

/// Which map a [`Conv`] computes.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
enum Kind {
    /// `Conv1d(c_in, c_out, k, stride, padding)`.
    Forward { stride: usize, pad: usize },
    /// `ConvTranspose1d(c_in, c_out, 4, stride 2, padding 1)`: output length `2 t`.
    Up2,
}

/// A 1-D convolution over weights in the flat buffer.
#[derive(Clone, Debug)]
pub struct Conv {
    w: Range<usize>,
    b: Option<Range<usize>>,
    pub c_in: usize,
    pub c_out: usize,
    k: usize,
    kind: Kind,
}

/// What a convolution's forward keeps for its backward: the im2col matrix and the repacked
/// weights (rows of the GEMM's `B^T`).
#[derive(Clone, Debug, Default)]
pub struct ConvTape {
    /// The im2col matrix, or the input itself when `implicit`.
    col: Vec<f32>,
    implicit: bool,
    w: Vec<f32>,
    /// The GEMM's output before the scatter (transposed convolutions).
    z: Vec<f32>,
    b: usize,
    t: usize,
}

/// The backward's scratch, shared by every convolution of a network.
#[derive(Clone, Debug, Default)]
pub struct ConvScratch {
    dcol: Vec<f32>,
    dw: Vec<f32>,
    dz: Vec<f32>,
}

impl Conv {
    /// `<prefix>.weight` (c_out, c_in, k) and `<prefix>.bias`.
    pub fn new(
        l: &Layout,
        prefix: &str,
        (c_in, c_out, k): (usize, usize, usize),
        stride: usize,
        pad: usize,
    ) -> Result<Self> {
        if k == 0 || stride == 0 {
            return Err(Error::config(format!(
                "fast engine: convolution `{prefix}` has kernel {k}, stride {stride}"
            )));
        }
        Ok(Self {
            w: l.range(&format!("{prefix}.weight"), &[c_out, c_in, k])?,
            b: Some(l.range(&format!("{prefix}.bias"), &[c_out])?),
            c_in,
            c_out,
            k,
            kind: Kind::Forward { stride, pad },
        })
    }

    /// `ConvTranspose1d(c, c, 4, stride 2, padding 1)`: `<prefix>.weight` (c_in, c_out, 4).
    pub fn up2(l: &Layout, prefix: &str, c_in: usize, c_out: usize) -> Result<Self> {
        Ok(Self {
            w: l.range(&format!("{prefix}.weight"), &[c_in, c_out, 4])?,
            b: Some(l.range(&format!("{prefix}.bias"), &[c_out])?),
            c_in,
            c_out,
            k: 4,
            kind: Kind::Up2,
        })
    }

    /// Output length for input length `t`.
    pub fn t_out(&self, t: usize) -> usize {
        match self.kind {
            Kind::Forward { stride, pad } => (t + 2 * pad).saturating_sub(self.k) / stride + 1,
            Kind::Up2 => 2 * t,
        }
    }

    /// Width of an im2col row.
    fn col_width(&self) -> usize {
        match self.kind {
            Kind::Forward { .. } => self.k * self.c_in,
            Kind::Up2 => 2 * self.c_in,
        }
    }

    /// Rows of the GEMM per sample (output steps; windows for a transposed convolution).
    fn gemm_rows(&self, t: usize) -> usize {
        match self.kind {
            Kind::Forward { .. } => self.t_out(t),
            Kind::Up2 => t + 1,
        }
    }

    /// Width of the GEMM's output.
    fn gemm_cols(&self) -> usize {
        match self.kind {
            Kind::Forward { .. } => self.c_out,
            Kind::Up2 => 2 * self.c_out,
        }
    }

    /// The weights as the GEMM's `(gemm_cols, col_width)` matrix.
    fn repack(&self, p: &[f32], out: &mut Vec<f32>) {
        let w = &p[self.w.clone()];
        let (ci, co, k) = (self.c_in, self.c_out, self.k);
        match self.kind {
            Kind::Forward { .. } => im2col::repack(w, (co, ci, k), out),
            Kind::Up2 => {
                out.resize(self.gemm_cols() * self.col_width(), 0.0);
                // y[2m] = [x[m-1], x[m]] . [W3; W1], y[2m+1] = [x[m], x[m+1]] . [W2; W0]
                let taps = [[3, 1], [2, 0]];
                for (phase, tap) in taps.iter().enumerate() {
                    for o in 0..co {
                        let row =
                            &mut out[(phase * co + o) * 2 * ci..(phase * co + o + 1) * 2 * ci];
                        for (half, &j) in tap.iter().enumerate() {
                            for c in 0..ci {
                                row[half * ci + c] = w[(c * co + o) * 4 + j];
                            }
                        }
                    }
                }
            }
        }
    }

    /// Adds the GEMM-ordered weight gradient `dw` into `g` in PyTorch's order.
    fn unpack_add(&self, dw: &[f32], g: &mut [f32]) {
        let g = &mut g[self.w.clone()];
        let (ci, co, k) = (self.c_in, self.c_out, self.k);
        match self.kind {
            Kind::Forward { .. } => im2col::unpack_add(dw, (co, ci, k), g),
            Kind::Up2 => {
                let taps = [[3, 1], [2, 0]];
                for (phase, tap) in taps.iter().enumerate() {
                    for o in 0..co {
                        let row = &dw[(phase * co + o) * 2 * ci..(phase * co + o + 1) * 2 * ci];
                        for (half, &j) in tap.iter().enumerate() {
                            for c in 0..ci {
                                g[(c * co + o) * 4 + j] += row[half * ci + c];
                            }
                        }
                    }
                }
            }
        }
    }

    /// The im2col matrix of `x` (b, t, c_in) into `col`.
    fn im2col(&self, x: &[f32], b: usize, t: usize, col: &mut Vec<f32>) {
        let ci = self.c_in;
        let (rows, w) = (self.gemm_rows(t), self.col_width());
        col.resize(b * rows * w, 0.0);
        // (window start, taps): tap j of output row r reads input step start(r) + j
        let (stride, shift, taps) = match self.kind {
            Kind::Forward { stride, pad } => (stride, pad as isize, self.k),
            Kind::Up2 => (1, 1, 2),
        };
        for bi in 0..b {
            let xs = &x[bi * t * ci..(bi + 1) * t * ci];
            for r in 0..rows {
                let dst = &mut col[(bi * rows + r) * w..(bi * rows + r + 1) * w];
                for j in 0..taps {
                    let src = (r * stride + j) as isize - shift;
                    let d = &mut dst[j * ci..(j + 1) * ci];
                    if src >= 0 && (src as usize) < t {
                        let s = src as usize;
                        d.copy_from_slice(&xs[s * ci..(s + 1) * ci]);
                    } else {
                        d.fill(0.0);
                    }
                }
            }
        }
    }

    /// Adds the im2col gradient `dcol` into `dx` (b, t, c_in).
    fn col2im(&self, dcol: &[f32], b: usize, t: usize, dx: &mut [f32]) {
        let ci = self.c_in;
        let (rows, w) = (self.gemm_rows(t), self.col_width());
        let (stride, shift, taps) = match self.kind {
            Kind::Forward { stride, pad } => (stride, pad as isize, self.k),
            Kind::Up2 => (1, 1, 2),
        };
        for bi in 0..b {
            let xs = &mut dx[bi * t * ci..(bi + 1) * t * ci];
            for r in 0..rows {
                let src_row = &dcol[(bi * rows + r) * w..(bi * rows + r + 1) * w];
                for j in 0..taps {
                    let s = (r * stride + j) as isize - shift;
                    if s >= 0 && (s as usize) < t {
                        let s = s as usize;
                        xs[s * ci..(s + 1) * ci]
                            .iter_mut()
                            .zip(&src_row[j * ci..(j + 1) * ci])
                            .for_each(|(a, d)| *a += d);
                    }
                }
            }
        }
    }

    /// `y` (b, t_out, c_out) from `x` (b, t, c_in); keeps what the backward needs in `tape`.
    #[allow(clippy::too_many_arguments)]
    pub fn forward(
        &self,
        isa: Isa,
        p: &[f32],
        x: &[f32],
        b: usize,
        t: usize,
        y: &mut [f32],
        tape: &mut ConvTape,
    ) {
        let sh = self.shape(b, t);
        let (rows, n) = (sh.rows, sh.n);
        let co = self.c_out;
        tape.b = b;
        tape.t = t;
        let geom = self.geometry(b, t);
        tape.implicit = geom.implicit(isa);
        if tape.implicit {
            tape.col.clear();
            tape.col.extend_from_slice(&x[..geom.input_len()]);
        } else {
            self.im2col(x, b, t, &mut tape.col);
        }
        self.repack(p, &mut tape.w);
        let to = self.t_out(t);
        let bias = self.b.as_ref().map(|r| &p[r.clone()]);
        // a transposed convolution's GEMM writes 2-row windows, scattered into `y` below
        let out: &mut [f32] = match self.kind {
            Kind::Forward { .. } => y,
            Kind::Up2 => {
                tape.z.resize(rows * n, 0.0);
                &mut tape.z
            }
        };
        if tape.implicit {
            implicit::col_times_wt(
                isa,
                &geom,
                &tape.col,
                &tape.w,
                n,
                &mut out[..rows * n],
                false,
            );
        } else {
            im2col::forward(isa, sh, &tape.col, &tape.w, &mut out[..rows * n]);
        }
        if let Kind::Up2 = self.kind {
            let wins = t + 1;
            for bi in 0..b {
                for m in 0..t {
                    let even = &tape.z[(bi * wins + m) * n..(bi * wins + m) * n + co];
                    let odd = &tape.z[(bi * wins + m + 1) * n + co..(bi * wins + m + 2) * n];
                    let y0 = (bi * to + 2 * m) * co;
                    y[y0..y0 + co].copy_from_slice(even);
                    y[y0 + co..y0 + 2 * co].copy_from_slice(odd);
                }
            }
        }
        if let Some(bias) = bias {
            im2col::add_bias(&mut y[..b * to * co], bias);
        }
    }

    /// From `dy` (b, t_out, c_out): adds the weight and bias gradients into `g` and writes
    /// (or adds, with `acc_dx`) `dx` (b, t, c_in).
    #[allow(clippy::too_many_arguments)]
    pub fn backward(
        &self,
        isa: Isa,
        tape: &ConvTape,
        dy: &[f32],
        dx: Option<&mut [f32]>,
        acc_dx: bool,
        g: &mut [f32],
        s: &mut ConvScratch,
    ) {
        let (b, t) = (tape.b, tape.t);
        let sh = self.shape(b, t);
        let (rows, n) = (sh.rows, sh.n);
        let co = self.c_out;
        let to = self.t_out(t);
        if let Some(bias) = &self.b {
            im2col::bias_grad(&dy[..b * to * co], &mut g[bias.clone()]);
        }
        // the GEMM's output gradient
        let dz: &[f32] = match self.kind {
            Kind::Forward { .. } => &dy[..rows * n],
            Kind::Up2 => {
                s.dz.clear();
                s.dz.resize(rows * n, 0.0);
                let wins = t + 1;
                for bi in 0..b {
                    for m in 0..t {
                        let y0 = (bi * to + 2 * m) * co;
                        let e = (bi * wins + m) * n;
                        s.dz[e..e + co].copy_from_slice(&dy[y0..y0 + co]);
                        let o = (bi * wins + m + 1) * n + co;
                        s.dz[o..o + co].copy_from_slice(&dy[y0 + co..y0 + 2 * co]);
                    }
                }
                &s.dz
            }
        };
        if !tape.implicit {
            let dcol = dx.is_some().then_some(&mut s.dcol);
            im2col::backward(isa, sh, dz, (&tape.col, &tape.w), &mut s.dw, dcol);
            self.unpack_add(&s.dw, g);
        } else {
            s.dw.resize(n * sh.cw, 0.0);
            let geom = self.geometry(b, t);
            implicit::dyt_times_col(isa, &geom, dz, n, &tape.col, &mut s.dw, false);
            self.unpack_add(&s.dw, g);
            if let Some(dx) = dx {
                let dx = &mut dx[..b * t * self.c_in];
                if let Some(back) = self.transposed(b, t).filter(|g| g.implicit(isa)) {
                    im2col::flip_transpose(&tape.w, (co, self.c_in, self.k), &mut s.dw);
                    implicit::col_times_wt(isa, &back, dz, &s.dw, self.c_in, dx, acc_dx);
                    return;
                }
                im2col::col_grad(isa, sh, dz, &tape.w, &mut s.dcol);
                if !acc_dx {
                    dx.fill(0.0);
                }
                self.col2im(&s.dcol, b, t, dx);
            }
            return;
        }
        if let Some(dx) = dx {
            let dx = &mut dx[..b * t * self.c_in];
            if !acc_dx {
                dx.fill(0.0);
            }
            self.col2im(&s.dcol, b, t, dx);
        }
    }

    /// The im2col matrix of `b` samples of length `t` as a 1-pixel-high image: a row per
    /// output step (per window of a transposed convolution).
    fn geometry(&self, b: usize, t: usize) -> Im2col {
        let (kw, stride, pad_w) = match self.kind {
            Kind::Forward { stride, pad } => (self.k, stride, pad),
            Kind::Up2 => (2, 1, 1),
        };
        Im2col {
            n: b,
            h: 1,
            w: t,
            c: self.c_in,
            kh: 1,
            kw,
            stride,
            pad_h: 0,
            pad_w,
        }
    }

    /// For a stride-1 convolution, the im2col matrix of its output (`b` samples of input
    /// length `t`) whose product with the weights of [`im2col::flip_transpose`] is the input
    /// gradient.
    fn transposed(&self, b: usize, t: usize) -> Option<Im2col> {
        let Kind::Forward { stride: 1, pad } = self.kind else {
            return None;
        };
        if pad >= self.k {
            return None;
        }
        let g = Im2col {
            n: b,
            h: 1,
            w: self.t_out(t),
            c: self.c_out,
            kh: 1,
            kw: self.k,
            stride: 1,
            pad_h: 0,
            pad_w: self.k - 1 - pad,
        };
        (g.out_size() == (1, t)).then_some(g)
    }

    /// The GEMM of one forward over `b` samples of length `t`.
    fn shape(&self, b: usize, t: usize) -> Shape {
        Shape {
            rows: b * self.gemm_rows(t),
            n: self.gemm_cols(),
            cw: self.col_width(),
        }
    }

    /// Multiply-adds of one forward over `b` samples of length `t`.
    pub fn macs(&self, b: usize, t: usize) -> f64 {
        let s = self.shape(b, t);
        (s.rows * s.n * s.cw) as f64
    }
}
