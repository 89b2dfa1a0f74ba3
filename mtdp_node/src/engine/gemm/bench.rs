//! Timing of the GEMM paths on the shapes of training, and the tile unit's register peak.
//!
//! [`report`] times every path of [`Isa::available`] on [`SHAPES`] and returns a table of
//! GFLOP/s (one core), with the AMX column also as a fraction of [`amx_peak_gflops`].

use std::fmt::Write as _;
use std::time::{Duration, Instant};

use super::conv::Im2col;
use super::{gemm, Isa, Trans};

/// One timed GEMM shape.
#[derive(Clone, Copy, Debug)]
pub struct Case {
    pub name: &'static str,
    pub ta: Trans,
    pub tb: Trans,
    pub m: usize,
    pub n: usize,
    pub k: usize,
}

impl Case {
    pub fn flops(&self) -> f64 {
        2.0 * self.m as f64 * self.n as f64 * self.k as f64
    }
}

const fn case(name: &'static str, ta: Trans, tb: Trans, m: usize, n: usize, k: usize) -> Case {
    Case {
        name,
        ta,
        tb,
        m,
        n,
        k,
    }
}

/// The shapes of a training step: forward `Y = X W^T` (N, T), input gradients `dX = dY W`
/// (N, N), weight gradients `dW += dY^T X` (T, N), small attention-sized products, and one
/// shape whose operands fit in L2.
pub const SHAPES: &[Case] = &[
    case("fwd 1024x384x128", Trans::N, Trans::T, 1024, 384, 128),
    case("fwd 1024x512x128", Trans::N, Trans::T, 1024, 512, 128),
    case("fwd 1024x128x512", Trans::N, Trans::T, 1024, 128, 512),
    case("fwd 4096x1024x256", Trans::N, Trans::T, 4096, 1024, 256),
    case("dX 1024x128x384", Trans::N, Trans::N, 1024, 128, 384),
    case("dW 384x128x1024", Trans::T, Trans::N, 384, 128, 1024),
    // a convolution's weight gradient: dy^T (64 channels x rows) . im2col (rows x 3*3*64)
    case("conv dW 64x576x14112", Trans::T, Trans::N, 64, 576, 14112),
    case("small 64x768x128", Trans::N, Trans::T, 64, 768, 128),
    case("attn 16x16x32", Trans::N, Trans::T, 16, 16, 32),
    // operands and result in L2 together: the kernels with little memory traffic
    case("in-L2 256x256x256", Trans::N, Trans::T, 256, 256, 256),
];

/// Seconds of CPU time this thread has run (wall time where that clock is missing), so
/// that timings on a shared machine do not count the time other processes ran.
fn thread_seconds(origin: Instant) -> f64 {
    #[cfg(target_os = "linux")]
    {
        let mut ts = libc::timespec {
            tv_sec: 0,
            tv_nsec: 0,
        };
        // SAFETY: `ts` is a valid timespec for the call to fill.
        if unsafe { libc::clock_gettime(libc::CLOCK_THREAD_CPUTIME_ID, &mut ts) } == 0 {
            return ts.tv_sec as f64 + ts.tv_nsec as f64 * 1e-9;
        }
    }
    origin.elapsed().as_secs_f64()
}

/// GFLOP/s of `isa` on `case` (`C =`): the best of repeated timings (of this thread's CPU
/// time) within about `budget` of wall time.
pub fn time_case(isa: Isa, case: &Case, budget: Duration) -> f64 {
    let (a_len, b_len) = (case.m * case.k, case.k * case.n);
    let a: Vec<f32> = (0..a_len)
        .map(|i| ((i * 7 % 13) as f32 - 6.0) / 8.0)
        .collect();
    let b: Vec<f32> = (0..b_len)
        .map(|i| ((i * 5 % 11) as f32 - 5.0) / 8.0)
        .collect();
    let mut c = vec![0f32; case.m * case.n];
    let lda = match case.ta {
        Trans::N => case.k,
        Trans::T => case.m,
    };
    let ldb = match case.tb {
        Trans::N => case.n,
        Trans::T => case.k,
    };
    let run = || {
        let (m, n, k) = (case.m, case.n, case.k);
        gemm(
            isa, case.ta, case.tb, m, n, k, &a, lda, &b, ldb, &mut c, n, false,
        );
    };
    case.flops() / best_seconds(budget, run) / 1e9
}

/// The best of repeated timings of `run` (of this thread's CPU time, about 2 ms per timing)
/// within about `budget` of wall time.
fn best_seconds(budget: Duration, mut run: impl FnMut()) -> f64 {
    let origin = Instant::now();
    run();
    let t = thread_seconds(origin);
    run();
    let once = (thread_seconds(origin) - t).max(1e-7);
    let reps = ((2e-3 / once) as usize).clamp(1, 100_000);
    let mut best = f64::INFINITY;
    let start = Instant::now();
    while start.elapsed() < budget || best.is_infinite() {
        let t = thread_seconds(origin);
        for _ in 0..reps {
            run();
        }
        best = best.min((thread_seconds(origin) - t) / reps as f64);
    }
    best
}

/// The convolution timed by [`conv_report`]: a 3 x 3 convolution of the first stage of
/// ResNet-18 on 84 x 84 images (21 x 21 x 64 maps), batch 32.
pub const CONV: Im2col = Im2col {
    n: 32,
    h: 21,
    w: 21,
    c: 64,
    kh: 3,
    kw: 3,
    stride: 1,
    pad_h: 1,
    pad_w: 1,
};

/// GFLOP/s of [`CONV`]'s forward and weight gradient on each path: with the im2col matrix
/// built first (the forward's time includes building it; the weight gradient reads the
/// built matrix), and as [`super::conv`] runs them (implicit where the path can).
pub fn conv_report(per_case: Duration) -> String {
    let g = CONV;
    let (rows, cw, co) = (g.rows(), g.width(), g.c);
    let flops = 2.0 * (rows * cw * co) as f64;
    let x: Vec<f32> = (0..g.input_len())
        .map(|i| ((i * 7 % 13) as f32 - 6.0) / 8.0)
        .collect();
    let w: Vec<f32> = (0..co * cw)
        .map(|i| ((i * 5 % 11) as f32 - 5.0) / 8.0)
        .collect();
    let dy: Vec<f32> = (0..rows * co)
        .map(|i| ((i * 3 % 7) as f32 - 3.0) / 4.0)
        .collect();
    let (mut col, mut y, mut dw) = (Vec::new(), vec![0f32; rows * co], vec![0f32; co * cw]);
    g.fill(&x, &mut col);
    let isas = Isa::available();
    let mut s = String::new();
    let _ = write!(s, "{:<34}", format!("conv 3x3 {rows}x{co}x{cw} GFLOP/s"));
    for i in &isas {
        let _ = write!(s, "{:>13}", i.name());
    }
    s.push('\n');
    type Row<'a> = (
        &'a str,
        Box<dyn Fn(Isa, &mut Vec<f32>, &mut [f32], &mut [f32]) + 'a>,
    );
    let rows_: [Row; 4] = [
        (
            "forward, im2col built",
            Box::new(|isa, col, y, _| {
                g.fill(&x, col);
                gemm(
                    isa,
                    Trans::N,
                    Trans::T,
                    rows,
                    co,
                    cw,
                    col,
                    cw,
                    &w,
                    cw,
                    y,
                    co,
                    false,
                );
            }),
        ),
        (
            "forward, as run",
            Box::new(|isa, _, y, _| super::conv::col_times_wt(isa, &g, &x, &w, co, y, false)),
        ),
        (
            "weight gradient, im2col built",
            Box::new(|isa, col, _, dw| {
                gemm(
                    isa,
                    Trans::T,
                    Trans::N,
                    co,
                    cw,
                    rows,
                    &dy,
                    co,
                    col,
                    cw,
                    dw,
                    cw,
                    false,
                );
            }),
        ),
        (
            "weight gradient, as run",
            Box::new(|isa, _, _, dw| super::conv::dyt_times_col(isa, &g, &dy, co, &x, dw, false)),
        ),
    ];
    for (name, f) in &rows_ {
        let _ = write!(s, "{name:<34}");
        for &isa in &isas {
            let t = best_seconds(per_case, || f(isa, &mut col, &mut y, &mut dw));
            let _ = write!(s, "{:>13.1}", flops / t / 1e9);
        }
        s.push('\n');
    }
    let implicit: Vec<&str> = isas
        .iter()
        .filter(|&&i| g.implicit(i))
        .map(|i| i.name())
        .collect();
    let _ = writeln!(
        s,
        "implicit im2col (\"as run\" reads the images): {}",
        if implicit.is_empty() {
            "none here".to_string()
        } else {
            implicit.join(", ")
        }
    );
    s
}

/// The tile unit's `tdpbf16ps` rate on registers only (four accumulators, no loads), in
/// GFLOP/s of one core; `None` without AMX.
pub fn amx_peak_gflops() -> Option<f64> {
    #[cfg(all(target_arch = "x86_64", target_os = "linux"))]
    if Isa::available().contains(&Isa::Amx) {
        let iters = 200_000;
        let mut best = f64::INFINITY;
        let origin = Instant::now();
        for _ in 0..5 {
            let t = thread_seconds(origin);
            // SAFETY: Amx is available: the CPU has it and the process has the tile state.
            unsafe { super::amx::peak_loop(iters) };
            best = best.min(thread_seconds(origin) - t);
        }
        // four tdpbf16ps of 16 x 16 x 32 multiply-adds per iteration
        return Some(iters as f64 * 4.0 * 16.0 * 16.0 * 32.0 * 2.0 / best / 1e9);
    }
    None
}

/// A table of GFLOP/s per shape (rows) and available path (columns), each timed for about
/// `per_case`, and the AMX register peak.
pub fn report_with(per_case: Duration) -> String {
    let isas = Isa::available();
    let peak = amx_peak_gflops();
    let mut s = String::new();
    let _ = write!(s, "{:<22}", "GFLOP/s (1 core)");
    for i in &isas {
        let _ = write!(s, "{:>13}", i.name());
    }
    if peak.is_some() {
        let _ = write!(s, "{:>11}", "amx/peak");
    }
    s.push('\n');
    for case in SHAPES {
        let _ = write!(s, "{:<22}", case.name);
        let mut amx = None;
        for &isa in &isas {
            let g = time_case(isa, case, per_case);
            if isa == Isa::Amx {
                amx = Some(g);
            }
            let _ = write!(s, "{g:>13.1}");
        }
        if let (Some(p), Some(g)) = (peak, amx) {
            let _ = write!(s, "{:>10.1}%", 100.0 * g / p);
        }
        s.push('\n');
    }
    if let Some(p) = peak {
        let _ = writeln!(
            s,
            "AMX register peak (tdpbf16ps, 4 accumulators): {p:.0} GFLOP/s"
        );
    }
    s
}

/// [`report_with`] and [`conv_report`] at 0.3 s per shape and path.
pub fn report() -> String {
    let per_case = Duration::from_millis(300);
    report_with(per_case) + "\n" + &conv_report(per_case)
}
