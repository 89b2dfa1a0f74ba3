//! Dense layers over packed weights: the batch-1 GEMM of the fast path.
//!
//! A PyTorch weight `W` (out, in) is repacked once, when the fast copy is built, into panels
//! of [`NR`] output features: panel `b` holds, for every input index `p`, the 16 weights
//! `W[16b .. 16b + 16][p]` side by side (zero past the last row). The kernel then walks `p`,
//! loads one vector of weights per panel and multiplies it by each token's `x[i][p]`
//! (broadcast), accumulating 16 outputs per register. Each weight is loaded once per block of
//! up to 12 tokens and no horizontal sums are needed; the panels are read front to back,
//! which the hardware prefetchers follow. Weights may be stored in half precision (widened on
//! load); products and sums are f32.
//!
//! Kernels: AVX-512 (two panels x up to 12 tokens in 24 registers), AVX2 + FMA (one panel x
//! up to 6 tokens) and a portable body, chosen at run time.

use super::buffer::WeightBuf;
use super::kernels::OutPtr;

/// Output features per panel.
pub(crate) const NR: usize = 16;

/// A weight element as stored: f32, or half precision widened on load.
pub(crate) trait Elem: Copy + Send + Sync + 'static {
    fn from_f32(v: f32) -> Self;
    fn f(self) -> f32;
}

impl Elem for f32 {
    #[inline(always)]
    fn from_f32(v: f32) -> Self {
        v
    }
    #[inline(always)]
    fn f(self) -> f32 {
        self
    }
}

impl Elem for half::f16 {
    #[inline(always)]
    fn from_f32(v: f32) -> Self {
        half::f16::from_f32(v)
    }
    #[inline(always)]
    fn f(self) -> f32 {
        self.to_f32()
    }
}

/// Packs the row-major (n, k) matrix `w` into panels (see the module docs).
pub(crate) fn pack<T: Elem>(w: &[f32], n: usize, k: usize) -> WeightBuf<T> {
    let panels = n.div_ceil(NR);
    WeightBuf::from_fn(panels * k * NR, |i| {
        let (b, rem) = (i / (k * NR), i % (k * NR));
        let (p, c) = (rem / NR, rem % NR);
        let row = b * NR + c;
        T::from_f32(if row < n { w[row * k + p] } else { 0.0 })
    })
}

/// The panels of one layer, as stored.
#[derive(Clone, Copy)]
pub(crate) enum Panels<'a> {
    F32(&'a [f32]),
    F16(&'a [half::f16]),
}

/// Which kernel runs.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Isa {
    Avx512,
    Avx2,
    Portable,
}

impl Isa {
    /// The best kernel this CPU runs (checked once).
    pub fn detect() -> Self {
        static ISA: std::sync::OnceLock<Isa> = std::sync::OnceLock::new();
        *ISA.get_or_init(Self::best)
    }

    /// `want` where this CPU runs it, else the best kernel it has (`None`: the best).
    pub fn choose(want: Option<Self>) -> Self {
        want.filter(|w| w.available()).unwrap_or_else(Self::detect)
    }

    /// `avx512`, `avx2` or `portable`.
    pub fn parse(s: &str) -> Option<Self> {
        match s {
            "avx512" => Some(Self::Avx512),
            "avx2" => Some(Self::Avx2),
            "portable" => Some(Self::Portable),
            _ => None,
        }
    }

    fn best() -> Self {
        #[cfg(target_arch = "x86_64")]
        {
            let avx2 = is_x86_feature_detected!("avx2")
                && is_x86_feature_detected!("fma")
                && is_x86_feature_detected!("f16c");
            if avx2 && is_x86_feature_detected!("avx512f") {
                return Self::Avx512;
            }
            if avx2 {
                return Self::Avx2;
            }
        }
        Self::Portable
    }

    /// Whether this CPU can run `self`.
    pub fn available(self) -> bool {
        matches!(
            (self, Self::best()),
            (Self::Portable, _)
                | (Self::Avx2, Self::Avx2 | Self::Avx512)
                | (Self::Avx512, Self::Avx512)
        )
    }

    /// (panels per call, most tokens per call).
    fn shape(self) -> (usize, usize) {
        match self {
            Self::Avx512 => (2, 12),
            Self::Avx2 => (1, 6),
            Self::Portable => (1, 4),
        }
    }
}

/// Columns `c0..c1` of `y = x W^T + b`: `x` is (m, k), `w` all panels of the layer, `b` its
/// whole bias; output column `c` goes to `y[i * ldy + c - col0]`.
///
/// # Safety
/// `y` must be valid for rows `0..m` of `ldy` floats at columns `c0 - col0 .. c1 - col0`, no
/// other thread may write those, `x.len() >= m * k`, `w` must hold the panels up to column
/// `c1` and `b` (if any) at least `c1` values; `isa` must be [`Isa::available`].
#[allow(clippy::too_many_arguments)]
pub(crate) unsafe fn linear(
    isa: Isa,
    x: &[f32],
    m: usize,
    k: usize,
    w: Panels,
    b: Option<&[f32]>,
    y: OutPtr,
    ldy: usize,
    col0: usize,
    c0: usize,
    c1: usize,
) {
    if c0 >= c1 || m == 0 {
        return;
    }
    let (np, max_mr) = isa.shape();
    let mr = m.div_ceil(m.div_ceil(max_mr));
    let mut tmp = [0f32; 12 * 2 * NR];
    let (first, end) = (c0 / NR, c1.div_ceil(NR));
    let mut pb = first;
    while pb < end {
        let here = (end - pb).min(np);
        let mut i = 0;
        while i < m {
            let rows = (m - i).min(mr);
            let xr = x.as_ptr().add(i * k);
            micro(isa, w, xr, k, pb, pb + here - 1, rows, tmp.as_mut_ptr());
            let (lo, hi) = (c0.max(pb * NR), c1.min((pb + here) * NR));
            for r in 0..rows {
                let t = &tmp[r * np * NR..(r + 1) * np * NR];
                let out = y.0.add((i + r) * ldy);
                for c in lo..hi {
                    let mut v = t[c - pb * NR];
                    if let Some(b) = b {
                        v += b[c];
                    }
                    *out.add(c - col0) = v;
                }
            }
            i += rows;
        }
        pb += here;
    }
}

/// One block: `rows` tokens from `x` times panels `p0` (and `p1` for two-panel kernels) into
/// `out` (rows x panels x NR).
#[allow(clippy::too_many_arguments)]
#[inline(always)]
unsafe fn micro(
    isa: Isa,
    w: Panels,
    x: *const f32,
    k: usize,
    p0: usize,
    p1: usize,
    rows: usize,
    out: *mut f32,
) {
    macro_rules! by_rows {
        ($f:ident, $($args:expr),*) => {
            match rows {
                1 => $f::<1>($($args),*),
                2 => $f::<2>($($args),*),
                3 => $f::<3>($($args),*),
                4 => $f::<4>($($args),*),
                5 => $f::<5>($($args),*),
                6 => $f::<6>($($args),*),
                7 => $f::<7>($($args),*),
                8 => $f::<8>($($args),*),
                9 => $f::<9>($($args),*),
                10 => $f::<10>($($args),*),
                11 => $f::<11>($($args),*),
                _ => $f::<12>($($args),*),
            }
        };
    }
    let stride = k * NR;
    match (isa, w) {
        #[cfg(target_arch = "x86_64")]
        (Isa::Avx512, Panels::F32(w)) => {
            let (a, b) = (w.as_ptr().add(p0 * stride), w.as_ptr().add(p1 * stride));
            by_rows!(avx512_f32, x, k, a, b, out)
        }
        #[cfg(target_arch = "x86_64")]
        (Isa::Avx512, Panels::F16(w)) => {
            let (a, b) = (w.as_ptr().add(p0 * stride), w.as_ptr().add(p1 * stride));
            by_rows!(avx512_f16, x, k, a, b, out)
        }
        #[cfg(target_arch = "x86_64")]
        (Isa::Avx2, Panels::F32(w)) => {
            let a = w.as_ptr().add(p0 * stride);
            by_rows!(avx2_f32, x, k, a, out)
        }
        #[cfg(target_arch = "x86_64")]
        (Isa::Avx2, Panels::F16(w)) => {
            let a = w.as_ptr().add(p0 * stride);
            by_rows!(avx2_f16, x, k, a, out)
        }
        (_, Panels::F32(w)) => {
            let a = &w[p0 * stride..(p0 + 1) * stride];
            by_rows!(portable_f32, x, k, a, out)
        }
        (_, Panels::F16(w)) => {
            let a = &w[p0 * stride..(p0 + 1) * stride];
            by_rows!(portable_f16, x, k, a, out)
        }
    }
}

/// The portable body: one panel, `MR` tokens.
#[inline(always)]
unsafe fn portable<const MR: usize, T: Elem>(x: *const f32, k: usize, w: &[T], out: *mut f32) {
    let mut acc = [[0f32; NR]; MR];
    for p in 0..k {
        let wv: [f32; NR] = std::array::from_fn(|c| w[p * NR + c].f());
        for (i, a) in acc.iter_mut().enumerate() {
            let xv = *x.add(i * k + p);
            for c in 0..NR {
                a[c] += xv * wv[c];
            }
        }
    }
    for (i, a) in acc.iter().enumerate() {
        std::ptr::copy_nonoverlapping(a.as_ptr(), out.add(i * NR), NR);
    }
}

unsafe fn portable_f32<const MR: usize>(x: *const f32, k: usize, w: &[f32], out: *mut f32) {
    portable::<MR, f32>(x, k, w, out)
}

unsafe fn portable_f16<const MR: usize>(x: *const f32, k: usize, w: &[half::f16], out: *mut f32) {
    portable::<MR, half::f16>(x, k, w, out)
}

#[cfg(target_arch = "x86_64")]
macro_rules! avx512_kernel {
    ($name:ident, $elem:ty, $load:expr) => {
        /// AVX-512: two panels x `MR` tokens, 2 * MR accumulators.
        #[target_feature(enable = "avx512f,fma,f16c")]
        unsafe fn $name<const MR: usize>(
            x: *const f32,
            k: usize,
            p0: *const $elem,
            p1: *const $elem,
            out: *mut f32,
        ) {
            use std::arch::x86_64::*;
            let load = $load;
            let mut a0 = [_mm512_setzero_ps(); MR];
            let mut a1 = [_mm512_setzero_ps(); MR];
            for p in 0..k {
                let w0 = load(p0.add(p * NR));
                let w1 = load(p1.add(p * NR));
                for i in 0..MR {
                    let xb = _mm512_set1_ps(*x.add(i * k + p));
                    a0[i] = _mm512_fmadd_ps(xb, w0, a0[i]);
                    a1[i] = _mm512_fmadd_ps(xb, w1, a1[i]);
                }
            }
            for i in 0..MR {
                _mm512_storeu_ps(out.add(i * 2 * NR), a0[i]);
                _mm512_storeu_ps(out.add(i * 2 * NR + NR), a1[i]);
            }
        }
    };
}

#[cfg(target_arch = "x86_64")]
avx512_kernel!(avx512_f32, f32, |p: *const f32| {
    std::arch::x86_64::_mm512_loadu_ps(p)
});

#[cfg(target_arch = "x86_64")]
avx512_kernel!(avx512_f16, half::f16, |p: *const half::f16| {
    use std::arch::x86_64::*;
    _mm512_cvtph_ps(_mm256_loadu_si256(p as *const __m256i))
});

#[cfg(target_arch = "x86_64")]
macro_rules! avx2_kernel {
    ($name:ident, $elem:ty, $load:expr) => {
        /// AVX2 + FMA: one panel (two registers) x `MR` tokens.
        #[target_feature(enable = "avx2,fma,f16c")]
        unsafe fn $name<const MR: usize>(x: *const f32, k: usize, p0: *const $elem, out: *mut f32) {
            use std::arch::x86_64::*;
            let load = $load;
            let mut a0 = [_mm256_setzero_ps(); MR];
            let mut a1 = [_mm256_setzero_ps(); MR];
            for p in 0..k {
                let w0 = load(p0.add(p * NR));
                let w1 = load(p0.add(p * NR + 8));
                for i in 0..MR {
                    let xb = _mm256_set1_ps(*x.add(i * k + p));
                    a0[i] = _mm256_fmadd_ps(xb, w0, a0[i]);
                    a1[i] = _mm256_fmadd_ps(xb, w1, a1[i]);
                }
            }
            for i in 0..MR {
                _mm256_storeu_ps(out.add(i * NR), a0[i]);
                _mm256_storeu_ps(out.add(i * NR + 8), a1[i]);
            }
        }
    };
}

#[cfg(target_arch = "x86_64")]
avx2_kernel!(avx2_f32, f32, |p: *const f32| {
    std::arch::x86_64::_mm256_loadu_ps(p)
});

#[cfg(target_arch = "x86_64")]
avx2_kernel!(avx2_f16, half::f16, |p: *const half::f16| {
    use std::arch::x86_64::*;
    _mm256_cvtph_ps(_mm_loadu_si128(p as *const __m128i))
});

#[cfg(test)]
mod tests {
    use super::*;

    fn reference(x: &[f32], m: usize, k: usize, w: &[f32], n: usize, b: &[f32]) -> Vec<f32> {
        let mut y = vec![0f32; m * n];
        for i in 0..m {
            for j in 0..n {
                let mut s = b[j] as f64;
                for p in 0..k {
                    s += x[i * k + p] as f64 * w[j * k + p] as f64;
                }
                y[i * n + j] = s as f32;
            }
        }
        y
    }

    /// Every kernel this CPU runs, f32 and f16 panels, ragged sizes, and column ranges that
    /// start and end inside a panel.
    #[test]
    fn every_kernel_matches_the_reference() {
        let isas: Vec<Isa> = [Isa::Avx512, Isa::Avx2, Isa::Portable]
            .into_iter()
            .filter(|i| i.available())
            .collect();
        let sizes = [
            (1, 3, 1),
            (3, 17, 5),
            (10, 256, 768),
            (2, 66, 9),
            (5, 8, 40),
            (16, 40, 50),
            (13, 7, 33),
        ];
        for &(m, k, n) in &sizes {
            let x: Vec<f32> = (0..m * k)
                .map(|i| ((i * 7 % 13) as f32 - 6.0) / 7.0)
                .collect();
            // multiples of 1/8 are exact in half precision
            let w: Vec<f32> = (0..n * k)
                .map(|i| ((i * 5 % 11) as f32 - 5.0) / 8.0)
                .collect();
            let b: Vec<f32> = (0..n).map(|i| i as f32 * 0.1).collect();
            let r = reference(&x, m, k, &w, n, &b);
            let p32 = pack::<f32>(&w, n, k);
            let p16 = pack::<half::f16>(&w, n, k);
            for &isa in &isas {
                for (name, panels) in [("f32", Panels::F32(&p32)), ("f16", Panels::F16(&p16))] {
                    for (c0, c1) in [
                        (0, n),
                        (n / 3, n),
                        (n / 3, (2 * n).div_ceil(3).max(n / 3 + 1)),
                    ] {
                        let ldy = c1 - c0;
                        let mut y = vec![f32::NAN; m * ldy];
                        // SAFETY: y holds m x ldy values for columns c0..c1.
                        unsafe {
                            linear(
                                isa,
                                &x,
                                m,
                                k,
                                panels,
                                Some(&b),
                                OutPtr(y.as_mut_ptr()),
                                ldy,
                                c0,
                                c0,
                                c1,
                            )
                        };
                        for i in 0..m {
                            for c in c0..c1 {
                                let (a, e) = (y[i * ldy + c - c0], r[i * n + c]);
                                assert!(
                                    (a - e).abs() <= 1e-4 * e.abs().max(1.0),
                                    "{isa:?} {name} {m}x{k}x{n} cols {c0}..{c1}: y[{i}][{c}] = {a}, want {e}"
                                );
                            }
                        }
                    }
                }
            }
        }
    }
}
