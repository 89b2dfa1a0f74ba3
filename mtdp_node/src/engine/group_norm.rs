//! GroupNorm over channel-last activations `(b, t, c)` (PyTorch's `nn.GroupNorm` on
//! `(b, c, t)`: statistics per sample and group of `c / groups` channels over all time steps),
//! with its backward.

use std::ops::Range;

use super::ops;
use super::params::Layout;
use crate::{Error, Result};

/// An affine GroupNorm over weights in the flat buffer.
#[derive(Clone, Debug)]
pub struct GroupNorm {
    w: Range<usize>,
    b: Range<usize>,
    pub c: usize,
    groups: usize,
    eps: f32,
}

/// What the forward keeps: the normalized values and 1 / std per (sample, group).
#[derive(Clone, Debug, Default)]
pub struct GroupNormTape {
    xhat: Vec<f32>,
    rstd: Vec<f32>,
    b: usize,
    t: usize,
}

impl GroupNorm {
    /// `<prefix>.weight`, `<prefix>.bias` (c), eps 1e-5 (PyTorch's default).
    pub fn new(l: &Layout, prefix: &str, c: usize, groups: usize) -> Result<Self> {
        if groups == 0 || !c.is_multiple_of(groups) {
            return Err(Error::config(format!(
                "fast engine: GroupNorm `{prefix}`: {c} channels in {groups} groups"
            )));
        }
        Ok(Self {
            w: l.range(&format!("{prefix}.weight"), &[c])?,
            b: l.range(&format!("{prefix}.bias"), &[c])?,
            c,
            groups,
            eps: 1e-5,
        })
    }

    /// `y` = GN(`x`), `x` and `y` (b, t, c).
    ///
    /// Every pass runs along the channels of a row (the rows are channel-last), so the loops
    /// vectorize: per-channel sums over blocks of [`BLOCK`] rows in f32, folded into f64, give
    /// the group means and then (two-pass) the variances; the normalization applies
    /// per-channel copies of the group statistics.
    pub fn forward(
        &self,
        p: &[f32],
        x: &[f32],
        b: usize,
        t: usize,
        y: &mut [f32],
        tape: &mut GroupNormTape,
    ) {
        let (c, g) = (self.c, self.groups);
        let cg = c / g;
        let n = (t * cg) as f64;
        tape.b = b;
        tape.t = t;
        tape.xhat.resize(b * t * c, 0.0);
        tape.rstd.resize(b * g, 0.0);
        let (w, bias) = (&p[self.w.clone()], &p[self.b.clone()]);
        let mut acc = vec![0f32; c];
        let mut sum = vec![0f64; c];
        let mut mean_c = vec![0f32; c];
        let mut rstd_c = vec![0f32; c];
        for bi in 0..b {
            let xs = &x[bi * t * c..(bi + 1) * t * c];
            channel_sums(xs, &mut acc, &mut sum, None);
            for (mc, s) in mean_c.chunks_exact_mut(cg).zip(sum.chunks_exact(cg)) {
                mc.fill((s.iter().sum::<f64>() / n) as f32);
            }
            channel_sums(xs, &mut acc, &mut sum, Some(&mean_c));
            let rs = &mut tape.rstd[bi * g..(bi + 1) * g];
            for ((r, s), rc) in rs
                .iter_mut()
                .zip(sum.chunks_exact(cg))
                .zip(rstd_c.chunks_exact_mut(cg))
            {
                let var = s.iter().sum::<f64>() / n;
                *r = (1.0 / (var + self.eps as f64).sqrt()) as f32;
                rc.fill(*r);
            }
            let xh = &mut tape.xhat[bi * t * c..(bi + 1) * t * c];
            let ys = &mut y[bi * t * c..(bi + 1) * t * c];
            kernels::normalize(xs, xh, ys, (&mean_c, &rstd_c), (w, bias));
        }
    }

    /// dx (written, or added with `acc`) from dy; adds the affine gradients into `g`.
    pub fn backward(
        &self,
        p: &[f32],
        tape: &GroupNormTape,
        dy: &[f32],
        dx: &mut [f32],
        acc: bool,
        g: &mut [f32],
    ) {
        let (c, gs) = (self.c, self.groups);
        let cg = c / gs;
        let (b, t) = (tape.b, tape.t);
        let n = (t * cg) as f32;
        let w = &p[self.w.clone()];
        let (gw, gb) = ops::split_two(g, self.w.clone(), self.b.clone());
        ops::norm_affine_grads(c, &dy[..b * t * c], &tape.xhat[..b * t * c], gw, gb);
        // per channel: sum of dy * w and of dy * w * xhat over the sample's rows
        let mut s1 = vec![0f32; c];
        let mut s2 = vec![0f32; c];
        let mut m1c = vec![0f32; c];
        let mut m2c = vec![0f32; c];
        let mut rsc = vec![0f32; c];
        for bi in 0..b {
            let r = bi * t * c..(bi + 1) * t * c;
            let (dys, xh) = (&dy[r.clone()], &tape.xhat[r.clone()]);
            s1.fill(0.0);
            s2.fill(0.0);
            kernels::backward_sums(dys, xh, w, &mut s1, &mut s2);
            let rs = &tape.rstd[bi * gs..(bi + 1) * gs];
            for (gi, &r) in rs.iter().enumerate() {
                let ch = gi * cg..(gi + 1) * cg;
                let m1 = s1[ch.clone()].iter().sum::<f32>() / n;
                let m2 = s2[ch.clone()].iter().sum::<f32>() / n;
                m1c[ch.clone()].fill(m1);
                m2c[ch.clone()].fill(m2);
                rsc[ch].fill(r);
            }
            let dxs = &mut dx[r];
            kernels::input_grad(dys, xh, w, (&m1c, &m2c, &rsc), dxs, acc);
        }
    }
}

/// Rows of f32 partial sums per channel before they are folded into f64.
const BLOCK: usize = 64;

/// `sum[ch]` = the sum over the rows of `xs` (rows of `c` channels) of `x` (`m` = `None`) or
/// of `(x - m[ch])^2`, added up in f32 over blocks of [`BLOCK`] rows (`acc`, `c` values) and
/// in f64 across blocks.
fn channel_sums(xs: &[f32], acc: &mut [f32], sum: &mut [f64], m: Option<&[f32]>) {
    let c = acc.len();
    sum.fill(0.0);
    for block in xs.chunks(BLOCK * c) {
        acc.fill(0.0);
        match m {
            None => kernels::add_rows(block, acc),
            Some(m) => kernels::add_square_deviations(block, m, acc),
        }
        for (s, &a) in sum.iter_mut().zip(acc.iter()) {
            *s += a as f64;
        }
    }
}

/// The loops over rows of channels, compiled per vector width ([`vectorized`]).
mod kernels {
    use crate::engine::math::vectorized;

    vectorized!(
        /// `acc[ch] += x[ch]` for every row of `xs`.
        add_rows(xs: &[f32], acc: &mut [f32]) {
            for row in xs.chunks_exact(acc.len()) {
                for (a, &x) in acc.iter_mut().zip(row) {
                    *a += x;
                }
            }
        }
    );

    vectorized!(
        /// `acc[ch] += (x[ch] - m[ch])^2` for every row of `xs`.
        add_square_deviations(xs: &[f32], m: &[f32], acc: &mut [f32]) {
            for row in xs.chunks_exact(acc.len()) {
                for ((a, &x), &m) in acc.iter_mut().zip(row).zip(m) {
                    let d = x - m;
                    *a += d * d;
                }
            }
        }
    );

    vectorized!(
        /// `xhat = (x - mean) * rstd`, `y = xhat * w + b`, per-channel statistics.
        normalize(
            xs: &[f32],
            xh: &mut [f32],
            ys: &mut [f32],
            stats: (&[f32], &[f32]),
            affine: (&[f32], &[f32])
        ) {
            let ((mean, rstd), (w, bias)) = (stats, affine);
            let c = w.len();
            for ((row, hrow), yrow) in xs
                .chunks_exact(c)
                .zip(xh.chunks_exact_mut(c))
                .zip(ys.chunks_exact_mut(c))
            {
                for (((((&x, h), y), &m), &r), (&w, &bb)) in row
                    .iter()
                    .zip(hrow.iter_mut())
                    .zip(yrow.iter_mut())
                    .zip(mean)
                    .zip(rstd)
                    .zip(w.iter().zip(bias))
                {
                    let v = (x - m) * r;
                    *h = v;
                    *y = v * w + bb;
                }
            }
        }
    );

    vectorized!(
        /// `s1[ch] += dy w`, `s2[ch] += dy w xhat` over the rows.
        backward_sums(dys: &[f32], xh: &[f32], w: &[f32], s1: &mut [f32], s2: &mut [f32]) {
            let c = w.len();
            for (dyr, hr) in dys.chunks_exact(c).zip(xh.chunks_exact(c)) {
                for ((((a1, a2), &d), &h), &w) in
                    s1.iter_mut().zip(s2.iter_mut()).zip(dyr).zip(hr).zip(w)
                {
                    let d = d * w;
                    *a1 += d;
                    *a2 += d * h;
                }
            }
        }
    );

    vectorized!(
        /// `dx (+)= rstd (dy w - m1 - xhat m2)`, per-channel `m1`, `m2`, `rstd`.
        input_grad(
            dys: &[f32],
            xh: &[f32],
            w: &[f32],
            stats: (&[f32], &[f32], &[f32]),
            dxs: &mut [f32],
            acc: bool
        ) {
            let (m1c, m2c, rsc) = stats;
            let c = w.len();
            for ((dyr, hr), dxr) in dys
                .chunks_exact(c)
                .zip(xh.chunks_exact(c))
                .zip(dxs.chunks_exact_mut(c))
            {
                let vals = dyr
                    .iter()
                    .zip(hr)
                    .zip(w)
                    .zip(m1c.iter().zip(m2c))
                    .zip(rsc)
                    .map(|((((&d, &h), &w), (&m1, &m2)), &r)| r * (d * w - m1 - h * m2));
                if acc {
                    dxr.iter_mut().zip(vals).for_each(|(o, v)| *o += v);
                } else {
                    dxr.iter_mut().zip(vals).for_each(|(o, v)| *o = v);
                }
            }
        }
    );
}
