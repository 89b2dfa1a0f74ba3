//! Safety limits on the published actions: per-dimension bounds (`action_min` / `action_max`)
//! and a per-control-step change bound (`max_action_delta`), enforced on every chunk before
//! it leaves the node, by clamping or by rejecting the whole chunk (`action_limit_mode`).
//!
//! The change bound chains across chunks: the first action of a chunk is held to the last
//! action of the previous chunk (the one the robot executes just before it), until a reset
//! starts a new episode.

/// What to do with a chunk that leaves the limits.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum LimitMode {
    /// Move each offending value to the nearest allowed one (bounds first, then the change
    /// bound step by step); publish the result.
    Clamp,
    /// Drop the chunk; the robot holds until a chunk within the limits arrives.
    Reject,
}

impl std::str::FromStr for LimitMode {
    type Err = String;
    fn from_str(s: &str) -> Result<Self, String> {
        match s {
            "clamp" => Ok(Self::Clamp),
            "reject" => Ok(Self::Reject),
            o => Err(format!("`{o}`: expected clamp or reject")),
        }
    }
}

impl LimitMode {
    pub fn name(self) -> &'static str {
        match self {
            Self::Clamp => "clamp",
            Self::Reject => "reject",
        }
    }
}

/// The limits; an empty vector is no limit. Vectors hold one value per action dimension, or
/// one value for all of them.
#[derive(Clone, Debug, PartialEq)]
pub struct ActionLimits {
    pub min: Vec<f64>,
    pub max: Vec<f64>,
    pub max_delta: Vec<f64>,
    pub mode: LimitMode,
}

impl Default for ActionLimits {
    fn default() -> Self {
        Self {
            min: vec![],
            max: vec![],
            max_delta: vec![],
            mode: LimitMode::Clamp,
        }
    }
}

/// What [`ActionLimits::apply`] did.
#[derive(Clone, Debug, Default, PartialEq)]
pub struct LimitOutcome {
    /// Values moved (clamp mode).
    pub clamped: usize,
    /// Why the chunk was dropped (reject mode).
    pub rejected: Option<String>,
}

/// Value `d` of a per-dimension vector (one value: for every dimension).
fn at(v: &[f64], d: usize) -> Option<f64> {
    match v.len() {
        0 => None,
        1 => Some(v[0]),
        _ => v.get(d).copied(),
    }
}

impl ActionLimits {
    pub fn is_empty(&self) -> bool {
        self.min.is_empty() && self.max.is_empty() && self.max_delta.is_empty()
    }

    /// Checks the limits against the action dimension: each vector has 0, 1 or `dim` values,
    /// `min <= max`, `max_delta > 0`; the error names the parameter.
    pub fn check(&self, dim: usize) -> Result<(), (&'static str, String)> {
        for (name, v) in [
            ("action_min", &self.min),
            ("action_max", &self.max),
            ("max_action_delta", &self.max_delta),
        ] {
            if !(v.len() <= 1 || v.len() == dim) {
                return Err((
                    name,
                    format!(
                        "has {} values: give one, or one per action dimension ({dim})",
                        v.len()
                    ),
                ));
            }
            if v.iter().any(|x| x.is_nan()) {
                return Err((name, "has a NaN".into()));
            }
        }
        for d in 0..dim {
            if let (Some(lo), Some(hi)) = (at(&self.min, d), at(&self.max, d)) {
                if lo > hi {
                    return Err((
                        "action_min",
                        format!("{lo} exceeds action_max {hi} in dimension {d}"),
                    ));
                }
            }
            if at(&self.max_delta, d).is_some_and(|x| x <= 0.0) {
                return Err(("max_action_delta", "must be positive".into()));
            }
        }
        Ok(())
    }

    /// Enforces the limits on `chunk` (`rows x dim`, row-major) in place; `prev` is the last
    /// action published before it (`None` at the start of an episode). In reject mode the
    /// chunk is left as it was and the outcome says why it must not be published.
    pub fn apply(&self, chunk: &mut [f32], dim: usize, prev: Option<&[f32]>) -> LimitOutcome {
        let mut out = LimitOutcome::default();
        if self.is_empty() || dim == 0 {
            return out;
        }
        let rows = chunk.len() / dim;
        let mut last: Option<Vec<f32>> = prev.filter(|p| p.len() == dim).map(<[f32]>::to_vec);
        for r in 0..rows {
            let row = &mut chunk[r * dim..(r + 1) * dim];
            for (d, v) in row.iter_mut().enumerate() {
                let mut lo = at(&self.min, d).unwrap_or(f64::NEG_INFINITY);
                let mut hi = at(&self.max, d).unwrap_or(f64::INFINITY);
                let x = *v as f64;
                let bounds_ok = x >= lo && x <= hi;
                if let (Some(m), Some(l)) = (at(&self.max_delta, d), &last) {
                    let p = l[d] as f64;
                    if (x - p).abs() > m && self.mode == LimitMode::Reject {
                        out.rejected = Some(format!(
                            "action {r}, dimension {d}: change {:.4} exceeds max_action_delta {m}",
                            x - p
                        ));
                        return out;
                    }
                    lo = lo.max(p - m);
                    hi = hi.min(p + m);
                }
                if !bounds_ok && self.mode == LimitMode::Reject {
                    out.rejected = Some(format!(
                        "action {r}, dimension {d}: {x:.4} outside [{}, {}]",
                        at(&self.min, d).unwrap_or(f64::NEG_INFINITY),
                        at(&self.max, d).unwrap_or(f64::INFINITY)
                    ));
                    return out;
                }
                // a previous action outside new bounds: the bounds win
                let y = if lo > hi { hi } else { x.clamp(lo, hi) };
                if y != x {
                    out.clamped += 1;
                    *v = y as f32;
                }
            }
            last = Some(row.to_vec());
        }
        out
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn lim(min: &[f64], max: &[f64], delta: &[f64], mode: LimitMode) -> ActionLimits {
        ActionLimits {
            min: min.to_vec(),
            max: max.to_vec(),
            max_delta: delta.to_vec(),
            mode,
        }
    }

    #[test]
    fn clamp_bounds_then_steps() {
        let l = lim(&[0.0, -1.0], &[10.0, 1.0], &[], LimitMode::Clamp);
        let mut c = vec![5.0, 0.5, 12.0, -3.0];
        assert_eq!(l.apply(&mut c, 2, None).clamped, 2);
        assert_eq!(c, vec![5.0, 0.5, 10.0, -1.0]);
        // one delta for both dimensions, chained from the previous chunk's last action
        let l = lim(&[], &[], &[1.0], LimitMode::Clamp);
        let mut c = vec![3.0, 0.0, 3.0, 0.0];
        let o = l.apply(&mut c, 2, Some(&[0.0, 0.0]));
        assert_eq!(o.clamped, 2);
        assert_eq!(c, vec![1.0, 0.0, 2.0, 0.0]);
        // no previous action: the first row is free
        let mut c = vec![3.0, 0.0, 3.0, 0.0];
        assert_eq!(l.apply(&mut c, 2, None).clamped, 0);
    }

    #[test]
    fn reject_leaves_the_chunk_and_says_why() {
        let l = lim(&[], &[1.0], &[], LimitMode::Reject);
        let mut c = vec![0.5, 2.0];
        let o = l.apply(&mut c, 1, None);
        assert_eq!(c, vec![0.5, 2.0]);
        assert!(o.rejected.unwrap().contains("action 1"));
        let l = lim(&[], &[], &[0.1], LimitMode::Reject);
        let o = l.apply(&mut [0.5], 1, Some(&[0.0]));
        assert!(o.rejected.unwrap().contains("max_action_delta"));
        assert_eq!(
            l.apply(&mut [0.05], 1, Some(&[0.0])),
            LimitOutcome::default()
        );
    }

    #[test]
    fn check_names_the_parameter() {
        assert!(ActionLimits::default().check(2).is_ok());
        assert_eq!(
            lim(&[0.0, 0.0, 0.0], &[], &[], LimitMode::Clamp)
                .check(2)
                .unwrap_err()
                .0,
            "action_min"
        );
        assert_eq!(
            lim(&[2.0], &[1.0], &[], LimitMode::Clamp)
                .check(2)
                .unwrap_err()
                .0,
            "action_min"
        );
        assert_eq!(
            lim(&[], &[], &[0.0], LimitMode::Clamp)
                .check(2)
                .unwrap_err()
                .0,
            "max_action_delta"
        );
    }
}
