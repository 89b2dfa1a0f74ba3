//! bf16 rounding, and the packing of f32 operands into the 1 KiB bf16 tiles of the bf16 paths.
//!
//! A tile is 16 rows of 64 bytes (512 `u16`), the shape of an AMX tile register:
//!
//! - a *row tile* of `op(A)` holds 16 rows of `op(A)` and 32 consecutive K values in each
//!   (the `A` operand of `tdpbf16ps`);
//! - a *pair tile* of `op(B)` holds 16 K pairs as rows and 16 columns, the two values of a
//!   pair side by side (the "VNNI" layout of the `B` operand of `tdpbf16ps`, and the vector
//!   operand of `vdpbf16ps`).
//!
//! Depending on the transposition, a tile is read straight from rows of the source (32
//! values of one row, or one pair of rows interleaved), or read the other way and transposed
//! as a 16 x 16 matrix of 32-bit pairs in registers.

/// `x` rounded to bf16, round-to-nearest-even; NaN stays NaN (made quiet), infinities stay.
#[inline]
pub fn to_bf16(x: f32) -> u16 {
    let b = x.to_bits();
    if x.is_nan() {
        return ((b >> 16) as u16) | 0x0040;
    }
    let lsb = (b >> 16) & 1;
    (b.wrapping_add(0x7fff + lsb) >> 16) as u16
}

/// The f32 value of a bf16.
#[inline]
pub fn from_bf16(h: u16) -> f32 {
    f32::from_bits((h as u32) << 16)
}

/// `x` rounded to the nearest bf16 (ties to even), as f32: what the bf16 paths multiply.
#[inline]
pub fn round_bf16(x: f32) -> f32 {
    from_bf16(to_bf16(x))
}

/// `u16`s per tile.
#[cfg(target_arch = "x86_64")]
pub(super) const TILE: usize = 512;

#[cfg(target_arch = "x86_64")]
pub(super) use x86::*;

#[cfg(target_arch = "x86_64")]
mod x86 {
    use super::super::conv::{Im2col, Window};
    use super::super::{Shape, Trans};
    use super::TILE;
    use std::arch::x86_64::*;

    /// The low `n` bits set (n <= 16).
    #[inline]
    pub(crate) fn mask16(n: usize) -> u16 {
        if n >= 16 {
            u16::MAX
        } else {
            (1u16 << n) - 1
        }
    }

    /// 32 f32 (`lo`, `hi`) rounded to bf16 as one vector of 16 pairs.
    #[inline]
    #[target_feature(enable = "avx512f,avx512bf16")]
    fn cvt(lo: __m512, hi: __m512) -> __m512i {
        let v = _mm512_cvtne2ps_pbh(hi, lo);
        // SAFETY: both are plain 512-bit vectors; every bit pattern is valid for either.
        unsafe { std::mem::transmute::<__m512bh, __m512i>(v) }
    }

    /// Transposes a 16 x 16 matrix of 32-bit elements held one row per vector.
    #[inline]
    #[target_feature(enable = "avx512f")]
    pub(crate) fn transpose16(r: &mut [__m512i; 16]) {
        let mut t = [_mm512_setzero_si512(); 16];
        for i in 0..8 {
            t[2 * i] = _mm512_unpacklo_epi32(r[2 * i], r[2 * i + 1]);
            t[2 * i + 1] = _mm512_unpackhi_epi32(r[2 * i], r[2 * i + 1]);
        }
        for i in 0..4 {
            r[4 * i] = _mm512_unpacklo_epi64(t[4 * i], t[4 * i + 2]);
            r[4 * i + 1] = _mm512_unpackhi_epi64(t[4 * i], t[4 * i + 2]);
            r[4 * i + 2] = _mm512_unpacklo_epi64(t[4 * i + 1], t[4 * i + 3]);
            r[4 * i + 3] = _mm512_unpackhi_epi64(t[4 * i + 1], t[4 * i + 3]);
        }
        for h in 0..2 {
            for i in 0..4 {
                let (x, y) = (r[8 * h + i], r[8 * h + i + 4]);
                t[8 * h + i] = _mm512_shuffle_i32x4::<0x88>(x, y);
                t[8 * h + i + 4] = _mm512_shuffle_i32x4::<0xdd>(x, y);
            }
        }
        for i in 0..8 {
            r[i] = _mm512_shuffle_i32x4::<0x88>(t[i], t[i + 8]);
            r[i + 8] = _mm512_shuffle_i32x4::<0xdd>(t[i], t[i + 8]);
        }
    }

    /// The lanes `lo..hi` of 16 set.
    #[inline]
    fn lanes(lo: usize, hi: usize) -> u16 {
        mask16(hi) & !mask16(lo)
    }

    /// Rows `r` of `src` (row stride `ld`) with `lo <= r < hi` (hi <= 16), values `0..cols`
    /// (<= 32) of each, rounded to bf16: one vector of 16 pairs per row, zero elsewhere.
    ///
    /// # Safety
    /// `src + r * ld + j` must be readable for `lo <= r < hi`, `j < cols`.
    #[inline]
    #[target_feature(enable = "avx512f,avx512bf16")]
    unsafe fn rows32(
        src: *const f32,
        ld: usize,
        lo: usize,
        hi: usize,
        cols: usize,
    ) -> [__m512i; 16] {
        let (ml, mh) = (mask16(cols), mask16(cols.saturating_sub(16)));
        let mut out = [_mm512_setzero_si512(); 16];
        for (r, o) in out.iter_mut().enumerate().take(hi).skip(lo) {
            let p = src.wrapping_add(r * ld);
            // SAFETY: the masks select values `0..cols` of a row in `lo..hi`, readable by the
            // contract; masked-off lanes are not accessed.
            let (l, h) = unsafe {
                (
                    _mm512_maskz_loadu_ps(ml, p),
                    _mm512_maskz_loadu_ps(mh, p.wrapping_add(16)),
                )
            };
            *o = cvt(l, h);
        }
        out
    }

    /// Row pairs `(2t, 2t + 1)` of `src` (rows `0..rows`, rows <= 32; row stride `ld`), lanes
    /// `lo..hi` (<= 16) of each, rounded to bf16 and interleaved: vector `t` holds
    /// `(src[2t][j], src[2t + 1][j])` as pair `j`; zero elsewhere.
    ///
    /// # Safety
    /// `src + r * ld + j` must be readable for `r < rows`, `lo <= j < hi`.
    #[inline]
    #[target_feature(enable = "avx512f,avx512bf16")]
    unsafe fn pairs16(
        src: *const f32,
        ld: usize,
        rows: usize,
        lo: usize,
        hi: usize,
    ) -> [__m512i; 16] {
        let m = lanes(lo, hi);
        let lo_idx = _mm512_setr_epi32(0, 16, 1, 17, 2, 18, 3, 19, 4, 20, 5, 21, 6, 22, 7, 23);
        let hi_idx =
            _mm512_setr_epi32(8, 24, 9, 25, 10, 26, 11, 27, 12, 28, 13, 29, 14, 30, 15, 31);
        let load = |r: usize| {
            if r < rows {
                // SAFETY: lanes `lo..hi` of row `r < rows` are readable by the contract;
                // masked-off lanes are not accessed.
                unsafe { _mm512_maskz_loadu_ps(m, src.wrapping_add(r * ld)) }
            } else {
                _mm512_setzero_ps()
            }
        };
        let mut out = [_mm512_setzero_si512(); 16];
        for (t, o) in out.iter_mut().enumerate().take(rows.div_ceil(2)) {
            let (r0, r1) = (load(2 * t), load(2 * t + 1));
            let l = _mm512_permutex2var_ps(r0, lo_idx, r1);
            let h = _mm512_permutex2var_ps(r0, hi_idx, r1);
            *o = cvt(l, h);
        }
        out
    }

    /// Stores 16 vectors as one tile.
    ///
    /// # Safety
    /// `dst` must be writable for one tile (512 `u16`).
    #[inline]
    #[target_feature(enable = "avx512f")]
    unsafe fn store_tile(dst: *mut u16, v: &[__m512i; 16]) {
        for (r, v) in v.iter().enumerate() {
            // SAFETY: row `r < 16` of the tile is inside it.
            unsafe { _mm512_storeu_si512(dst.add(r * 32).cast(), *v) };
        }
    }

    /// One row tile straight from 16 rows of 32 values: rows `0..rows` of `src` (stride
    /// `ld`), values `0..cols` (<= 32), zero elsewhere.
    ///
    /// # Safety
    /// As for [`rows32`] with `lo = 0, hi = rows`; `dst` writable for one tile.
    #[inline]
    #[target_feature(enable = "avx512f,avx512bf16")]
    unsafe fn row_tile(src: *const f32, ld: usize, rows: usize, cols: usize, dst: *mut u16) {
        let (ml, mh) = (mask16(cols), mask16(cols.saturating_sub(16)));
        for r in 0..16 {
            let v = if r < rows {
                let p = src.wrapping_add(r * ld);
                // SAFETY: values `0..cols` of row `r < rows`, readable by the contract.
                unsafe {
                    cvt(
                        _mm512_maskz_loadu_ps(ml, p),
                        _mm512_maskz_loadu_ps(mh, p.wrapping_add(16)),
                    )
                }
            } else {
                _mm512_setzero_si512()
            };
            // SAFETY: row r < 16 of the tile at `dst`.
            unsafe { _mm512_storeu_si512(dst.add(r * 32).cast(), v) };
        }
    }

    /// The row tile of op(A) rows `r0 .. r0 + 16` and K values `p0 .. p0 + 32` (zero past
    /// `m` / `k`) at `dst`.
    ///
    /// # Safety
    /// `a` must hold `op(A)` as checked by `gemm` for `s`; `r0 < s.m`, `p0 < s.k`; `dst` must
    /// be writable for one tile.
    #[inline]
    #[target_feature(enable = "avx512f,avx512bf16")]
    pub(crate) unsafe fn pack_a_tile(s: &Shape, a: &[f32], r0: usize, p0: usize, dst: *mut u16) {
        let (rows, ks) = ((s.m - r0).min(16), (s.k - p0).min(32));
        let base = a.as_ptr();
        // SAFETY (both arms): the reads stay inside op(A) rows r0 .. r0 + rows (<= m) and K
        // values p0 .. p0 + ks (<= k), which `gemm` checked `a` holds; one tile is written.
        match s.ta {
            Trans::N => unsafe {
                row_tile(base.wrapping_add(r0 * s.lda + p0), s.lda, rows, ks, dst)
            },
            Trans::T => unsafe {
                let mut v = pairs16(base.wrapping_add(p0 * s.lda + r0), s.lda, ks, 0, rows);
                transpose16(&mut v);
                store_tile(dst, &v);
            },
        }
    }

    /// Pair tiles of all of op(B), its columns shifted right by `lead` (< 16) zero columns:
    /// tile `(nb, kb)` holds columns `16 nb - lead ..` and K values `32 kb ..` (zero outside
    /// op(B)), at `dst + (nb * kt + kb) * TILE` with `kt = k.div_ceil(32)`. Reads the source
    /// in its storage order.
    ///
    /// # Safety
    /// `b` must hold `op(B)` as checked by `gemm` for `s`; `dst` must be writable for
    /// `(n + lead).div_ceil(16) * kt` tiles.
    #[target_feature(enable = "avx512f,avx512bf16")]
    pub(crate) unsafe fn pack_b(s: &Shape, b: &[f32], lead: usize, dst: *mut u16) {
        let (kt, nt) = (s.k.div_ceil(32), (s.n + lead).div_ceil(16));
        let base = b.as_ptr();
        // the valid columns of tile nb, as lanes lo..hi; the real column of lane 0
        let span = |nb: usize| {
            let v0 = 16 * nb;
            (
                lead.saturating_sub(v0),
                (s.n + lead - v0).min(16),
                v0.wrapping_sub(lead),
            )
        };
        match s.tb {
            Trans::N => {
                for kb in 0..kt {
                    let p0 = 32 * kb;
                    let ks = (s.k - p0).min(32);
                    for nb in 0..nt {
                        let (lo, hi, j0) = span(nb);
                        // SAFETY: reads op(B) rows p0 .. p0 + ks (< k), lanes lo..hi i.e.
                        // columns j0 + lo .. j0 + hi (<= n), which `gemm` checked `b` holds
                        // (lane 0 may lie before the row: it is masked off); writes tile
                        // nb * kt + kb, inside `dst`.
                        unsafe {
                            let src = base.wrapping_add(p0 * s.ldb).wrapping_add(j0);
                            let v = pairs16(src, s.ldb, ks, lo, hi);
                            store_tile(dst.add((nb * kt + kb) * TILE), &v);
                        }
                    }
                }
            }
            Trans::T => {
                for nb in 0..nt {
                    let (lo, hi, j0) = span(nb);
                    for kb in 0..kt {
                        let p0 = 32 * kb;
                        // SAFETY: reads stored rows j0 + lo .. j0 + hi (<= n) of `b`, K
                        // values p0 .. p0 + ks (<= k); writes tile nb * kt + kb of `dst`.
                        unsafe {
                            let src = base.wrapping_add(j0.wrapping_mul(s.ldb)).wrapping_add(p0);
                            let mut v = rows32(src, s.ldb, lo, hi, (s.k - p0).min(32));
                            transpose16(&mut v);
                            store_tile(dst.add((nb * kt + kb) * TILE), &v);
                        }
                    }
                }
            }
        }
    }

    /// 16 values of `x` from offset `o`; zero for `None` (a tap in the padding).
    ///
    /// # Safety
    /// `x + o .. x + o + 16` must be readable when `o` is `Some`.
    #[inline]
    #[target_feature(enable = "avx512f")]
    unsafe fn load16(x: *const f32, o: Option<usize>) -> __m512 {
        match o {
            // SAFETY: readable by the contract.
            Some(o) => unsafe { _mm512_loadu_ps(x.add(o)) },
            None => _mm512_setzero_ps(),
        }
    }

    /// The row tiles of the im2col rows `r0 .. r0 + 16` of `g` (zero past `m`) over the K
    /// values (columns) `k0 .. k0 + kpass`: tile `kb` (K values `k0 + 32 kb ..`) at
    /// `dst + kb * TILE`, read from the images `x`.
    ///
    /// # Safety
    /// `g.c`, `k0` and `kpass` are multiples of 16 (so 16 consecutive columns lie in one tap),
    /// `k0 + kpass <= g.width()`; `x` holds the images of `g`; `r0 < m <= g.rows()`; `dst` is
    /// writable for `kpass.div_ceil(32)` tiles.
    #[target_feature(enable = "avx512f,avx512bf16")]
    pub(crate) unsafe fn pack_col_a(
        g: &Im2col,
        x: &[f32],
        m: usize,
        r0: usize,
        (k0, kpass): (usize, usize),
        dst: *mut u16,
    ) {
        let rows = (m - r0).min(16);
        let mut win = [Window::default(); 16];
        for (i, w) in win.iter_mut().enumerate().take(rows) {
            *w = g.window(r0 + i);
        }
        let xp = x.as_ptr();
        for kb in 0..kpass.div_ceil(32) {
            let lo = g.tap(k0 + 32 * kb);
            let hi = (32 * kb + 16 < kpass).then(|| g.tap(k0 + 32 * kb + 16));
            for (i, &w) in win.iter().enumerate() {
                let v = if i < rows {
                    // SAFETY: `at` gives the offset of 16 channels ch .. ch + 16 <= c (ch and
                    // c multiples of 16) of one pixel of an image of `x`, inside `x`.
                    unsafe {
                        let l = load16(xp, g.at(w, lo));
                        let h = match hi {
                            Some(t) => load16(xp, g.at(w, t)),
                            None => _mm512_setzero_ps(),
                        };
                        cvt(l, h)
                    }
                } else {
                    _mm512_setzero_si512()
                };
                // SAFETY: row i < 16 of tile kb < kpass.div_ceil(32), inside `dst`.
                unsafe { _mm512_storeu_si512(dst.add(kb * TILE + 32 * i).cast(), v) };
            }
        }
    }

    /// The pair tiles of the im2col rows `k0 .. k0 + kpass` of `g` as the K values of op(B)
    /// (its `g.width()` columns as `n`): tile `(nb, kb)` (columns `16 nb ..`, rows
    /// `k0 + 32 kb ..`) at `dst + (nb * kt + kb) * TILE`, `kt = kpass.div_ceil(32)`, zero past
    /// the pass's rows; read from the images `x`.
    ///
    /// # Safety
    /// `g.c` is a multiple of 16; `k0 + kpass <= g.rows()`; `x` holds the images of `g`;
    /// `dst` is writable for `g.width() / 16 * kt` tiles.
    #[target_feature(enable = "avx512f,avx512bf16")]
    pub(crate) unsafe fn pack_col_b(
        g: &Im2col,
        x: &[f32],
        (k0, kpass): (usize, usize),
        dst: *mut u16,
    ) {
        let (kt, nt) = (kpass.div_ceil(32), g.width() / 16);
        let lo_idx = _mm512_setr_epi32(0, 16, 1, 17, 2, 18, 3, 19, 4, 20, 5, 21, 6, 22, 7, 23);
        let hi_idx =
            _mm512_setr_epi32(8, 24, 9, 25, 10, 26, 11, 27, 12, 28, 13, 29, 14, 30, 15, 31);
        let xp = x.as_ptr();
        let mut win = [Window::default(); 32];
        for kb in 0..kt {
            let ks = (kpass - 32 * kb).min(32);
            for (q, w) in win.iter_mut().enumerate().take(ks) {
                *w = g.window(k0 + 32 * kb + q);
            }
            for nb in 0..nt {
                let tap = g.tap(16 * nb);
                let mut v = [_mm512_setzero_si512(); 16];
                for (t, o) in v.iter_mut().enumerate().take(ks.div_ceil(2)) {
                    // SAFETY: as in `pack_col_a`, `at` gives 16 channels of one pixel of `x`.
                    let (r0, r1) = unsafe {
                        (
                            load16(xp, g.at(win[2 * t], tap)),
                            if 2 * t + 1 < ks {
                                load16(xp, g.at(win[2 * t + 1], tap))
                            } else {
                                _mm512_setzero_ps()
                            },
                        )
                    };
                    let l = _mm512_permutex2var_ps(r0, lo_idx, r1);
                    let h = _mm512_permutex2var_ps(r0, hi_idx, r1);
                    *o = cvt(l, h);
                }
                // SAFETY: tile nb * kt + kb < nt * kt of `dst`.
                unsafe { store_tile(dst.add((nb * kt + kb) * TILE), &v) };
            }
        }
    }

    #[cfg(test)]
    mod tests {
        use super::*;

        #[test]
        fn transpose16_transposes() {
            if !is_x86_feature_detected!("avx512f") {
                return;
            }
            let src: Vec<i32> = (0..256).collect();
            // SAFETY: avx512f is present; each row reads 16 of the 256 values.
            unsafe {
                let mut v = [_mm512_setzero_si512(); 16];
                for (r, v) in v.iter_mut().enumerate() {
                    *v = _mm512_loadu_si512(src.as_ptr().add(16 * r).cast());
                }
                transpose16(&mut v);
                let mut out = [0i32; 256];
                for (r, v) in v.iter().enumerate() {
                    _mm512_storeu_si512(out.as_mut_ptr().add(16 * r).cast(), *v);
                }
                for i in 0..16 {
                    for j in 0..16 {
                        assert_eq!(out[i * 16 + j], src[j * 16 + i], "({i}, {j})");
                    }
                }
            }
        }
    }
}
