//! Solver settings. Every field has a serde default, so a file may name only what it changes.

use serde::{Deserialize, Serialize};

use crate::Error;

/// RANSAC, refinement and acceptance settings of one solve.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct RansacOptions {
    /// Reprojection error (pixels) below which a correspondence is an inlier.
    pub inlier_threshold_px: f64,
    /// Probability of having drawn at least one all-inlier sample before stopping early.
    pub confidence: f64,
    /// Hypotheses drawn even when the confidence bound is met sooner.
    pub min_iterations: usize,
    /// Hard cap on hypotheses drawn.
    pub max_iterations: usize,
    /// Seed of the sampling; the same seed gives the same result on any thread count.
    pub seed: u64,
    /// Sample the least uncertain correspondences first (PROSAC-style) when uncertainties are
    /// given. The pool grows from the best few percent to all points.
    pub use_uncertainties: bool,
    /// Hypotheses after which the uncertainty-ordered pool covers every correspondence.
    pub sampling_pool_growth: usize,
    /// Refine promising hypotheses inside RANSAC (LO-RANSAC) so the stopping bound uses a
    /// truer inlier count.
    pub local_optimisation: bool,
    /// Rounds of "optimise over inliers, re-collect inliers" in the final refinement; it stops
    /// sooner once the inlier set no longer grows.
    pub refine_rounds: usize,
    /// Levenberg-Marquardt iterations per refinement round.
    pub refine_iterations: usize,
    /// Robust loss of the refinement.
    pub loss: RobustLoss,
    /// Fewer inliers than this: not localized.
    pub min_inliers: usize,
    /// A smaller inlier share than this: not localized.
    pub min_inlier_ratio: f64,
    /// Smallest spread (pixels, one sigma along the narrowest image direction) of the inliers:
    /// inliers bunched in a patch or along a line fit wrong poses as well as the right one,
    /// and the local covariance does not see it.
    pub min_inlier_spread_px: f64,
    /// Largest one-sigma rotation uncertainty (degrees) of an accepted pose.
    pub max_rotation_std_deg: f64,
    /// Largest one-sigma camera-position uncertainty (metres) of an accepted pose.
    pub max_position_std_m: f64,
}

impl Default for RansacOptions {
    fn default() -> Self {
        RansacOptions {
            inlier_threshold_px: 6.0,
            confidence: 0.999,
            min_iterations: 8,
            max_iterations: 100_000,
            seed: 0,
            use_uncertainties: true,
            sampling_pool_growth: 200_000,
            local_optimisation: true,
            refine_rounds: 10,
            refine_iterations: 10,
            loss: RobustLoss::Huber { scale_px: 3.0 },
            min_inliers: 30,
            min_inlier_ratio: 0.03,
            min_inlier_spread_px: 8.0,
            max_rotation_std_deg: 1.0,
            max_position_std_m: 0.1,
        }
    }
}

impl RansacOptions {
    /// Rejects settings that would make the solver loop forever or accept nonsense.
    pub fn validate(&self) -> Result<(), Error> {
        let bad = |what: &str| Err(Error::InvalidInput(format!("RANSAC options: {what}")));
        let positive = |v: f64| v.is_finite() && v > 0.0;
        if !positive(self.inlier_threshold_px) {
            return bad("inlier_threshold_px must be positive");
        }
        if !(self.confidence > 0.0 && self.confidence < 1.0) {
            return bad("confidence must lie in (0, 1)");
        }
        if self.max_iterations == 0 || self.min_iterations > self.max_iterations {
            return bad("need 0 < max_iterations and min_iterations <= max_iterations");
        }
        if self.sampling_pool_growth == 0 {
            return bad("sampling_pool_growth must be positive");
        }
        if !(0.0..=1.0).contains(&self.min_inlier_ratio) {
            return bad("min_inlier_ratio must lie in [0, 1]");
        }
        if !self.min_inlier_spread_px.is_finite() || self.min_inlier_spread_px < 0.0 {
            return bad("min_inlier_spread_px must be >= 0");
        }
        if !positive(self.max_rotation_std_deg) || !positive(self.max_position_std_m) {
            return bad("max_rotation_std_deg and max_position_std_m must be positive");
        }
        if !positive(self.loss.scale_px()) {
            return bad("loss scale_px must be positive");
        }
        Ok(())
    }
}

/// Robust loss on the reprojection error `e` (pixels) of one correspondence.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(tag = "kind", rename_all = "snake_case", deny_unknown_fields)]
pub enum RobustLoss {
    /// Quadratic up to `scale_px`, linear beyond.
    Huber { scale_px: f64 },
    /// `scale^2 log(1 + e^2 / scale^2)`: large errors barely pull at all.
    Cauchy { scale_px: f64 },
}

impl RobustLoss {
    pub fn scale_px(&self) -> f64 {
        match *self {
            RobustLoss::Huber { scale_px } | RobustLoss::Cauchy { scale_px } => scale_px,
        }
    }
}

/// How many alternative poses [`super::ranked_hypotheses`] draws and keeps.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct HypothesisOptions {
    /// Minimal samples drawn (each gives up to four poses).
    pub samples: usize,
    /// Reprojection error (pixels) below which a correspondence supports a pose: looser than
    /// RANSAC's, since these poses are only starts for a finer method.
    pub inlier_threshold_px: f64,
    /// Poses returned at most.
    pub keep: usize,
    /// Two poses closer than this (camera centres, metres, and rotation, degrees) count as
    /// one: the better-supported one is kept.
    pub distinct_m: f64,
    pub distinct_deg: f64,
    pub seed: u64,
}

impl Default for HypothesisOptions {
    fn default() -> Self {
        HypothesisOptions {
            samples: 3000,
            inlier_threshold_px: 16.0,
            keep: 80,
            distinct_m: 0.1,
            distinct_deg: 3.0,
            seed: 0,
        }
    }
}

impl HypothesisOptions {
    /// Whether `a` and `b` are within `distinct_m` and `distinct_deg` of each other.
    pub fn same_pose(&self, a: &super::WorldToCamera, b: &super::WorldToCamera) -> bool {
        let difference = a.difference(b);
        difference.translation_m <= self.distinct_m && difference.rotation_deg <= self.distinct_deg
    }
}
