//! The numeric kernels of the batch-1 fast path, on plain `f32` slices (row-major).
//!
//! The dense layer is written as dot products of an input row with weight rows, in PyTorch's
//! `(out, in)` layout, so weights are used as stored. On x86-64 with AVX2 + FMA (detected at
//! run time) the dense layer and GELU use intrinsics; elsewhere the portable bodies (plain Rust
//! over fixed-size lane arrays, which LLVM vectorizes; NEON is baseline on aarch64) run.

/// Lanes of the accumulators (one 256-bit register of f32).
const L: usize = 8;

/// How the inner loop multiplies and adds: fused where the CPU has FMA.
trait MulAdd {
    fn mul_add(a: f32, b: f32, c: f32) -> f32;
}

#[cfg_attr(not(target_arch = "aarch64"), allow(dead_code))]
struct Fused;
impl MulAdd for Fused {
    #[inline(always)]
    fn mul_add(a: f32, b: f32, c: f32) -> f32 {
        a.mul_add(b, c)
    }
}

struct Plain;
impl MulAdd for Plain {
    #[inline(always)]
    fn mul_add(a: f32, b: f32, c: f32) -> f32 {
        a * b + c
    }
}

#[inline(always)]
fn hsum(a: &[f32; L]) -> f32 {
    ((a[0] + a[4]) + (a[1] + a[5])) + ((a[2] + a[6]) + (a[3] + a[7]))
}

/// `y[i][j] = b[j] + x[i] . w[j]` for rows `i < m` and weight rows `j` in `j0..j1`.
/// `x` is (m, k), `w` is (n, k), `y` has row stride `ldy`.
#[inline(always)]
#[allow(clippy::too_many_arguments)]
fn linear_body<F: MulAdd>(
    x: &[f32],
    m: usize,
    k: usize,
    w: &[f32],
    b: Option<&[f32]>,
    y: *mut f32,
    ldy: usize,
    j0: usize,
    j1: usize,
) {
    let kv = k / L * L;
    let mut j = j0;
    while j < j1 {
        let nj = (j1 - j).min(4);
        let wr: [&[f32]; 4] = std::array::from_fn(|r| {
            let jj = j + r.min(nj - 1);
            &w[jj * k..jj * k + k]
        });
        let mut i = 0;
        while i < m {
            let ni = (m - i).min(2);
            let xr: [&[f32]; 2] = std::array::from_fn(|r| {
                let ii = i + r.min(ni - 1);
                &x[ii * k..ii * k + k]
            });
            let mut acc = [[[0f32; L]; 4]; 2];
            let mut p = 0;
            while p < kv {
                let xa: [&[f32]; 2] = [&xr[0][p..p + L], &xr[1][p..p + L]];
                for (r, wrow) in wr.iter().enumerate() {
                    let wv = &wrow[p..p + L];
                    for l in 0..L {
                        acc[0][r][l] = F::mul_add(xa[0][l], wv[l], acc[0][r][l]);
                        acc[1][r][l] = F::mul_add(xa[1][l], wv[l], acc[1][r][l]);
                    }
                }
                p += L;
            }
            for (ri, xrow) in xr.iter().enumerate().take(ni) {
                for (r, wrow) in wr.iter().enumerate().take(nj) {
                    let mut s = hsum(&acc[ri][r]);
                    for q in kv..k {
                        s = F::mul_add(xrow[q], wrow[q], s);
                    }
                    if let Some(b) = b {
                        s += b[j + r];
                    }
                    // SAFETY: the caller guarantees y covers m rows of ldy >= j1 columns and
                    // that no other thread writes columns j0..j1.
                    unsafe { *y.add((i + ri) * ldy + j + r) = s };
                }
            }
            i += ni;
        }
        j += nj;
    }
}

/// AVX2 + FMA form of [`linear_body`]: blocks of 4 weight rows x 2 input rows, eight 256-bit
/// accumulators, so each weight vector loaded is used twice and each input vector four times.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2,fma")]
#[allow(clippy::too_many_arguments)]
unsafe fn linear_avx2(
    x: &[f32],
    m: usize,
    k: usize,
    w: &[f32],
    b: Option<&[f32]>,
    y: *mut f32,
    ldy: usize,
    j0: usize,
    j1: usize,
) {
    use std::arch::x86_64::*;
    #[inline(always)]
    unsafe fn hsum256(v: __m256) -> f32 {
        let lo = _mm256_castps256_ps128(v);
        let hi = _mm256_extractf128_ps(v, 1);
        let s = _mm_add_ps(lo, hi);
        let s = _mm_add_ps(s, _mm_movehl_ps(s, s));
        let s = _mm_add_ss(s, _mm_shuffle_ps(s, s, 1));
        _mm_cvtss_f32(s)
    }
    let kv = k / L * L;
    let xp = x.as_ptr();
    let wp = w.as_ptr();
    let mut j = j0;
    while j < j1 {
        let nj = (j1 - j).min(4);
        let wrow: [*const f32; 4] = std::array::from_fn(|r| wp.add((j + r.min(nj - 1)) * k));
        // Rows 4 and 16 ahead (clamped to this call's last row) are fetched into L1 / L2 while
        // this block computes: batch-1 products are bound by how fast weights stream in.
        let ahead = |d: usize, r: usize| wp.add((j + d + r).min(j1 - 1) * k);
        let mut q = 0;
        while q < k {
            for r in 0..4 {
                _mm_prefetch(ahead(4, r).add(q) as *const i8, _MM_HINT_T0);
                _mm_prefetch(ahead(16, r).add(q) as *const i8, _MM_HINT_T1);
            }
            q += 16;
        }
        let mut i = 0;
        while i < m {
            let ni = (m - i).min(2);
            let x0 = xp.add(i * k);
            let x1 = xp.add((i + ni - 1) * k);
            let mut a = [_mm256_setzero_ps(); 8];
            let mut p = 0;
            while p < kv {
                let xa = _mm256_loadu_ps(x0.add(p));
                let xb = _mm256_loadu_ps(x1.add(p));
                let w0 = _mm256_loadu_ps(wrow[0].add(p));
                let w1 = _mm256_loadu_ps(wrow[1].add(p));
                let w2 = _mm256_loadu_ps(wrow[2].add(p));
                let w3 = _mm256_loadu_ps(wrow[3].add(p));
                a[0] = _mm256_fmadd_ps(xa, w0, a[0]);
                a[1] = _mm256_fmadd_ps(xa, w1, a[1]);
                a[2] = _mm256_fmadd_ps(xa, w2, a[2]);
                a[3] = _mm256_fmadd_ps(xa, w3, a[3]);
                a[4] = _mm256_fmadd_ps(xb, w0, a[4]);
                a[5] = _mm256_fmadd_ps(xb, w1, a[5]);
                a[6] = _mm256_fmadd_ps(xb, w2, a[6]);
                a[7] = _mm256_fmadd_ps(xb, w3, a[7]);
                p += L;
            }
            for ri in 0..ni {
                let xr = if ri == 0 { x0 } else { x1 };
                for r in 0..nj {
                    let mut s = hsum256(a[ri * 4 + r]);
                    for q in kv..k {
                        s = (*xr.add(q)).mul_add(*wrow[r].add(q), s);
                    }
                    if let Some(b) = b {
                        s += b[j + r];
                    }
                    *y.add((i + ri) * ldy + j + r) = s;
                }
            }
            i += ni;
        }
        j += nj;
    }
}

/// Whether this CPU runs the AVX2 + FMA kernels (checked once).
pub fn has_avx2_fma() -> bool {
    #[cfg(target_arch = "x86_64")]
    {
        static HAS: std::sync::OnceLock<bool> = std::sync::OnceLock::new();
        *HAS.get_or_init(|| is_x86_feature_detected!("avx2") && is_x86_feature_detected!("fma"))
    }
    #[cfg(not(target_arch = "x86_64"))]
    {
        false
    }
}

/// A raw output pointer that several threads write disjoint parts of.
#[derive(Clone, Copy)]
pub(crate) struct OutPtr(pub *mut f32);
// SAFETY: only used by `linear_cols`, whose callers give each thread its own columns.
unsafe impl Send for OutPtr {}
unsafe impl Sync for OutPtr {}

/// Columns `j0..j1` of `y = x w^T + b` (see [`linear_body`]); `y` must hold `m * ldy` values.
///
/// # Safety
/// `y` must point to `m * ldy` writable floats, `j1 <= ldy`, `x.len() >= m * k`,
/// `w.len() >= j1 * k`, and no other thread may access columns `j0..j1` of `y` meanwhile.
#[allow(clippy::too_many_arguments)]
pub(crate) unsafe fn linear_cols(
    x: &[f32],
    m: usize,
    k: usize,
    w: &[f32],
    b: Option<&[f32]>,
    y: OutPtr,
    ldy: usize,
    j0: usize,
    j1: usize,
) {
    #[cfg(target_arch = "x86_64")]
    {
        if has_avx2_fma() {
            return linear_avx2(x, m, k, w, b, y.0, ldy, j0, j1);
        }
    }
    #[cfg(target_arch = "aarch64")]
    {
        linear_body::<Fused>(x, m, k, w, b, y.0, ldy, j0, j1)
    }
    #[cfg(not(target_arch = "aarch64"))]
    {
        linear_body::<Plain>(x, m, k, w, b, y.0, ldy, j0, j1)
    }
}

/// LayerNorm of each of the `m` rows of `x` (width `n`) into `y`; affine when `w`/`b` given.
pub fn layer_norm(
    x: &[f32],
    n: usize,
    w: Option<&[f32]>,
    b: Option<&[f32]>,
    eps: f32,
    y: &mut [f32],
) {
    for (xr, yr) in x.chunks_exact(n).zip(y.chunks_exact_mut(n)) {
        let mean = xr.iter().sum::<f32>() / n as f32;
        let var = xr.iter().map(|v| (v - mean) * (v - mean)).sum::<f32>() / n as f32;
        let inv = 1.0 / (var + eps).sqrt();
        for (o, v) in yr.iter_mut().zip(xr) {
            *o = (v - mean) * inv;
        }
        if let Some(w) = w {
            yr.iter_mut().zip(w).for_each(|(o, w)| *o *= w);
        }
        if let Some(b) = b {
            yr.iter_mut().zip(b).for_each(|(o, b)| *o += b);
        }
    }
}

/// `y = y * (1 + scale) + shift` for each row of `y` (width `n`).
pub fn modulate(y: &mut [f32], n: usize, shift: &[f32], scale: &[f32]) {
    for r in y.chunks_exact_mut(n) {
        for ((v, s), sc) in r.iter_mut().zip(shift).zip(scale) {
            *v = *v * (1.0 + sc) + s;
        }
    }
}

/// `x += h` (residual), or `x += gate * h` with `gate` broadcast over rows of width `n`.
pub fn residual(x: &mut [f32], h: &[f32], n: usize, gate: Option<&[f32]>) {
    match gate {
        None => x.iter_mut().zip(h).for_each(|(a, b)| *a += b),
        Some(g) => {
            for (xr, hr) in x.chunks_exact_mut(n).zip(h.chunks_exact(n)) {
                for ((a, b), g) in xr.iter_mut().zip(hr).zip(g) {
                    *a += g * b;
                }
            }
        }
    }
}

/// Exact (erf) GELU, in place; erf to within 1.5e-7 (Abramowitz & Stegun 7.1.26), with a
/// polynomial `exp` so that the loop vectorizes.
pub fn gelu_erf(x: &mut [f32]) {
    #[cfg(target_arch = "x86_64")]
    {
        if has_avx2_fma() {
            // SAFETY: the CPU has AVX2 and FMA (checked).
            return unsafe { gelu_avx2(x) };
        }
    }
    gelu_body(x)
}

/// [`gelu_body`] eight lanes at a time (same polynomials, same operation order).
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2,fma")]
unsafe fn gelu_avx2(x: &mut [f32]) {
    use std::arch::x86_64::*;
    let c = |v: f32| _mm256_set1_ps(v);
    let n8 = x.len() / L * L;
    let p = x.as_mut_ptr();
    let sign_mask = c(-0.0);
    let mut i = 0;
    while i < n8 {
        let v = _mm256_loadu_ps(p.add(i));
        let u = _mm256_mul_ps(v, c(std::f32::consts::FRAC_1_SQRT_2));
        let z = _mm256_andnot_ps(sign_mask, u);
        let t = _mm256_div_ps(c(1.0), _mm256_fmadd_ps(c(0.327_591_1), z, c(1.0)));
        let mut q = _mm256_fmadd_ps(t, c(1.061_405_4), c(-1.453_152_1));
        q = _mm256_fmadd_ps(t, q, c(1.421_413_7));
        q = _mm256_fmadd_ps(t, q, c(-0.284_496_74));
        q = _mm256_fmadd_ps(t, q, c(0.254_829_6));
        let poly = _mm256_mul_ps(t, q);
        // exp(-z^2)
        let a = _mm256_mul_ps(
            _mm256_xor_ps(_mm256_mul_ps(z, z), sign_mask),
            c(std::f32::consts::LOG2_E),
        );
        let y = _mm256_max_ps(a, c(-126.0));
        let n = _mm256_sub_ps(_mm256_add_ps(y, c(12_582_912.0)), c(12_582_912.0));
        let f = _mm256_sub_ps(y, n);
        let mut e = _mm256_fmadd_ps(c(1.535_336_2e-4), f, c(1.339_887_4e-3));
        e = _mm256_fmadd_ps(e, f, c(9.618_437e-3));
        e = _mm256_fmadd_ps(e, f, c(5.550_332_5e-2));
        e = _mm256_fmadd_ps(e, f, c(0.240_226_5));
        e = _mm256_fmadd_ps(e, f, c(std::f32::consts::LN_2));
        e = _mm256_fmadd_ps(e, f, c(1.0));
        let bits = _mm256_slli_epi32(
            _mm256_add_epi32(_mm256_cvtps_epi32(n), _mm256_set1_epi32(127)),
            23,
        );
        let ex = _mm256_mul_ps(e, _mm256_castsi256_ps(bits));
        let r = _mm256_sub_ps(c(1.0), _mm256_mul_ps(poly, ex));
        let erf = _mm256_or_ps(r, _mm256_and_ps(u, sign_mask));
        let g = _mm256_mul_ps(_mm256_mul_ps(c(0.5), v), _mm256_add_ps(c(1.0), erf));
        _mm256_storeu_ps(p.add(i), g);
        i += L;
    }
    gelu_body(&mut x[n8..])
}

#[inline(always)]
fn gelu_body(x: &mut [f32]) {
    for v in x.iter_mut() {
        *v = 0.5 * *v * (1.0 + erf_f32(*v * std::f32::consts::FRAC_1_SQRT_2));
    }
}

/// `exp(x)` for x <= 0 to ~2e-7 relative, branch-free (vectorizes): 2^(x log2 e) split into
/// an integer power of two and a degree-6 polynomial on [-0.5, 0.5].
#[inline(always)]
fn exp_neg(x: f32) -> f32 {
    let y = (x * std::f32::consts::LOG2_E).max(-126.0);
    // Round to nearest with the 1.5 * 2^23 trick.
    let n = (y + 12_582_912.0) - 12_582_912.0;
    let f = y - n;
    let p = 1.535_336_2e-4f32;
    let p = p.mul_add(f, 1.339_887_4e-3);
    let p = p.mul_add(f, 9.618_437e-3);
    let p = p.mul_add(f, 5.550_332_5e-2);
    let p = p.mul_add(f, 0.240_226_5);
    let p = p.mul_add(f, std::f32::consts::LN_2);
    let p = p.mul_add(f, 1.0);
    let scale = f32::from_bits(((n as i32 + 127) as u32) << 23);
    p * scale
}

#[inline(always)]
fn erf_f32(x: f32) -> f32 {
    let z = x.abs();
    let t = 1.0 / (1.0 + 0.327_591_1 * z);
    let poly = t
        * (0.254_829_6
            + t * (-0.284_496_74 + t * (1.421_413_7 + t * (-1.453_152_1 + t * 1.061_405_4))));
    let r = 1.0 - poly * exp_neg(-z * z);
    r.copysign(x)
}

/// Mish, `x * tanh(softplus(x))`, in place.
pub fn mish(x: &mut [f32]) {
    for v in x {
        let sp = if *v > 20.0 { *v } else { v.exp().ln_1p() };
        *v *= sp.tanh();
    }
}

/// SiLU, `x * sigmoid(x)`, into `y`.
pub fn silu(x: &[f32], y: &mut [f32]) {
    y.copy_from_slice(x);
    silu_inplace(y);
}

/// SiLU in place.
pub fn silu_inplace(x: &mut [f32]) {
    for v in x {
        *v /= 1.0 + (-*v).exp();
    }
}

/// Multi-head scaled dot-product attention for one sequence.
///
/// `q` (lq rows, stride `ldq`), `k`/`v` (lk rows, strides `ldk`/`ldv`), each row holding the
/// `n_head` heads of width `d` side by side; `mask` (lq, lk) additive; output `o` (lq, n_head * d).
/// `scores` is scratch of at least `lk` floats.
#[allow(clippy::too_many_arguments)]
pub fn attention(
    q: &[f32],
    ldq: usize,
    k: &[f32],
    ldk: usize,
    v: &[f32],
    ldv: usize,
    lq: usize,
    lk: usize,
    n_head: usize,
    d: usize,
    mask: Option<&[f32]>,
    scores: &mut [f32],
    o: &mut [f32],
) {
    let scale = 1.0 / (d as f32).sqrt();
    let e = n_head * d;
    for h in 0..n_head {
        for i in 0..lq {
            let qi = &q[i * ldq + h * d..i * ldq + h * d + d];
            let mut mx = f32::NEG_INFINITY;
            for (j, s) in scores[..lk].iter_mut().enumerate() {
                let kj = &k[j * ldk + h * d..j * ldk + h * d + d];
                let mut acc = 0f32;
                for (a, b) in qi.iter().zip(kj) {
                    acc += a * b;
                }
                let mut val = acc * scale;
                if let Some(m) = mask {
                    val += m[i * lk + j];
                }
                *s = val;
                mx = mx.max(val);
            }
            let mut sum = 0f32;
            for s in scores[..lk].iter_mut() {
                *s = if mx == f32::NEG_INFINITY {
                    0.0
                } else {
                    (*s - mx).exp()
                };
                sum += *s;
            }
            let inv = if sum > 0.0 { 1.0 / sum } else { 0.0 };
            let oi = &mut o[i * e + h * d..i * e + h * d + d];
            oi.iter_mut().for_each(|x| *x = 0.0);
            for (j, s) in scores[..lk].iter().enumerate() {
                let p = s * inv;
                let vj = &v[j * ldv + h * d..j * ldv + h * d + d];
                for (a, b) in oi.iter_mut().zip(vj) {
                    *a += p * b;
                }
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn lin_ref(x: &[f32], m: usize, k: usize, w: &[f32], n: usize, b: &[f32]) -> Vec<f32> {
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

    #[test]
    fn linear_matches_reference_for_ragged_sizes() {
        for &(m, k, n) in &[(1, 3, 1), (3, 17, 5), (10, 256, 768), (2, 66, 9), (5, 8, 4)] {
            let x: Vec<f32> = (0..m * k)
                .map(|i| ((i * 7 % 13) as f32 - 6.0) / 7.0)
                .collect();
            let w: Vec<f32> = (0..n * k)
                .map(|i| ((i * 5 % 11) as f32 - 5.0) / 9.0)
                .collect();
            let b: Vec<f32> = (0..n).map(|i| i as f32 * 0.1).collect();
            let r = lin_ref(&x, m, k, &w, n, &b);
            // the dispatched kernel (AVX2 here) and the portable body, which other CPUs run
            let mut y = vec![f32::NAN; m * n];
            // SAFETY: y holds m * n floats, single thread.
            unsafe { linear_cols(&x, m, k, &w, Some(&b), OutPtr(y.as_mut_ptr()), n, 0, n) };
            let mut y_portable = vec![f32::NAN; m * n];
            linear_body::<Plain>(&x, m, k, &w, Some(&b), y_portable.as_mut_ptr(), n, 0, n);
            for (name, y) in [("dispatched", &y), ("portable", &y_portable)] {
                for (a, b) in y.iter().zip(&r) {
                    assert!(
                        (a - b).abs() <= 1e-4 * b.abs().max(1.0),
                        "{name} {m}x{k}x{n}: {a} vs {b}"
                    );
                }
            }
        }
    }

    #[test]
    fn exp_is_accurate() {
        // erf needs exp(-z^2) only where it is above ~1e-8 (z^2 < 18).
        for i in 0..=360 {
            let x = -(i as f32) * 0.05;
            let (a, b) = (exp_neg(x), x.exp());
            assert!((a - b).abs() <= 1e-6 * b + 1e-38, "exp({x}) = {a} vs {b}");
        }
    }

    #[test]
    fn erf_is_accurate() {
        for &(x, want) in &[
            (0.0f32, 0.0f32),
            (0.5, 0.520_499_9),
            (1.0, 0.842_700_8),
            (-2.0, -0.995_322_3),
            (3.5, 0.999_999_3),
        ] {
            assert!(
                (erf_f32(x) - want).abs() < 4e-7,
                "erf({x}) = {}",
                erf_f32(x)
            );
        }
    }

    #[test]
    fn gelu_vector_path_equals_scalar_path() {
        let xs: Vec<f32> = (0..1003).map(|i| (i as f32 - 500.0) * 0.013).collect();
        let mut a = xs.clone();
        gelu_erf(&mut a);
        let mut b = xs.clone();
        gelu_body(&mut b);
        let d = a
            .iter()
            .zip(&b)
            .map(|(a, b)| (a - b).abs())
            .fold(0f32, f32::max);
        assert!(d <= 1e-6, "GELU vector vs scalar path differ by {d}");
    }

    #[test]
    fn attention_masks_and_normalises() {
        // one head, two queries, two keys; query 0 may not see key 1.
        let q = [1.0f32, 0.0, 0.0, 1.0];
        let k = [1.0f32, 0.0, 0.0, 1.0];
        let v = [1.0f32, 2.0, 3.0, 4.0];
        let mask = [0.0, f32::NEG_INFINITY, 0.0, 0.0];
        let mut s = [0f32; 2];
        let mut o = [0f32; 4];
        attention(&q, 2, &k, 2, &v, 2, 2, 2, 1, 2, Some(&mask), &mut s, &mut o);
        assert_eq!(&o[..2], &[1.0, 2.0]);
        let w1 = 1.0 / (1.0 + (-(1.0f32) / 2f32.sqrt()).exp());
        assert!((o[2] - (1.0 * (1.0 - w1) + 3.0 * w1)).abs() < 1e-6);
    }
}

#[cfg(test)]
mod speed {
    use super::*;

    /// GFLOP/s and GB/s of weights of `reps` products (m, k) x (n, k)^T.
    fn time_linear(m: usize, k: usize, n: usize, reps: usize) -> (f64, f64) {
        let x = vec![0.5f32; m * k];
        let w = vec![0.25f32; n * k];
        let mut y = vec![0f32; m * n];
        let t = std::time::Instant::now();
        for _ in 0..reps {
            // SAFETY: y holds m * n floats, single thread.
            unsafe { linear_cols(&x, m, k, &w, None, OutPtr(y.as_mut_ptr()), n, 0, n) };
        }
        let s = t.elapsed().as_secs_f64();
        (
            2.0 * (m * k * n * reps) as f64 / s / 1e9,
            (n * k * 4 * reps) as f64 / s / 1e9,
        )
    }

    /// `cargo test --release -p mtdp_node --lib fast::kernels::speed -- --ignored --nocapture`
    #[test]
    #[ignore]
    fn kernel_speed() {
        let (g, _) = time_linear(10, 256, 1024, 2000);
        println!(
            "linear 10x256x1024: {g:.1} GFLOP/s (avx2 {})",
            has_avx2_fma()
        );
        let (g, bw) = time_linear(10, 256, 36 * 1024, 50);
        println!("linear 10x256x36864 (36 MiB of weights): {g:.1} GFLOP/s, {bw:.1} GB/s");
        let src: Vec<f32> = (0..10 * 1024)
            .map(|i| (i % 97) as f32 * 0.05 - 2.0)
            .collect();
        let mut h = src.clone();
        let t = std::time::Instant::now();
        for _ in 0..200 {
            h.copy_from_slice(&src);
            gelu_erf(&mut h);
        }
        println!(
            "gelu 10x1024: {:.1} us",
            t.elapsed().as_secs_f64() / 200.0 * 1e6
        );
    }
}
