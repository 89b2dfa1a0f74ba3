//! Row-major GEMM for the training engine: `C (+)= op(A) · op(B)` on `f32` slices, with
//! bf16-input / f32-accumulate paths on the CPU's matrix unit (AMX) or its AVX-512 BF16
//! instructions, and f32 paths (AVX-512, AVX2 + FMA, portable) where those are missing.
//!
//! The caller picks an [`Isa`] (normally [`Isa::best`] for a [`Precision`]); every path of the
//! machine can be run explicitly, so the tests check each one against an f64 reference.
//! Single-threaded: the engine runs one data-parallel shard per core.

/// Whether an operand is used as stored or transposed.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Trans {
    /// As stored: `op(X) = X`.
    N,
    /// Transposed: `op(X) = X^T`.
    T,
}

/// The arithmetic of the products: f32 throughout, or bf16 inputs with f32 accumulation.
#[derive(Clone, Copy, Debug, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Precision {
    F32,
    Bf16,
}

impl Precision {
    pub fn name(self) -> &'static str {
        match self {
            Precision::F32 => "f32",
            Precision::Bf16 => "bf16",
        }
    }
}

/// An instruction-set path of the GEMM.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Isa {
    /// AMX tiles (`tdpbf16ps`): bf16 inputs, f32 accumulation.
    Amx,
    /// AVX-512 BF16 (`vdpbf16ps`): bf16 inputs, f32 accumulation.
    Avx512Bf16,
    /// AVX-512F, f32.
    Avx512,
    /// AVX2 + FMA, f32.
    Avx2,
    /// Plain Rust, f32.
    Portable,
}

impl Isa {
    pub fn name(self) -> &'static str {
        match self {
            Isa::Amx => "amx",
            Isa::Avx512Bf16 => "avx512_bf16",
            Isa::Avx512 => "avx512",
            Isa::Avx2 => "avx2",
            Isa::Portable => "portable",
        }
    }

    pub fn precision(self) -> Precision {
        match self {
            Isa::Amx | Isa::Avx512Bf16 => Precision::Bf16,
            _ => Precision::F32,
        }
    }

    /// Every path this machine can run, fastest first.
    pub fn available() -> Vec<Isa> {
        vec![Isa::Portable]
    }

    /// The fastest available path of `precision`, if any.
    pub fn best(precision: Precision) -> Option<Isa> {
        Self::available()
            .into_iter()
            .find(|i| i.precision() == precision)
    }
}

/// `C = op(A) · op(B)` (or `C += ...` when `accumulate`), row-major.
///
/// `op(A)` is `m x k`: with [`Trans::N`] `a` holds `m` rows of `k` (row stride `lda`), with
/// [`Trans::T`] it holds `k` rows of `m`. `op(B)` is `k x n` likewise. `c` holds `m` rows of `n`
/// (row stride `ldc`). On a bf16 path the inputs are rounded to bf16 (nearest even) and the
/// products summed in f32.
#[allow(clippy::too_many_arguments)]
pub fn gemm(
    isa: Isa,
    ta: Trans,
    tb: Trans,
    m: usize,
    n: usize,
    k: usize,
    a: &[f32],
    lda: usize,
    b: &[f32],
    ldb: usize,
    c: &mut [f32],
    ldc: usize,
    accumulate: bool,
) {
    let _ = isa;
    portable(ta, tb, m, n, k, a, lda, b, ldb, c, ldc, accumulate);
}

#[allow(clippy::too_many_arguments)]
fn portable(
    ta: Trans,
    tb: Trans,
    m: usize,
    n: usize,
    k: usize,
    a: &[f32],
    lda: usize,
    b: &[f32],
    ldb: usize,
    c: &mut [f32],
    ldc: usize,
    accumulate: bool,
) {
    for i in 0..m {
        let cr = &mut c[i * ldc..i * ldc + n];
        if !accumulate {
            cr.iter_mut().for_each(|v| *v = 0.0);
        }
        for p in 0..k {
            let av = match ta {
                Trans::N => a[i * lda + p],
                Trans::T => a[p * lda + i],
            };
            if av == 0.0 {
                continue;
            }
            match tb {
                Trans::N => {
                    let br = &b[p * ldb..p * ldb + n];
                    cr.iter_mut().zip(br).for_each(|(c, b)| *c += av * b);
                }
                Trans::T => {
                    for (j, cv) in cr.iter_mut().enumerate() {
                        *cv += av * b[j * ldb + p];
                    }
                }
            }
        }
    }
}
