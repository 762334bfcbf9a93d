//! Learning-rate schedule: linear warm-up, then cosine annealing to `final_fraction` of the
//! base rate at `total` steps.

use serde::{Deserialize, Serialize};

#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct CosineSchedule {
    pub base: f64,
    pub warmup: usize,
    pub total: usize,
    pub final_fraction: f64,
}

impl CosineSchedule {
    /// The rate for step `t` (0-based).
    pub fn lr(&self, t: usize) -> f64 {
        let span = self.total.saturating_sub(self.warmup).max(1) as f64;
        self.lr_at(t, t.saturating_sub(self.warmup) as f64 / span)
    }

    /// The rate for step `t` when the caller measures how far the annealing is (`progress`,
    /// 0..1: of a time budget, of a training phase) instead of `t / total`; the warm-up still
    /// counts steps.
    pub fn lr_at(&self, t: usize, progress: f64) -> f64 {
        if t < self.warmup {
            return self.base * (t + 1) as f64 / self.warmup as f64;
        }
        let cosine = 0.5 * (1.0 + (std::f64::consts::PI * progress.clamp(0.0, 1.0)).cos());
        self.base * (self.final_fraction + (1.0 - self.final_fraction) * cosine)
    }
}
