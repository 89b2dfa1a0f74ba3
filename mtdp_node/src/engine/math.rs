//! Element-wise activations of the engine and their derivatives, written so that the compiler
//! vectorizes them: branch-free f32 `exp` (Cody-Waite range reduction, degree-6 polynomial,
//! relative error < 2e-7) and `erf` (Abramowitz & Stegun 7.1.26, absolute error < 1.5e-7).
//! Each loop is compiled three times, for AVX-512, for AVX2 + FMA and for the baseline, and
//! the widest the CPU has runs (checked once).

/// e^x for x up to 88 (clamped above; 0 below -87), branch-free: k = round(x log2 e) by the
/// 1.5 * 2^23 trick, r = x - k ln 2 in two parts, a degree-6 polynomial of r, times 2^k
/// built in the exponent bits.
#[inline(always)]
pub fn exp(x: f32) -> f32 {
    const MAGIC: f32 = 12_582_912.0;
    let x0 = x;
    let x = x.clamp(-87.0, 88.0);
    let kf = x * std::f32::consts::LOG2_E + MAGIC;
    let ki = kf.to_bits().wrapping_sub(MAGIC.to_bits()) as i32;
    let k = kf - MAGIC;
    let r = x - k * 0.693_145_75 - k * 1.428_606_8e-6;
    let p = 1.0
        + r * (1.0
            + r * (0.5
                + r * (0.166_666_67 + r * (0.041_666_83 + r * (0.008_333_6 + r * 0.001_388_9)))));
    let y = p * f32::from_bits((ki.wrapping_add(127) as u32) << 23);
    // 0 below the range rather than ~1e-38: a masked attention score must give exactly 0,
    // not a value whose products are denormal (each costs a microcode assist)
    if x0 < -87.0 {
        0.0
    } else {
        y
    }
}

/// erf(x), branch-free (A&S 7.1.26).
#[inline(always)]
pub fn erf(x: f32) -> f32 {
    let a = x.abs();
    let t = 1.0 / (1.0 + 0.327_591_1 * a);
    let y = 1.0
        - t * (0.254_829_6
            + t * (-0.284_496_74 + t * (1.421_413_7 + t * (-1.453_152 + t * 1.061_405_4))))
            * exp(-a * a);
    y.copysign(x)
}

#[inline(always)]
fn sigmoid(x: f32) -> f32 {
    1.0 / (1.0 + exp(-x))
}

/// tanh(softplus(x)) = ((1 + e^x)^2 - 1) / ((1 + e^x)^2 + 1), exact to f32 rounding and
/// without overflow (saturates to 1 for large x).
#[inline(always)]
fn tanh_softplus(x: f32) -> f32 {
    let e = exp(x.min(20.0));
    let q = (1.0 + e) * (1.0 + e);
    (q - 1.0) / (q + 1.0)
}

const FRAC_1_SQRT_2: f32 = std::f32::consts::FRAC_1_SQRT_2;
const INV_SQRT_2PI: f32 = 0.398_942_3;

/// Defines `pub fn $name(...)` running `$body` over the slices, dispatched at run time to an
/// AVX-512, AVX2 + FMA or baseline copy of the same loop.
macro_rules! vectorized {
    ($(#[$m:meta])* $name:ident ( $($arg:ident : $ty:ty),* ) $body:block) => {
        $(#[$m])*
        pub fn $name($($arg: $ty),*) {
            #[inline(always)]
            #[allow(clippy::too_many_arguments)]
            fn body($($arg: $ty),*) $body
            #[cfg(target_arch = "x86_64")]
            {
                // `wide` / `mid` are unsafe only for their target features: they are called
                // below only where `level()` found those features on this CPU.
                #[target_feature(enable = "avx512f,avx2,fma")]
                #[allow(clippy::too_many_arguments)]
                unsafe fn wide($($arg: $ty),*) { body($($arg),*) }
                #[target_feature(enable = "avx2,fma")]
                #[allow(clippy::too_many_arguments)]
                unsafe fn mid($($arg: $ty),*) { body($($arg),*) }
                match $crate::engine::math::level() {
                    // SAFETY: level() reported these features on this CPU.
                    2 => return unsafe { wide($($arg),*) },
                    // SAFETY: as above.
                    1 => return unsafe { mid($($arg),*) },
                    _ => {}
                }
            }
            body($($arg),*)
        }
    };
}

pub(crate) use vectorized;

/// 2: AVX-512F (+ AVX2, FMA), 1: AVX2 + FMA, 0: neither.
#[cfg(target_arch = "x86_64")]
pub(crate) fn level() -> u8 {
    static L: std::sync::OnceLock<u8> = std::sync::OnceLock::new();
    *L.get_or_init(|| {
        let avx2 = is_x86_feature_detected!("avx2") && is_x86_feature_detected!("fma");
        if avx2 && is_x86_feature_detected!("avx512f") {
            2
        } else {
            u8::from(avx2)
        }
    })
}

vectorized!(
    /// Exact (erf) GELU, `y = x * Phi(x)`.
    gelu(x: &[f32], y: &mut [f32]) {
        for (o, &v) in y.iter_mut().zip(x) {
            *o = 0.5 * v * (1.0 + erf(v * FRAC_1_SQRT_2));
        }
    }
);

vectorized!(
    /// `d *= gelu'(x)` = Phi(x) + x phi(x).
    gelu_backward(x: &[f32], d: &mut [f32]) {
        for (g, &v) in d.iter_mut().zip(x) {
            let cdf = 0.5 * (1.0 + erf(v * FRAC_1_SQRT_2));
            *g *= cdf + v * INV_SQRT_2PI * exp(-0.5 * v * v);
        }
    }
);

vectorized!(
    /// GELU and its derivative in one pass: `y = gelu(x)`, then `x` is overwritten with
    /// `gelu'(x)` (what the backward multiplies by; the pre-activation is not needed again).
    gelu_keep_grad(x: &mut [f32], y: &mut [f32]) {
        for (o, v) in y.iter_mut().zip(x.iter_mut()) {
            let cdf = 0.5 * (1.0 + erf(*v * FRAC_1_SQRT_2));
            *o = *v * cdf;
            *v = cdf + *v * INV_SQRT_2PI * exp(-0.5 * *v * *v);
        }
    }
);

vectorized!(
    /// `d *= g` element-wise.
    mul_in_place(d: &mut [f32], g: &[f32]) {
        for (a, &b) in d.iter_mut().zip(g) {
            *a *= b;
        }
    }
);

vectorized!(
    /// Mish, `x * tanh(softplus(x))`.
    mish(x: &[f32], y: &mut [f32]) {
        for (o, &v) in y.iter_mut().zip(x) {
            *o = v * tanh_softplus(v);
        }
    }
);

vectorized!(
    /// `d *= mish'(x)` = tanh(sp(x)) + x sech^2(sp(x)) sigmoid(x).
    mish_backward(x: &[f32], d: &mut [f32]) {
        for (g, &v) in d.iter_mut().zip(x) {
            let t = tanh_softplus(v);
            *g *= t + v * (1.0 - t * t) * sigmoid(v);
        }
    }
);

vectorized!(
    /// SiLU, `x * sigmoid(x)`.
    silu(x: &[f32], y: &mut [f32]) {
        for (o, &v) in y.iter_mut().zip(x) {
            *o = v * sigmoid(v);
        }
    }
);

vectorized!(
    /// `d *= silu'(x)` = s (1 + x (1 - s)), s = sigmoid(x).
    silu_backward(x: &[f32], d: &mut [f32]) {
        for (g, &v) in d.iter_mut().zip(x) {
            let s = sigmoid(v);
            *g *= s * (1.0 + v * (1.0 - s));
        }
    }
);

vectorized!(
    /// ReLU in place.
    relu(x: &mut [f32]) {
        for v in x.iter_mut() {
            *v = v.max(0.0);
        }
    }
);

vectorized!(
    /// `d *= (y > 0)`: the ReLU's backward given its output `y` (a select, not a branch).
    relu_backward(d: &mut [f32], y: &[f32]) {
        for (g, &v) in d.iter_mut().zip(y) {
            *g = if v > 0.0 { *g } else { 0.0 };
        }
    }
);

vectorized!(
    /// `a += b` element-wise.
    add_in_place(a: &mut [f32], b: &[f32]) {
        for (x, &y) in a.iter_mut().zip(b) {
            *x += y;
        }
    }
);

vectorized!(
    /// One tap of a max pooling: where `x[j] > m[j]`, `m[j] = x[j]` and `at[j] = first + j`
    /// (selects, so that the loop vectorizes).
    max_in_place(m: &mut [f32], at: &mut [u32], x: &[f32], first: u32) {
        for (j, ((m, at), &v)) in m.iter_mut().zip(at.iter_mut()).zip(x).enumerate() {
            let gt = v > *m;
            *m = if gt { v } else { *m };
            *at = if gt { first + j as u32 } else { *at };
        }
    }
);

vectorized!(
    /// `x = exp(x)` in place.
    exp_in_place(x: &mut [f32]) {
        for v in x.iter_mut() {
            *v = exp(*v);
        }
    }
);

/// Makes this thread flush denormal results to zero and read denormal inputs as zero (the
/// SSE / AVX control register's FTZ and DAZ bits) until the returned guard is dropped, which
/// restores the thread's previous mode (a caller's own float code is not changed behind its
/// back). A training step meets values near 1e-38 (attention tails, gradients of saturated
/// activations) whose every operation would otherwise cost a microcode assist of ~100
/// cycles; their contribution is below f32's resolution of the sums they enter. No-op off
/// x86-64.
#[must_use = "the mode holds only while the guard lives"]
pub fn flush_denormals() -> DenormalsFlushed {
    let saved = mxcsr();
    #[cfg(target_arch = "x86_64")]
    set_mxcsr(saved | (1 << 15) | (1 << 6));
    DenormalsFlushed { saved }
}

/// Restores the float mode [`flush_denormals`] changed, when dropped.
pub struct DenormalsFlushed {
    saved: u32,
}

impl Drop for DenormalsFlushed {
    fn drop(&mut self) {
        #[cfg(target_arch = "x86_64")]
        set_mxcsr(self.saved);
    }
}

/// This thread's MXCSR (0 off x86-64).
fn mxcsr() -> u32 {
    #[allow(unused_mut)]
    let mut csr: u32 = 0;
    #[cfg(target_arch = "x86_64")]
    // SAFETY: stmxcsr writes 4 bytes through a valid pointer to a local. SSE is part of the
    // x86-64 baseline.
    unsafe {
        std::arch::asm!("stmxcsr [{p}]", p = in(reg) &mut csr, options(nostack));
    }
    csr
}

#[cfg(target_arch = "x86_64")]
fn set_mxcsr(csr: u32) {
    // SAFETY: ldmxcsr reads 4 bytes through a valid pointer to a local; the values written
    // here are ones read from MXCSR with only the FTZ / DAZ bits changed, so no reserved bit
    // is set and only this thread's rounding of denormals changes.
    unsafe {
        std::arch::asm!("ldmxcsr [{p}]", p = in(reg) &csr, options(nostack, readonly));
    }
}

#[cfg(test)]
mod tests {
    #[cfg(target_arch = "x86_64")]
    #[test]
    fn denormals_flush_only_while_the_guard_lives() {
        let half = |x: f32| std::hint::black_box(x) * std::hint::black_box(0.5f32);
        assert!(half(f32::MIN_POSITIVE) > 0.0);
        {
            let _g = super::flush_denormals();
            assert_eq!(half(f32::MIN_POSITIVE), 0.0);
        }
        assert!(
            half(f32::MIN_POSITIVE) > 0.0,
            "the thread's float mode was not restored"
        );
    }

    #[test]
    fn exp_and_erf_match_f64() {
        let mut worst = (0f64, 0f64);
        for i in -8000..8000 {
            let x = i as f32 * 0.01;
            let e = (super::exp(x) as f64 - (x as f64).exp()).abs() / (x as f64).exp();
            worst.0 = worst.0.max(e);
            let r = libm_erf(x as f64);
            worst.1 = worst.1.max((super::erf(x) as f64 - r).abs());
        }
        assert!(worst.0 < 5e-7, "exp relative error {}", worst.0);
        assert!(worst.1 < 3e-7, "erf absolute error {}", worst.1);
    }

    /// erf by its Taylor series (|x| < 3) or continued fraction tail, in f64.
    fn libm_erf(x: f64) -> f64 {
        if x.abs() > 5.0 {
            return x.signum();
        }
        let mut sum = 0f64;
        let mut term = x;
        let mut n = 0.0;
        while term.abs() > 1e-17 * sum.abs().max(1e-300) || n < 5.0 {
            sum += term / (2.0 * n + 1.0);
            n += 1.0;
            term *= -x * x / n;
            if n > 200.0 {
                break;
            }
        }
        sum * 2.0 / std::f64::consts::PI.sqrt()
    }

    #[test]
    fn activations_match_their_definitions() {
        // |x| <= 5: where the f64 series reference of erf stays exact
        let x: Vec<f32> = (-200..=200).map(|i| i as f32 * 0.025).collect();
        let mut y = vec![0f32; x.len()];
        super::gelu(&x, &mut y);
        for (&v, &o) in x.iter().zip(&y) {
            let want = 0.5 * v as f64 * (1.0 + libm_erf(v as f64 / 2f64.sqrt()));
            assert!(
                (o as f64 - want).abs() < 1e-6 * want.abs().max(1.0),
                "gelu({v}) = {o}, want {want}"
            );
        }
        super::mish(&x, &mut y);
        for (&v, &o) in x.iter().zip(&y) {
            let want = v as f64 * (v as f64).exp().ln_1p().tanh();
            assert!(
                (o as f64 - want).abs() < 1e-6 * want.abs().max(1.0),
                "mish({v}) = {o}, want {want}"
            );
        }
        // derivatives against central differences of the f64 definitions
        let mut d = vec![1f32; x.len()];
        super::mish_backward(&x, &mut d);
        for (&v, &g) in x.iter().zip(&d) {
            let f = |z: f64| z * z.exp().ln_1p().tanh();
            let h = 1e-5f64;
            let want = (f(v as f64 + h) - f(v as f64 - h)) / (2.0 * h);
            assert!(
                (g as f64 - want).abs() < 1e-5,
                "mish'({v}) = {g}, want {want}"
            );
        }
        let mut d = vec![1f32; x.len()];
        super::gelu_backward(&x, &mut d);
        for (&v, &g) in x.iter().zip(&d) {
            let f = |z: f64| 0.5 * z * (1.0 + libm_erf(z / 2f64.sqrt()));
            let h = 1e-5f64;
            let want = (f(v as f64 + h) - f(v as f64 - h)) / (2.0 * h);
            assert!(
                (g as f64 - want).abs() < 1e-5,
                "gelu'({v}) = {g}, want {want}"
            );
        }
        // the fused forward gives the same activation and derivative
        let (mut a, mut y2) = (x.clone(), vec![0f32; x.len()]);
        super::gelu_keep_grad(&mut a, &mut y2);
        let mut y1 = vec![0f32; x.len()];
        super::gelu(&x, &mut y1);
        let mut d1 = vec![1f32; x.len()];
        super::gelu_backward(&x, &mut d1);
        assert_eq!(y1, y2);
        assert_eq!(d1, a);
        let mut d = vec![1f32; x.len()];
        super::silu_backward(&x, &mut d);
        for (&v, &g) in x.iter().zip(&d) {
            let f = |z: f64| z / (1.0 + (-z).exp());
            let h = 1e-5f64;
            let want = (f(v as f64 + h) - f(v as f64 - h)) / (2.0 * h);
            assert!(
                (g as f64 - want).abs() < 1e-5,
                "silu'({v}) = {g}, want {want}"
            );
        }
    }
}
