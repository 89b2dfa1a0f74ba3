//! The node's time source: the system clock, or ROS simulated time (`use_sim_time: true`),
//! the latest `rosgraph_msgs/Clock` received on `/clock`.
//!
//! Every age, schedule and stamp of the node is read from one [`NodeClock`]: observation
//! ages, the receding-horizon boundaries, the chunk stamps and the diagnostics. Under sim
//! time the clock stands still between `/clock` messages, so a simulator that waits for the
//! next chunk before stepping (the bridge's `--lockstep`) sees the same schedule as in real
//! time, however long inference takes. Inference latencies stay in wall time.

use std::time::Duration;

use parking_lot::{Condvar, Mutex};

/// Nanoseconds since the Unix epoch on the system clock.
pub fn system_now_ns() -> i64 {
    std::time::SystemTime::now()
        .duration_since(std::time::UNIX_EPOCH)
        .map(|d| d.as_nanos() as i64)
        .unwrap_or(0)
}

/// System time, or simulated time fed by [`NodeClock::set`].
#[derive(Debug)]
pub struct NodeClock {
    /// `None`: system time; `Some(None)`: sim time before the first `/clock`.
    sim: Option<Mutex<Option<i64>>>,
    tick: Condvar,
}

impl NodeClock {
    /// The system clock.
    pub fn system() -> Self {
        Self {
            sim: None,
            tick: Condvar::new(),
        }
    }

    /// Simulated time; it has no value until the first [`Self::set`].
    pub fn simulated() -> Self {
        Self {
            sim: Some(Mutex::new(None)),
            tick: Condvar::new(),
        }
    }

    pub fn is_simulated(&self) -> bool {
        self.sim.is_some()
    }

    /// Now in nanoseconds; `None` under sim time until a `/clock` message has arrived.
    pub fn now_ns(&self) -> Option<i64> {
        match &self.sim {
            None => Some(system_now_ns()),
            Some(t) => *t.lock(),
        }
    }

    /// A `/clock` message: the simulated time is now `t_ns` (a jump back, e.g. a restarted
    /// simulator, is taken as is). Ignored under system time.
    pub fn set(&self, t_ns: i64) {
        if let Some(t) = &self.sim {
            *t.lock() = Some(t_ns);
            self.tick.notify_all();
        }
    }

    /// Waits until the clock reads at least `t_ns`, or at most `max_wait` of wall time;
    /// returns whether the clock reached `t_ns`.
    pub fn wait_until(&self, t_ns: i64, max_wait: Duration) -> bool {
        match &self.sim {
            None => {
                let now = system_now_ns();
                if now >= t_ns {
                    return true;
                }
                let d = Duration::from_nanos((t_ns - now) as u64);
                std::thread::sleep(d.min(max_wait));
                d <= max_wait
            }
            Some(t) => {
                let mut g = t.lock();
                if g.is_some_and(|v| v >= t_ns) {
                    return true;
                }
                let _ = self.tick.wait_for(&mut g, max_wait);
                g.is_some_and(|v| v >= t_ns)
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::sync::Arc;
    use std::time::Instant;

    #[test]
    fn sim_time_stands_still_between_clock_messages() {
        let c = Arc::new(NodeClock::simulated());
        assert_eq!(c.now_ns(), None);
        c.set(5_000);
        assert_eq!(c.now_ns(), Some(5_000));
        assert!(c.wait_until(4_000, Duration::from_millis(1)));
        let t = Instant::now();
        assert!(!c.wait_until(6_000, Duration::from_millis(30)));
        assert!(t.elapsed() >= Duration::from_millis(25));
        // a /clock message wakes a waiter at once
        let c2 = c.clone();
        let h = std::thread::spawn(move || c2.wait_until(6_000, Duration::from_secs(5)));
        std::thread::sleep(Duration::from_millis(20));
        c.set(6_000);
        assert!(h.join().unwrap());
        c.set(1_000); // a restarted simulator
        assert_eq!(c.now_ns(), Some(1_000));
    }

    #[test]
    fn system_time_ignores_clock_messages() {
        let c = NodeClock::system();
        let a = c.now_ns().unwrap();
        c.set(1);
        assert!(c.now_ns().unwrap() >= a);
        assert!(c.wait_until(a, Duration::from_millis(1)));
        assert!(c.wait_until(system_now_ns() + 2_000_000, Duration::from_millis(50)));
    }
}
