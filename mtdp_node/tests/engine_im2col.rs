//! The GEMMs over an implicit im2col operand (`engine::gemm::conv`) on every GEMM path of this
//! machine, against an f64 reference built from the definition of a convolution's im2col
//! matrix: ragged rows and outputs, strides, paddings, kernels larger than the padding, K long
//! enough for the bf16 path's passes, and channel counts the implicit path cannot take.

use mtdp::engine::gemm::conv::{col_times_wt, dyt_times_col, Im2col};
use mtdp::engine::gemm::{round_bf16, Isa, Precision};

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

/// The im2col matrix from its definition: row `(b, oy, ox)`, column `(ky, kx, ch)` holds
/// `x[b][oy * stride + ky - pad_h][ox * stride + kx - pad_w][ch]`, zero outside the image.
fn reference_col(g: &Im2col, x: &[f32]) -> Vec<f32> {
    let (ho, wo) = g.out_size();
    let mut col = Vec::with_capacity(g.rows() * g.width());
    for b in 0..g.n {
        for oy in 0..ho {
            for ox in 0..wo {
                for ky in 0..g.kh {
                    for kx in 0..g.kw {
                        let iy = (oy * g.stride + ky) as isize - g.pad_h as isize;
                        let ix = (ox * g.stride + kx) as isize - g.pad_w as isize;
                        let inside = iy >= 0 && ix >= 0 && iy < g.h as isize && ix < g.w as isize;
                        for ch in 0..g.c {
                            col.push(if inside {
                                x[((b * g.h + iy as usize) * g.w + ix as usize) * g.c + ch]
                            } else {
                                0.0
                            });
                        }
                    }
                }
            }
        }
    }
    col
}

fn geom(
    n: usize,
    (h, w, c): (usize, usize, usize),
    k: (usize, usize),
    stride: usize,
    pad: (usize, usize),
) -> Im2col {
    Im2col {
        n,
        h,
        w,
        c,
        kh: k.0,
        kw: k.1,
        stride,
        pad_h: pad.0,
        pad_w: pad.1,
    }
}

/// Checks `got` against `want` (sum, magnitude) element by element.
fn close(what: &str, got: &[f32], want: &[(f64, f64)]) {
    for (i, (&g, &(sum, mag))) in got.iter().zip(want).enumerate() {
        let err = (g as f64 - sum).abs();
        assert!(
            err <= 1e-5 * mag + 1e-30,
            "{what}: element {i} = {g}, want {sum} (err {err:e}, scale {mag:e})"
        );
    }
}

/// `(sum, sum of magnitudes)` for every `(i, j)` of an `ni x nj` result: `init[i][j]` (when
/// given) plus `term(i, j, p)` over `p < np`.
fn sums(
    (ni, nj, np): (usize, usize, usize),
    init: Option<&[f32]>,
    term: impl Fn(usize, usize, usize) -> f64,
) -> Vec<(f64, f64)> {
    let mut out = Vec::with_capacity(ni * nj);
    for i in 0..ni {
        for j in 0..nj {
            let c = init.map_or(0.0, |v| v[i * nj + j] as f64);
            let (mut s, mut m) = (c, c.abs());
            for p in 0..np {
                let t = term(i, j, p);
                s += t;
                m += t.abs();
            }
            out.push((s, m));
        }
    }
    out
}

/// Both GEMMs of `g` with `n_out` outputs on every path against the reference.
fn check(g: &Im2col, n_out: usize, seed: u64) {
    let x: Vec<f32> = (0..g.input_len()).map(|i| val(seed, i)).collect();
    let col = reference_col(g, &x);
    let mut filled = Vec::new();
    g.fill(&x, &mut filled);
    assert_eq!(
        filled, col,
        "{g:?}: Im2col::fill differs from the definition"
    );
    let (rows, cw) = (g.rows(), g.width());
    let w: Vec<f32> = (0..n_out * cw).map(|i| val(seed + 1, i)).collect();
    let dy: Vec<f32> = (0..rows * n_out).map(|i| val(seed + 2, i)).collect();
    let dw0: Vec<f32> = (0..n_out * cw).map(|i| val(seed + 3, i)).collect();
    for isa in Isa::available() {
        let round = |v: f32| match isa.precision() {
            Precision::Bf16 => round_bf16(v) as f64,
            Precision::F32 => v as f64,
        };
        let what = format!(
            "{} {g:?} n_out {n_out} (implicit: {})",
            isa.name(),
            g.implicit(isa)
        );
        // y (+)= col . w^T
        let y0: Vec<f32> = (0..rows * n_out).map(|i| val(seed + 4, i)).collect();
        for accumulate in [false, true] {
            let init = accumulate.then_some(&y0[..]);
            let want = sums((rows, n_out, cw), init, |r, j, p| {
                round(col[r * cw + p]) * round(w[j * cw + p])
            });
            let mut y = if accumulate {
                y0.clone()
            } else {
                vec![f32::NAN; rows * n_out]
            };
            col_times_wt(isa, g, &x, &w, n_out, &mut y, accumulate);
            close(
                &format!("{what}: col . w^T, accumulate {accumulate}"),
                &y,
                &want,
            );
        }
        // dw (+)= dy^T . col
        for accumulate in [false, true] {
            let init = accumulate.then_some(&dw0[..]);
            let want = sums((n_out, cw, rows), init, |j, p, r| {
                round(dy[r * n_out + j]) * round(col[r * cw + p])
            });
            let mut dw = if accumulate {
                dw0.clone()
            } else {
                vec![f32::NAN; n_out * cw]
            };
            dyt_times_col(isa, g, &dy, n_out, &x, &mut dw, accumulate);
            close(
                &format!("{what}: dy^T . col, accumulate {accumulate}"),
                &dw,
                &want,
            );
        }
    }
}

#[test]
fn implicit_im2col_gemms_match_the_definition() {
    // (images, (h, w, c), kernel, stride, padding, outputs)
    let cases = [
        (2, (7, 9, 16), (3, 3), 1, (1, 1), 20),
        (1, (12, 10, 32), (3, 3), 2, (1, 1), 33),
        (3, (5, 5, 48), (1, 1), 2, (0, 0), 16),
        (2, (9, 8, 16), (7, 7), 2, (3, 3), 5),
        (1, (4, 4, 16), (5, 5), 1, (2, 2), 7),
        (1, (1, 17, 32), (1, 5), 1, (0, 2), 9),
        // K of the forward (width 1,152) and of the weight gradient (rows 1,152) in passes
        (1, (6, 5, 128), (3, 3), 1, (1, 1), 18),
        (2, (24, 24, 16), (3, 3), 1, (1, 1), 17),
        // channels the implicit path does not take: built, then multiplied
        (2, (9, 9, 3), (7, 7), 2, (3, 3), 16),
        (1, (6, 6, 24), (3, 3), 1, (1, 1), 8),
    ];
    for (i, &(n, hwc, k, stride, pad, n_out)) in cases.iter().enumerate() {
        check(&geom(n, hwc, k, stride, pad), n_out, 100 + i as u64);
    }
}

#[test]
fn the_implicit_path_runs_where_the_machine_has_avx512_bf16() {
    let g = geom(1, (8, 8, 64), (3, 3), 1, (1, 1));
    let has = Isa::available().contains(&Isa::Avx512Bf16);
    assert_eq!(g.implicit(Isa::Avx512Bf16), has);
    assert!(!geom(1, (8, 8, 3), (3, 3), 1, (1, 1)).implicit(Isa::Avx512Bf16));
    for isa in [Isa::Avx512, Isa::Avx2, Isa::Portable] {
        assert!(
            !g.implicit(isa),
            "{}: an f32 path builds the matrix",
            isa.name()
        );
    }
    eprintln!(
        "implicit im2col on this machine: {}",
        if has {
            "avx512_bf16"
        } else {
            "none (every path builds the matrix)"
        }
    );
}

/// `Conv2d`'s forward, weight gradient and input gradient (written and added) on every path,
/// against an f64 convolution on the same inputs (rounded to bf16 on the bf16 paths: then
/// every product is exact in f64 and only the order of the f32 sums differs). Covers the
/// implicit forward and weight gradient, and the stride-1 input gradient as the implicit
/// transposed convolution, where the machine has them.
#[test]
fn conv2d_matches_an_f64_convolution() {
    use mtdp::engine::conv2d::{Conv2d, Conv2dScratch, Conv2dTape};
    use mtdp::engine::params::Layout;
    // (images, h, w, c_in, c_out, kernel, stride, pad)
    let cases = [
        (2, 7, 6, 16, 32, 3, 1, 1),
        (1, 9, 9, 32, 16, 3, 2, 1),
        (2, 5, 7, 16, 16, 1, 2, 0),
        (1, 8, 8, 16, 48, 5, 1, 2),
        (1, 6, 6, 16, 16, 3, 1, 0),
        (2, 11, 11, 3, 16, 7, 2, 3),
        (1, 6, 5, 24, 16, 3, 1, 1),
    ];
    for (ci, &(n, h, w, c_in, c_out, k, stride, pad)) in cases.iter().enumerate() {
        let seed = 300 + 10 * ci as u64;
        let shape = [c_out, c_in, k, k];
        let layout = Layout::new([("conv.weight", &shape[..])]);
        let conv = Conv2d::new(&layout, "conv", (c_in, c_out, k), stride, pad, false).unwrap();
        let p: Vec<f32> = (0..layout.len()).map(|i| 0.3 * val(seed, i)).collect();
        let x: Vec<f32> = (0..n * h * w * c_in).map(|i| val(seed + 1, i)).collect();
        let (ho, wo) = conv.out_size(h, w);
        let dy: Vec<f32> = (0..n * ho * wo * c_out).map(|i| val(seed + 2, i)).collect();
        let dx0: Vec<f32> = (0..x.len()).map(|i| val(seed + 3, i)).collect();
        for isa in Isa::available() {
            let r = |v: f32| match isa.precision() {
                Precision::Bf16 => round_bf16(v) as f64,
                Precision::F32 => v as f64,
            };
            let g = Im2col {
                n,
                h,
                w,
                c: c_in,
                kh: k,
                kw: k,
                stride,
                pad_h: pad,
                pad_w: pad,
            };
            let what = format!(
                "{} conv {c_in}->{c_out} k{k} s{stride} p{pad} {h}x{w} (implicit: {})",
                isa.name(),
                g.implicit(isa)
            );
            // f64 reference: y, dW (PyTorch's order), dx
            let mut y_want = vec![(0f64, 0f64); dy.len()];
            let mut dw_want = vec![(0f64, 0f64); p.len()];
            let mut dx_want: Vec<(f64, f64)> =
                dx0.iter().map(|&v| (v as f64, (v as f64).abs())).collect();
            for b in 0..n {
                for oy in 0..ho {
                    for ox in 0..wo {
                        let o = ((b * ho + oy) * wo + ox) * c_out;
                        for ky in 0..k {
                            for kx in 0..k {
                                let iy = (oy * stride + ky) as isize - pad as isize;
                                let ix = (ox * stride + kx) as isize - pad as isize;
                                if iy < 0 || ix < 0 || iy >= h as isize || ix >= w as isize {
                                    continue;
                                }
                                let xi = ((b * h + iy as usize) * w + ix as usize) * c_in;
                                for co in 0..c_out {
                                    for c in 0..c_in {
                                        let wi = ((co * c_in + c) * k + ky) * k + kx;
                                        let t = r(x[xi + c]) * r(p[wi]);
                                        y_want[o + co].0 += t;
                                        y_want[o + co].1 += t.abs();
                                        let t = r(dy[o + co]) * r(x[xi + c]);
                                        dw_want[wi].0 += t;
                                        dw_want[wi].1 += t.abs();
                                        let t = r(dy[o + co]) * r(p[wi]);
                                        dx_want[xi + c].0 += t;
                                        dx_want[xi + c].1 += t.abs();
                                    }
                                }
                            }
                        }
                    }
                }
            }
            let mut tape = Conv2dTape::default();
            let mut y = vec![f32::NAN; dy.len()];
            conv.forward(isa, &p, &x, (n, h, w), &mut y, &mut tape);
            close(&format!("{what}: forward"), &y, &y_want);
            let mut scratch = Conv2dScratch::default();
            for acc_dx in [false, true] {
                let mut grads = vec![0f32; p.len()];
                let mut dx = if acc_dx {
                    dx0.clone()
                } else {
                    vec![f32::NAN; x.len()]
                };
                conv.backward(
                    isa,
                    &tape,
                    &dy,
                    Some(&mut dx),
                    acc_dx,
                    &mut grads,
                    &mut scratch,
                );
                close(&format!("{what}: weight gradient"), &grads, &dw_want);
                let want: Vec<(f64, f64)> = if acc_dx {
                    dx_want.clone()
                } else {
                    dx_want
                        .iter()
                        .zip(&dx0)
                        .map(|(&(s, m), &v)| (s - v as f64, m - (v as f64).abs()))
                        .collect()
                };
                close(
                    &format!("{what}: input gradient, accumulate {acc_dx}"),
                    &dx,
                    &want,
                );
            }
        }
    }
}

/// The 1-D convolutions (`Conv1d` at strides 1 and 2, the UNet's `ConvTranspose1d(4, 2, 1)`)
/// on every path against an f64 reference: forward, weight and bias gradients, input
/// gradient written and added.
#[test]
fn conv1d_matches_an_f64_convolution() {
    use mtdp::engine::conv::{Conv, ConvScratch, ConvTape};
    use mtdp::engine::params::Layout;
    // (samples, length, c_in, c_out, kernel, stride, pad); kernel 0 = the transposed one
    let cases = [
        (3, 16, 16, 32, 5, 1, 2),
        (2, 9, 32, 16, 3, 1, 1),
        (2, 16, 16, 16, 3, 2, 1),
        (2, 8, 32, 16, 0, 0, 0),
        (2, 12, 2, 16, 5, 1, 2),
        (1, 7, 16, 8, 3, 1, 0),
    ];
    for (ci_, &(b, t, c_in, c_out, k, stride, pad)) in cases.iter().enumerate() {
        let seed = 500 + 10 * ci_ as u64;
        let up = k == 0;
        let wshape = if up {
            [c_in, c_out, 4]
        } else {
            [c_out, c_in, k]
        };
        let bshape = [c_out];
        let layout = Layout::new([("c.weight", &wshape[..]), ("c.bias", &bshape[..])]);
        let conv = if up {
            Conv::up2(&layout, "c", c_in, c_out).unwrap()
        } else {
            Conv::new(&layout, "c", (c_in, c_out, k), stride, pad).unwrap()
        };
        let wr = layout.range("c.weight", &wshape).unwrap();
        let br = layout.range("c.bias", &bshape).unwrap();
        let p: Vec<f32> = (0..layout.len()).map(|i| 0.3 * val(seed, i)).collect();
        let x: Vec<f32> = (0..b * t * c_in).map(|i| val(seed + 1, i)).collect();
        let to = conv.t_out(t);
        let dy: Vec<f32> = (0..b * to * c_out).map(|i| val(seed + 2, i)).collect();
        let dx0: Vec<f32> = (0..x.len()).map(|i| val(seed + 3, i)).collect();
        // every product: (index into y, index into x, index into p)
        let mut terms = Vec::new();
        for bi in 0..b {
            for o in 0..to {
                for c in 0..c_in {
                    for co in 0..c_out {
                        let taps: Vec<(isize, usize)> = if up {
                            // y[o] gets x[i] W[kk] where o = 2 i - 1 + kk
                            (0..4)
                                .map(|kk| (((o + 1) as isize - kk as isize) / 2, kk))
                                .filter(|&(i, kk)| 2 * i - 1 + kk as isize == o as isize)
                                .collect()
                        } else {
                            (0..k)
                                .map(|j| ((o * stride + j) as isize - pad as isize, j))
                                .collect()
                        };
                        for (i, j) in taps {
                            if i < 0 || i >= t as isize {
                                continue;
                            }
                            let wi = if up {
                                (c * c_out + co) * 4 + j
                            } else {
                                (co * c_in + c) * k + j
                            };
                            terms.push((
                                (bi * to + o) * c_out + co,
                                (bi * t + i as usize) * c_in + c,
                                wr.start + wi,
                            ));
                        }
                    }
                }
            }
        }
        for isa in Isa::available() {
            let r = |v: f32| match isa.precision() {
                Precision::Bf16 => round_bf16(v) as f64,
                Precision::F32 => v as f64,
            };
            let what = format!(
                "{} conv1d {c_in}->{c_out} k{k} s{stride} p{pad} t{t}",
                isa.name()
            );
            let bias = |i: usize| p[br.start + i % c_out] as f64;
            let mut y_want: Vec<(f64, f64)> =
                (0..dy.len()).map(|i| (bias(i), bias(i).abs())).collect();
            let mut g_want = vec![(0f64, 0f64); p.len()];
            let mut dx_want = vec![(0f64, 0f64); x.len()];
            for &(yi, xi, wi) in &terms {
                let t1 = r(x[xi]) * r(p[wi]);
                y_want[yi].0 += t1;
                y_want[yi].1 += t1.abs();
                let t2 = r(dy[yi]) * r(x[xi]);
                g_want[wi].0 += t2;
                g_want[wi].1 += t2.abs();
                let t3 = r(dy[yi]) * r(p[wi]);
                dx_want[xi].0 += t3;
                dx_want[xi].1 += t3.abs();
            }
            for (i, &d) in dy.iter().enumerate() {
                g_want[br.start + i % c_out].0 += d as f64;
                g_want[br.start + i % c_out].1 += (d as f64).abs();
            }
            let mut tape = ConvTape::default();
            let mut y = vec![f32::NAN; dy.len()];
            conv.forward(isa, &p, &x, b, t, &mut y, &mut tape);
            close(&format!("{what}: forward"), &y, &y_want);
            let mut scratch = ConvScratch::default();
            for acc_dx in [false, true] {
                let mut grads = vec![0f32; p.len()];
                let mut dx = if acc_dx {
                    dx0.clone()
                } else {
                    vec![f32::NAN; x.len()]
                };
                conv.backward(
                    isa,
                    &tape,
                    &dy,
                    Some(&mut dx),
                    acc_dx,
                    &mut grads,
                    &mut scratch,
                );
                close(&format!("{what}: parameter gradients"), &grads, &g_want);
                let want: Vec<(f64, f64)> = dx_want
                    .iter()
                    .zip(&dx0)
                    .map(|(&(s, m), &v)| {
                        if acc_dx {
                            (s + v as f64, m + (v as f64).abs())
                        } else {
                            (s, m)
                        }
                    })
                    .collect();
                close(
                    &format!("{what}: input gradient, accumulate {acc_dx}"),
                    &dx,
                    &want,
                );
            }
        }
    }
}
