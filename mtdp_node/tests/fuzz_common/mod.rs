//! The stable-Rust fuzz harness (issue 14), shared by `examples/fuzz.rs` (long runs) and
//! `tests/fuzz_smoke.rs` (10 000 inputs per target in `cargo test`).
//!
//! A plain mutation fuzzer: no nightly, no cargo-fuzz, no coverage instrumentation. Every target
//! starts from a small corpus of *valid* inputs built in code or read from the committed
//! fixtures ([`targets`]), mutates them with a seeded RNG ([`Mutator`]: bit flips, byte sets,
//! `0xff` runs, truncation, deletion, insertion, chunk repetition, splicing, length fields
//! overwritten with huge `u32` / `u64` values, dictionary tokens, numbers in text replaced by
//! extreme ones) and feeds each input to the project's own parsing entry point under
//! [`std::panic::catch_unwind`]. Inputs the target accepts may join the corpus, a cheap stand-in
//! for coverage feedback. What counts as a failure of one input:
//!
//! - a panic (the input is saved as `<out>/<target>/crash-<n>.bin`, the message printed);
//! - taking more than [`HANG_MS`], twice in a row (saved as `hang-<n>.bin`; a slow input is
//!   timed again, so that a stall of a busy machine is not taken for a hang); an input still
//!   running after [`ABORT_HANG`] is saved by a watchdog thread, which then ends the process
//!   (exit 70);
//! - one allocation request larger than [`MAX_ALLOC`] (1 GiB), seen by the counting global
//!   allocator below (saved as `alloc-<n>.bin`); a request above [`ABORT_ALLOC`] is not even
//!   tried: the input is saved as `alloc-abort.bin` and the allocation fails, which aborts.
//!
//! Only allocations of the thread that runs the input are counted (the targets are
//! single-threaded parsers). Overflow checks are on in the dev profile only: `cargo test` and
//! `cargo run --example fuzz` without `--release` also catch arithmetic overflows.

#![allow(dead_code)] // the example and the test each use a part of it

pub mod targets;

use std::alloc::{GlobalAlloc, Layout, System};
use std::cell::{Cell, RefCell};
use std::io::Write;
use std::panic::{catch_unwind, AssertUnwindSafe};
use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
use std::sync::{Arc, Mutex, Once};
use std::time::{Duration, Instant};

use rand::rngs::StdRng;
use rand::{Rng, SeedableRng};

/// The largest single allocation one input may request (1 GiB).
pub const MAX_ALLOC: usize = 1 << 30;
/// Requests above this are refused (after saving the input): the process aborts.
pub const ABORT_ALLOC: usize = 8 << 30;
/// An input that takes longer than this is a hang.
pub const HANG_MS: f64 = 1000.0;
/// An input still running after this long is saved and the process ends.
pub const ABORT_HANG: Duration = Duration::from_secs(30);

// ------------------------------------------------------------------------------------------
// The counting allocator.

/// `System`, plus a per-thread record of the largest request made while an input runs.
pub struct CountingAlloc;

#[global_allocator]
static ALLOC: CountingAlloc = CountingAlloc;

thread_local! {
    /// Whether this thread is running a fuzz input (its requests are recorded).
    static TRACKING: Cell<bool> = const { Cell::new(false) };
    /// The largest request since the input started.
    static MAX_REQUEST: Cell<usize> = const { Cell::new(0) };
    /// Set while the allocator itself saves an input (its own allocations are not checked).
    static IN_ALLOC_DUMP: Cell<bool> = const { Cell::new(false) };
    /// Set while an input runs: panics are recorded instead of printed.
    static IN_INPUT: Cell<bool> = const { Cell::new(false) };
    /// The message and location of the last panic of an input.
    static LAST_PANIC: RefCell<Option<String>> = const { RefCell::new(None) };
    /// The run in progress on this thread (for the allocator's abort path).
    static CURRENT: RefCell<Option<Arc<Running>>> = const { RefCell::new(None) };
}

/// Records a request of `size` bytes; false when it must be refused.
fn note_request(size: usize) -> bool {
    if !TRACKING.try_with(Cell::get).unwrap_or(false) {
        return true;
    }
    let _ = MAX_REQUEST.try_with(|m| {
        if size > m.get() {
            m.set(size)
        }
    });
    if size <= ABORT_ALLOC {
        return true;
    }
    if IN_ALLOC_DUMP.try_with(|d| d.replace(true)) == Ok(false) {
        let _ = CURRENT.try_with(|c| {
            if let Some(run) = c.try_borrow().ok().as_deref().and_then(Option::as_ref) {
                let path = run.save("alloc-abort");
                eprintln!(
                    "fuzz: target {} input #{} requests {size} bytes in one allocation \
                     (> {ABORT_ALLOC}): saved as {}; the request is refused (an infallible \
                     allocation then aborts the process)",
                    run.name,
                    run.index.load(Ordering::Relaxed),
                    path.display()
                );
            }
        });
        let _ = IN_ALLOC_DUMP.try_with(|d| d.set(false));
    }
    false
}

// SAFETY: every method forwards its arguments unchanged to `System`, which upholds the
// `GlobalAlloc` contract; the only addition is a request-size record in thread-local `Cell`s
// (const-initialised, no destructor: touching them never allocates) and, for requests that
// are refused, a null return, which `GlobalAlloc::alloc` allows.
unsafe impl GlobalAlloc for CountingAlloc {
    unsafe fn alloc(&self, layout: Layout) -> *mut u8 {
        if !note_request(layout.size()) {
            return std::ptr::null_mut();
        }
        // SAFETY: the caller's contract for `alloc` is passed on unchanged.
        unsafe { System.alloc(layout) }
    }

    unsafe fn alloc_zeroed(&self, layout: Layout) -> *mut u8 {
        if !note_request(layout.size()) {
            return std::ptr::null_mut();
        }
        // SAFETY: as for `alloc`.
        unsafe { System.alloc_zeroed(layout) }
    }

    unsafe fn dealloc(&self, ptr: *mut u8, layout: Layout) {
        // SAFETY: `ptr` was allocated by `System` with `layout` (every allocation goes there).
        unsafe { System.dealloc(ptr, layout) }
    }

    unsafe fn realloc(&self, ptr: *mut u8, layout: Layout, new_size: usize) -> *mut u8 {
        if !note_request(new_size) {
            return std::ptr::null_mut();
        }
        // SAFETY: `ptr` / `layout` come from `System` (see `dealloc`); the rest is the caller's.
        unsafe { System.realloc(ptr, layout, new_size) }
    }
}

// ------------------------------------------------------------------------------------------
// Panics, RSS.

/// Installs (once) a panic hook that records panics of fuzz inputs instead of printing them;
/// other panics (failed test assertions) go to the previous hook.
fn install_panic_hook() {
    static ONCE: Once = Once::new();
    ONCE.call_once(|| {
        let prev = std::panic::take_hook();
        std::panic::set_hook(Box::new(move |info| {
            if IN_INPUT.try_with(Cell::get).unwrap_or(false) {
                let msg = if let Some(s) = info.payload().downcast_ref::<&str>() {
                    (*s).to_string()
                } else if let Some(s) = info.payload().downcast_ref::<String>() {
                    s.clone()
                } else {
                    "<non-string panic payload>".to_string()
                };
                let at = info
                    .location()
                    .map(|l| format!(" at {}:{}:{}", l.file(), l.line(), l.column()))
                    .unwrap_or_default();
                let _ = LAST_PANIC.try_with(|p| *p.borrow_mut() = Some(format!("{msg}{at}")));
            } else {
                prev(info)
            }
        }));
    });
}

/// The process's peak resident set size (`VmHWM`), in MiB.
pub fn peak_rss_mib() -> f64 {
    let status = std::fs::read_to_string("/proc/self/status").unwrap_or_default();
    status
        .lines()
        .find_map(|l| l.strip_prefix("VmHWM:"))
        .and_then(|v| v.trim().trim_end_matches("kB").trim().parse::<f64>().ok())
        .map(|kb| kb / 1024.0)
        .unwrap_or(f64::NAN)
}

/// Resets the peak RSS to the current RSS (Linux: `5` into `/proc/self/clear_refs`).
pub fn reset_peak_rss() {
    let _ = std::fs::write("/proc/self/clear_refs", "5");
}

// ------------------------------------------------------------------------------------------
// Targets and runs.

/// One fuzz target: seeds, mutation hints and the function under test.
pub struct Target {
    pub name: &'static str,
    /// Valid inputs the mutations start from (run once unmutated first).
    pub seeds: Vec<Vec<u8>>,
    /// Tokens the mutator inserts (keywords, delimiters, opcodes).
    pub dict: Vec<Vec<u8>>,
    /// Mutated inputs are cut to this length.
    pub max_len: usize,
    /// Text input: random bytes are mostly printable ASCII, numbers get replaced.
    pub text: bool,
    /// Inputs for `cargo test` (default 10 000); lower only for slow targets, with a reason.
    pub smoke_iters: u64,
    /// A format-aware mutation, used for a third of the inputs when set (e.g. numbers of a
    /// pickle re-encoded, the JSON header of a safetensors file edited as text).
    pub custom: Option<CustomMutation>,
    /// Runs one input; `true` when the target accepted it (it may then join the corpus).
    pub run: RunFn,
}

/// See [`Target::run`].
pub type RunFn = Box<dyn Fn(&[u8]) -> bool>;

/// See [`Target::custom`]: edits `data` in place.
pub type CustomMutation = fn(data: &mut Vec<u8>, rng: &mut StdRng);

/// How to run.
#[derive(Clone, Debug)]
pub struct RunOptions {
    pub iters: u64,
    pub seed: u64,
    /// Failing inputs go to `<out>/<target>/`.
    pub out: PathBuf,
    /// Reset the peak RSS before the target (only meaningful with one target at a time).
    pub reset_peak_rss: bool,
    /// Panic messages printed per target (all are counted).
    pub print_panics: usize,
    /// Save the slowest input as `<out>/<target>/slowest-0.bin`.
    pub save_slowest: bool,
}

impl RunOptions {
    pub fn new(iters: u64, seed: u64, out: PathBuf) -> Self {
        Self {
            iters,
            seed,
            out,
            reset_peak_rss: true,
            print_panics: 10,
            save_slowest: false,
        }
    }
}

/// What a run of one target found.
#[derive(Clone, Debug, Default)]
pub struct Report {
    pub name: String,
    pub inputs: u64,
    /// Inputs the target accepted (parsed without error).
    pub accepted: u64,
    pub panics: u64,
    pub hangs: u64,
    /// Inputs with one allocation request over [`MAX_ALLOC`].
    pub big_allocs: u64,
    pub max_input_ms: f64,
    pub max_alloc_bytes: usize,
    pub peak_rss_mib: f64,
    pub wall_s: f64,
    /// The distinct panic messages (with the saved input), at most 20.
    pub failures: Vec<String>,
}

impl Report {
    /// No panic, no hang, no allocation over 1 GiB.
    pub fn ok(&self) -> bool {
        self.panics == 0 && self.hangs == 0 && self.big_allocs == 0
    }

    /// The one-line summary (`target=... inputs=... panics=... max_input_ms=...
    /// peak_rss_mib=...`, then the other counts).
    pub fn line(&self) -> String {
        format!(
            "target={} inputs={} panics={} max_input_ms={:.3} peak_rss_mib={:.1} hangs={} \
             allocs_over_1gib={} max_alloc_mib={:.3} accepted={} wall_s={:.1}",
            self.name,
            self.inputs,
            self.panics,
            self.max_input_ms,
            self.peak_rss_mib,
            self.hangs,
            self.big_allocs,
            self.max_alloc_bytes as f64 / (1 << 20) as f64,
            self.accepted,
            self.wall_s
        )
    }
}

/// State of a run that the watchdog and the allocator's abort path read.
pub struct Running {
    name: &'static str,
    dir: PathBuf,
    /// A copy of the input being run.
    input: Mutex<Vec<u8>>,
    index: AtomicU64,
    /// When the current input started (ns since `epoch`); 0 when idle.
    started_ns: AtomicU64,
    epoch: Instant,
    stop: AtomicBool,
}

impl Running {
    /// Saves the current input as `<dir>/<stem>.bin`.
    fn save(&self, stem: &str) -> PathBuf {
        let path = self.dir.join(format!("{stem}.bin"));
        let _ = std::fs::create_dir_all(&self.dir);
        let data = match self.input.try_lock() {
            Ok(d) => d.clone(),
            Err(_) => vec![],
        };
        let _ = std::fs::write(&path, data);
        path
    }

    fn now_ns(&self) -> u64 {
        self.epoch.elapsed().as_nanos().max(1) as u64
    }
}

/// Saves `data` as `<dir>/<kind>-<n>.bin`.
fn save_input(dir: &Path, kind: &str, n: u64, data: &[u8]) -> PathBuf {
    let _ = std::fs::create_dir_all(dir);
    let path = dir.join(format!("{kind}-{n}.bin"));
    let _ = std::fs::write(&path, data);
    path
}

fn name_hash(name: &str) -> u64 {
    // FNV-1a: a stable per-target seed offset
    name.bytes().fold(0xcbf2_9ce4_8422_2325u64, |h, b| {
        (h ^ b as u64).wrapping_mul(0x0100_0000_01b3)
    })
}

/// Runs `opts.iters` inputs of `t` (its seeds first, then mutations).
pub fn run_target(t: &Target, opts: &RunOptions) -> Report {
    install_panic_hook();
    if opts.reset_peak_rss {
        reset_peak_rss();
    }
    let dir = opts.out.join(t.name);
    let running = Arc::new(Running {
        name: t.name,
        dir: dir.clone(),
        input: Mutex::new(Vec::new()),
        index: AtomicU64::new(0),
        started_ns: AtomicU64::new(0),
        epoch: Instant::now(),
        stop: AtomicBool::new(false),
    });
    CURRENT.with(|c| *c.borrow_mut() = Some(running.clone()));
    let watchdog = {
        let run = running.clone();
        std::thread::spawn(move || {
            while !run.stop.load(Ordering::Relaxed) {
                std::thread::sleep(Duration::from_millis(100));
                let s = run.started_ns.load(Ordering::Relaxed);
                if s != 0 && run.now_ns().saturating_sub(s) > ABORT_HANG.as_nanos() as u64 {
                    let path = run.save("hang-abort");
                    eprintln!(
                        "fuzz: target {} input #{} has run for over {:?} (a hang): saved as {}",
                        run.name,
                        run.index.load(Ordering::Relaxed),
                        ABORT_HANG,
                        path.display()
                    );
                    std::process::exit(70);
                }
            }
        })
    };

    let wall = Instant::now();
    let mut rep = Report {
        name: t.name.to_string(),
        ..Default::default()
    };
    let mut rng = StdRng::seed_from_u64(opts.seed ^ name_hash(t.name));
    let mutator = Mutator {
        dict: &t.dict,
        max_len: t.max_len,
        text: t.text,
        custom: t.custom,
    };
    let mut corpus: Vec<Vec<u8>> = t.seeds.clone();
    let seed_bytes: usize = t.seeds.iter().map(Vec::len).sum::<usize>().max(1);
    // accepted inputs kept as extra seeds: up to 256, and about 64 MiB
    let extra_cap = ((64usize << 20) / (seed_bytes / t.seeds.len().max(1) + 1)).clamp(4, 256);
    let mut extra = 0usize;
    let mut seen_panics: Vec<String> = vec![];
    let mut slowest: Vec<u8> = vec![];
    for i in 0..opts.iters {
        let input = if (i as usize) < t.seeds.len() {
            t.seeds[i as usize].clone()
        } else {
            mutator.mutate(&corpus, &mut rng)
        };
        {
            let mut cur = running.input.lock().unwrap_or_else(|e| e.into_inner());
            cur.clear();
            cur.extend_from_slice(&input);
        }
        running.index.store(i, Ordering::Relaxed);
        running
            .started_ns
            .store(running.now_ns(), Ordering::Relaxed);
        MAX_REQUEST.with(|m| m.set(0));
        IN_INPUT.with(|f| f.set(true));
        TRACKING.with(|f| f.set(true));
        let t0 = Instant::now();
        let result = catch_unwind(AssertUnwindSafe(|| (t.run)(&input)));
        let dt = t0.elapsed();
        TRACKING.with(|f| f.set(false));
        IN_INPUT.with(|f| f.set(false));
        running.started_ns.store(0, Ordering::Relaxed);
        let max_req = MAX_REQUEST.with(Cell::get);

        rep.inputs += 1;
        let mut ms = dt.as_secs_f64() * 1e3;
        if ms > HANG_MS && result.is_ok() {
            // a slow input is timed once more: a stall of the machine is not a hang
            let t1 = Instant::now();
            let again = catch_unwind(AssertUnwindSafe(|| (t.run)(&input)));
            ms = ms.min(t1.elapsed().as_secs_f64() * 1e3);
            drop(again);
        }
        if ms > rep.max_input_ms {
            rep.max_input_ms = ms;
            slowest.clone_from(&input);
        }
        rep.max_alloc_bytes = rep.max_alloc_bytes.max(max_req);
        match result {
            Ok(accepted) => {
                if accepted {
                    rep.accepted += 1;
                    if i as usize >= t.seeds.len() && rng.gen_ratio(1, 8) {
                        if extra < extra_cap {
                            corpus.push(input.clone());
                            extra += 1;
                        } else {
                            let k = t.seeds.len() + rng.gen_range(0..extra);
                            corpus[k] = input.clone();
                        }
                    }
                }
            }
            Err(_) => {
                rep.panics += 1;
                let msg = LAST_PANIC
                    .with(|p| p.borrow_mut().take())
                    .unwrap_or_else(|| "<no message>".into());
                let path = save_input(&dir, "crash", rep.panics, &input);
                if (rep.panics as usize) <= opts.print_panics {
                    eprintln!(
                        "fuzz: target {} input #{i} panicked: {msg} (input saved as {})",
                        t.name,
                        path.display()
                    );
                }
                // group by message without the location's column
                if !seen_panics.contains(&msg) && seen_panics.len() < 20 {
                    seen_panics.push(msg.clone());
                    rep.failures
                        .push(format!("panic: {msg} ({})", path.display()));
                }
            }
        }
        if ms > HANG_MS {
            rep.hangs += 1;
            let path = save_input(&dir, "hang", rep.hangs, &input);
            eprintln!(
                "fuzz: target {} input #{i} took {ms:.0} ms (> {HANG_MS} ms): saved as {}",
                t.name,
                path.display()
            );
            if rep.failures.len() < 40 {
                rep.failures
                    .push(format!("hang: {ms:.0} ms ({})", path.display()));
            }
        }
        if max_req > MAX_ALLOC {
            rep.big_allocs += 1;
            let path = save_input(&dir, "alloc", rep.big_allocs, &input);
            eprintln!(
                "fuzz: target {} input #{i} requested {max_req} bytes in one allocation \
                 (> 1 GiB): saved as {}",
                t.name,
                path.display()
            );
            if rep.failures.len() < 40 {
                rep.failures.push(format!(
                    "allocation of {max_req} bytes ({})",
                    path.display()
                ));
            }
        }
    }
    if opts.save_slowest {
        save_input(&dir, "slowest", 0, &slowest);
    }
    running.stop.store(true, Ordering::Relaxed);
    let _ = watchdog.join();
    CURRENT.with(|c| *c.borrow_mut() = None);
    rep.wall_s = wall.elapsed().as_secs_f64();
    rep.peak_rss_mib = peak_rss_mib();
    let _ = std::io::stderr().flush();
    rep
}

/// Runs the saved input `file` once through `t` (panics, time and allocations recorded as in
/// [`run_target`]; nothing is saved).
pub fn replay(t: &mut Target, file: &Path) -> Result<Report, String> {
    let data = std::fs::read(file).map_err(|e| e.to_string())?;
    let seeds = std::mem::replace(&mut t.seeds, vec![data]);
    let tmp = std::env::temp_dir().join(format!("mtdp_fuzz_replay_{}", std::process::id()));
    let mut opts = RunOptions::new(1, 0, tmp.clone());
    opts.print_panics = 1;
    let rep = run_target(t, &opts);
    t.seeds = seeds;
    let _ = std::fs::remove_dir_all(&tmp);
    Ok(rep)
}

// ------------------------------------------------------------------------------------------
// Mutations.

/// 32-bit values written over length fields.
const INTERESTING_32: &[u32] = &[
    0xffff_ffff,
    0x7fff_ffff,
    0x8000_0000,
    0x4000_0000,
    0x1000_0000,
    0x0100_0000,
    0x0001_0000,
    0x0000_ffff,
    0x0000_8000,
    0x0000_0100,
    0xff,
    0x80,
    0x7f,
    2,
    1,
    0,
];

/// 64-bit values (pickle `BINUNICODE8` / `FRAME`, the safetensors header length).
const INTERESTING_64: &[u64] = &[
    u64::MAX,
    i64::MAX as u64,
    1 << 63,
    1 << 40,
    1 << 32,
    0xffff_ffff,
    1 << 30,
    1 << 20,
    0,
];

/// Numbers written over numbers in text inputs.
const INTERESTING_NUMBERS: &[&str] = &[
    "18446744073709551615",
    "18446744073709551616",
    "9223372036854775807",
    "-9223372036854775808",
    "4294967295",
    "4294967296",
    "2147483647",
    "1073741824",
    "65536",
    "-1",
    "0",
    "1",
    "-0.0",
    "1e308",
    "1e309",
    "-1e309",
    "NaN",
    ".nan",
    ".inf",
    "-.inf",
    "0.000000000000000000001",
    "99999999999999999999999999999999",
];

/// Mutates corpus entries (see the module docs for the operators).
pub struct Mutator<'a> {
    pub dict: &'a [Vec<u8>],
    pub max_len: usize,
    pub text: bool,
    pub custom: Option<CustomMutation>,
}

impl Mutator<'_> {
    /// One new input: a random corpus entry with 1 to 8 stacked mutations (format-aware ones
    /// for a third of the inputs, when the target has them).
    pub fn mutate(&self, corpus: &[Vec<u8>], rng: &mut StdRng) -> Vec<u8> {
        let mut d = corpus[rng.gen_range(0..corpus.len())].clone();
        let rounds = [1, 1, 1, 1, 2, 2, 3, 4, 6, 8][rng.gen_range(0..10)];
        match self.custom {
            Some(custom) if rng.gen_ratio(1, 3) => {
                for _ in 0..rounds {
                    custom(&mut d, rng);
                }
            }
            _ => {
                for _ in 0..rounds {
                    self.once(&mut d, corpus, rng);
                }
            }
        }
        d.truncate(self.max_len);
        d
    }

    /// Mutates `d` as text with `dict` (for format-aware mutations of embedded text).
    pub fn mutate_text(d: &mut Vec<u8>, dict: &[Vec<u8>], rng: &mut StdRng) {
        let m = Mutator {
            dict,
            max_len: usize::MAX,
            text: true,
            custom: None,
        };
        let corpus = [d.clone()];
        let rounds = [1, 1, 1, 2, 3, 4][rng.gen_range(0..6)];
        for _ in 0..rounds {
            m.once(d, &corpus, rng);
        }
    }

    fn random_byte(&self, rng: &mut StdRng) -> u8 {
        if self.text && rng.gen_ratio(3, 4) {
            let printable = b" \n\t:-_/*~[]{},.'\"#&!|>0123456789abcdefxyz";
            printable[rng.gen_range(0..printable.len())]
        } else {
            rng.gen()
        }
    }

    fn pos(d: &[u8], rng: &mut StdRng) -> usize {
        rng.gen_range(0..=d.len())
    }

    fn once(&self, d: &mut Vec<u8>, corpus: &[Vec<u8>], rng: &mut StdRng) {
        let len = d.len();
        match rng.gen_range(0..15) {
            0 if len > 0 => {
                let i = rng.gen_range(0..len);
                d[i] ^= 1 << rng.gen_range(0..8);
            }
            1 if len > 0 => {
                let i = rng.gen_range(0..len);
                d[i] = self.random_byte(rng);
            }
            2 if len > 0 => {
                let i = rng.gen_range(0..len);
                d[i] = [0u8, 0xff, 0x7f, 0x80, 1, b'\n', b':'][rng.gen_range(0..7)];
            }
            3 => {
                // a run of 0xff (or 0x00)
                let i = Self::pos(d, rng);
                let n = rng.gen_range(1..=16);
                let b = if rng.gen_ratio(3, 4) { 0xff } else { 0 };
                for k in i..i + n {
                    if k < d.len() {
                        d[k] = b;
                    } else {
                        d.push(b);
                    }
                }
            }
            4 => {
                let i = Self::pos(d, rng);
                d.truncate(i);
            }
            5 if len > 0 => {
                let i = rng.gen_range(0..len);
                let n = rng.gen_range(1..=(len - i).min(64));
                d.drain(i..i + n);
            }
            6 => {
                let i = Self::pos(d, rng);
                let n = rng.gen_range(1..=16);
                let bytes: Vec<u8> = (0..n).map(|_| self.random_byte(rng)).collect();
                d.splice(i..i, bytes);
            }
            7 if len > 0 => {
                // repeat a chunk (deep nesting, long runs of one token)
                let i = rng.gen_range(0..len);
                let n = rng.gen_range(1..=(len - i).min(32));
                let k = rng.gen_range(1..=64);
                let chunk = d[i..i + n].to_vec();
                let rep: Vec<u8> = chunk.iter().copied().cycle().take(n * k).collect();
                d.splice(i..i, rep);
            }
            8 => {
                // splice from another corpus entry (insert or overwrite)
                let other = &corpus[rng.gen_range(0..corpus.len())];
                if !other.is_empty() {
                    let a = rng.gen_range(0..other.len());
                    let n = rng.gen_range(1..=(other.len() - a).min(256));
                    let chunk = &other[a..a + n];
                    let i = Self::pos(d, rng);
                    if rng.gen() {
                        d.splice(i..i, chunk.iter().copied());
                    } else {
                        let end = (i + n).min(d.len());
                        d.splice(i..end, chunk.iter().copied());
                    }
                }
            }
            9 if len >= 4 => {
                // a length field: u32 at an aligned (or any) offset, little or big endian
                let mut i = rng.gen_range(0..=len - 4);
                if rng.gen() {
                    i &= !3;
                }
                let v = if rng.gen_ratio(1, 6) {
                    (len as u32)
                        .wrapping_add(rng.gen_range(0..3))
                        .wrapping_sub(1)
                } else {
                    INTERESTING_32[rng.gen_range(0..INTERESTING_32.len())]
                };
                let b = if rng.gen_ratio(3, 4) {
                    v.to_le_bytes()
                } else {
                    v.to_be_bytes()
                };
                d[i..i + 4].copy_from_slice(&b);
            }
            10 if len >= 8 => {
                let mut i = rng.gen_range(0..=len - 8);
                if rng.gen() {
                    i &= !7;
                }
                let v = INTERESTING_64[rng.gen_range(0..INTERESTING_64.len())];
                d[i..i + 8].copy_from_slice(&v.to_le_bytes());
            }
            11 | 12 if !self.dict.is_empty() => {
                // a dictionary token, inserted (sometimes many times) or written over
                let tok = &self.dict[rng.gen_range(0..self.dict.len())];
                let i = Self::pos(d, rng);
                let k = if rng.gen_ratio(1, 4) {
                    rng.gen_range(2..=40)
                } else {
                    1
                };
                let rep: Vec<u8> = tok.iter().copied().cycle().take(tok.len() * k).collect();
                if rng.gen_ratio(3, 4) {
                    d.splice(i..i, rep);
                } else {
                    let end = (i + rep.len()).min(d.len());
                    d.splice(i..end, rep);
                }
            }
            13 if self.text => {
                // a number in the text replaced by an extreme one
                let starts: Vec<usize> = (0..len)
                    .filter(|&i| d[i].is_ascii_digit() && (i == 0 || !d[i - 1].is_ascii_digit()))
                    .collect();
                if !starts.is_empty() {
                    let s = starts[rng.gen_range(0..starts.len())];
                    let mut e = s;
                    while e < len && (d[e].is_ascii_digit() || d[e] == b'.') {
                        e += 1;
                    }
                    let num = INTERESTING_NUMBERS[rng.gen_range(0..INTERESTING_NUMBERS.len())];
                    d.splice(s..e, num.bytes());
                }
            }
            _ if len > 0 => {
                // arithmetic on a byte or a little-endian u32
                let delta = rng.gen_range(1..=35u32);
                if len >= 4 && rng.gen() {
                    let i = rng.gen_range(0..=len - 4);
                    let mut b = [0u8; 4];
                    b.copy_from_slice(&d[i..i + 4]);
                    let v = u32::from_le_bytes(b);
                    let v = if rng.gen() {
                        v.wrapping_add(delta)
                    } else {
                        v.wrapping_sub(delta)
                    };
                    d[i..i + 4].copy_from_slice(&v.to_le_bytes());
                } else {
                    let i = rng.gen_range(0..len);
                    d[i] = if rng.gen() {
                        d[i].wrapping_add(delta as u8)
                    } else {
                        d[i].wrapping_sub(delta as u8)
                    };
                }
            }
            _ => {
                let i = Self::pos(d, rng);
                d.insert(i, self.random_byte(rng));
            }
        }
    }
}
