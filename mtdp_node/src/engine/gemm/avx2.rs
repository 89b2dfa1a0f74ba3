//! The AVX2 + FMA path: f32, 6 rows x 16 columns of `C` in 12 `ymm` registers.

use std::arch::x86_64::*;

use super::portable::{pack_a_sliver, pack_b_panels};
use super::{with_scratch, Shape};

/// Rows of `C` per register block.
const MR: usize = 6;
/// K values per packed chunk.
const KC: usize = 256;

/// One register block: the sliver `a` (`kc` rows of `MR`) times the panel `b` (`kc` rows of
/// 16) into `C` at `c` (`rows` x `cols` valid).
///
/// # Safety
/// `a` holds `kc * MR` values, `b` `kc * 16`; `c` (row stride `ldc`) is writable, and
/// readable if `load`, for `rows` rows of `cols <= 16` values.
#[allow(clippy::too_many_arguments)]
#[inline]
#[target_feature(enable = "avx2,fma")]
unsafe fn block(
    a: &[f32],
    b: &[f32],
    kc: usize,
    c: *mut f32,
    ldc: usize,
    rows: usize,
    cols: usize,
    load: bool,
) {
    let mut acc = [[_mm256_setzero_ps(); 2]; MR];
    for (ar, br) in a[..kc * MR]
        .chunks_exact(MR)
        .zip(b[..kc * 16].chunks_exact(16))
    {
        // SAFETY: `br` holds 16 values: two loads of 8.
        let (b0, b1) = unsafe {
            (
                _mm256_loadu_ps(br.as_ptr()),
                _mm256_loadu_ps(br.as_ptr().add(8)),
            )
        };
        for (acc, &x) in acc.iter_mut().zip(ar) {
            let x = _mm256_set1_ps(x);
            acc[0] = _mm256_fmadd_ps(x, b0, acc[0]);
            acc[1] = _mm256_fmadd_ps(x, b1, acc[1]);
        }
    }
    let mut tmp = [0f32; 16];
    for (r, acc) in acc.iter().enumerate().take(rows) {
        // SAFETY: `tmp` holds 16 values; row r < rows of C holds `cols` values at `c`.
        unsafe {
            _mm256_storeu_ps(tmp.as_mut_ptr(), acc[0]);
            _mm256_storeu_ps(tmp.as_mut_ptr().add(8), acc[1]);
            let cr = std::slice::from_raw_parts_mut(c.add(r * ldc), cols);
            if load {
                cr.iter_mut().zip(&tmp).for_each(|(c, t)| *c += t);
            } else {
                cr.copy_from_slice(&tmp[..cols]);
            }
        }
    }
}

/// `C (+)= op(A) op(B)` in f32 on AVX2 + FMA.
///
/// # Safety
/// The CPU has AVX2 and FMA; the slices hold the operands of `s` as checked by `gemm`;
/// `s.m, s.n, s.k >= 1`.
#[target_feature(enable = "avx2,fma")]
pub(super) unsafe fn gemm_f32(s: &Shape, a: &[f32], b: &[f32], c: &mut [f32]) {
    let (m, n, k) = (s.m, s.n, s.k);
    let nb_all = n.div_ceil(16);
    let kc_max = k.min(KC);
    with_scratch(|sa, sb| {
        let bp = sb.f32s(nb_all * kc_max * 16);
        let ap = sa.f32s(kc_max * MR);
        let cp = c.as_mut_ptr();
        for p0 in (0..k).step_by(KC) {
            let kc = (k - p0).min(KC);
            let load = s.accumulate || p0 > 0;
            pack_b_panels(s, b, p0, kc, bp);
            for i0 in (0..m).step_by(MR) {
                let rows = (m - i0).min(MR);
                pack_a_sliver(s, a, i0, rows, MR, p0, kc, ap);
                for jb in 0..nb_all {
                    let cols = (n - 16 * jb).min(16);
                    // SAFETY: rows i0 .. i0 + rows <= m and columns 16 jb .. + cols <= n are
                    // inside C; AVX2 + FMA by the contract.
                    unsafe {
                        let cb = cp.add(i0 * s.ldc + 16 * jb);
                        block(ap, &bp[jb * kc * 16..], kc, cb, s.ldc, rows, cols, load);
                    }
                }
            }
        }
    });
}
