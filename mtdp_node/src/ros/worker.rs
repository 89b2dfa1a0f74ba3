//! The inference thread and its receding-horizon schedule.
//!
//! Subscriptions only push converted samples into the shared [`ObsBuffer`]; this thread takes
//! the latest window, runs the [`ChunkPredictor`] and hands the chunk to a publish callback.
//! Schedule: the first chunk of an episode starts as soon as `To` observation steps are there
//! and its first action is due when it is published. Each later chunk is started so that it
//! is ready when the current one runs out (`Ta / control_rate_hz` after its first action),
//! using an estimate of the inference time (1.5 x the p90 of recent ones + 10 ms), and its
//! first action is due exactly then. A chunk finishing after that is an *overrun* (counted,
//! its stamp is its publish time). When observations are missing or stale the chain breaks
//! and restarts from the next valid window.
//!
//! All of it runs on the node's [`NodeClock`]. Under sim time a chained chunk sees the
//! observations stamped up to the moment real time would have started it (its start time, or
//! the previous chunk's publication if later), however far the clock has jumped since: a
//! lockstep simulator gets the schedule of real time. That schedule still follows the
//! *measured* inference time, so a loaded machine starts chunks earlier and shows them older
//! observations; [`Schedule::sim_inference_s`] fixes the assumed inference time in sim time
//! instead (0: every chunk sees the observation of its first action's step, diffusion_policy's
//! evaluation protocol), which makes a lockstep evaluation independent of the machine's load.

use std::collections::VecDeque;
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::Arc;
use std::time::Duration;

use parking_lot::{Condvar, Mutex};

use super::clock::NodeClock;
use super::obs_buffer::{NotReady, ObsBuffer, Window};
use super::params::Live;
use crate::diffusion::SamplerSpec;

/// The observation window in the policy's layout (flat `f32`, batch 1).
#[derive(Clone, Debug, Default)]
pub struct ObsWindow {
    /// Per camera, (To, 3, H, W).
    pub images: Vec<Vec<f32>>,
    /// (To, low-dim total).
    pub low_dim: Vec<f32>,
}

/// What one chunk is computed with (the dynamic parameters at its start).
#[derive(Clone, Debug)]
pub struct ChunkRequest {
    pub seed: u64,
    /// Ta: the rows of the chunk.
    pub n_action_steps: usize,
    pub sampler: SamplerSpec,
}

/// Computes one action chunk: `n_action_steps x action_dim` values, row-major.
pub trait ChunkPredictor: Send {
    fn predict(&mut self, obs: &ObsWindow, req: &ChunkRequest) -> anyhow::Result<Vec<f32>>;
}

/// How the sources of an observation step map to the window (sources: cameras in order, then
/// the proprio source when there is one).
#[derive(Clone, Debug)]
pub struct WindowLayout {
    pub n_cameras: usize,
    pub has_low_dim: bool,
}

impl WindowLayout {
    pub fn assemble(&self, w: &Window) -> ObsWindow {
        let mut out = ObsWindow {
            images: vec![Vec::new(); self.n_cameras],
            low_dim: Vec::new(),
        };
        for step in &w.steps {
            for (img, data) in out.images.iter_mut().zip(step) {
                img.extend_from_slice(data);
            }
            if self.has_low_dim {
                out.low_dim.extend_from_slice(&step[self.n_cameras]);
            }
        }
        out
    }
}

/// A chunk ready to publish.
#[derive(Clone, Debug)]
pub struct Chunk {
    /// ta x dim, row-major.
    pub actions: Vec<f32>,
    /// Rows (Ta) and their spacing.
    pub ta: usize,
    pub period_ns: i64,
    /// Time of the first action (ns).
    pub stamp_ns: i64,
    pub seq: u64,
}

/// Counters and latencies, read by the diagnostics.
#[derive(Clone, Debug, Default)]
pub struct Stats {
    pub chunks: u64,
    pub overruns: u64,
    pub starved: u64,
    pub predict_errors: u64,
    pub bad_outputs: u64,
    /// Safety limits: chunks with clamped values, the values clamped, chunks rejected.
    pub limit_clamped_chunks: u64,
    pub limit_clamped_values: u64,
    pub limit_rejected_chunks: u64,
    /// Inference latencies (s), last 256.
    pub inference_s: VecDeque<f64>,
    /// Newest observation received -> chunk published (s, on the node's clock: sim time
    /// under `use_sim_time`), last 256.
    pub obs_to_chunk_s: VecDeque<f64>,
    pub not_ready: Option<NotReady>,
    pub last_error: Option<String>,
}

fn push_bounded(q: &mut VecDeque<f64>, v: f64) {
    q.push_back(v);
    if q.len() > 256 {
        q.pop_front();
    }
}

/// The `p` quantile (0..=1) of `v` by nearest rank; `None` when empty.
pub fn quantile(v: &VecDeque<f64>, p: f64) -> Option<f64> {
    if v.is_empty() {
        return None;
    }
    let mut s: Vec<f64> = v.iter().copied().collect();
    s.sort_by(f64::total_cmp);
    let idx = ((p * s.len() as f64).ceil() as usize).clamp(1, s.len()) - 1;
    Some(s[idx])
}

/// State shared by the subscriptions, the worker and the diagnostics.
pub struct Shared {
    pub buffer: Mutex<ObsBuffer>,
    /// The dynamic parameters, read at the start of every chunk.
    pub live: Mutex<Live>,
    /// The loaded policy (`None`: unconfigured, the model is not in memory).
    pub predictor: Mutex<Option<Box<dyn ChunkPredictor>>>,
    /// Lifecycle state active: observations are taken and chunks published.
    pub active: AtomicBool,
    pub wake: Condvar,
    pub stats: Mutex<Stats>,
    pub shutdown: AtomicBool,
}

impl Shared {
    pub fn new(buffer: ObsBuffer, live: Live) -> Arc<Self> {
        Arc::new(Self {
            buffer: Mutex::new(buffer),
            live: Mutex::new(live),
            predictor: Mutex::new(None),
            active: AtomicBool::new(false),
            wake: Condvar::new(),
            stats: Mutex::new(Stats::default()),
            shutdown: AtomicBool::new(false),
        })
    }
}

/// How chained chunks are scheduled.
#[derive(Clone, Copy, Debug, Default, PartialEq)]
pub struct Schedule {
    /// Under sim time: the inference time (s) a chained chunk's start assumes instead of the
    /// measured one. `None`: measured (1.5 x p90 + 10 ms), as in real time.
    pub sim_inference_s: Option<f64>,
}

/// Under sim time, how long (wall time) a chained chunk waits for the observation of the step
/// at its cutoff (the bridge publishes it with the clock, on other topics that may arrive later).
const SIM_STEP_WAIT: Duration = Duration::from_millis(500);

/// Publishes a chunk (the DDS side).
pub type PublishFn = Box<dyn FnMut(&Chunk) -> anyhow::Result<()> + Send>;

/// Runs the worker loop until `shared.shutdown` is set; it computes and publishes chunks while
/// `shared.active` is set and a predictor is loaded. Every time it reads (observation ages,
/// boundaries, stamps) is on `clock`; inference latencies are wall time.
pub fn run(
    shared: Arc<Shared>,
    clock: Arc<NodeClock>,
    layout: WindowLayout,
    schedule: Schedule,
    seed: u64,
    mut publish: PublishFn,
    mut on_error: Box<dyn FnMut(&str) + Send>,
) {
    let mut boundary: Option<i64> = None; // when the current chunk runs out
    let mut generation = shared.buffer.lock().generation();
    let mut seq = 0u64;
    // when the last chunk was published
    let mut free_at = i64::MIN;
    // the last action published (the change bound of the safety limits starts from it)
    let mut last_action: Option<Vec<f32>> = None;
    // since when the current chained chunk waits for its cutoff step's observations
    let mut waited: Option<std::time::Instant> = None;
    while !shared.shutdown.load(Ordering::Relaxed) {
        if !shared.active.load(Ordering::Relaxed) {
            // inactive (lifecycle): the chain ends, the next activation starts a new one
            (boundary, last_action) = (None, None);
            let mut buf = shared.buffer.lock();
            shared.wake.wait_for(&mut buf, Duration::from_millis(20));
            continue;
        }
        // under sim time, the observations there at the moment the chunk was due to start
        let mut cutoff = i64::MAX;
        let Some(now) = clock.now_ns() else {
            // sim time before the first /clock
            clock.wait_until(i64::MIN, Duration::from_millis(20));
            continue;
        };
        {
            // a reset (new episode) ends the chain at once, not at its next boundary
            let g = shared.buffer.lock().generation();
            if g != generation {
                generation = g;
                boundary = None;
                last_action = None;
            }
        }
        let period_now = shared.live.lock().period_ns();
        if let Some(b) = boundary {
            let lead = match schedule.sim_inference_s {
                Some(s) if clock.is_simulated() => (s * 1e9) as i64,
                _ => {
                    let st = shared.stats.lock();
                    let est = quantile(&st.inference_s, 0.9).unwrap_or(0.0);
                    (est * 1.5 * 1e9) as i64 + 10_000_000
                }
            };
            let start_at = b - lead;
            if now < start_at {
                clock.wait_until(start_at, Duration::from_millis(20));
                continue;
            }
            if clock.is_simulated() {
                // real time would start at start_at, or when the last chunk was out if later
                cutoff = start_at.max(free_at);
            }
        }
        let window = {
            let mut buf = shared.buffer.lock();
            if buf.generation() != generation {
                generation = buf.generation();
                boundary = None;
                last_action = None;
            }
            match buf.window_until(now, cutoff) {
                // under sim time the step real time would have had at the cutoff is awaited
                // (for a while): the clock can arrive before that step's observations. A
                // newer step already in says that one was lost: no wait then.
                Ok(w)
                    if cutoff != i64::MAX
                        && w.newest_stamp_ns <= cutoff - period_now
                        && !buf.has_anchor_after(cutoff)
                        && waited.get_or_insert_with(std::time::Instant::now).elapsed()
                            < SIM_STEP_WAIT =>
                {
                    shared.wake.wait_for(&mut buf, Duration::from_millis(5));
                    continue;
                }
                Ok(w) => w,
                Err(nr) => {
                    if boundary.is_some_and(|b| now > b) {
                        boundary = None;
                        shared.stats.lock().starved += 1;
                    }
                    shared.stats.lock().not_ready = Some(nr);
                    shared.wake.wait_for(&mut buf, Duration::from_millis(10));
                    continue;
                }
            }
        };
        waited = None;
        shared.stats.lock().not_ready = None;
        let obs = layout.assemble(&window);
        let live = shared.live.lock().clone();
        let (ta, period_ns) = (live.n_action_steps, live.period_ns());
        let req = ChunkRequest {
            seed: seed.wrapping_add(seq),
            n_action_steps: ta,
            sampler: live.sampler.clone(),
        };
        let t0 = std::time::Instant::now();
        let result = match shared.predictor.lock().as_mut() {
            Some(p) => p.predict(&obs, &req),
            None => {
                // cleaned up while active would be a bug of the lifecycle; wait for a model
                std::thread::sleep(Duration::from_millis(20));
                continue;
            }
        };
        let t1 = clock.now_ns().unwrap_or(now);
        {
            let mut st = shared.stats.lock();
            push_bounded(&mut st.inference_s, t0.elapsed().as_secs_f64());
        }
        if shared.buffer.lock().generation() != window.generation
            || !shared.active.load(Ordering::Relaxed)
        {
            // reset (or deactivated) while predicting: this chunk belongs to the past
            continue;
        }
        let mut actions = match result {
            Ok(a) if !a.is_empty() && a.len() % ta == 0 => a,
            Ok(a) => {
                let msg = format!("the policy returned {} values for {ta} actions", a.len());
                shared.stats.lock().bad_outputs += 1;
                on_error(&msg);
                boundary = None;
                continue;
            }
            Err(e) => {
                let msg = format!("inference failed: {e:#}");
                {
                    let mut st = shared.stats.lock();
                    st.predict_errors += 1;
                    st.last_error = Some(msg.clone());
                }
                on_error(&msg);
                boundary = None;
                std::thread::sleep(Duration::from_millis(50));
                continue;
            }
        };
        if actions.iter().any(|v| !v.is_finite()) {
            let msg = "the policy produced non-finite actions; chunk dropped".to_string();
            {
                let mut st = shared.stats.lock();
                st.bad_outputs += 1;
                st.last_error = Some(msg.clone());
            }
            on_error(&msg);
            boundary = None;
            continue;
        }
        let dim = actions.len() / ta;
        let outcome = live.limits.apply(&mut actions, dim, last_action.as_deref());
        {
            let mut st = shared.stats.lock();
            st.limit_clamped_values += outcome.clamped as u64;
            st.limit_clamped_chunks += u64::from(outcome.clamped > 0);
            st.limit_rejected_chunks += u64::from(outcome.rejected.is_some());
        }
        if let Some(why) = outcome.rejected {
            on_error(&format!(
                "chunk rejected by the safety limits (action_limit_mode reject): {why}"
            ));
            boundary = None;
            // a retry on the same observations would be rejected again
            std::thread::sleep(Duration::from_nanos(period_ns.clamp(0, 50_000_000) as u64));
            continue;
        }
        let stamp_ns = match boundary {
            Some(b) if t1 <= b => b,
            Some(_) => {
                shared.stats.lock().overruns += 1;
                t1
            }
            None => t1,
        };
        last_action = Some(actions[(ta - 1) * dim..].to_vec());
        let chunk = Chunk {
            actions,
            ta,
            period_ns,
            stamp_ns,
            seq,
        };
        seq += 1;
        if let Err(e) = publish(&chunk) {
            on_error(&format!("cannot publish the chunk: {e:#}"));
        }
        let done = clock.now_ns().unwrap_or(t1);
        free_at = done;
        let mut st = shared.stats.lock();
        st.chunks += 1;
        push_bounded(
            &mut st.obs_to_chunk_s,
            (done - window.newest_recv_ns) as f64 * 1e-9,
        );
        boundary = Some(stamp_ns + ta as i64 * period_ns);
    }
}

#[cfg(test)]
mod tests {
    use super::super::clock::system_now_ns as now_ns;
    use super::super::obs_buffer::Sample;
    use super::*;

    /// Sums the window and sleeps a fixed time: a stand-in for the network to test the schedule.
    struct Summer {
        sleep: Duration,
    }
    impl ChunkPredictor for Summer {
        fn predict(&mut self, obs: &ObsWindow, req: &ChunkRequest) -> anyhow::Result<Vec<f32>> {
            std::thread::sleep(self.sleep);
            let s: f32 = obs.low_dim.iter().sum();
            Ok(vec![s; req.n_action_steps])
        }
    }

    fn activate(shared: &Shared, p: impl ChunkPredictor + 'static) {
        *shared.predictor.lock() = Some(Box::new(p));
        shared.active.store(true, Ordering::Relaxed);
    }

    /// Ta actions every `period_ns`, no limits.
    fn live(ta: usize, period_ns: i64) -> Live {
        Live {
            sampler: SamplerSpec::default(),
            n_action_steps: ta,
            control_rate_hz: 1e9 / period_ns as f64,
            limits: Default::default(),
        }
    }

    fn feed(shared: &Shared, stop: &AtomicBool, period: Duration) {
        let mut v = 0.0f32;
        while !stop.load(Ordering::Relaxed) {
            let t = now_ns();
            let _ = shared.buffer.lock().push(
                0,
                Sample {
                    stamp_ns: t,
                    recv_ns: t,
                    data: Arc::new(vec![v]),
                },
            );
            shared.wake.notify_all();
            v += 1.0;
            std::thread::sleep(period);
        }
    }

    fn run_for(infer_ms: u64, ta: usize) -> (Vec<Chunk>, Stats) {
        let shared = Shared::new(ObsBuffer::new(1, 0, 2, 0.005, 0.5), live(ta, 20_000_000));
        let out = Arc::new(Mutex::new(Vec::new()));
        let stop = Arc::new(AtomicBool::new(false));
        let (s2, o2) = (shared.clone(), out.clone());
        activate(
            &shared,
            Summer {
                sleep: Duration::from_millis(infer_ms),
            },
        );
        let worker = std::thread::spawn(move || {
            run(
                s2,
                Arc::new(NodeClock::system()),
                WindowLayout {
                    n_cameras: 0,
                    has_low_dim: true,
                },
                Schedule::default(),
                0,
                Box::new(move |c| {
                    o2.lock().push(c.clone());
                    Ok(())
                }),
                Box::new(|_| {}),
            )
        });
        let (s3, st3) = (shared.clone(), stop.clone());
        let feeder = std::thread::spawn(move || feed(&s3, &st3, Duration::from_millis(20)));
        std::thread::sleep(Duration::from_millis(700));
        stop.store(true, Ordering::Relaxed);
        shared.shutdown.store(true, Ordering::Relaxed);
        feeder.join().unwrap();
        worker.join().unwrap();
        let chunks = out.lock().clone();
        let stats = shared.stats.lock().clone();
        (chunks, stats)
    }

    #[test]
    fn receding_horizon_is_contiguous() {
        // Ta 5 x 20 ms = 100 ms per chunk, inference 15 ms: chunks back to back, no overrun
        let (chunks, stats) = run_for(15, 5);
        assert!(chunks.len() >= 5, "{} chunks", chunks.len());
        // a loaded machine can deschedule the worker past a deadline; such a chunk is counted
        // as an overrun, and every chunk that is not late follows its predecessor exactly
        let contiguous = chunks
            .windows(2)
            .filter(|w| w[1].stamp_ns - w[0].stamp_ns == 100_000_000)
            .count();
        assert!(
            contiguous + stats.overruns as usize >= chunks.len() - 1
                && stats.overruns * 2 < chunks.len() as u64,
            "{contiguous} contiguous of {} chunks, {stats:?}",
            chunks.len()
        );
        // each chunk is computed from observations newer than the previous chunk's
        assert!(chunks.windows(2).all(|w| w[1].actions[0] > w[0].actions[0]));
    }

    #[test]
    fn slow_inference_counts_overruns() {
        // Ta 2 x 20 ms = 40 ms per chunk, inference 60 ms: every chained chunk is late
        let (chunks, stats) = run_for(60, 2);
        assert!(chunks.len() >= 4);
        assert!(stats.overruns as usize >= chunks.len() - 2, "{stats:?}");
    }

    /// Runs a lockstep simulator (it steps only when it holds an action for the step) for 16
    /// steps of 20 ms against a worker with Ta = 2 whose inference takes 60 ms of wall time;
    /// `clock_first`: each step's clock is published 10 ms before its observation (the order
    /// in which different topics can arrive). Returns the chunks, the worker's stats and how
    /// often the simulator waited in vain.
    fn lockstep(schedule: Schedule, clock_first: bool) -> (Vec<Chunk>, Stats, usize) {
        let (ta, period) = (2usize, 20_000_000i64);
        let shared = Shared::new(ObsBuffer::new(1, 0, 2, 0.005, 0.5), live(ta, period));
        let clock = Arc::new(NodeClock::simulated());
        let out = Arc::new(Mutex::new(Vec::<Chunk>::new()));
        let (s2, c2, o2) = (shared.clone(), clock.clone(), out.clone());
        // inference 3 control periods long (in wall time)
        activate(
            &shared,
            Summer {
                sleep: Duration::from_millis(60),
            },
        );
        let worker = std::thread::spawn(move || {
            run(
                s2,
                c2,
                WindowLayout {
                    n_cameras: 0,
                    has_low_dim: true,
                },
                schedule,
                0,
                Box::new(move |c| {
                    o2.lock().push(c.clone());
                    Ok(())
                }),
                Box::new(|_| {}),
            )
        });
        let covered = |t: i64| {
            out.lock()
                .iter()
                .any(|c| c.stamp_ns <= t && t < c.stamp_ns + ta as i64 * period)
        };
        let mut waited_out = 0;
        for k in 0..16i64 {
            let t = T0 + k * period;
            if clock_first {
                clock.set(t);
                std::thread::sleep(Duration::from_millis(10));
            }
            shared
                .buffer
                .lock()
                .push(
                    0,
                    Sample {
                        stamp_ns: t,
                        recv_ns: t,
                        data: Arc::new(vec![k as f32]),
                    },
                )
                .unwrap();
            shared.wake.notify_all();
            if !clock_first {
                clock.set(t);
            }
            // from the second step on (To = 2), step only with an action for this step
            let deadline = std::time::Instant::now() + Duration::from_secs(5);
            while k >= 1 && !covered(t) {
                if std::time::Instant::now() > deadline {
                    waited_out += 1;
                    break;
                }
                std::thread::sleep(Duration::from_millis(1));
            }
        }
        shared.shutdown.store(true, Ordering::Relaxed);
        worker.join().unwrap();
        let chunks = out.lock().clone();
        let stats = shared.stats.lock().clone();
        (chunks, stats, waited_out)
    }

    const T0: i64 = 1_000_000_000;

    /// Under sim time a lockstep simulator gets contiguous chunks, each stamped on its
    /// boundary, however slow inference is against the control period: the schedule of real
    /// time, without its overruns.
    #[test]
    fn sim_time_lockstep_has_no_overruns() {
        let (chunks, stats, waited_out) = lockstep(Schedule::default(), false);
        let (ta, period) = (2i64, 20_000_000i64);
        assert_eq!(waited_out, 0, "the simulator waited in vain: {stats:?}");
        assert_eq!(stats.overruns, 0, "{stats:?}");
        assert!(chunks.len() >= 7, "{} chunks", chunks.len());
        // the first chunk starts at the second step, every later one on its boundary
        assert_eq!(chunks[0].stamp_ns, T0 + period);
        assert!(chunks
            .windows(2)
            .all(|w| w[1].stamp_ns - w[0].stamp_ns == ta * period));
        // inference (60 ms) outlasts a chunk (40 ms): as in real time, the next chunk starts
        // at once, from the observations of that moment (never older ones)
        assert!(chunks
            .windows(2)
            .all(|w| w[1].actions[0] >= w[0].actions[0]));
    }

    /// With the inference time fixed in sim time (0), every chunk is computed from exactly the
    /// observations of the steps up to its first action's, whatever the wall-time inference
    /// takes and even when the clock arrives before the step's observation: the chunks depend
    /// on sim time only.
    #[test]
    fn fixed_sim_inference_time_makes_lockstep_chunks_load_independent() {
        let schedule = Schedule {
            sim_inference_s: Some(0.0),
        };
        for clock_first in [false, true] {
            let (chunks, stats, waited_out) = lockstep(schedule, clock_first);
            assert_eq!(waited_out, 0, "clock first {clock_first}: {stats:?}");
            assert_eq!(chunks.len(), 8, "clock first {clock_first}: {chunks:?}");
            for (j, c) in chunks.iter().enumerate() {
                // stamped on step k = 1 + 2j, from the observations k - 1 and k (To = 2)
                let k = 1 + 2 * j as i64;
                assert_eq!(c.stamp_ns, T0 + k * 20_000_000, "chunk {j}");
                assert_eq!(
                    c.actions[0],
                    (2 * k - 1) as f32,
                    "chunk {j}, clock first {clock_first}"
                );
            }
        }
    }
}
