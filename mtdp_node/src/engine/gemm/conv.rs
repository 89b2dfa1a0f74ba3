//! GEMMs with a convolution's im2col matrix as one operand, read from the images themselves
//! while the GEMM packs it ("implicit im2col") instead of being stored first.
//!
//! A convolution over channel-last images `x` `(n, h, w, c)` is `y = col · w^T` forward and
//! `dw = dy^T · col` for its weight gradient, where `col` has a row per output position and
//! `kh · kw · c` values per row (each tap's `c` channels in turn). Stored, `col` is the kernel's
//! area times the size of `x` (9x for 3 x 3): writing it, and reading it back from memory for
//! the weight gradient, costs as much as a good part of the multiplications on the bf16 path.
//! Here the bf16 path packs its tiles straight from `x` ([`Im2col::implicit`] says where it
//! can: AVX-512 BF16 and `c` a multiple of 16, so that 16 consecutive values of a row lie in
//! one tap); elsewhere [`col_times_wt`] and [`dyt_times_col`] build `col` ([`Im2col::fill`])
//! and run [`super::gemm`], with the same results up to the order of the f32 sums.

use super::{gemm, Isa, Trans};

/// The geometry of an im2col matrix: `n` channel-last images of `h x w x c`, a `kh x kw`
/// kernel at `stride` with `pad_h` / `pad_w` zeros on each side.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct Im2col {
    pub n: usize,
    pub h: usize,
    pub w: usize,
    pub c: usize,
    pub kh: usize,
    pub kw: usize,
    pub stride: usize,
    pub pad_h: usize,
    pub pad_w: usize,
}

/// Where one row's window starts: the offset of its image in `x` and the input coordinates
/// of its top-left tap (negative inside the padding).
#[derive(Clone, Copy, Debug, Default)]
pub(super) struct Window {
    pub base: usize,
    pub y0: isize,
    pub x0: isize,
}

/// One column of the matrix: the tap `(ky, kx)` and the channel.
#[derive(Clone, Copy, Debug)]
pub(super) struct Tap {
    pub ky: isize,
    pub kx: isize,
    pub ch: usize,
}

impl Im2col {
    /// Output height and width.
    pub fn out_size(&self) -> (usize, usize) {
        let f = |len: usize, k: usize, pad: usize| {
            (len + 2 * pad).saturating_sub(k) / self.stride.max(1) + 1
        };
        (
            f(self.h, self.kh, self.pad_h),
            f(self.w, self.kw, self.pad_w),
        )
    }

    /// Rows of the matrix (output positions).
    pub fn rows(&self) -> usize {
        let (ho, wo) = self.out_size();
        self.n * ho * wo
    }

    /// Values per row.
    pub fn width(&self) -> usize {
        self.kh * self.kw * self.c
    }

    /// Values of the images.
    pub fn input_len(&self) -> usize {
        self.n * self.h * self.w * self.c
    }

    /// Whether the GEMMs of this module read the matrix from the images on `isa` (else they
    /// build it first).
    pub fn implicit(&self, isa: Isa) -> bool {
        isa.or_fallback() == Isa::Avx512Bf16
            && self.c.is_multiple_of(16)
            && self.stride > 0
            && self.kh <= self.h + 2 * self.pad_h
            && self.kw <= self.w + 2 * self.pad_w
    }

    /// The window of row `r`.
    #[inline]
    pub(super) fn window(&self, r: usize) -> Window {
        let (ho, wo) = self.out_size();
        let b = r / (ho * wo);
        let rem = r - b * ho * wo;
        let oy = rem / wo;
        let ox = rem - oy * wo;
        Window {
            base: b * self.h * self.w * self.c,
            y0: (oy * self.stride) as isize - self.pad_h as isize,
            x0: (ox * self.stride) as isize - self.pad_w as isize,
        }
    }

    /// The tap and channel of column `p`.
    #[inline]
    pub(super) fn tap(&self, p: usize) -> Tap {
        let t = p / self.c;
        let ky = t / self.kw;
        Tap {
            ky: ky as isize,
            kx: (t - ky * self.kw) as isize,
            ch: p - t * self.c,
        }
    }

    /// The offset in `x` of the value of `win`'s row at `tap`, or `None` in the padding.
    #[inline]
    pub(super) fn at(&self, win: Window, tap: Tap) -> Option<usize> {
        let (iy, ix) = (win.y0 + tap.ky, win.x0 + tap.kx);
        if iy < 0 || ix < 0 || iy >= self.h as isize || ix >= self.w as isize {
            return None;
        }
        Some(win.base + (iy as usize * self.w + ix as usize) * self.c + tap.ch)
    }

    /// The matrix of `x` into `col` (`rows x width`, resized).
    pub fn fill(&self, x: &[f32], col: &mut Vec<f32>) {
        let (rows, cw, c) = (self.rows(), self.width(), self.c);
        col.resize(rows * cw, 0.0);
        for r in 0..rows {
            let win = self.window(r);
            let dst = &mut col[r * cw..(r + 1) * cw];
            for (t, tap_vals) in dst.chunks_exact_mut(c).enumerate() {
                match self.at(win, self.tap(t * c)) {
                    Some(o) => tap_vals.copy_from_slice(&x[o..o + c]),
                    None => tap_vals.fill(0.0),
                }
            }
        }
    }

    fn check(&self, x: &[f32]) {
        assert!(
            self.n > 0 && self.c > 0 && self.kh > 0 && self.kw > 0 && self.stride > 0,
            "im2col: empty geometry {self:?}"
        );
        assert_eq!(x.len(), self.input_len(), "im2col: images for {self:?}");
    }
}

/// `y (rows, n_out) (+)= col(x) · w^T`, `w` holding `n_out` rows of `width` values (adds
/// into `y` when `accumulate`).
pub fn col_times_wt(
    isa: Isa,
    g: &Im2col,
    x: &[f32],
    w: &[f32],
    n_out: usize,
    y: &mut [f32],
    accumulate: bool,
) {
    g.check(x);
    let (rows, cw) = (g.rows(), g.width());
    assert!(
        w.len() >= n_out * cw && y.len() >= rows * n_out,
        "col_times_wt: short operands"
    );
    if n_out == 0 {
        return;
    }
    #[cfg(target_arch = "x86_64")]
    {
        if g.implicit(isa) {
            let s = super::Shape {
                ta: Trans::N,
                tb: Trans::T,
                m: rows,
                n: n_out,
                k: cw,
                lda: cw,
                ldb: cw,
                ldc: n_out,
                accumulate,
            };
            let a = super::avx512::Src::Col { g, x, k0: 0 };
            // SAFETY: `implicit` checked AVX-512 BF16 (detected) and c % 16 == 0; `x` holds the
            // images of `g` (checked), `w` and `y` the operands of `s` (checked above).
            unsafe { super::avx512::gemm_bf16_src(&s, a, super::avx512::Src::Dense(w), y) };
            return;
        }
    }
    let mut col = Vec::new();
    g.fill(x, &mut col);
    gemm(
        isa,
        Trans::N,
        Trans::T,
        rows,
        n_out,
        cw,
        &col,
        cw,
        w,
        cw,
        y,
        n_out,
        accumulate,
    );
}

/// `dw (n_out, width) (+)= dy^T · col(x)`, `dy` holding `rows` rows of `n_out` (adds into `dw`
/// when `accumulate`).
pub fn dyt_times_col(
    isa: Isa,
    g: &Im2col,
    dy: &[f32],
    n_out: usize,
    x: &[f32],
    dw: &mut [f32],
    accumulate: bool,
) {
    g.check(x);
    let (rows, cw) = (g.rows(), g.width());
    assert!(
        dy.len() >= rows * n_out && dw.len() >= n_out * cw,
        "dyt_times_col: short operands"
    );
    if n_out == 0 {
        return;
    }
    #[cfg(target_arch = "x86_64")]
    {
        if g.implicit(isa) {
            let s = super::Shape {
                ta: Trans::T,
                tb: Trans::N,
                m: n_out,
                n: cw,
                k: rows,
                lda: n_out,
                ldb: cw,
                ldc: cw,
                accumulate,
            };
            let b = super::avx512::Src::Col { g, x, k0: 0 };
            // SAFETY: as in `col_times_wt`: AVX-512 BF16, c % 16 == 0, every operand checked.
            unsafe { super::avx512::gemm_bf16_src(&s, super::avx512::Src::Dense(dy), b, dw) };
            return;
        }
    }
    let mut col = Vec::new();
    g.fill(x, &mut col);
    gemm(
        isa,
        Trans::T,
        Trans::N,
        n_out,
        cw,
        rows,
        dy,
        n_out,
        &col,
        cw,
        dw,
        cw,
        accumulate,
    );
}
