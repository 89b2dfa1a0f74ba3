//! The portable path, and the scalar packing of the AVX2 path.

use super::{with_scratch, Shape, Trans};

/// Packs K values `p0 .. p0 + kc` of op(B) into 16-column panels: panel `nb`, K index `p`,
/// column `j` at `dst[(nb * kc + p) * 16 + j]` (zero past `n`).
pub(super) fn pack_b_panels(s: &Shape, b: &[f32], p0: usize, kc: usize, dst: &mut [f32]) {
    for nb in 0..s.n.div_ceil(16) {
        let j0 = 16 * nb;
        let cols = (s.n - j0).min(16);
        let panel = &mut dst[nb * kc * 16..(nb + 1) * kc * 16];
        for (p, row) in panel.chunks_exact_mut(16).enumerate() {
            match s.tb {
                Trans::N => {
                    let src = &b[(p0 + p) * s.ldb + j0..][..cols];
                    row[..cols].copy_from_slice(src);
                }
                Trans::T => {
                    for (j, v) in row[..cols].iter_mut().enumerate() {
                        *v = b[(j0 + j) * s.ldb + p0 + p];
                    }
                }
            }
            row[cols..].fill(0.0);
        }
    }
}

/// Packs op(A) rows `i0 .. i0 + rows` (rows <= mr), K values `p0 .. p0 + kc`, as `kc` rows of
/// `mr` (zero past `rows`): `dst[p * mr + r]`.
#[allow(clippy::too_many_arguments)]
pub(super) fn pack_a_sliver(
    s: &Shape,
    a: &[f32],
    i0: usize,
    rows: usize,
    mr: usize,
    p0: usize,
    kc: usize,
    dst: &mut [f32],
) {
    for (p, row) in dst[..kc * mr].chunks_exact_mut(mr).enumerate() {
        match s.ta {
            Trans::N => {
                for (r, v) in row[..rows].iter_mut().enumerate() {
                    *v = a[(i0 + r) * s.lda + p0 + p];
                }
            }
            Trans::T => {
                row[..rows].copy_from_slice(&a[(p0 + p) * s.lda + i0..][..rows]);
            }
        }
        row[rows..].fill(0.0);
    }
}

/// `C (+)= op(A) op(B)` in plain Rust: op(B) copied row-major, then one row of `C` at a
/// time as a sum of scaled rows of op(B) (which the compiler vectorizes).
pub(super) fn gemm(s: &Shape, a: &[f32], b: &[f32], c: &mut [f32]) {
    let (m, n, k) = (s.m, s.n, s.k);
    with_scratch(|_, sb| {
        let bp = sb.f32s(k * n);
        for p in 0..k {
            for (j, v) in bp[p * n..(p + 1) * n].iter_mut().enumerate() {
                *v = s.b(b, p, j);
            }
        }
        for i in 0..m {
            let cr = &mut c[i * s.ldc..i * s.ldc + n];
            if !s.accumulate {
                cr.fill(0.0);
            }
            for (p, br) in bp.chunks_exact(n).enumerate() {
                let av = s.a(a, i, p);
                cr.iter_mut().zip(br).for_each(|(c, b)| *c += av * b);
            }
        }
    });
}
