//! Every GEMM path of this machine against an f64 reference: all transpositions, `C =` and
//! `C +=`, strides wider than the rows, ragged and large sizes.

use mtdp::engine::gemm::{self, gemm, round_bf16, to_bf16, Isa, Precision, Trans};

/// A deterministic pseudo-random value in [-1, 1).
fn val(seed: u64, i: usize) -> f32 {
    let mut x = seed
        .wrapping_mul(0x9e37_79b9_7f4a_7c15)
        .wrapping_add(i as u64)
        .wrapping_mul(0xbf58_476d_1ce4_e5b9);
    x ^= x >> 31;
    x = x.wrapping_mul(0x94d0_49bb_1331_11eb);
    x ^= x >> 29;
    ((x >> 40) as f32 / (1u64 << 23) as f32) - 1.0
}

struct Case {
    ta: Trans,
    tb: Trans,
    m: usize,
    n: usize,
    k: usize,
    /// Extra values per stored row of each operand.
    pad: usize,
    accumulate: bool,
    /// Where `C` starts in its buffer (values), to vary its alignment.
    c_off: usize,
}

/// Runs every path of `paths` on one case and checks every element of `C` against an f64
/// reference on the same inputs (rounded to bf16 for the bf16 paths), and that the stride
/// gaps and the values before `C` are untouched.
fn check(paths: &[Isa], c: &Case, seed: u64) {
    let Case {
        ta,
        tb,
        m,
        n,
        k,
        pad,
        accumulate,
        c_off,
    } = *c;
    let (ar, ac) = if ta == Trans::N { (m, k) } else { (k, m) };
    let (br, bc) = if tb == Trans::N { (k, n) } else { (n, k) };
    let (lda, ldb, ldc) = (ac + pad, bc + pad, n + pad);
    let a: Vec<f32> = (0..ar * lda).map(|i| val(seed, i)).collect();
    let b: Vec<f32> = (0..br * ldb).map(|i| val(seed + 1, i)).collect();
    let c0: Vec<f32> = (0..c_off + m * ldc).map(|i| val(seed + 2, i)).collect();
    for precision in [Precision::F32, Precision::Bf16] {
        let here: Vec<Isa> = paths
            .iter()
            .copied()
            .filter(|i| i.precision() == precision)
            .collect();
        if here.is_empty() {
            continue;
        }
        let round = |x: f32| match precision {
            Precision::Bf16 => round_bf16(x) as f64,
            Precision::F32 => x as f64,
        };
        // op(A) row-major and op(B) transposed, so that each reference dot product is
        // contiguous
        let mut oa = vec![0f64; m * k];
        let mut obt = vec![0f64; n * k];
        for i in 0..m {
            for p in 0..k {
                oa[i * k + p] = round(if ta == Trans::N {
                    a[i * lda + p]
                } else {
                    a[p * lda + i]
                });
            }
        }
        for j in 0..n {
            for p in 0..k {
                obt[j * k + p] = round(if tb == Trans::N {
                    b[p * ldb + j]
                } else {
                    b[j * ldb + p]
                });
            }
        }
        let mut want = vec![(0f64, 0f64); m * n];
        for i in 0..m {
            let ar = &oa[i * k..(i + 1) * k];
            for j in 0..n {
                let br = &obt[j * k..(j + 1) * k];
                let (mut sum, mut mag) = (0f64, 0f64);
                for (x, y) in ar.iter().zip(br) {
                    sum += x * y;
                    mag += (x * y).abs();
                }
                if accumulate {
                    let c = c0[c_off + i * ldc + j] as f64;
                    sum += c;
                    mag += c.abs();
                }
                want[i * n + j] = (sum, mag);
            }
        }
        for &isa in &here {
            let mut cc = c0.clone();
            gemm(
                isa,
                ta,
                tb,
                m,
                n,
                k,
                &a,
                lda,
                &b,
                ldb,
                &mut cc[c_off..],
                ldc,
                accumulate,
            );
            assert_eq!(cc[..c_off], c0[..c_off], "{isa:?}: written before C");
            let (c0, cc) = (&c0[c_off..], &cc[c_off..]);
            for i in 0..m {
                for j in 0..ldc {
                    let got = cc[i * ldc + j];
                    if j >= n {
                        assert_eq!(
                            got.to_bits(),
                            c0[i * ldc + j].to_bits(),
                            "{isa:?}: gap ({i}, {j}) written"
                        );
                        continue;
                    }
                    let (sum, mag) = want[i * n + j];
                    let err = (got as f64 - sum).abs();
                    assert!(
                        err <= 1e-5 * mag + 1e-30,
                        "{isa:?} {ta:?}{tb:?} m={m} n={n} k={k} pad={pad} acc={accumulate} \
                         c_off={c_off}: C[{i}][{j}] = {got}, want {sum} (err {err:e}, scale {mag:e})"
                    );
                }
            }
        }
    }
}

const TRANS: [(Trans, Trans); 4] = [
    (Trans::N, Trans::N),
    (Trans::N, Trans::T),
    (Trans::T, Trans::N),
    (Trans::T, Trans::T),
];

/// A case with the given shape and options.
#[allow(clippy::too_many_arguments)]
fn case(
    ta: Trans,
    tb: Trans,
    m: usize,
    n: usize,
    k: usize,
    pad: usize,
    acc: bool,
    off: usize,
) -> Case {
    Case {
        ta,
        tb,
        m,
        n,
        k,
        pad,
        accumulate: acc,
        c_off: off,
    }
}

#[test]
fn every_path_matches_the_f64_reference() {
    let sizes = [1usize, 3, 17, 31, 33, 65, 100, 129];
    let paths = Isa::available();
    for isa in &paths {
        eprintln!("gemm path: {}", isa.name());
    }
    let mut seed = 0;
    for (ta, tb) in TRANS {
        // every size in every dimension, without exploding the count: (m, n, k) runs over the
        // sizes in three rotations
        for (x, &s) in sizes.iter().enumerate() {
            for (m, n, k) in [
                (s, sizes[(x + 3) % 8], sizes[(x + 5) % 8]),
                (sizes[(x + 6) % 8], s, sizes[(x + 1) % 8]),
                (sizes[(x + 2) % 8], sizes[(x + 7) % 8], s),
            ] {
                for accumulate in [false, true] {
                    seed += 3;
                    // strides wider than the rows when accumulating
                    let pad = if accumulate { 5 } else { 0 };
                    let off = seed as usize % 16;
                    check(&paths, &case(ta, tb, m, n, k, pad, accumulate, off), seed);
                }
            }
        }
        // K past two bf16 passes of 512, with a short last one: the passes after the first
        // add into C whether or not the call accumulates
        for accumulate in [false, true] {
            seed += 3;
            check(&paths, &case(ta, tb, 40, 70, 1500, 2, accumulate, 7), seed);
        }
        // larger ones (several K chunks and A blocks), and the degenerate edges
        for (m, n, k, pad) in [
            (300, 200, 700, 3),
            (96, 160, 512, 0),
            (1, 1, 1, 0),
            (16, 16, 32, 0),
            (32, 32, 64, 1),
        ] {
            seed += 3;
            let off = seed as usize % 16;
            check(
                &paths,
                &case(ta, tb, m, n, k, pad, seed % 2 == 0, off),
                seed,
            );
        }
    }
}

/// Shapes of training (widths that are multiples of 16, several K chunks and A blocks), with
/// `C` at several alignments within a cache line: the paths that move whole rows of `C` with
/// tile instructions and the edge blocks around them.
#[test]
fn training_shapes_match_the_reference() {
    let paths = Isa::available();
    let shapes = [
        (Trans::N, Trans::T, 256, 384, 128),
        (Trans::T, Trans::N, 160, 128, 600),
        (Trans::N, Trans::N, 130, 96, 384),
        (Trans::T, Trans::T, 64, 48, 300),
    ];
    for (x, (ta, tb, m, n, k)) in shapes.into_iter().enumerate() {
        for (y, off) in [0usize, 1, 4, 9, 15].into_iter().enumerate() {
            let accumulate = (x + y) % 2 == 0;
            check(
                &paths,
                &case(ta, tb, m, n, k, 0, accumulate, off),
                77 + y as u64,
            );
        }
    }
}

/// Every path gives the same bits wherever `C` lies: `C +=` over several K chunks with `C` at
/// each offset within a cache line (the AMX path moves aligned blocks of `C` with the tiles
/// and edge blocks through a buffer; both must add in one order). A resumed training run
/// equals an uninterrupted one only if this holds, since buffers move between runs.
#[test]
fn results_do_not_depend_on_where_c_lies() {
    let (m, n, k, ldc) = (48, 80, 600, 96);
    let a: Vec<f32> = (0..m * k).map(|i| val(5, i)).collect();
    let b: Vec<f32> = (0..k * n).map(|i| val(6, i)).collect();
    let c0: Vec<f32> = (0..m * ldc).map(|i| val(7, i)).collect();
    for isa in Isa::available() {
        let run = |off: usize| {
            let mut buf = vec![0f32; off + m * ldc];
            buf[off..].copy_from_slice(&c0);
            gemm(
                isa,
                Trans::N,
                Trans::N,
                m,
                n,
                k,
                &a,
                k,
                &b,
                n,
                &mut buf[off..],
                ldc,
                true,
            );
            buf[off..].to_vec()
        };
        let base = run(0);
        for off in 1..16 {
            let got = run(off);
            let same = got
                .iter()
                .zip(&base)
                .all(|(x, y)| x.to_bits() == y.to_bits());
            assert!(
                same,
                "[{}]: C at offset {off} gives other bits than at 0",
                isa.name()
            );
        }
    }
}

#[test]
fn k_zero_clears_or_keeps_c() {
    for isa in Isa::available() {
        let mut c = vec![1.0f32; 6];
        gemm(
            isa,
            Trans::N,
            Trans::N,
            2,
            3,
            0,
            &[],
            0,
            &[],
            3,
            &mut c,
            3,
            true,
        );
        assert_eq!(c, vec![1.0; 6]);
        gemm(
            isa,
            Trans::N,
            Trans::N,
            2,
            3,
            0,
            &[],
            0,
            &[],
            3,
            &mut c,
            3,
            false,
        );
        assert_eq!(c, vec![0.0; 6]);
    }
}

#[test]
fn an_unavailable_path_falls_back() {
    // every path runs here, the others fall back; all give the same product of exact values
    let a = [1.0f32, 2.0, 3.0, 4.0];
    let b = [5.0f32, 6.0, 7.0, 8.0];
    for isa in [
        Isa::Amx,
        Isa::Avx512Bf16,
        Isa::Avx512,
        Isa::Avx2,
        Isa::Portable,
    ] {
        let mut c = [0f32; 4];
        gemm(
            isa,
            Trans::N,
            Trans::N,
            2,
            2,
            2,
            &a,
            2,
            &b,
            2,
            &mut c,
            2,
            false,
        );
        assert_eq!(c, [19.0, 22.0, 43.0, 50.0], "{isa:?}");
    }
}

#[test]
fn bf16_rounds_to_nearest_even() {
    // 1 + 2^-8 is halfway between 1 and 1 + 2^-7: ties to even (1)
    assert_eq!(to_bf16(1.0 + 1.0 / 256.0), to_bf16(1.0));
    // 1 + 3 * 2^-8 is halfway between 1 + 2^-7 (odd) and 1 + 2^-6 (even): up
    assert_eq!(round_bf16(1.0 + 3.0 / 256.0), 1.0 + 1.0 / 64.0);
    // just above the tie rounds up, just below down
    assert_eq!(
        round_bf16(f32::from_bits(0x3f80_8001)),
        f32::from_bits(0x3f81_0000)
    );
    assert_eq!(round_bf16(f32::from_bits(0x3f80_7fff)), 1.0);
    assert_eq!(round_bf16(-2.5), -2.5);
    assert_eq!(to_bf16(0.0), 0);
    assert_eq!(to_bf16(-0.0), 0x8000);
    assert_eq!(round_bf16(f32::INFINITY), f32::INFINITY);
    assert_eq!(round_bf16(f32::NEG_INFINITY), f32::NEG_INFINITY);
    // the largest f32 rounds to infinity, the largest bf16 stays
    assert_eq!(round_bf16(f32::MAX), f32::INFINITY);
    assert_eq!(
        round_bf16(f32::from_bits(0x7f7f_0000)),
        f32::from_bits(0x7f7f_0000)
    );
    // NaN stays NaN, including one whose payload is only in the low bits, and keeps its sign
    assert!(round_bf16(f32::NAN).is_nan());
    let low_nan = f32::from_bits(0x7f80_0001);
    assert!(low_nan.is_nan() && round_bf16(low_nan).is_nan());
    assert!(round_bf16(-f32::NAN).is_sign_negative());
    // relative error at most 2^-8 (half an ulp of an 8-bit significand) over a sweep of normal values
    for i in 0..10_000 {
        let x = (i as f32 - 5000.0) * 0.0137;
        assert!((round_bf16(x) - x).abs() <= x.abs() / 256.0, "{x}");
    }
}

/// The bf16 paths round their inputs exactly like [`to_bf16`] (ties to even, NaN kept): a
/// product with 1 gives the rounded value itself, through every packing of `A` and `B`.
#[test]
fn bf16_paths_round_like_to_bf16() {
    let mut vals = vec![
        1.0 + 1.0 / 256.0,
        1.0 + 3.0 / 256.0,
        -(1.0 + 1.0 / 256.0),
        f32::from_bits(0x3f80_8001),
        f32::from_bits(0x3f80_7fff),
        f32::from_bits(0x4049_0fdb),
        1e30,
        -3e-30,
        f32::INFINITY,
        f32::NAN,
    ];
    vals.extend((0..40).map(|i| val(9, i) * 100.0));
    let len = vals.len();
    for isa in Isa::available() {
        if isa.precision() != Precision::Bf16 {
            continue;
        }
        for t in [Trans::N, Trans::T] {
            // as B: C (1 x len) = [1] (1 x 1) * vals (1 x len), stored either way
            let mut c = vec![0f32; len];
            let ldb = if t == Trans::N { len } else { 1 };
            gemm(
                isa,
                Trans::N,
                t,
                1,
                len,
                1,
                &[1.0],
                1,
                &vals,
                ldb,
                &mut c,
                len,
                false,
            );
            // as A: C (len x 1) = vals (len x 1) * [1]
            let mut d = vec![0f32; len];
            let lda = if t == Trans::N { 1 } else { len };
            gemm(
                isa,
                t,
                Trans::N,
                len,
                1,
                1,
                &vals,
                lda,
                &[1.0],
                1,
                &mut d,
                1,
                false,
            );
            for (j, &x) in vals.iter().enumerate() {
                let want = round_bf16(x);
                for (what, got) in [("B", c[j]), ("A", d[j])] {
                    assert!(
                        got.to_bits() == want.to_bits() || (got.is_nan() && want.is_nan()),
                        "{isa:?} {what} {t:?}: {x:e} -> {got:e}, want {want:e}"
                    );
                }
            }
        }
        // and as the second value of a K pair
        let mut c = vec![0f32; len];
        let two: Vec<f32> = vec![0.0; len]
            .into_iter()
            .chain(vals.iter().copied())
            .collect();
        gemm(
            isa,
            Trans::N,
            Trans::N,
            1,
            len,
            2,
            &[0.0, 1.0],
            2,
            &two,
            len,
            &mut c,
            len,
            false,
        );
        for (j, &x) in vals.iter().enumerate() {
            let want = round_bf16(x);
            assert!(
                c[j].to_bits() == want.to_bits() || (c[j].is_nan() && want.is_nan()),
                "{isa:?} pair: {x:e} -> {:e}, want {want:e}",
                c[j]
            );
        }
    }
}

#[test]
fn best_bf16_path_is_amx_iff_available() {
    let paths = Isa::available();
    eprintln!("available gemm paths: {paths:?}");
    assert_eq!(paths.last(), Some(&Isa::Portable));
    let amx = paths.contains(&Isa::Amx);
    assert_eq!(Isa::best(Precision::Bf16) == Some(Isa::Amx), amx);
    if amx {
        assert_eq!(paths[0], Isa::Amx);
    }
    // on x86_64 Linux, a CPU that reports AMX-BF16 and AMX-TILE gets the path
    #[cfg(all(target_arch = "x86_64", target_os = "linux"))]
    {
        let cpuinfo = std::fs::read_to_string("/proc/cpuinfo").unwrap_or_default();
        let flags = cpuinfo
            .lines()
            .find(|l| l.starts_with("flags"))
            .unwrap_or("");
        let has = |f: &str| flags.split_whitespace().any(|x| x == f);
        if has("amx_bf16") && has("amx_tile") && has("avx512_bf16") {
            assert!(amx, "the CPU has AMX but the path is not offered");
        }
    }
    assert_eq!(
        Isa::best(Precision::F32),
        paths
            .iter()
            .copied()
            .find(|i| i.precision() == Precision::F32)
    );
}

#[test]
fn bench_times_a_small_case() {
    let case = &gemm::bench::SHAPES[gemm::bench::SHAPES.len() - 1];
    for isa in Isa::available() {
        let g = gemm::bench::time_case(isa, case, std::time::Duration::from_millis(1));
        assert!(g.is_finite() && g > 0.0, "{isa:?}: {g}");
    }
}
