//! GroupNorm over channel-last activations `(b, t, c)` (PyTorch's `nn.GroupNorm` on
//! `(b, c, t)`: statistics per sample and group of `c / groups` channels over all time steps),
//! with its backward.

use std::ops::Range;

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
        let mut mean = vec![0f64; g];
        let mut var = vec![0f64; g];
        for bi in 0..b {
            let xs = &x[bi * t * c..(bi + 1) * t * c];
            mean.fill(0.0);
            var.fill(0.0);
            for row in xs.chunks_exact(c) {
                for (gi, grp) in row.chunks_exact(cg).enumerate() {
                    mean[gi] += grp.iter().map(|&v| v as f64).sum::<f64>();
                }
            }
            mean.iter_mut().for_each(|m| *m /= n);
            for row in xs.chunks_exact(c) {
                for (gi, grp) in row.chunks_exact(cg).enumerate() {
                    let m = mean[gi];
                    var[gi] += grp.iter().map(|&v| (v as f64 - m).powi(2)).sum::<f64>();
                }
            }
            let rs = &mut tape.rstd[bi * g..(bi + 1) * g];
            for gi in 0..g {
                rs[gi] = (1.0 / (var[gi] / n + self.eps as f64).sqrt()) as f32;
            }
            let xh = &mut tape.xhat[bi * t * c..(bi + 1) * t * c];
            let ys = &mut y[bi * t * c..(bi + 1) * t * c];
            for ((row, hrow), yrow) in xs
                .chunks_exact(c)
                .zip(xh.chunks_exact_mut(c))
                .zip(ys.chunks_exact_mut(c))
            {
                for ch in 0..c {
                    let gi = ch / cg;
                    let h = ((row[ch] as f64 - mean[gi]) as f32) * rs[gi];
                    hrow[ch] = h;
                    yrow[ch] = h * w[ch] + bias[ch];
                }
            }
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
        {
            let gw = &mut g[self.w.clone()];
            for (dyr, xh) in dy[..b * t * c]
                .chunks_exact(c)
                .zip(tape.xhat.chunks_exact(c))
            {
                for ch in 0..c {
                    gw[ch] += dyr[ch] * xh[ch];
                }
            }
        }
        {
            let gb = &mut g[self.b.clone()];
            for dyr in dy[..b * t * c].chunks_exact(c) {
                gb.iter_mut().zip(dyr).for_each(|(g, d)| *g += d);
            }
        }
        let mut m1 = vec![0f32; gs];
        let mut m2 = vec![0f32; gs];
        for bi in 0..b {
            let r = bi * t * c..(bi + 1) * t * c;
            let (dys, xh) = (&dy[r.clone()], &tape.xhat[r.clone()]);
            m1.fill(0.0);
            m2.fill(0.0);
            for (dyr, hr) in dys.chunks_exact(c).zip(xh.chunks_exact(c)) {
                for ch in 0..c {
                    let d = dyr[ch] * w[ch];
                    m1[ch / cg] += d;
                    m2[ch / cg] += d * hr[ch];
                }
            }
            m1.iter_mut().for_each(|v| *v /= n);
            m2.iter_mut().for_each(|v| *v /= n);
            let rs = &tape.rstd[bi * gs..(bi + 1) * gs];
            let dxs = &mut dx[r];
            for ((dyr, hr), dxr) in dys
                .chunks_exact(c)
                .zip(xh.chunks_exact(c))
                .zip(dxs.chunks_exact_mut(c))
            {
                for ch in 0..c {
                    let gi = ch / cg;
                    let v = rs[gi] * (dyr[ch] * w[ch] - m1[gi] - hr[ch] * m2[gi]);
                    if acc {
                        dxr[ch] += v;
                    } else {
                        dxr[ch] = v;
                    }
                }
            }
        }
    }
}
