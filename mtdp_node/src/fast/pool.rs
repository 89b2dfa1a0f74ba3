//! A tiny fork-join pool for the fast path's dense layers.
//!
//! A denoising step runs about a hundred small matrix products of a few microseconds each, so
//! handing work to another thread must cost far less than that. A round splits the work into
//! parts that every thread, the caller included, claims one at a time from a shared counter:
//! when a worker is slow to wake (another process holds its core) the caller simply does its
//! parts too, so an oversubscribed machine degrades to single-threaded speed instead of
//! waiting on the scheduler. Workers spin briefly between rounds and park when idle (about
//! 50 us), so an idle node costs no CPU. `threads = 1` runs everything inline.

use std::sync::atomic::{AtomicBool, AtomicU64, AtomicUsize, Ordering};
use std::sync::{Arc, Mutex};
use std::thread::JoinHandle;
use std::time::{Duration, Instant};

/// The job of one round: called once per part index.
type Job = dyn Fn(usize) + Sync;

#[derive(Clone, Copy)]
struct JobPtr(*const Job);
// SAFETY: the pointee is `Sync`, and `Pool::run` keeps it alive while any part may run (it
// waits until every claimed part is done).
unsafe impl Send for JobPtr {}

struct Shared {
    /// `epoch << 32 | next unclaimed part` of the current round.
    state: AtomicU64,
    /// Parts finished in the current round.
    done: AtomicUsize,
    /// The current round: (epoch, job, parts).
    job: Mutex<Option<(u64, JobPtr, usize)>>,
    quit: AtomicBool,
    /// Set while the caller is parked waiting for `done`.
    waiting: AtomicBool,
    caller: Mutex<Option<std::thread::Thread>>,
}

impl Shared {
    /// Claims the next part of round `epoch`, if any is left.
    fn claim(&self, epoch: u64, parts: usize) -> Option<usize> {
        let mut s = self.state.load(Ordering::Acquire);
        loop {
            let part = (s & 0xffff_ffff) as usize;
            if s >> 32 != epoch || part >= parts {
                return None;
            }
            match self
                .state
                .compare_exchange_weak(s, s + 1, Ordering::AcqRel, Ordering::Acquire)
            {
                Ok(_) => return Some(part),
                Err(now) => s = now,
            }
        }
    }

    /// Runs parts of round `epoch` until none is left.
    fn work(&self, epoch: u64, job: &(dyn Fn(usize) + Sync + '_), parts: usize) {
        while let Some(p) = self.claim(epoch, parts) {
            let _ = std::panic::catch_unwind(std::panic::AssertUnwindSafe(|| job(p)));
            self.done.fetch_add(1, Ordering::SeqCst);
            if self.waiting.load(Ordering::SeqCst) {
                if let Some(t) = self
                    .caller
                    .lock()
                    .unwrap_or_else(|e| e.into_inner())
                    .as_ref()
                {
                    t.unpark();
                }
            }
        }
    }
}

/// The pool: `threads - 1` workers plus the calling thread.
pub struct Pool {
    shared: Arc<Shared>,
    /// The dense-layer kernels the pool's rounds run.
    isa: super::KernelIsa,
    workers: Vec<JoinHandle<()>>,
    /// Serialises rounds (one policy may be shared by several threads) and counts epochs.
    round: Mutex<u64>,
}

const SPIN_FOR: Duration = Duration::from_micros(50);
/// Spins of the caller before it parks.
const CALLER_SPINS: u32 = 4000;

impl Pool {
    /// A pool of `threads` (at least 1) threads in all.
    pub fn new(threads: usize) -> Self {
        let shared = Arc::new(Shared {
            state: AtomicU64::new(0),
            done: AtomicUsize::new(0),
            job: Mutex::new(None),
            quit: AtomicBool::new(false),
            waiting: AtomicBool::new(false),
            caller: Mutex::new(None),
        });
        let workers = (1..threads.max(1))
            .map(|i| {
                let s = shared.clone();
                std::thread::Builder::new()
                    .name(format!("mtdp-fast-{i}"))
                    .spawn(move || worker(s))
                    .ok()
            })
            .collect::<Option<Vec<_>>>()
            .unwrap_or_default();
        Self {
            shared,
            isa: super::KernelIsa::detect(),
            workers,
            round: Mutex::new(0),
        }
    }

    /// The same pool running the kernels `want` chooses ([`super::KernelIsa::choose`]).
    pub fn with_kernels(mut self, want: Option<super::KernelIsa>) -> Self {
        self.isa = super::KernelIsa::choose(want);
        self
    }

    /// The dense-layer kernels.
    pub fn isa(&self) -> super::KernelIsa {
        self.isa
    }

    /// Threads taking part in a round (workers that started, plus the caller).
    pub fn threads(&self) -> usize {
        self.workers.len() + 1
    }

    /// Calls `f(part)` once for every `part < parts`, spread over the pool's threads, and
    /// returns when all are done.
    pub fn run(&self, parts: usize, f: &(dyn Fn(usize) + Sync)) {
        if self.workers.is_empty() || parts <= 1 {
            (0..parts).for_each(f);
            return;
        }
        let mut epoch = self.round.lock().unwrap_or_else(|e| e.into_inner());
        *epoch = (*epoch % 0xffff_ffff) + 1; // 1..=u32::MAX: epoch 0 is the initial state
        let epoch_v = *epoch;
        let sh = &self.shared;
        // SAFETY: erases the closure's lifetime; we do not return before every claimed part
        // has finished (the `done` wait below), and no part can be claimed after that.
        let ptr: *const Job =
            unsafe { std::mem::transmute::<&(dyn Fn(usize) + Sync), &'static Job>(f) };
        {
            let mut c = sh.caller.lock().unwrap_or_else(|e| e.into_inner());
            if c.as_ref().map(|t| t.id()) != Some(std::thread::current().id()) {
                *c = Some(std::thread::current());
            }
        }
        *sh.job.lock().unwrap_or_else(|e| e.into_inner()) = Some((epoch_v, JobPtr(ptr), parts));
        sh.done.store(0, Ordering::SeqCst);
        sh.state.store(epoch_v << 32, Ordering::SeqCst);
        for w in &self.workers {
            w.thread().unpark();
        }
        sh.work(epoch_v, f, parts);
        let mut spins = 0u32;
        while sh.done.load(Ordering::Acquire) < parts {
            if spins < CALLER_SPINS {
                spins += 1;
                std::hint::spin_loop();
                continue;
            }
            sh.waiting.store(true, Ordering::SeqCst);
            if sh.done.load(Ordering::SeqCst) < parts {
                std::thread::park_timeout(Duration::from_millis(2));
            }
            sh.waiting.store(false, Ordering::SeqCst);
        }
        *sh.job.lock().unwrap_or_else(|e| e.into_inner()) = None;
    }
}

fn worker(s: Arc<Shared>) {
    let mut seen = 0u64;
    loop {
        let idle = Instant::now();
        let mut spins = 0u32;
        let epoch = loop {
            if s.quit.load(Ordering::Acquire) {
                return;
            }
            let e = s.state.load(Ordering::Acquire) >> 32;
            if e != seen {
                break e;
            }
            spins = spins.wrapping_add(1);
            if spins.is_multiple_of(256) && idle.elapsed() > SPIN_FOR {
                std::thread::park_timeout(Duration::from_millis(50));
            } else {
                std::hint::spin_loop();
            }
        };
        seen = epoch;
        let job = *s.job.lock().unwrap_or_else(|e| e.into_inner());
        if let Some((e, JobPtr(p), parts)) = job {
            if e == epoch {
                // SAFETY: a part of round `e` can only be claimed while `run` for that round
                // is still waiting, so the closure is alive whenever `work` calls it.
                s.work(e, unsafe { &*p }, parts);
            }
        }
    }
}

impl Drop for Pool {
    fn drop(&mut self) {
        self.shared.quit.store(true, Ordering::Release);
        for w in self.workers.drain(..) {
            w.thread().unpark();
            let _ = w.join();
        }
    }
}

/// Splits `0..n` into `parts` contiguous ranges whose bounds are multiples of `align`.
pub fn split(n: usize, parts: usize, part: usize, align: usize) -> (usize, usize) {
    let parts = parts.max(1);
    let chunk = n.div_ceil(parts).div_ceil(align) * align;
    let a = (part * chunk).min(n);
    let b = ((part + 1) * chunk).min(n);
    (a, b)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn every_part_runs_once_per_round() {
        for threads in [1, 2, 3] {
            let pool = Pool::new(threads);
            let hits: Vec<AtomicUsize> = (0..5).map(|_| AtomicUsize::new(0)).collect();
            for _ in 0..2000 {
                pool.run(5, &|p| {
                    hits[p].fetch_add(1, Ordering::Relaxed);
                });
            }
            for h in &hits {
                assert_eq!(h.load(Ordering::Relaxed), 2000, "{threads} threads");
            }
        }
    }

    #[test]
    fn split_covers_the_range() {
        for n in [0, 1, 7, 64, 1000] {
            let mut covered = 0;
            for p in 0..3 {
                let (a, b) = split(n, 3, p, 4);
                assert!(a <= b);
                covered += b - a;
            }
            assert_eq!(covered, n);
        }
    }
}
