//! The element-wise and attention kernels of the batch-1 fast path, on plain `f32` slices
//! (row-major). The dense layers are in [`super::packed`].
//!
//! On x86-64 with AVX2 + FMA (detected at run time) GELU and Mish use intrinsics; elsewhere
//! the portable bodies (the same polynomials in plain Rust) run.

/// Lanes of the accumulators (one 256-bit register of f32).
const L: usize = 8;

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
// SAFETY: only used by the dense layers, whose callers give each thread its own columns.
unsafe impl Send for OutPtr {}
unsafe impl Sync for OutPtr {}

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

/// Mish, `x * tanh(softplus(x))`, in place, with one polynomial `exp` per value:
/// with `u = exp(-|x|)`, `tanh(softplus(x))` is `(1 + 2u) / (1 + 2u + 2u^2)` for `x > 0` and
/// `u (u + 2) / (u (u + 2) + 2)` otherwise (both exact rewrites, no overflow, no cancellation).
pub fn mish(x: &mut [f32]) {
    #[cfg(target_arch = "x86_64")]
    {
        if has_avx2_fma() {
            // SAFETY: the CPU has AVX2 and FMA (checked).
            return unsafe { mish_avx2(x) };
        }
    }
    mish_body(x)
}

/// [`mish_body`] compiled for AVX2 + FMA (LLVM vectorizes it eight lanes wide).
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2,fma")]
unsafe fn mish_avx2(x: &mut [f32]) {
    mish_body(x)
}

#[inline(always)]
fn mish_body(x: &mut [f32]) {
    for v in x.iter_mut() {
        let a = *v;
        let u = exp_neg(-a.abs());
        let pos = (1.0 + 2.0 * u) / (1.0 + 2.0 * u + 2.0 * u * u);
        let n = u * (u + 2.0);
        let neg = n / (n + 2.0);
        *v = a * if a > 0.0 { pos } else { neg };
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

    #[test]
    fn mish_matches_its_definition() {
        let xs: Vec<f32> = (-4000..=4000)
            .map(|i| i as f32 * 0.01)
            .chain([-200.0, 95.0])
            .collect();
        let mut y = xs.clone();
        mish(&mut y);
        for (x, y) in xs.iter().zip(&y) {
            let x64 = *x as f64;
            let want = x64 * (x64.exp().ln_1p()).tanh();
            assert!(
                (*y as f64 - want).abs() <= 1e-6 * want.abs().max(1e-3),
                "mish({x}) = {y}, want {want}"
            );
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

/// Speed of this CPU's batch-1 kernels (`mtdp bench-kernels`): the dense-layer kernel at the
/// transformer's and the UNet's shapes, f32 and f16 weights, one thread, and the activations.
pub mod speed {
    use super::*;
    use crate::fast::packed::{self, Isa, Panels};

    /// GFLOP/s and GB/s of `reps` products (m, k) x (n, k)^T, each with its own weights.
    fn time_linear(isa: Isa, m: usize, k: usize, n: usize, reps: usize, half: bool) -> (f64, f64) {
        let x = vec![0.5f32; m * k];
        let w = vec![0.25f32; n * k];
        let w32: Vec<_> = (0..reps).map(|_| packed::pack::<f32>(&w, n, k)).collect();
        let w16: Vec<_> = (0..reps)
            .map(|_| packed::pack::<half::f16>(&w, n, k))
            .collect();
        let mut y = vec![0f32; m * n];
        let t = std::time::Instant::now();
        for r in 0..reps {
            let panels = if half {
                Panels::F16(&w16[r])
            } else {
                Panels::F32(&w32[r])
            };
            // SAFETY: y holds m * n floats, single thread.
            unsafe {
                packed::linear(
                    isa,
                    &x,
                    m,
                    k,
                    panels,
                    None,
                    OutPtr(y.as_mut_ptr()),
                    n,
                    0,
                    0,
                    n,
                )
            };
        }
        let s = t.elapsed().as_secs_f64();
        let bytes = if half { 2 } else { 4 };
        (
            2.0 * (m * k * n * reps) as f64 / s / 1e9,
            (n * k * bytes * reps) as f64 / s / 1e9,
        )
    }

    /// One line per measurement, for this CPU's best kernel path (the `fast_path` tests check
    /// every path against the others).
    pub fn report() -> Vec<String> {
        let mut out = Vec::new();
        let isa = Isa::detect();
        out.push(format!("dense-layer kernel: {isa:?}"));
        // the transformer's shapes (weights in cache / 36 MiB), then the UNet's at batch 1
        // (256 MiB of f32 weights streamed, far past the caches), one thread
        for (m, k, n, reps) in [
            (10, 256, 1024, 2000),
            (10, 256, 36 * 1024, 50),
            (16, 2560, 512, 50),
            (8, 5120, 1024, 12),
            (4, 10240, 2048, 3),
        ] {
            for half in [false, true] {
                let (g, bw) = time_linear(isa, m, k, n, reps, half);
                out.push(format!(
                    "linear {m}x{k}x{n} {}: {g:.1} GFLOP/s, {bw:.1} GB/s of weights",
                    if half { "f16" } else { "f32" }
                ));
            }
        }
        let src: Vec<f32> = (0..10 * 1024)
            .map(|i| (i % 97) as f32 * 0.05 - 2.0)
            .collect();
        let mut h = src.clone();
        let t = std::time::Instant::now();
        for _ in 0..200 {
            h.copy_from_slice(&src);
            gelu_erf(&mut h);
        }
        out.push(format!(
            "gelu 10x1024: {:.1} us",
            t.elapsed().as_secs_f64() / 200.0 * 1e6
        ));
        let t = std::time::Instant::now();
        for _ in 0..200 {
            h.copy_from_slice(&src);
            mish(&mut h);
        }
        out.push(format!(
            "mish 10x1024: {:.1} us",
            t.elapsed().as_secs_f64() / 200.0 * 1e6
        ));
        out
    }
}
