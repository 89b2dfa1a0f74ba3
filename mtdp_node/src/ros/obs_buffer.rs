//! The observation history: the last `To` observation steps, each step one sample of every
//! source (cameras and proprio) whose header stamps agree within a tolerance.
//!
//! Samples are pushed per source as they arrive (already converted and checked). A sample
//! whose stamp is not newer than the previous one of its source is rejected (out of order).
//! [`ObsBuffer::window`] assembles the `To` newest complete steps, anchored on the proprio
//! source (or the first camera without proprio), and refuses when they are too few, when the
//! newest is older than `max_age`, or when two consecutive steps are further apart than
//! `max_age`. Times are nanoseconds on the clock of the header stamps.

use std::collections::VecDeque;
use std::sync::Arc;

/// One converted message.
#[derive(Clone, Debug)]
pub struct Sample {
    /// Header stamp.
    pub stamp_ns: i64,
    /// When the node received it.
    pub recv_ns: i64,
    pub data: Arc<Vec<f32>>,
}

/// Why a sample was refused.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum PushError {
    #[error(
        "stamp {got_ns} ns is not newer than the previous sample's {last_ns} ns (out of order)"
    )]
    OutOfOrder { last_ns: i64, got_ns: i64 },
}

/// Why no window is available yet.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum NotReady {
    #[error("waiting for observations: {have} of {need} complete steps")]
    TooFew { have: usize, need: usize },
    #[error("newest complete observation is {age_s:.3} s old (obs_max_age_s {max_s})")]
    Stale { age_s: f64, max_s: f64 },
    #[error("observation steps {gap_s:.3} s apart (obs_max_age_s {max_s})")]
    Gap { gap_s: f64, max_s: f64 },
}

/// `To` observation steps, oldest first: `steps[t][source]`.
#[derive(Clone, Debug)]
pub struct Window {
    pub steps: Vec<Vec<Arc<Vec<f32>>>>,
    pub newest_stamp_ns: i64,
    /// Receive time of the newest sample used (for the observation-to-chunk latency).
    pub newest_recv_ns: i64,
    pub generation: u64,
}

/// The history buffer.
#[derive(Debug)]
pub struct ObsBuffer {
    sources: Vec<VecDeque<Sample>>,
    anchor: usize,
    n_steps: usize,
    capacity: usize,
    tol_ns: i64,
    max_age_ns: i64,
    generation: u64,
}

impl ObsBuffer {
    /// `n_sources` sources, source `anchor` drives the steps; `n_steps` = To.
    pub fn new(
        n_sources: usize,
        anchor: usize,
        n_steps: usize,
        tol_s: f64,
        max_age_s: f64,
    ) -> Self {
        Self {
            sources: vec![VecDeque::new(); n_sources],
            anchor,
            n_steps,
            capacity: n_steps + 8,
            tol_ns: (tol_s * 1e9) as i64,
            max_age_ns: (max_age_s * 1e9) as i64,
            generation: 0,
        }
    }

    /// Adds a sample of `source`.
    pub fn push(&mut self, source: usize, s: Sample) -> Result<(), PushError> {
        let q = &mut self.sources[source];
        if let Some(last) = q.back() {
            if s.stamp_ns <= last.stamp_ns {
                return Err(PushError::OutOfOrder {
                    last_ns: last.stamp_ns,
                    got_ns: s.stamp_ns,
                });
            }
        }
        q.push_back(s);
        while q.len() > self.capacity {
            q.pop_front();
        }
        Ok(())
    }

    /// Forgets every sample (a new episode); windows of older generations are outdated.
    pub fn reset(&mut self) {
        self.sources.iter_mut().for_each(VecDeque::clear);
        self.generation += 1;
    }

    pub fn generation(&self) -> u64 {
        self.generation
    }

    /// Receive time of the newest sample of each source.
    pub fn last_receive_ns(&self) -> Vec<Option<i64>> {
        self.sources
            .iter()
            .map(|q| q.back().map(|s| s.recv_ns))
            .collect()
    }

    /// Whether a sample of the anchor source stamped after `t_ns` is in.
    pub fn has_anchor_after(&self, t_ns: i64) -> bool {
        self.sources[self.anchor]
            .back()
            .is_some_and(|s| s.stamp_ns > t_ns)
    }

    /// The `To` newest complete steps at time `now_ns`.
    pub fn window(&self, now_ns: i64) -> Result<Window, NotReady> {
        self.window_until(now_ns, i64::MAX)
    }

    /// [`Self::window`] from the samples stamped at or before `cutoff_ns` only: what was there
    /// at `cutoff_ns` (under sim time the clock can jump past the moment a chunk was due to
    /// start; the chunk still sees what real time would have shown it).
    pub fn window_until(&self, now_ns: i64, cutoff_ns: i64) -> Result<Window, NotReady> {
        // (anchor stamp, newest receive time, one sample per source)
        type Step = (i64, i64, Vec<Arc<Vec<f32>>>);
        let mut steps: Vec<Step> = Vec::with_capacity(self.n_steps);
        let anchors = self.sources[self.anchor].iter().rev();
        for a in anchors.filter(|a| a.stamp_ns <= cutoff_ns) {
            let mut step = Vec::with_capacity(self.sources.len());
            let mut recv = a.recv_ns;
            for (i, q) in self.sources.iter().enumerate() {
                if i == self.anchor {
                    step.push(a.data.clone());
                    continue;
                }
                let best = q
                    .iter()
                    .filter(|s| s.stamp_ns <= cutoff_ns)
                    .filter(|s| (s.stamp_ns - a.stamp_ns).abs() <= self.tol_ns)
                    .min_by_key(|s| (s.stamp_ns - a.stamp_ns).abs());
                match best {
                    Some(s) => {
                        recv = recv.max(s.recv_ns);
                        step.push(s.data.clone());
                    }
                    None => break,
                }
            }
            if step.len() == self.sources.len() {
                steps.push((a.stamp_ns, recv, step));
                if steps.len() == self.n_steps {
                    break;
                }
            }
        }
        if steps.len() < self.n_steps {
            return Err(NotReady::TooFew {
                have: steps.len(),
                need: self.n_steps,
            });
        }
        let max_s = self.max_age_ns as f64 * 1e-9;
        let age = now_ns - steps[0].0;
        if age > self.max_age_ns {
            return Err(NotReady::Stale {
                age_s: age as f64 * 1e-9,
                max_s,
            });
        }
        if let Some(gap) = steps
            .windows(2)
            .map(|w| w[0].0 - w[1].0)
            .find(|g| *g > self.max_age_ns)
        {
            return Err(NotReady::Gap {
                gap_s: gap as f64 * 1e-9,
                max_s,
            });
        }
        let (newest_stamp_ns, newest_recv_ns) = (steps[0].0, steps[0].1);
        steps.reverse();
        Ok(Window {
            steps: steps.into_iter().map(|s| s.2).collect(),
            newest_stamp_ns,
            newest_recv_ns,
            generation: self.generation,
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    const MS: i64 = 1_000_000;

    fn s(t_ms: i64, v: f32) -> Sample {
        Sample {
            stamp_ns: t_ms * MS,
            recv_ns: t_ms * MS + MS,
            data: Arc::new(vec![v]),
        }
    }

    fn vals(w: &Window) -> Vec<Vec<f32>> {
        w.steps
            .iter()
            .map(|st| st.iter().map(|d| d[0]).collect())
            .collect()
    }

    #[test]
    fn matches_by_stamp_and_keeps_to_newest() {
        // source 0 = camera, 1 = proprio (anchor); To = 2, tolerance 20 ms, max age 500 ms
        let mut b = ObsBuffer::new(2, 1, 2, 0.02, 0.5);
        b.push(1, s(0, 10.0)).unwrap();
        assert_eq!(
            b.window(0).unwrap_err(),
            NotReady::TooFew { have: 0, need: 2 }
        );
        b.push(0, s(5, 0.0)).unwrap();
        b.push(1, s(100, 11.0)).unwrap();
        b.push(0, s(130, 1.0)).unwrap(); // 30 ms off: no match for step 100
        assert_eq!(
            b.window(150 * MS).unwrap_err(),
            NotReady::TooFew { have: 1, need: 2 }
        );
        b.push(0, s(195, 2.0)).unwrap();
        b.push(1, s(200, 12.0)).unwrap();
        let w = b.window(210 * MS).unwrap();
        assert_eq!(vals(&w), vec![vec![0.0, 10.0], vec![2.0, 12.0]]);
        assert_eq!(w.newest_stamp_ns, 200 * MS);
        assert_eq!(w.newest_recv_ns, 201 * MS);
    }

    #[test]
    fn out_of_order_stale_gap_and_reset() {
        let mut b = ObsBuffer::new(1, 0, 2, 0.02, 0.5);
        b.push(0, s(100, 1.0)).unwrap();
        assert_eq!(
            b.push(0, s(100, 2.0)),
            Err(PushError::OutOfOrder {
                last_ns: 100 * MS,
                got_ns: 100 * MS
            })
        );
        assert!(b.push(0, s(50, 2.0)).is_err());
        b.push(0, s(200, 3.0)).unwrap();
        assert_eq!(
            vals(&b.window(250 * MS).unwrap()),
            vec![vec![1.0], vec![3.0]]
        );
        assert!(matches!(b.window(800 * MS), Err(NotReady::Stale { .. })));
        b.push(0, s(300, 3.5)).unwrap();
        // what was there at 250 ms: the 300 ms sample is left out
        assert_eq!(
            vals(&b.window_until(300 * MS, 250 * MS).unwrap()),
            vec![vec![1.0], vec![3.0]]
        );
        assert_eq!(
            vals(&b.window_until(300 * MS, 300 * MS).unwrap()),
            vec![vec![3.0], vec![3.5]]
        );
        b.push(0, s(900, 4.0)).unwrap();
        assert!(matches!(b.window(900 * MS), Err(NotReady::Gap { .. })));
        let g = b.generation();
        b.reset();
        assert_eq!(b.generation(), g + 1);
        assert!(matches!(
            b.window(900 * MS),
            Err(NotReady::TooFew { have: 0, .. })
        ));
        // after a reset, older stamps are accepted again (a new episode may restart the clock)
        b.push(0, s(10, 5.0)).unwrap();
    }
}
