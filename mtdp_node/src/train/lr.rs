//! Learning-rate schedules (diffusers' `get_scheduler` names): linear warm-up, then cosine
//! decay to zero (`cosine`) or constant.

/// Which schedule.
#[derive(serde::Serialize, serde::Deserialize, Clone, Copy, Debug, PartialEq, Eq, Default)]
#[serde(rename_all = "snake_case")]
pub enum LrSchedule {
    #[default]
    Cosine,
    Constant,
}

/// The learning rate at optimizer step `step` (0-based) of `total`.
pub fn lr_at(kind: LrSchedule, base: f64, step: u64, warmup: u64, total: u64) -> f64 {
    if step < warmup {
        return base * step as f64 / warmup.max(1) as f64;
    }
    match kind {
        LrSchedule::Constant => base,
        LrSchedule::Cosine => {
            let progress = (step - warmup) as f64 / (total.saturating_sub(warmup)).max(1) as f64;
            base * 0.5 * (1.0 + (std::f64::consts::PI * progress.min(1.0)).cos())
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn warmup_then_cosine_to_zero() {
        assert_eq!(lr_at(LrSchedule::Cosine, 1.0, 0, 10, 110), 0.0);
        assert!((lr_at(LrSchedule::Cosine, 1.0, 5, 10, 110) - 0.5).abs() < 1e-12);
        assert!((lr_at(LrSchedule::Cosine, 1.0, 10, 10, 110) - 1.0).abs() < 1e-12);
        assert!((lr_at(LrSchedule::Cosine, 1.0, 60, 10, 110) - 0.5).abs() < 1e-12);
        assert!(lr_at(LrSchedule::Cosine, 1.0, 110, 10, 110).abs() < 1e-12);
        assert_eq!(lr_at(LrSchedule::Constant, 2.0, 50, 10, 110), 2.0);
    }
}
