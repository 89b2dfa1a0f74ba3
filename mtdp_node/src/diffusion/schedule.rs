//! Noise schedules (betas, cumulative alphas) and the forward process `add_noise`.

use super::ScheduleConfig;

pub struct NoiseSchedule {
    cfg: ScheduleConfig,
}

impl NoiseSchedule {
    pub fn config(&self) -> &ScheduleConfig {
        &self.cfg
    }
}
