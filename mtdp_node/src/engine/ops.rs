//! The layers of the engine with their backward passes, side by side, on row-major `f32`
//! slices: dense layers (over [`super::gemm`]), LayerNorm (plain and adaLN-modulated), GELU,
//! Mish, SiLU, gated residuals, softmax attention and dropout.
//!
//! Conventions: a batch of `b` samples of `l` tokens is `b * l` rows; per-sample vectors
//! (modulation shift / scale / gate) are `b` rows. Backward functions *add* into parameter
//! gradients (the caller zeroes them once per step) and *write* input gradients unless they
//! say otherwise.

use std::ops::Range;

use super::gemm::{gemm, Isa, Trans};
use super::math::vectorized;
use super::params::Layout;
use crate::Result;

/// A dense layer `y = x W^T + b` over weights in the flat buffer (`W` (out, in)).
#[derive(Clone, Debug)]
pub struct Dense {
    w: Range<usize>,
    b: Option<Range<usize>>,
    pub inp: usize,
    pub out: usize,
}

impl Dense {
    /// `<prefix>.weight` (out, in) and `<prefix>.bias` (out).
    pub fn new(l: &Layout, prefix: &str, inp: usize, out: usize) -> Result<Self> {
        Ok(Self {
            w: l.range(&format!("{prefix}.weight"), &[out, inp])?,
            b: Some(l.range(&format!("{prefix}.bias"), &[out])?),
            inp,
            out,
        })
    }

    /// A weight / bias pair under other names (attention's `in_proj_weight` / `in_proj_bias`).
    pub fn named(l: &Layout, w: &str, b: &str, inp: usize, out: usize) -> Result<Self> {
        Ok(Self {
            w: l.range(w, &[out, inp])?,
            b: Some(l.range(b, &[out])?),
            inp,
            out,
        })
    }

    /// Output features `r0 .. r0 + n` of this layer (rows of `W`).
    pub fn rows(&self, r0: usize, n: usize) -> Self {
        let ws = self.w.start + r0 * self.inp;
        Self {
            w: ws..ws + n * self.inp,
            b: self.b.as_ref().map(|b| b.start + r0..b.start + r0 + n),
            inp: self.inp,
            out: n,
        }
    }

    /// `y` (rows, out) = `x` (rows, in) W^T + b.
    pub fn forward(&self, isa: Isa, p: &[f32], x: &[f32], rows: usize, y: &mut [f32]) {
        let (i, o) = (self.inp, self.out);
        gemm(
            isa,
            Trans::N,
            Trans::T,
            rows,
            o,
            i,
            x,
            i,
            &p[self.w.clone()],
            i,
            y,
            o,
            false,
        );
        if let Some(b) = &self.b {
            let b = &p[b.clone()];
            for r in y[..rows * o].chunks_exact_mut(o) {
                r.iter_mut().zip(b).for_each(|(y, b)| *y += b);
            }
        }
    }

    /// Adds dW += dy^T x and db += sum(dy); writes (or adds, with `acc_dx`) dx = dy W.
    #[allow(clippy::too_many_arguments)]
    pub fn backward(
        &self,
        isa: Isa,
        p: &[f32],
        x: &[f32],
        dy: &[f32],
        rows: usize,
        dx: Option<&mut [f32]>,
        acc_dx: bool,
        g: &mut [f32],
    ) {
        let (i, o) = (self.inp, self.out);
        gemm(
            isa,
            Trans::T,
            Trans::N,
            o,
            i,
            rows,
            dy,
            o,
            x,
            i,
            &mut g[self.w.clone()],
            i,
            true,
        );
        if let Some(b) = &self.b {
            let gb = &mut g[b.clone()];
            for r in dy[..rows * o].chunks_exact(o) {
                gb.iter_mut().zip(r).for_each(|(g, d)| *g += d);
            }
        }
        if let Some(dx) = dx {
            gemm(
                isa,
                Trans::N,
                Trans::N,
                rows,
                i,
                o,
                dy,
                o,
                &p[self.w.clone()],
                i,
                dx,
                i,
                acc_dx,
            );
        }
    }
}

/// LayerNorm over rows of width `n`; affine (`weight`, `bias`) or not.
#[derive(Clone, Debug)]
pub struct Norm {
    w: Option<Range<usize>>,
    b: Option<Range<usize>>,
    pub n: usize,
    eps: f32,
}

/// What a LayerNorm forward keeps for its backward: the normalized rows and 1 / std.
#[derive(Clone, Debug, Default)]
pub struct NormTape {
    pub xhat: Vec<f32>,
    pub rstd: Vec<f32>,
}

impl Norm {
    /// DP's affine LayerNorm (`<prefix>.weight`, `<prefix>.bias`, eps 1e-5).
    pub fn affine(l: &Layout, prefix: &str, n: usize) -> Result<Self> {
        Ok(Self {
            w: Some(l.range(&format!("{prefix}.weight"), &[n])?),
            b: Some(l.range(&format!("{prefix}.bias"), &[n])?),
            n,
            eps: 1e-5,
        })
    }

    /// DiT's LayerNorm without affine parameters (eps 1e-6).
    pub fn plain(n: usize) -> Self {
        Self {
            w: None,
            b: None,
            n,
            eps: 1e-6,
        }
    }

    /// `y` = LN(`x`) over `rows` rows; keeps x-hat and 1/std in `t`.
    pub fn forward(&self, p: &[f32], x: &[f32], rows: usize, y: &mut [f32], t: &mut NormTape) {
        let n = self.n;
        t.xhat.resize(rows * n, 0.0);
        t.rstd.resize(rows, 0.0);
        let wb = match (&self.w, &self.b) {
            (Some(w), Some(b)) => Some((&p[w.clone()], &p[b.clone()])),
            _ => None,
        };
        norm_forward(
            n,
            self.eps,
            wb,
            &x[..rows * n],
            &mut y[..rows * n],
            &mut t.xhat[..rows * n],
            &mut t.rstd[..rows],
        );
    }

    /// dx from dy (written, or added with `acc`); adds the affine parameters' gradients.
    #[allow(clippy::too_many_arguments)]
    pub fn backward(
        &self,
        p: &[f32],
        t: &NormTape,
        dy: &[f32],
        rows: usize,
        dx: &mut [f32],
        acc: bool,
        g: &mut [f32],
        scratch: &mut Vec<f32>,
    ) {
        let n = self.n;
        scratch.resize(n, 0.0);
        if let (Some(w), Some(b)) = (&self.w, &self.b) {
            // the affine parameters' gradients, then dy * w as the x-hat gradient
            let (gw, gb) = split_two(g, w.clone(), b.clone());
            norm_affine_grads(n, &dy[..rows * n], &t.xhat[..rows * n], gw, gb);
        }
        let w = self.w.as_ref().map(|w| &p[w.clone()]);
        norm_backward(
            n,
            w,
            &t.xhat[..rows * n],
            &t.rstd[..rows],
            &dy[..rows * n],
            &mut dx[..rows * n],
            acc,
            scratch,
        );
    }
}

/// Two disjoint ranges of `g`, mutably.
pub(crate) fn split_two(
    g: &mut [f32],
    a: Range<usize>,
    b: Range<usize>,
) -> (&mut [f32], &mut [f32]) {
    if a.start < b.start {
        let (lo, hi) = g.split_at_mut(b.start);
        (&mut lo[a], &mut hi[..b.len()])
    } else {
        let (lo, hi) = g.split_at_mut(a.start);
        let bl = b.len();
        (&mut hi[..a.len()], &mut lo[b.start..b.start + bl])
    }
}

/// Sum of `x`, in 16 lanes.
#[inline(always)]
fn lsum(x: &[f32]) -> f32 {
    let mut acc = [0f32; 16];
    let mut it = x.chunks_exact(16);
    for c in &mut it {
        for t in 0..16 {
            acc[t] += c[t];
        }
    }
    hsum(acc) + it.remainder().iter().sum::<f32>()
}

/// Sum of `a * b`, in 16 lanes.
#[inline(always)]
fn ldot(a: &[f32], b: &[f32]) -> f32 {
    let mut acc = [0f32; 16];
    let (mut ia, mut ib) = (a.chunks_exact(16), b.chunks_exact(16));
    for (x, y) in (&mut ia).zip(&mut ib) {
        for t in 0..16 {
            acc[t] += x[t] * y[t];
        }
    }
    hsum(acc)
        + ia.remainder()
            .iter()
            .zip(ib.remainder())
            .map(|(x, y)| x * y)
            .sum::<f32>()
}

vectorized!(
    #[allow(clippy::too_many_arguments)]
    norm_forward(
        n: usize,
        eps: f32,
        wb: Option<(&[f32], &[f32])>,
        x: &[f32],
        y: &mut [f32],
        xhat: &mut [f32],
        rstd: &mut [f32]
    ) {
        for (((xr, yr), xh), rs) in x
            .chunks_exact(n)
            .zip(y.chunks_exact_mut(n))
            .zip(xhat.chunks_exact_mut(n))
            .zip(rstd.iter_mut())
        {
            let mean = lsum(xr) / n as f32;
            for (h, &v) in xh.iter_mut().zip(xr) {
                *h = v - mean;
            }
            let var = ldot(xh, xh) / n as f32;
            let r = 1.0 / (var + eps).sqrt();
            *rs = r;
            match wb {
                Some((w, b)) => {
                    for (((h, o), &w), &b) in xh.iter_mut().zip(yr.iter_mut()).zip(w).zip(b) {
                        *h *= r;
                        *o = *h * w + b;
                    }
                }
                None => {
                    for (h, o) in xh.iter_mut().zip(yr.iter_mut()) {
                        *h *= r;
                        *o = *h;
                    }
                }
            }
        }
    }
);

vectorized!(
    norm_affine_grads(n: usize, dy: &[f32], xhat: &[f32], gw: &mut [f32], gb: &mut [f32]) {
        for (dyr, xh) in dy.chunks_exact(n).zip(xhat.chunks_exact(n)) {
            for (((gw, gb), &d), &h) in gw.iter_mut().zip(gb.iter_mut()).zip(dyr).zip(xh) {
                *gw += d * h;
                *gb += d;
            }
        }
    }
);

vectorized!(
    #[allow(clippy::too_many_arguments)]
    norm_backward(
        n: usize,
        w: Option<&[f32]>,
        xhat: &[f32],
        rstd: &[f32],
        dy: &[f32],
        dx: &mut [f32],
        acc: bool,
        dxh: &mut [f32]
    ) {
        for (((xh, &rs), dyr), dxr) in xhat
            .chunks_exact(n)
            .zip(rstd)
            .zip(dy.chunks_exact(n))
            .zip(dx.chunks_exact_mut(n))
        {
            match w {
                Some(w) => {
                    for ((d, &y), &w) in dxh.iter_mut().zip(dyr).zip(w) {
                        *d = y * w;
                    }
                }
                None => dxh.copy_from_slice(dyr),
            }
            let m1 = lsum(dxh) / n as f32;
            let m2 = ldot(dxh, xh) / n as f32;
            if acc {
                for ((o, &d), &h) in dxr.iter_mut().zip(dxh.iter()).zip(xh) {
                    *o += rs * (d - m1 - h * m2);
                }
            } else {
                for ((o, &d), &h) in dxr.iter_mut().zip(dxh.iter()).zip(xh) {
                    *o = rs * (d - m1 - h * m2);
                }
            }
        }
    }
);

/// `h = h * (1 + scale_s) + shift_s` in place, sample `s` owning rows `s*l .. (s+1)*l`;
/// `m` (b, k*n) holds the modulation chunks, `shift` / `scale` are chunk indices.
#[allow(clippy::too_many_arguments)]
pub fn modulate(
    h: &mut [f32],
    b: usize,
    l: usize,
    n: usize,
    m: &[f32],
    mk: usize,
    shift: usize,
    scale: usize,
) {
    for s in 0..b {
        let mrow = &m[s * mk * n..(s + 1) * mk * n];
        let (sh, sc) = (
            &mrow[shift * n..(shift + 1) * n],
            &mrow[scale * n..(scale + 1) * n],
        );
        for r in h[s * l * n..(s + 1) * l * n].chunks_exact_mut(n) {
            for ((v, a), c) in r.iter_mut().zip(sh).zip(sc) {
                *v = *v * (1.0 + c) + a;
            }
        }
    }
}

/// Backward of [`modulate`]: `xn` is the un-modulated input (LN output), `dh` the gradient of
/// the modulated output; adds dshift / dscale into `dm`, turns `dh` into d(xn) in place.
#[allow(clippy::too_many_arguments)]
pub fn modulate_backward(
    dh: &mut [f32],
    xn: &[f32],
    b: usize,
    l: usize,
    n: usize,
    m: &[f32],
    dm: &mut [f32],
    mk: usize,
    shift: usize,
    scale: usize,
) {
    for s in 0..b {
        let base = s * mk * n;
        for r in 0..l {
            let off = (s * l + r) * n;
            for j in 0..n {
                let d = dh[off + j];
                dm[base + shift * n + j] += d;
                dm[base + scale * n + j] += d * xn[off + j];
                dh[off + j] = d * (1.0 + m[base + scale * n + j]);
            }
        }
    }
}

/// `x += gate_s * h` (gate chunk `gate` of `m`), or `x += h` without a gate.
pub fn residual(
    x: &mut [f32],
    h: &[f32],
    b: usize,
    l: usize,
    n: usize,
    gate: Option<(&[f32], usize, usize)>,
) {
    match gate {
        None => x.iter_mut().zip(h).for_each(|(a, b)| *a += b),
        Some((m, mk, gi)) => {
            for s in 0..b {
                let g = &m[s * mk * n + gi * n..s * mk * n + (gi + 1) * n];
                let off = s * l * n;
                for (xr, hr) in x[off..off + l * n]
                    .chunks_exact_mut(n)
                    .zip(h[off..off + l * n].chunks_exact(n))
                {
                    for ((a, b), g) in xr.iter_mut().zip(hr).zip(g) {
                        *a += g * b;
                    }
                }
            }
        }
    }
}

/// Backward of a gated residual: d(h) = dx * gate into `dh`, dgate += sum(dx * h) into `dm`.
#[allow(clippy::too_many_arguments)]
pub fn gate_backward(
    dx: &[f32],
    h: &[f32],
    b: usize,
    l: usize,
    n: usize,
    m: &[f32],
    dm: &mut [f32],
    mk: usize,
    gi: usize,
    dh: &mut [f32],
) {
    for s in 0..b {
        let gofs = s * mk * n + gi * n;
        for r in 0..l {
            let off = (s * l + r) * n;
            for j in 0..n {
                dm[gofs + j] += dx[off + j] * h[off + j];
                dh[off + j] = dx[off + j] * m[gofs + j];
            }
        }
    }
}

pub use super::math::{gelu, gelu_backward, mish, mish_backward, silu, silu_backward};

/// An additive attention mask (0 or -inf), `l x s`, row-major.
pub type Mask = Vec<f32>;

/// Shapes of one multi-head attention call over a batch.
#[derive(Clone, Copy, Debug)]
pub struct AttnShape {
    pub b: usize,
    /// Query tokens per sample.
    pub l: usize,
    /// Key / value tokens per sample.
    pub s: usize,
    pub heads: usize,
    /// Width of all heads together.
    pub e: usize,
}

/// Softmax attention: `q` rows (b*l) with row stride `qs`, `k` / `v` rows (b*s) with strides
/// `ks` / `vs` (so q, k, v may be column ranges of one projection); heads are contiguous
/// column blocks of width e / heads. Writes `y` (b*l, e) and the probabilities `p`
/// (b, heads, l, s), before dropout; `drop` is the keep-scaled dropout mask of `p` (same
/// shape). Every inner loop is element-wise over a contiguous row (the keys are transposed
/// per head into `scratch`), so it vectorizes.
#[allow(clippy::too_many_arguments)]
pub fn attention(
    sh: AttnShape,
    q: &[f32],
    qs: usize,
    k: &[f32],
    ks: usize,
    v: &[f32],
    vs: usize,
    mask: Option<&[f32]>,
    p: &mut Vec<f32>,
    drop: Option<&[f32]>,
    y: &mut [f32],
    scratch: &mut Vec<f32>,
) {
    let AttnShape { b, l, s, heads, e } = sh;
    p.resize(b * heads * l * s, 0.0);
    if (e / heads).is_multiple_of(16) {
        scratch.resize((e / heads) * s.next_multiple_of(16), 0.0);
        attention_lanes(sh, q, qs, k, ks, v, vs, mask, p, drop, y, scratch);
        return;
    }
    scratch.resize((e / heads) * s, 0.0);
    attention_body(sh, q, qs, k, ks, v, vs, mask, p, drop, y, scratch);
    let _ = (b, l);
}

/// 16 lanes of `x` from `at` (the caller guarantees they exist).
#[inline(always)]
fn lanes(x: &[f32], at: usize) -> &[f32; 16] {
    x[at..at + 16]
        .first_chunk::<16>()
        .expect("a 16-wide slice has 16 lanes")
}

#[inline(always)]
fn lanes_mut(x: &mut [f32], at: usize) -> &mut [f32; 16] {
    x[at..at + 16]
        .first_chunk_mut::<16>()
        .expect("a 16-wide slice has 16 lanes")
}

/// The sum of 16 lanes as a tree (so it vectorizes as shuffles).
#[inline(always)]
fn hsum(a: [f32; 16]) -> f32 {
    let b: [f32; 8] = std::array::from_fn(|t| a[t] + a[t + 8]);
    let c: [f32; 4] = std::array::from_fn(|t| b[t] + b[t + 4]);
    (c[0] + c[2]) + (c[1] + c[3])
}

vectorized!(
    /// [`attention`] for head widths that are multiples of 16: dot products and weighted
    /// sums over 16-lane register accumulators.
    #[allow(clippy::too_many_arguments)]
    attention_lanes(
        sh: AttnShape,
        q: &[f32],
        qs: usize,
        k: &[f32],
        ks: usize,
        v: &[f32],
        vs: usize,
        mask: Option<&[f32]>,
        p: &mut [f32],
        drop: Option<&[f32]>,
        y: &mut [f32],
        kt: &mut [f32]
    ) {
        let AttnShape { b, l, s, heads, e } = sh;
        let d = e / heads;
        let scale = 1.0 / (d as f32).sqrt();
        // keys transposed per head, (d, sp), zero past s: the scores of 16 keys at a time
        // are then 16-lane multiply-adds over d
        let sp = s.next_multiple_of(16);
        kt.iter_mut().for_each(|x| *x = 0.0);
        for bi in 0..b {
            for h in 0..heads {
                for j in 0..s {
                    let kr = &k[(bi * s + j) * ks + h * d..][..d];
                    for (c, &x) in kr.iter().enumerate() {
                        kt[c * sp + j] = x * scale;
                    }
                }
                for i in 0..l {
                    let qa = (bi * l + i) * qs + h * d;
                    let qr = &q[qa..qa + d];
                    let pr = &mut p[((bi * heads + h) * l + i) * s..][..s];
                    for j0 in (0..s).step_by(16) {
                        let mut acc = [0f32; 16];
                        for (c, &qc) in qr.iter().enumerate() {
                            let x = lanes(kt, c * sp + j0);
                            for t in 0..16 {
                                acc[t] += qc * x[t];
                            }
                        }
                        for (o, &a) in pr[j0..].iter_mut().zip(&acc) {
                            *o = a;
                        }
                    }
                    if let Some(m) = mask {
                        for (o, &a) in pr.iter_mut().zip(&m[i * s..(i + 1) * s]) {
                            *o += a;
                        }
                    }
                    let mx = pr.iter().fold(f32::NEG_INFINITY, |a, &x| a.max(x));
                    for x in pr.iter_mut() {
                        *x = super::math::exp(*x - mx);
                    }
                    let inv = 1.0 / lsum(pr);
                    pr.iter_mut().for_each(|x| *x *= inv);
                    let dr = drop.map(|m| &m[((bi * heads + h) * l + i) * s..][..s]);
                    let ya = (bi * l + i) * e + h * d;
                    for c0 in (0..d).step_by(16) {
                        let mut acc = [0f32; 16];
                        for (j, &pj) in pr.iter().enumerate() {
                            let pj = pj * dr.map_or(1.0, |m| m[j]);
                            let x = lanes(v, (bi * s + j) * vs + h * d + c0);
                            for t in 0..16 {
                                acc[t] += pj * x[t];
                            }
                        }
                        *lanes_mut(y, ya + c0) = acc;
                    }
                }
            }
        }
    }
);

vectorized!(
    #[allow(clippy::too_many_arguments)]
    attention_body(
        sh: AttnShape,
        q: &[f32],
        qs: usize,
        k: &[f32],
        ks: usize,
        v: &[f32],
        vs: usize,
        mask: Option<&[f32]>,
        p: &mut [f32],
        drop: Option<&[f32]>,
        y: &mut [f32],
        kt: &mut [f32]
    ) {
        let AttnShape { b, l, s, heads, e } = sh;
        let d = e / heads;
        let scale = 1.0 / (d as f32).sqrt();
        for bi in 0..b {
            for h in 0..heads {
                for j in 0..s {
                    let kr = &k[(bi * s + j) * ks + h * d..][..d];
                    for (c, &x) in kr.iter().enumerate() {
                        kt[c * s + j] = x * scale;
                    }
                }
                for i in 0..l {
                    let qr = &q[(bi * l + i) * qs + h * d..][..d];
                    let pr = &mut p[((bi * heads + h) * l + i) * s..][..s];
                    match mask {
                        Some(m) => pr.copy_from_slice(&m[i * s..(i + 1) * s]),
                        None => pr.iter_mut().for_each(|x| *x = 0.0),
                    }
                    // scores 16 keys at a time in registers
                    for j0 in (0..s).step_by(16) {
                        let w = 16.min(s - j0);
                        let mut acc = [0f32; 16];
                        acc[..w].copy_from_slice(&pr[j0..j0 + w]);
                        for (c, &qc) in qr.iter().enumerate() {
                            let kr = &kt[c * s + j0..][..w];
                            for (o, &kv) in acc.iter_mut().zip(kr) {
                                *o += qc * kv;
                            }
                        }
                        pr[j0..j0 + w].copy_from_slice(&acc[..w]);
                    }
                    let mx = pr.iter().fold(f32::NEG_INFINITY, |a, &x| a.max(x));
                    let mut sum = 0f32;
                    for x in pr.iter_mut() {
                        *x = super::math::exp(*x - mx);
                        sum += *x;
                    }
                    let inv = 1.0 / sum;
                    pr.iter_mut().for_each(|x| *x *= inv);
                    let yr = &mut y[(bi * l + i) * e + h * d..][..d];
                    let dr = drop.map(|m| &m[((bi * heads + h) * l + i) * s..][..s]);
                    // 16 outputs at a time in registers
                    for c0 in (0..d).step_by(16) {
                        let w = 16.min(d - c0);
                        let mut acc = [0f32; 16];
                        for j in 0..s {
                            let pj = pr[j] * dr.map_or(1.0, |m| m[j]);
                            let vr = &v[(bi * s + j) * vs + h * d + c0..][..w];
                            for (o, &x) in acc.iter_mut().zip(vr) {
                                *o += pj * x;
                            }
                        }
                        yr[c0..c0 + w].copy_from_slice(&acc[..w]);
                    }
                }
            }
        }
    }
);

/// Backward of [`attention`]: from `dy` (b*l, e) writes `dq` (b*l, e) and adds d(k) / d(v)
/// into `dkv` (b*s, 2e: k in the first e columns, v in the last); `p` are the probabilities
/// before dropout, `drop` the same mask.
#[allow(clippy::too_many_arguments)]
pub fn attention_backward(
    sh: AttnShape,
    q: &[f32],
    qs: usize,
    k: &[f32],
    ks: usize,
    v: &[f32],
    vs: usize,
    p: &[f32],
    drop: Option<&[f32]>,
    dy: &[f32],
    dq: &mut [f32],
    dkv: &mut [f32],
    scratch: &mut Vec<f32>,
) {
    let d = sh.e / sh.heads;
    if d.is_multiple_of(16) {
        scratch.resize(2 * sh.l * sh.s + d * sh.s.next_multiple_of(16), 0.0);
        attention_backward_lanes(sh, q, qs, k, ks, v, vs, p, drop, dy, dq, dkv, scratch);
        return;
    }
    scratch.resize(d * sh.s + 2 * sh.s, 0.0);
    attention_backward_body(sh, q, qs, k, ks, v, vs, p, drop, dy, dq, dkv, scratch);
}

vectorized!(
    /// [`attention_backward`] for head widths that are multiples of 16; per sample and head
    /// it keeps d(scores) and the dropped probabilities (l x s each) in `scratch` so that
    /// d(k) and d(v) are each accumulated in registers and stored once.
    #[allow(clippy::too_many_arguments)]
    attention_backward_lanes(
        sh: AttnShape,
        q: &[f32],
        qs: usize,
        k: &[f32],
        ks: usize,
        v: &[f32],
        vs: usize,
        p: &[f32],
        drop: Option<&[f32]>,
        dy: &[f32],
        dq: &mut [f32],
        dkv: &mut [f32],
        scratch: &mut [f32]
    ) {
        let AttnShape { b, l, s, heads, e } = sh;
        let d = e / heads;
        let scale = 1.0 / (d as f32).sqrt();
        let (dsm, rest) = scratch.split_at_mut(l * s);
        let (pdm, vt) = rest.split_at_mut(l * s);
        // values transposed per head, (d, sp), zero past s (as the keys in the forward)
        let sp = s.next_multiple_of(16);
        vt.iter_mut().for_each(|x| *x = 0.0);
        for bi in 0..b {
            for h in 0..heads {
                for j in 0..s {
                    let vr = &v[(bi * s + j) * vs + h * d..][..d];
                    for (c, &x) in vr.iter().enumerate() {
                        vt[c * sp + j] = x;
                    }
                }
                for i in 0..l {
                    let base = ((bi * heads + h) * l + i) * s;
                    let pr = &p[base..base + s];
                    let dr = drop.map(|m| &m[base..base + s]);
                    let dya = (bi * l + i) * e + h * d;
                    let dyr = &dy[dya..dya + d];
                    let dsr = &mut dsm[i * s..(i + 1) * s];
                    let pdr = &mut pdm[i * s..(i + 1) * s];
                    // d(P after dropout)[j] = dy . v_j, 16 keys at a time
                    for j0 in (0..s).step_by(16) {
                        let mut acc = [0f32; 16];
                        for (c, &g) in dyr.iter().enumerate() {
                            let x = lanes(vt, c * sp + j0);
                            for t in 0..16 {
                                acc[t] += g * x[t];
                            }
                        }
                        for (o, &a) in dsr[j0..].iter_mut().zip(&acc) {
                            *o = a;
                        }
                    }
                    let mut dot = 0f32;
                    for j in 0..s {
                        let keep = dr.map_or(1.0, |m| m[j]);
                        let g = dsr[j] * keep;
                        dsr[j] = g;
                        pdr[j] = pr[j] * keep;
                        dot += g * pr[j];
                    }
                    for (o, &pj) in dsr.iter_mut().zip(pr) {
                        *o = pj * (*o - dot) * scale;
                    }
                    let dqa = (bi * l + i) * e + h * d;
                    for c0 in (0..d).step_by(16) {
                        let mut acc = [0f32; 16];
                        for (j, &g) in dsr.iter().enumerate() {
                            let x = lanes(k, (bi * s + j) * ks + h * d + c0);
                            for t in 0..16 {
                                acc[t] += g * x[t];
                            }
                        }
                        *lanes_mut(dq, dqa + c0) = acc;
                    }
                }
                for j in 0..s {
                    let ka = (bi * s + j) * 2 * e + h * d;
                    for c0 in (0..d).step_by(16) {
                        let (mut ak, mut av) = ([0f32; 16], [0f32; 16]);
                        for i in 0..l {
                            let (g, pd) = (dsm[i * s + j], pdm[i * s + j]);
                            let xq = lanes(q, (bi * l + i) * qs + h * d + c0);
                            let xg = lanes(dy, (bi * l + i) * e + h * d + c0);
                            for t in 0..16 {
                                ak[t] += g * xq[t];
                                av[t] += pd * xg[t];
                            }
                        }
                        let ok = lanes_mut(dkv, ka + c0);
                        for t in 0..16 {
                            ok[t] += ak[t];
                        }
                        let ov = lanes_mut(dkv, ka + e + c0);
                        for t in 0..16 {
                            ov[t] += av[t];
                        }
                    }
                }
            }
        }
    }
);

vectorized!(
    #[allow(clippy::too_many_arguments)]
    attention_backward_body(
        sh: AttnShape,
        q: &[f32],
        qs: usize,
        k: &[f32],
        ks: usize,
        v: &[f32],
        vs: usize,
        p: &[f32],
        drop: Option<&[f32]>,
        dy: &[f32],
        dq: &mut [f32],
        dkv: &mut [f32],
        scratch: &mut [f32]
    ) {
        let AttnShape { b, l, s, heads, e } = sh;
        let d = e / heads;
        let scale = 1.0 / (d as f32).sqrt();
        let (vt, rest) = scratch.split_at_mut(d * s);
        let (dp, ds) = rest.split_at_mut(s);
        for bi in 0..b {
            for h in 0..heads {
                for j in 0..s {
                    let vr = &v[(bi * s + j) * vs + h * d..][..d];
                    for (c, &x) in vr.iter().enumerate() {
                        vt[c * s + j] = x;
                    }
                }
                for i in 0..l {
                    let pr = &p[((bi * heads + h) * l + i) * s..][..s];
                    let dyr = &dy[(bi * l + i) * e + h * d..][..d];
                    // dP (after dropout) = dy . v_j, then through the dropout mask
                    for j0 in (0..s).step_by(16) {
                        let w = 16.min(s - j0);
                        let mut acc = [0f32; 16];
                        for (c, &g) in dyr.iter().enumerate() {
                            let vr = &vt[c * s + j0..][..w];
                            for (o, &x) in acc.iter_mut().zip(vr) {
                                *o += g * x;
                            }
                        }
                        dp[j0..j0 + w].copy_from_slice(&acc[..w]);
                    }
                    let dr = drop.map(|m| &m[((bi * heads + h) * l + i) * s..][..s]);
                    if let Some(m) = dr {
                        dp.iter_mut().zip(m).for_each(|(x, &k)| *x *= k);
                    }
                    // dV_j += p_dropped[j] dy
                    for j in 0..s {
                        let pj = pr[j] * dr.map_or(1.0, |m| m[j]);
                        let dvr = &mut dkv[(bi * s + j) * 2 * e + e + h * d..][..d];
                        for (o, &g) in dvr.iter_mut().zip(dyr) {
                            *o += pj * g;
                        }
                    }
                    let dot: f32 = dp.iter().zip(pr).map(|(a, c)| a * c).sum();
                    for ((o, &pj), &g) in ds.iter_mut().zip(pr).zip(dp.iter()) {
                        *o = pj * (g - dot) * scale;
                    }
                    let qr = &q[(bi * l + i) * qs + h * d..][..d];
                    let dqr = &mut dq[(bi * l + i) * e + h * d..][..d];
                    for c0 in (0..d).step_by(16) {
                        let w = 16.min(d - c0);
                        let mut acc = [0f32; 16];
                        for (j, &g) in ds.iter().enumerate() {
                            let kr = &k[(bi * s + j) * ks + h * d + c0..][..w];
                            for (o, &x) in acc.iter_mut().zip(kr) {
                                *o += g * x;
                            }
                        }
                        dqr[c0..c0 + w].copy_from_slice(&acc[..w]);
                    }
                    for (j, &g) in ds.iter().enumerate() {
                        let dkr = &mut dkv[(bi * s + j) * 2 * e + h * d..][..d];
                        for (o, &x) in dkr.iter_mut().zip(qr) {
                            *o += g * x;
                        }
                    }
                }
            }
        }
    }
);

/// A small, fast, seedable generator for dropout masks (splitmix64).
#[derive(Clone, Debug)]
pub struct MaskRng(u64);

impl MaskRng {
    pub fn new(seed: u64) -> Self {
        Self(seed)
    }

    fn next(&mut self) -> u64 {
        self.0 = self.0.wrapping_add(0x9E37_79B9_7F4A_7C15);
        let mut z = self.0;
        z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
        z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
        z ^ (z >> 31)
    }

    /// Fills `m` with a keep-scaled dropout mask: `1 / (1 - p)` with probability `1 - p`, else 0.
    pub fn fill(&mut self, m: &mut Vec<f32>, n: usize, p: f64) {
        m.resize(n, 0.0);
        let keep = 1.0 - p;
        let thr = (keep * (1u64 << 32) as f64) as u64;
        let sc = (1.0 / keep) as f32;
        let mut i = 0;
        while i < n {
            let r = self.next();
            for half in [r & 0xFFFF_FFFF, r >> 32] {
                if i < n {
                    m[i] = if half < thr { sc } else { 0.0 };
                    i += 1;
                }
            }
        }
    }
}

/// `x *= mask` element-wise.
pub fn apply_mask(x: &mut [f32], mask: &[f32]) {
    x.iter_mut().zip(mask).for_each(|(a, m)| *a *= m);
}

/// DP's sinusoidal timestep embedding, `[sin(t f_i), cos(t f_i)]`, into `y` (b, dim).
pub fn time_embedding(t: &[f32], dim: usize, y: &mut [f32]) {
    let half = dim / 2;
    let scale = (10000f64).ln() / (half.max(2) - 1) as f64;
    for (bi, &tv) in t.iter().enumerate() {
        for i in 0..half {
            let f = (-(i as f64) * scale).exp() as f32;
            let a = tv * f;
            y[bi * dim + i] = a.sin();
            y[bi * dim + half + i] = a.cos();
        }
    }
}

/// Additive causal mask (t, t).
pub fn causal_mask(t: usize) -> Mask {
    (0..t)
        .flat_map(|i| (0..t).map(move |j| if j <= i { 0.0 } else { f32::NEG_INFINITY }))
        .collect()
}

/// DP's memory mask (t, s): token i sees condition token j iff i + 1 >= j.
pub fn memory_mask(t: usize, s: usize) -> Mask {
    (0..t)
        .flat_map(|i| (0..s).map(move |j| if i + 1 >= j { 0.0 } else { f32::NEG_INFINITY }))
        .collect()
}
