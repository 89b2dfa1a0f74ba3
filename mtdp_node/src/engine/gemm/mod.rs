//! Row-major GEMM for the training engine: `C (+)= op(A) · op(B)` on `f32` slices, with
//! bf16-input / f32-accumulate paths on the CPU's matrix unit (AMX) or its AVX-512 BF16
//! instructions, and f32 paths (AVX-512, AVX2 + FMA, portable) where those are missing.
//!
//! The caller picks an [`Isa`] (normally [`Isa::best`] for a [`Precision`]); every path of the
//! machine can be run explicitly, so the tests check each one against an f64 reference.
//! Single-threaded: the engine runs one data-parallel shard per core.
//!
//! # The paths
//!
//! - [`Isa::Amx`] (`amx.rs`): the tile unit of Sapphire Rapids and later. One `tdpbf16ps`
//!   multiplies a 16 x 32 bf16 tile of `A` by a 32 x 16 bf16 tile of `B` into a 16 x 16 f32
//!   accumulator tile (8192 multiply-adds per instruction), an order of magnitude above what
//!   the vector units reach. The kernel holds 2 x 2 accumulator tiles (a 32 x 32 block of `C`)
//!   in tile registers over a K chunk of up to 256, so every tile load feeds two multiplies.
//!   `B` is rounded to bf16 once per call into "VNNI" pair tiles (the two values of each K
//!   pair side by side: 16 pair-rows x 16 columns, 1 KiB); `A` is rounded into row tiles one
//!   block of up to 128 rows at a time, small enough to stay in L1 while the kernel sweeps all
//!   of `B`, and the next block is packed between the kernel calls of the current one. Tile
//!   loads and stores that split cache lines run several times slower, so where the rows of
//!   `C` start on cache lines (row stride a multiple of 16) the columns are tiled from a line
//!   boundary and the tiles load and store `C` in place; edge blocks, and `C` with other
//!   strides, go through a small buffer and masked AVX-512 stores. The tile unit needs the
//!   kernel's permission (`arch_prctl(ARCH_REQ_XCOMP_PERM)`, asked once per process) and a tile
//!   configuration on the thread (`ldtilecfg` at the start of every call, `tilerelease` at its
//!   end). Stable Rust has no AMX intrinsics, so the tile instructions are inline assembly.
//!   With K of a few hundred, reading the f32 operands and writing f32 `C` costs about as
//!   much as the multiplications, so training shapes run well below the unit's peak
//!   ([`bench::amx_peak_gflops`]); the share of the multiplications grows with K.
//! - [`Isa::Avx512Bf16`] (`avx512.rs`): the same bf16 tiles, multiplied with `vdpbf16ps`
//!   (two bf16 products per f32 lane) in an 8-row x 48-column block of 24 registers. The bf16
//!   path of CPUs with AVX-512 BF16 but no AMX; on Sapphire Rapids `vdpbf16ps` has half the
//!   FLOP rate of the f32 FMA, so there [`Isa::Avx512`] is the faster of the two.
//! - [`Isa::Avx512`] (`avx512.rs`): f32 FMA, 12 rows x 32 columns of `C` in 24 registers;
//!   `B` packed per K chunk of 256 into 16-column panels (L2), `A` into 12-row slivers (L1).
//! - [`Isa::Avx2`] (`avx2.rs`): the same scheme with 6 x 16 blocks in 12 `ymm` registers.
//! - [`Isa::Portable`] (`portable.rs`): plain Rust (the compiler vectorizes the inner loop);
//!   the only path on other architectures.
//!
//! The bf16 paths round with round-to-nearest-even ([`to_bf16`]; NaN stays NaN) and sum in
//! f32; the hardware treats bf16 subnormals as zero. Edges are padded with zeros, so every
//! `m`, `n`, `k` works. Packing buffers are thread-local and reused, so a call allocates
//! nothing once they have grown to the largest shape. [`bench`] times the paths. [`conv`] has
//! the GEMMs of a convolution with its im2col matrix read from the images while the bf16 path
//! packs it, instead of stored first.

pub mod bench;
mod bf16;
pub mod conv;
mod portable;

#[cfg(all(target_arch = "x86_64", target_os = "linux"))]
mod amx;
#[cfg(target_arch = "x86_64")]
mod avx2;
#[cfg(target_arch = "x86_64")]
mod avx512;

pub use bf16::{from_bf16, round_bf16, to_bf16};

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

    /// Every path this machine can run, in the order of [`Isa`]: the bf16 paths (fastest
    /// first), then the f32 ones (fastest first), then the portable one.
    pub fn available() -> Vec<Isa> {
        detected().to_vec()
    }

    /// The fastest available path of `precision`, if any.
    pub fn best(precision: Precision) -> Option<Isa> {
        Self::available()
            .into_iter()
            .find(|i| i.precision() == precision)
    }

    /// Whether this machine can run `self`.
    fn runs_here(self) -> bool {
        detected().contains(&self)
    }

    /// `self` if this machine runs it, else the best available path of the same precision,
    /// else the portable one.
    fn or_fallback(self) -> Isa {
        if self.runs_here() {
            self
        } else {
            Self::best(self.precision()).unwrap_or(Isa::Portable)
        }
    }
}

/// The paths of this machine, in the order of [`Isa`] (detected once per process).
fn detected() -> &'static [Isa] {
    static PATHS: std::sync::OnceLock<Vec<Isa>> = std::sync::OnceLock::new();
    PATHS.get_or_init(|| {
        let mut v = Vec::new();
        #[cfg(target_arch = "x86_64")]
        {
            let avx512f = is_x86_feature_detected!("avx512f");
            let avx512bf16 = avx512f && is_x86_feature_detected!("avx512bf16");
            // the packing of the AMX path uses AVX-512 BF16 (every AMX CPU has it)
            #[cfg(target_os = "linux")]
            if avx512bf16 && amx::usable() {
                v.push(Isa::Amx);
            }
            if avx512bf16 {
                v.push(Isa::Avx512Bf16);
            }
            if avx512f {
                v.push(Isa::Avx512);
            }
            if is_x86_feature_detected!("avx2") && is_x86_feature_detected!("fma") {
                v.push(Isa::Avx2);
            }
        }
        v.push(Isa::Portable);
        v
    })
}

/// Checks that `x` holds `op(X)` (`rows x cols`) with row stride `ld`.
fn check_operand(what: &str, t: Trans, rows: usize, cols: usize, x: &[f32], ld: usize) {
    let (sr, sc) = match t {
        Trans::N => (rows, cols),
        Trans::T => (cols, rows),
    };
    if sr == 0 || sc == 0 {
        return;
    }
    assert!(
        sr == 1 || ld >= sc,
        "gemm: {what} has rows of {sc} but a row stride of {ld}"
    );
    let need = (sr - 1) * ld + sc;
    assert!(
        x.len() >= need,
        "gemm: {what} ({sr} x {sc}, stride {ld}) needs {need} values, got {}",
        x.len()
    );
}

/// `C = op(A) · op(B)` (or `C += ...` when `accumulate`), row-major.
///
/// `op(A)` is `m x k`: with [`Trans::N`] `a` holds `m` rows of `k` (row stride `lda`), with
/// [`Trans::T`] it holds `k` rows of `m`. `op(B)` is `k x n` likewise. `c` holds `m` rows of `n`
/// (row stride `ldc`). On a bf16 path the inputs are rounded to bf16 (nearest even) and the
/// products summed in f32.
///
/// A path this machine lacks runs as the best available path of the same precision (else
/// the portable one). Panics if a slice is too short for its shape and stride.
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
    check_operand("A", ta, m, k, a, lda);
    check_operand("B", tb, k, n, b, ldb);
    check_operand("C", Trans::N, m, n, c, ldc);
    if m == 0 || n == 0 {
        return;
    }
    if k == 0 {
        if !accumulate {
            for i in 0..m {
                c[i * ldc..i * ldc + n].fill(0.0);
            }
        }
        return;
    }
    let shape = Shape {
        ta,
        tb,
        m,
        n,
        k,
        lda,
        ldb,
        ldc,
        accumulate,
    };
    match isa.or_fallback() {
        #[cfg(all(target_arch = "x86_64", target_os = "linux"))]
        // SAFETY: `or_fallback` returned Amx, so the CPU has AMX-BF16 and AVX-512 BF16 and
        // the kernel granted this process the tile state; the operands were checked above.
        Isa::Amx => unsafe { amx::gemm(&shape, a, b, c) },
        #[cfg(target_arch = "x86_64")]
        // SAFETY: the CPU has AVX-512F and AVX-512 BF16 (detected); operands checked above.
        Isa::Avx512Bf16 => unsafe { avx512::gemm_bf16(&shape, a, b, c) },
        #[cfg(target_arch = "x86_64")]
        // SAFETY: the CPU has AVX-512F (detected); operands checked above.
        Isa::Avx512 => unsafe { avx512::gemm_f32(&shape, a, b, c) },
        #[cfg(target_arch = "x86_64")]
        // SAFETY: the CPU has AVX2 and FMA (detected); operands checked above.
        Isa::Avx2 => unsafe { avx2::gemm_f32(&shape, a, b, c) },
        _ => portable::gemm(&shape, a, b, c),
    }
}

/// The shape and strides of one call, checked against the slices by [`gemm`].
#[derive(Clone, Copy, Debug)]
struct Shape {
    ta: Trans,
    tb: Trans,
    m: usize,
    n: usize,
    k: usize,
    lda: usize,
    ldb: usize,
    ldc: usize,
    accumulate: bool,
}

impl Shape {
    /// `op(A)[i][p]`.
    #[inline(always)]
    fn a(&self, a: &[f32], i: usize, p: usize) -> f32 {
        match self.ta {
            Trans::N => a[i * self.lda + p],
            Trans::T => a[p * self.lda + i],
        }
    }

    /// `op(B)[p][j]`.
    #[inline(always)]
    fn b(&self, b: &[f32], p: usize, j: usize) -> f32 {
        match self.tb {
            Trans::N => b[p * self.ldb + j],
            Trans::T => b[j * self.ldb + p],
        }
    }
}

/// A growable, 64-byte aligned scratch buffer (one cache line per element).
#[derive(Default)]
struct Scratch {
    lines: Vec<Line>,
}

#[derive(Clone, Copy)]
#[repr(C, align(64))]
struct Line([u8; 64]);

impl Scratch {
    /// At least `bytes` bytes, 64-byte aligned; contents unspecified (earlier data or zero).
    fn get(&mut self, bytes: usize) -> *mut u8 {
        let lines = bytes.div_ceil(64).max(1);
        if self.lines.len() < lines {
            self.lines.resize(lines, Line([0; 64]));
        }
        self.lines.as_mut_ptr().cast()
    }

    /// At least `len` f32 (64-byte aligned); contents unspecified.
    fn f32s(&mut self, len: usize) -> &mut [f32] {
        let p = self.get(len * 4).cast::<f32>();
        // SAFETY: `get` returned at least `len * 4` initialized, 64-byte aligned bytes owned
        // by `self` (borrowed mutably for the slice's lifetime); every bit pattern is an f32.
        unsafe { std::slice::from_raw_parts_mut(p, len) }
    }
}

/// Runs `f` with this thread's packing buffers (taken out of the thread-local for the call,
/// so a nested call gets fresh ones; fresh ones too during thread teardown).
fn with_scratch<R>(f: impl FnOnce(&mut Scratch, &mut Scratch) -> R) -> R {
    use std::cell::Cell;
    thread_local! {
        static BUFS: Cell<(Scratch, Scratch)> = Cell::new(Default::default());
    }
    let (mut x, mut y) = BUFS.try_with(Cell::take).unwrap_or_default();
    let r = f(&mut x, &mut y);
    // a failure means the thread is going away, and the buffers with it
    let _ = BUFS.try_with(|b| b.set((x, y)));
    r
}
