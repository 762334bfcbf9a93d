//! Camera pose from dense 2D-3D correspondences: Lambda Twist P3P inside a parallel,
//! deterministic, uncertainty-ordered MSAC RANSAC with local optimisation, then a robust
//! Levenberg-Marquardt refinement and an acceptance test that prefers "not localized" to a
//! confident wrong pose.
//!
//! Conventions are those of [`crate::camera`]: x right, y down, z forward; the returned pose
//! is camera-to-world. Internally the solver works with world-to-camera motions.

pub mod correspondences;
mod estimate;
mod input;
pub mod metrics;
mod options;
pub mod p3p;
mod ransac;
mod refine;
mod vectorised;

use std::time::Instant;

use nalgebra::{Isometry3, Matrix3, Rotation3, Vector3, Vector6};

pub use estimate::{
    CameraPose, ErrorStats, NotLocalizedReason, PoseEstimate, PoseStd, Timing, Verdict,
};
pub use input::Correspondences;
pub use options::{HypothesisOptions, RansacOptions, RobustLoss};

use crate::Error;
use crate::camera::Intrinsics;

/// A world-to-camera rigid motion: `camera = rotation * world + translation`.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct WorldToCamera {
    pub rotation: Matrix3<f64>,
    pub translation: Vector3<f64>,
}

impl Default for WorldToCamera {
    fn default() -> Self {
        WorldToCamera { rotation: Matrix3::identity(), translation: Vector3::zeros() }
    }
}

impl WorldToCamera {
    /// The motion of a camera-to-world pose.
    pub fn from_camera_to_world(pose: &Isometry3<f64>) -> WorldToCamera {
        let inverse = pose.inverse();
        WorldToCamera {
            rotation: inverse.rotation.to_rotation_matrix().into_inner(),
            translation: inverse.translation.vector,
        }
    }

    /// The camera centre in world coordinates.
    pub fn centre(&self) -> Vector3<f64> {
        -(self.rotation.transpose() * self.translation)
    }

    /// How far apart two camera poses are: their centres (metres) and rotations (degrees).
    pub fn difference(&self, other: &WorldToCamera) -> metrics::PoseError {
        let isometry = |m| CameraPose::from_world_to_camera(m).isometry();
        metrics::pose_error(&isometry(self), &isometry(other))
    }

    /// The rotation's entries row by row.
    #[inline]
    pub fn rotation_rows(&self) -> [f64; 9] {
        let r = &self.rotation;
        [
            r[(0, 0)],
            r[(0, 1)],
            r[(0, 2)],
            r[(1, 0)],
            r[(1, 1)],
            r[(1, 2)],
            r[(2, 0)],
            r[(2, 1)],
            r[(2, 2)],
        ]
    }

    /// The same view from a camera moved by `shift` along its own axes (x right, y down,
    /// z forward; metres).
    pub fn moved(&self, shift: Vector3<f64>) -> WorldToCamera {
        WorldToCamera { rotation: self.rotation, translation: self.translation - shift }
    }

    /// Applies a left perturbation `(w, dt)` in the camera frame.
    pub fn retract(&self, step: &Vector6<f64>) -> WorldToCamera {
        let turn = Rotation3::new(Vector3::new(step[0], step[1], step[2]));
        WorldToCamera {
            rotation: turn * self.rotation,
            translation: turn * self.translation + Vector3::new(step[3], step[4], step[5]),
        }
    }
}

/// Estimates the camera-to-world pose of one frame.
///
/// Errors are reserved for unusable input (too few, non-finite or degenerate correspondences,
/// bad intrinsics or options); a frame that is valid but cannot be localized returns
/// `Ok` with a [`Verdict::NotLocalized`].
pub fn solve_pose(
    input: &Correspondences<'_>,
    intrinsics: &Intrinsics,
    options: &RansacOptions,
) -> Result<PoseEstimate, Error> {
    let start = Instant::now();
    options.validate()?;
    let data = input::Prepared::new(input, intrinsics, options.use_uncertainties)?;
    let points = &data.points;
    let n = points.len();
    let search = ransac::ransac(&data, options);
    let ransac_ms = elapsed_ms(start);

    let mut estimate = PoseEstimate {
        verdict: Verdict::NotLocalized { reason: NotLocalizedReason::NoHypothesis },
        pose: None,
        candidate: None,
        correspondences: n,
        inliers: 0,
        inlier_ratio: 0.0,
        inlier_spread_px: 0.0,
        reprojection_error_px: None,
        pose_std: None,
        iterations: search.iterations,
        refinement_iterations: 0,
        time_ms: Timing { ransac: ransac_ms, refinement: 0.0, total: ransac_ms },
    };
    let Some(best) = search.best else {
        return Ok(estimate);
    };

    let refined = refine::refine(points, best.pose, options);
    let inliers = points.subset(refined.inliers.iter().copied());
    let squared_errors = points.squared_errors(&refined.pose);
    let mut errors: Vec<f64> = refined.inliers.iter().map(|&i| squared_errors[i].sqrt()).collect();
    estimate.inliers = errors.len();
    estimate.inlier_ratio = errors.len() as f64 / n as f64;
    estimate.inlier_spread_px = narrowest_spread_px(&inliers);
    estimate.reprojection_error_px = error_stats(&mut errors);
    estimate.refinement_iterations = refined.iterations;
    let std = refine::pose_std(&inliers, &refined.pose);
    estimate.pose_std = std.map(|(rotation, position)| PoseStd {
        rotation_deg: rotation.to_degrees(),
        position_m: position,
    });
    estimate.candidate = Some(refined.pose);
    estimate.verdict = verdict(&estimate, options);
    if estimate.is_localized() {
        estimate.pose = Some(CameraPose::from_world_to_camera(&refined.pose));
    }
    let total = elapsed_ms(start);
    estimate.time_ms = Timing { ransac: ransac_ms, refinement: total - ransac_ms, total };
    Ok(estimate)
}

/// Alternative poses for a frame whose best RANSAC pose a later check refused (the scene
/// map's): the best-supported distinct poses of many P3P hypotheses, most inliers first.
/// Where the coordinates are off by decimetres in places, RANSAC's single best pose can be
/// a metre off while a pose near the truth is among the next few dozen (docs/scene-map.md).
pub fn ranked_hypotheses(
    input: &Correspondences<'_>,
    intrinsics: &Intrinsics,
    options: &HypothesisOptions,
) -> Result<Vec<WorldToCamera>, Error> {
    let threshold = options.inlier_threshold_px;
    if options.samples == 0 || !threshold.is_finite() || threshold <= 0.0 {
        return Err(Error::InvalidInput(format!("bad hypothesis options {options:?}")));
    }
    let data = input::Prepared::new(input, intrinsics, true)?;
    Ok(ransac::ranked_hypotheses(&data, options))
}

fn verdict(estimate: &PoseEstimate, options: &RansacOptions) -> Verdict {
    let reason = if estimate.inliers < options.min_inliers {
        NotLocalizedReason::TooFewInliers {
            inliers: estimate.inliers,
            required: options.min_inliers,
        }
    } else if estimate.inlier_ratio < options.min_inlier_ratio {
        NotLocalizedReason::LowInlierRatio {
            ratio: estimate.inlier_ratio,
            required: options.min_inlier_ratio,
        }
    } else if estimate.inlier_spread_px < options.min_inlier_spread_px {
        NotLocalizedReason::ClusteredInliers {
            spread_px: estimate.inlier_spread_px,
            required: options.min_inlier_spread_px,
        }
    } else {
        match estimate.pose_std {
            Some(std)
                if std.rotation_deg <= options.max_rotation_std_deg
                    && std.position_m <= options.max_position_std_m =>
            {
                return Verdict::Localized;
            }
            pose_std => NotLocalizedReason::IllConditioned { pose_std },
        }
    };
    Verdict::NotLocalized { reason }
}

/// Standard deviation of the pixels along their narrowest direction.
fn narrowest_spread_px(points: &input::Points) -> f64 {
    let n = points.len() as f64;
    if n == 0.0 {
        return 0.0;
    }
    let u: Vec<f64> = points.xn.iter().map(|x| x * points.fx).collect();
    let v: Vec<f64> = points.yn.iter().map(|y| y * points.fy).collect();
    let (mu, mv) = (u.iter().sum::<f64>() / n, v.iter().sum::<f64>() / n);
    let (mut suu, mut suv, mut svv) = (0.0, 0.0, 0.0);
    for (a, b) in u.iter().zip(&v) {
        let (du, dv) = (a - mu, b - mv);
        suu += du * du;
        suv += du * dv;
        svv += dv * dv;
    }
    let (suu, suv, svv) = (suu / n, suv / n, svv / n);
    let half_trace = 0.5 * (suu + svv);
    let gap = (0.25 * (suu - svv) * (suu - svv) + suv * suv).sqrt();
    (half_trace - gap).max(0.0).sqrt()
}

fn error_stats(errors: &mut [f64]) -> Option<ErrorStats> {
    if errors.is_empty() {
        return None;
    }
    let mean = errors.iter().sum::<f64>() / errors.len() as f64;
    Some(ErrorStats { median: metrics::median(errors), mean })
}

fn elapsed_ms(since: Instant) -> f64 {
    since.elapsed().as_secs_f64() * 1e3
}
