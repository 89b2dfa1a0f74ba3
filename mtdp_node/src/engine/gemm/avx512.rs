//! The AVX-512 paths: bf16 pairs with `vdpbf16ps` (AVX-512 BF16), and f32 FMA (AVX-512F).

use std::arch::x86_64::*;

use super::bf16::{mask16, pack_a_tile, pack_b, pack_col_a, pack_col_b, transpose16, TILE};
use super::conv::Im2col;
use super::{with_scratch, Shape, Trans};

/// Rows of `C` per register block of the bf16 kernel (half a row tile of `A`).
const BF_MR: usize = 8;
/// 16-column panels of `C` per register block of the bf16 kernel.
const BF_NP: usize = 3;

/// Adds `acc` to (if `load`) and stores it in row `c` of `C`, `cols` valid values from 16 `j`.
///
/// # Safety
/// `c + 16 j + i` must be writable (and readable if `load`) for `16 j + i < cols`.
#[inline]
#[target_feature(enable = "avx512f")]
unsafe fn store_row<const NP: usize>(c: *mut f32, acc: &[__m512; NP], cols: usize, load: bool) {
    for (j, &v) in acc.iter().enumerate() {
        let m = mask16(cols.saturating_sub(16 * j));
        let p = c.wrapping_add(16 * j);
        // SAFETY: the mask selects columns 16 j .. cols, inside the row by the contract.
        unsafe {
            let v = if load {
                _mm512_add_ps(v, _mm512_maskz_loadu_ps(m, p))
            } else {
                v
            };
            _mm512_mask_storeu_ps(p, m, v);
        }
    }
}

/// One register block of the bf16 path: rows `0..rows` (<= 8) of the row tiles at `a`
/// (`kt` consecutive tiles, rows at 32 `u16` apart) times `NP` columns of pair tiles (`kt`
/// consecutive tiles each, columns `kt * TILE` apart, from `b`) into `C` at `c`.
///
/// # Safety
/// `a` readable for `kt` tiles minus 8 rows, `b` for `NP * kt` tiles; `c` (row stride `ldc`)
/// writable, and readable if `load`, for `rows` rows of `cols <= 16 NP` values.
#[allow(clippy::too_many_arguments)]
#[inline]
#[target_feature(enable = "avx512f,avx512bf16")]
unsafe fn bf16_block<const NP: usize>(
    a: *const u16,
    b: *const u16,
    kt: usize,
    c: *mut f32,
    ldc: usize,
    rows: usize,
    cols: usize,
    load: bool,
) {
    let mut acc = [[_mm512_setzero_ps(); NP]; BF_MR];
    for kb in 0..kt {
        let at = a.wrapping_add(kb * TILE);
        for q in 0..16 {
            let mut bv = [_mm512_setzero_si512(); NP];
            for (j, v) in bv.iter_mut().enumerate() {
                // SAFETY: pair row q of tile kb of column panel j < NP, inside `b`.
                *v = unsafe { _mm512_loadu_si512(b.add((j * kt + kb) * TILE + 32 * q).cast()) };
            }
            for (r, acc) in acc.iter_mut().enumerate() {
                // SAFETY: pair q of row r < 8 of tile kb, inside `a`.
                let x = unsafe { at.add(32 * r + 2 * q).cast::<i32>().read_unaligned() };
                let x = _mm512_set1_epi32(x);
                for j in 0..NP {
                    // SAFETY: plain 512-bit vectors; every bit pattern is valid for either.
                    let (x, y) = unsafe {
                        (
                            std::mem::transmute::<__m512i, __m512bh>(x),
                            std::mem::transmute::<__m512i, __m512bh>(bv[j]),
                        )
                    };
                    acc[j] = _mm512_dpbf16_ps(acc[j], x, y);
                }
            }
        }
    }
    for (r, acc) in acc.iter().enumerate().take(rows) {
        // SAFETY: row r < rows of the block, `cols` values, by the contract.
        unsafe { store_row::<NP>(c.add(r * ldc), acc, cols, load) };
    }
}

/// Column panels of the next register block of the bf16 path with `left` panels to go:
/// [`BF_NP`], but 2 + 2 for the last 4, since a one-panel block runs at about half the rate
/// (eight broadcasts of `A` per panel load instead of per three).
fn panels(left: usize) -> usize {
    if left == 4 {
        2
    } else {
        left.min(BF_NP)
    }
}

/// K values per pass of the bf16 path over a long K (weight gradients, whose K is the batch's
/// rows: 14,112 for the first stage of ResNet-18 at 84x84, batch 32): 16 pair tiles per
/// column panel, so the packed `B` of one pass (`n / 16` panels of 16 KiB) stays in L2 while
/// every row block of `A` sweeps it, instead of streaming all of `B` from memory once per
/// 8-row block.
const BF_KC: usize = 512;

/// Where the bf16 path reads an operand from while it packs it.
#[derive(Clone, Copy)]
pub(super) enum Src<'a> {
    /// A stored matrix holding the operand as the call's [`Shape`] describes it (its
    /// transposition and row stride), from its first K value on.
    Dense(&'a [f32]),
    /// The im2col matrix of the images `x` ([`Im2col`]), from its K value `k0` on: as `A`,
    /// its rows are the output positions and its columns the K values; as `B`, its rows are
    /// the K values and its columns the `n` outputs.
    Col {
        g: &'a Im2col,
        x: &'a [f32],
        k0: usize,
    },
}

impl<'a> Src<'a> {
    /// The operand from K value `p0` on; `is_a` says which operand of `s` it is.
    fn at_k(self, s: &Shape, p0: usize, is_a: bool) -> Self {
        match self {
            Src::Dense(x) => {
                let (t, ld) = if is_a { (s.ta, s.lda) } else { (s.tb, s.ldb) };
                let at = match (t, is_a) {
                    (Trans::N, true) | (Trans::T, false) => p0,
                    (Trans::T, true) | (Trans::N, false) => p0 * ld,
                };
                Src::Dense(&x[at..])
            }
            Src::Col { g, x, k0 } => Src::Col { g, x, k0: k0 + p0 },
        }
    }
}

/// `C (+)= op(A) op(B)` with bf16 inputs on `vdpbf16ps`; K longer than `2 BF_KC` in passes of
/// [`BF_KC`], each adding into `C` (sums in f32 as without the passes, in another order).
///
/// # Safety
/// The CPU has AVX-512F and AVX-512 BF16; the slices hold the operands of `s` as checked by
/// `gemm`; `s.m, s.n, s.k >= 1`.
#[target_feature(enable = "avx512f,avx512bf16")]
pub(super) unsafe fn gemm_bf16(s: &Shape, a: &[f32], b: &[f32], c: &mut [f32]) {
    // SAFETY: the contract of this function.
    unsafe { gemm_bf16_src(s, Src::Dense(a), Src::Dense(b), c) }
}

/// [`gemm_bf16`] with either operand read from a [`Src`].
///
/// # Safety
/// The CPU has AVX-512F and AVX-512 BF16; `c` holds `C` of `s`; a dense operand holds its
/// operand of `s` as `gemm` checks it; an im2col operand has images that hold its geometry,
/// `c` a multiple of 16, and the geometry's width as its K (for `A`, with `s.m` at most its
/// rows) or as `s.n` (for `B`, with its rows as K); `s.m, s.n, s.k >= 1`.
#[target_feature(enable = "avx512f,avx512bf16")]
pub(super) unsafe fn gemm_bf16_src(s: &Shape, a: Src, b: Src, c: &mut [f32]) {
    if s.k <= 2 * BF_KC {
        // SAFETY: the contract of this function.
        return unsafe { gemm_bf16_pass(s, a, b, c) };
    }
    for p0 in (0..s.k).step_by(BF_KC) {
        let part = Shape {
            k: (s.k - p0).min(BF_KC),
            accumulate: s.accumulate || p0 > 0,
            ..*s
        };
        // SAFETY: the features are present by the contract; from K value p0 the operands
        // hold `part`'s (p0 + k' <= k, with the same strides; an im2col operand's K offset
        // stays a multiple of 16 as BF_KC is); m, n, k' >= 1.
        unsafe { gemm_bf16_pass(&part, a.at_k(s, p0, true), b.at_k(s, p0, false), c) };
    }
}

/// One pass of [`gemm_bf16_src`] over all of `s.k`.
///
/// # Safety
/// As for [`gemm_bf16_src`].
#[target_feature(enable = "avx512f,avx512bf16")]
unsafe fn gemm_bf16_pass(s: &Shape, a: Src, b: Src, c: &mut [f32]) {
    let (m, n) = (s.m, s.n);
    let (kt, mt_all, nt_all) = (s.k.div_ceil(32), m.div_ceil(16), n.div_ceil(16));
    with_scratch(|sa, sb| {
        let bp = sb.get(nt_all * kt * TILE * 2).cast::<u16>();
        let ap = sa.get(kt * TILE * 2).cast::<u16>();
        let cp = c.as_mut_ptr();
        // SAFETY: the features are present by the contract, `b` holds op(B), `bp` has room
        // for all of its pair tiles (an im2col `B` has n = its width, a multiple of 16).
        unsafe {
            match b {
                Src::Dense(b) => pack_b(s, b, 0, bp),
                Src::Col { g, x, k0 } => pack_col_b(g, x, (k0, s.k), bp),
            }
        }
        for ib in 0..mt_all {
            match a {
                Src::Dense(a) => {
                    for kb in 0..kt {
                        // SAFETY: as above; 16 ib < m, 32 kb < k; `ap` has room for kt tiles.
                        unsafe { pack_a_tile(s, a, 16 * ib, 32 * kb, ap.add(kb * TILE)) };
                    }
                }
                // SAFETY: as above; 16 ib < m <= the matrix's rows, k0 + k <= its width.
                Src::Col { g, x, k0 } => unsafe { pack_col_a(g, x, m, 16 * ib, (k0, s.k), ap) },
            }
            for half in 0..2 {
                let i0 = 16 * ib + BF_MR * half;
                if i0 >= m {
                    break;
                }
                let rows = (m - i0).min(BF_MR);
                let at = ap.wrapping_add(32 * BF_MR * half);
                let mut jb = 0;
                while jb < nt_all {
                    let np = panels(nt_all - jb);
                    let cols = (n - 16 * jb).min(16 * np);
                    let bt = bp.wrapping_add(jb * kt * TILE);
                    // SAFETY: rows i0 .. i0 + rows < m and columns 16 jb .. + cols <= n are
                    // inside C; `at` is 8 rows into the packed row tiles, `bt` at np panels.
                    unsafe {
                        let cb = cp.add(i0 * s.ldc + 16 * jb);
                        match np {
                            3 => bf16_block::<3>(at, bt, kt, cb, s.ldc, rows, cols, s.accumulate),
                            2 => bf16_block::<2>(at, bt, kt, cb, s.ldc, rows, cols, s.accumulate),
                            _ => bf16_block::<1>(at, bt, kt, cb, s.ldc, rows, cols, s.accumulate),
                        }
                    }
                    jb += np;
                }
            }
        }
    });
}

/// Rows of `C` per register block of the f32 kernel.
const MR: usize = 12;
/// K values per packed chunk of the f32 path.
const KC: usize = 256;

/// Packs K values `p0 .. p0 + kc` of op(B) into 16-column panels: panel `nb`, K index `p`,
/// column `j` at `dst[(nb * kc + p) * 16 + j]` (zero past `n`).
///
/// # Safety
/// `b` holds op(B) as checked by `gemm` for `s`; `p0 + kc <= s.k`; `dst` has room for
/// `n.div_ceil(16) * kc * 16` values.
#[target_feature(enable = "avx512f")]
unsafe fn pack_b_f32(s: &Shape, b: &[f32], p0: usize, kc: usize, dst: *mut f32) {
    let base = b.as_ptr();
    for nb in 0..s.n.div_ceil(16) {
        let j0 = 16 * nb;
        let cols = (s.n - j0).min(16);
        let d = dst.wrapping_add(nb * kc * 16);
        match s.tb {
            Trans::N => {
                let m = mask16(cols);
                for p in 0..kc {
                    // SAFETY: op(B) row p0 + p < k, columns j0 .. j0 + cols (masked); panel
                    // row p < kc inside `dst`.
                    unsafe {
                        let v = _mm512_maskz_loadu_ps(m, base.add((p0 + p) * s.ldb + j0));
                        _mm512_storeu_ps(d.add(16 * p), v);
                    }
                }
            }
            Trans::T => {
                for q0 in (0..kc).step_by(16) {
                    let ks = (kc - q0).min(16);
                    let m = mask16(ks);
                    let mut v = [_mm512_setzero_si512(); 16];
                    for (j, v) in v.iter_mut().enumerate().take(cols) {
                        // SAFETY: stored row j0 + j < n of b, values p0 + q0 .. + ks < k.
                        *v = unsafe {
                            _mm512_castps_si512(_mm512_maskz_loadu_ps(
                                m,
                                base.add((j0 + j) * s.ldb + p0 + q0),
                            ))
                        };
                    }
                    transpose16(&mut v);
                    for (q, v) in v.iter().enumerate().take(ks) {
                        // SAFETY: panel row q0 + q < kc inside `dst`.
                        unsafe { _mm512_storeu_si512(d.add(16 * (q0 + q)).cast(), *v) };
                    }
                }
            }
        }
    }
}

/// Packs op(A) rows `i0 .. i0 + rows` (rows <= MR), K values `p0 .. p0 + kc`, as `kc` rows of
/// `MR` (zero past `rows`): `dst[p * MR + r]`.
///
/// # Safety
/// `a` holds op(A) as checked by `gemm`; `i0 + rows <= s.m`, `p0 + kc <= s.k`; `dst` has room
/// for `kc * MR + 16` values (the last row is written 16 wide).
#[target_feature(enable = "avx512f")]
unsafe fn pack_a_f32(
    s: &Shape,
    a: &[f32],
    i0: usize,
    rows: usize,
    p0: usize,
    kc: usize,
    dst: *mut f32,
) {
    let base = a.as_ptr();
    let m = mask16(rows);
    match s.ta {
        Trans::T => {
            for p in 0..kc {
                // SAFETY: stored row p0 + p < k of a, values i0 .. i0 + rows <= m (masked);
                // 16 values at row p of `dst`, which has 16 spare values at the end.
                unsafe {
                    let v = _mm512_maskz_loadu_ps(m, base.add((p0 + p) * s.lda + i0));
                    _mm512_storeu_ps(dst.add(p * MR), v);
                }
            }
        }
        Trans::N => {
            for q0 in (0..kc).step_by(16) {
                let ks = (kc - q0).min(16);
                let mk = mask16(ks);
                let mut v = [_mm512_setzero_si512(); 16];
                for (r, v) in v.iter_mut().enumerate().take(rows) {
                    // SAFETY: op(A) row i0 + r < m, values p0 + q0 .. + ks <= k (masked).
                    *v = unsafe {
                        _mm512_castps_si512(_mm512_maskz_loadu_ps(
                            mk,
                            base.add((i0 + r) * s.lda + p0 + q0),
                        ))
                    };
                }
                transpose16(&mut v);
                for (q, v) in v.iter().enumerate().take(ks) {
                    // SAFETY: row q0 + q < kc of `dst`, 16 wide (spare values at the end).
                    unsafe { _mm512_storeu_si512(dst.add((q0 + q) * MR).cast(), *v) };
                }
            }
        }
    }
}

/// One register block of the f32 path: the `MR`-row sliver at `a` (`kc` rows of `MR`) times
/// `NP` panels at `b` (`kc` rows of 16 each, panels `kc * 16` apart) into `C` at `c`.
///
/// # Safety
/// `a` readable for `kc * MR` values, `b` for `NP` panels; `c` (row stride `ldc`) writable,
/// and readable if `load`, for `rows` rows of `cols <= 16 NP` values.
#[allow(clippy::too_many_arguments)]
#[inline]
#[target_feature(enable = "avx512f")]
unsafe fn f32_block<const NP: usize>(
    a: *const f32,
    b: *const f32,
    kc: usize,
    c: *mut f32,
    ldc: usize,
    rows: usize,
    cols: usize,
    load: bool,
) {
    let mut acc = [[_mm512_setzero_ps(); NP]; MR];
    for p in 0..kc {
        let mut bv = [_mm512_setzero_ps(); NP];
        for (j, v) in bv.iter_mut().enumerate() {
            // SAFETY: row p < kc of panel j < NP.
            *v = unsafe { _mm512_loadu_ps(b.add(j * kc * 16 + 16 * p)) };
        }
        for (r, acc) in acc.iter_mut().enumerate() {
            // SAFETY: value r of sliver row p.
            let x = _mm512_set1_ps(unsafe { *a.add(p * MR + r) });
            for j in 0..NP {
                acc[j] = _mm512_fmadd_ps(x, bv[j], acc[j]);
            }
        }
    }
    for (r, acc) in acc.iter().enumerate().take(rows) {
        // SAFETY: row r < rows of the block, `cols` values, by the contract.
        unsafe { store_row::<NP>(c.add(r * ldc), acc, cols, load) };
    }
}

/// `C (+)= op(A) op(B)` in f32 on AVX-512F.
///
/// # Safety
/// The CPU has AVX-512F; the slices hold the operands of `s` as checked by `gemm`;
/// `s.m, s.n, s.k >= 1`.
#[target_feature(enable = "avx512f")]
pub(super) unsafe fn gemm_f32(s: &Shape, a: &[f32], b: &[f32], c: &mut [f32]) {
    let (m, n, k) = (s.m, s.n, s.k);
    let nb_all = n.div_ceil(16);
    let kc_max = k.min(KC);
    with_scratch(|sa, sb| {
        let bp = sb.get(nb_all * kc_max * 16 * 4).cast::<f32>();
        let ap = sa.get((kc_max * MR + 16) * 4).cast::<f32>();
        let cp = c.as_mut_ptr();
        for p0 in (0..k).step_by(KC) {
            let kc = (k - p0).min(KC);
            let load = s.accumulate || p0 > 0;
            // SAFETY: AVX-512F by the contract; p0 + kc <= k; `bp` has room for the chunk.
            unsafe { pack_b_f32(s, b, p0, kc, bp) };
            for i0 in (0..m).step_by(MR) {
                let rows = (m - i0).min(MR);
                // SAFETY: as above; `ap` has room for kc * MR + 16 values.
                unsafe { pack_a_f32(s, a, i0, rows, p0, kc, ap) };
                for jb in (0..nb_all).step_by(2) {
                    let np = (nb_all - jb).min(2);
                    let cols = (n - 16 * jb).min(16 * np);
                    // SAFETY: rows i0 .. i0 + rows <= m and columns 16 jb .. + cols <= n are
                    // inside C; the panels jb .. jb + np were packed.
                    unsafe {
                        let cb = cp.add(i0 * s.ldc + 16 * jb);
                        let bt = bp.add(jb * kc * 16);
                        if np == 2 {
                            f32_block::<2>(ap, bt, kc, cb, s.ldc, rows, cols, load);
                        } else {
                            f32_block::<1>(ap, bt, kc, cb, s.ldc, rows, cols, load);
                        }
                    }
                }
            }
        }
    });
}
