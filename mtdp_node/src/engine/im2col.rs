//! The GEMM half of a convolution as im2col-GEMM, shared by the 1-D ([`super::conv`]) and 2-D
//! ([`super::conv2d`]) convolutions: they build the im2col matrix of their own geometry, this
//! module does the rest.
//!
//! With `col` the `(rows, cw)` im2col matrix (a row per output position, `cw = taps * c_in`
//! values: each tap's `c_in` channels in turn) and `w` the weights as `(n, cw)` rows (`n`
//! outputs), the forward is `y = col . w^T`; the backward is `dw = dy^T . col` and
//! `dcol = dy . w`. PyTorch stores weights `(out, in, taps...)`: [`repack`] and
//! [`unpack_add`] convert to and from the `(out, taps, in)` order of the GEMM.

use super::gemm::{gemm, Isa, Trans};

/// `(c_out, c_in, taps)` weights (PyTorch's order, the taps flattened) into the GEMM's
/// `(c_out, taps, c_in)` rows.
pub(crate) fn repack(w: &[f32], (co, ci, taps): (usize, usize, usize), out: &mut Vec<f32>) {
    out.resize(co * taps * ci, 0.0);
    for o in 0..co {
        let (src, dst) = (&w[o * ci * taps..], &mut out[o * taps * ci..]);
        blocked_transpose(ci, taps, |c, j| dst[j * ci + c] = src[c * taps + j]);
    }
}

/// Calls `f(r, c)` for every `r < rows`, `c < cols`, in 16 x 16 blocks, so that a transpose
/// between two row-major matrices touches 16 cache lines of each at a time, not a line of
/// one per element.
#[inline]
fn blocked_transpose(rows: usize, cols: usize, mut f: impl FnMut(usize, usize)) {
    const B: usize = 16;
    for r0 in (0..rows).step_by(B) {
        for c0 in (0..cols).step_by(B) {
            for r in r0..(r0 + B).min(rows) {
                for c in c0..(c0 + B).min(cols) {
                    f(r, c);
                }
            }
        }
    }
}

/// Adds a weight gradient in the GEMM's `(c_out, taps, c_in)` order into `g` in PyTorch's
/// `(c_out, c_in, taps)` order (the inverse of [`repack`]).
pub(crate) fn unpack_add(dw: &[f32], (co, ci, taps): (usize, usize, usize), g: &mut [f32]) {
    for o in 0..co {
        for c in 0..ci {
            for j in 0..taps {
                g[(o * ci + c) * taps + j] += dw[(o * taps + j) * ci + c];
            }
        }
    }
}

/// The GEMM's weight rows `(c_out, taps, c_in)` as those of the transposed convolution,
/// `(c_in, taps, c_out)` with the taps in reverse order: for stride 1, the input gradient is
/// the convolution of the output gradient with these, over `taps - 1 - pad` zeros.
pub(crate) fn flip_transpose(w: &[f32], (co, ci, taps): (usize, usize, usize), out: &mut Vec<f32>) {
    out.resize(co * ci * taps, 0.0);
    for t in 0..taps {
        let tf = taps - 1 - t;
        // out[i][tf][o] = w[o][t][i]: a transpose of (co x ci) per tap
        blocked_transpose(co, ci, |o, i| {
            out[(i * taps + tf) * co + o] = w[(o * taps + t) * ci + i];
        });
    }
}

/// Adds `bias` (one value per channel) to every row of `y`.
pub(crate) fn add_bias(y: &mut [f32], bias: &[f32]) {
    for r in y.chunks_exact_mut(bias.len()) {
        r.iter_mut().zip(bias).for_each(|(y, b)| *y += b);
    }
}

/// Adds the bias gradient (the column sums of `dy`) into `gb`.
pub(crate) fn bias_grad(dy: &[f32], gb: &mut [f32]) {
    for r in dy.chunks_exact(gb.len()) {
        gb.iter_mut().zip(r).for_each(|(g, d)| *g += d);
    }
}

/// The shape of one im2col GEMM: `rows` output positions, `n` outputs per position, `cw`
/// values per im2col row.
#[derive(Clone, Copy, Debug)]
pub(crate) struct Shape {
    pub rows: usize,
    pub n: usize,
    pub cw: usize,
}

/// `y (rows, n) = col (rows, cw) . w (n, cw)^T` (overwrites `y`).
pub(crate) fn forward(isa: Isa, s: Shape, col: &[f32], w: &[f32], y: &mut [f32]) {
    gemm(
        isa,
        Trans::N,
        Trans::T,
        s.rows,
        s.n,
        s.cw,
        col,
        s.cw,
        w,
        s.cw,
        y,
        s.n,
        false,
    );
}

/// From the output gradient `dy (rows, n)`: the weight gradient `dw (n, cw)` in the GEMM's
/// order and, when asked, the im2col gradient `dcol (rows, cw)` (both overwritten).
pub(crate) fn backward(
    isa: Isa,
    s: Shape,
    dy: &[f32],
    (col, w): (&[f32], &[f32]),
    dw: &mut Vec<f32>,
    dcol: Option<&mut Vec<f32>>,
) {
    dw.resize(s.n * s.cw, 0.0);
    gemm(
        isa,
        Trans::T,
        Trans::N,
        s.n,
        s.cw,
        s.rows,
        dy,
        s.n,
        col,
        s.cw,
        dw,
        s.cw,
        false,
    );
    if let Some(dcol) = dcol {
        col_grad(isa, s, dy, w, dcol);
    }
}

/// The im2col gradient `dcol (rows, cw) = dy . w` (overwritten).
pub(crate) fn col_grad(isa: Isa, s: Shape, dy: &[f32], w: &[f32], dcol: &mut Vec<f32>) {
    dcol.resize(s.rows * s.cw, 0.0);
    gemm(
        isa,
        Trans::N,
        Trans::N,
        s.rows,
        s.cw,
        s.n,
        dy,
        s.n,
        w,
        s.cw,
        dcol,
        s.cw,
        false,
    );
}
