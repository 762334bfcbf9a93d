//! Levenberg-Marquardt on SE(3) with a robust loss (IRLS weights), and the final
//! "optimise, re-collect inliers" loop.
//!
//! The pose is perturbed on the left in the camera frame: `Xc' = exp(w) Xc + dt`, i.e.
//! `R' = exp(w) R`, `t' = exp(w) t + dt`. Normal equations are summed in fixed chunks of
//! correspondences and the chunk sums are added in order, so the result does not depend on
//! whether the chunks ran in parallel.

use nalgebra::{Matrix6, Rotation3, Vector3, Vector6};
use rayon::prelude::*;

use super::WorldToCamera;
use super::input::{Motion, Points};
use super::options::{RansacOptions, RobustLoss};

const CHUNK: usize = 512;
/// Below this many correspondences the chunks run on the calling thread.
const PARALLEL_MIN: usize = 2048;

pub(crate) struct Optimised {
    pub pose: WorldToCamera,
    pub iterations: usize,
}

/// Minimises the robust reprojection cost over all of `points`, starting at `start`.
pub(crate) fn optimise(
    points: &Points,
    start: WorldToCamera,
    loss: &RobustLoss,
    max_iterations: usize,
) -> Optimised {
    let mut pose = start;
    let mut current = normal_equations(points, &pose, Some(loss));
    let mut damping = 1e-4;
    let mut iterations = 0;
    while iterations < max_iterations {
        iterations += 1;
        let mut h = current.h;
        for k in 0..6 {
            h[(k, k)] += damping * h[(k, k)].max(1e-12);
        }
        let Some(step) = h.cholesky().map(|c| c.solve(&-current.g)) else { break };
        let candidate = pose.retract(&step);
        let next = normal_equations(points, &candidate, Some(loss));
        if next.cost < current.cost {
            let decrease = current.cost - next.cost;
            pose = candidate;
            current = next;
            damping = (damping * 0.1).max(1e-10);
            let tiny_step = step.fixed_rows::<3>(0).norm() < 1e-10
                && step.fixed_rows::<3>(3).norm() < 1e-10 * (1.0 + pose.translation.norm());
            if tiny_step || decrease <= 1e-10 * current.cost {
                break;
            }
        } else {
            damping *= 10.0;
            if damping > 1e6 {
                break;
            }
        }
    }
    Optimised { pose, iterations }
}

pub(crate) struct Refinement {
    pub pose: WorldToCamera,
    pub inliers: Vec<usize>,
    pub iterations: usize,
}

/// Optimises over the inliers and re-collects them until the inlier set stops growing.
pub(crate) fn refine(points: &Points, start: WorldToCamera, options: &RansacOptions) -> Refinement {
    let tau2 = options.inlier_threshold_px * options.inlier_threshold_px;
    let mut pose = start;
    let mut inliers = points.inliers(&pose, tau2);
    let mut iterations = 0;
    for _ in 0..options.refine_rounds {
        if inliers.len() < 4 {
            break;
        }
        let subset = points.subset(inliers.iter().copied());
        let optimised = optimise(&subset, pose, &options.loss, options.refine_iterations);
        iterations += optimised.iterations;
        pose = optimised.pose;
        let previous = inliers.len();
        inliers = points.inliers(&pose, tau2);
        if inliers.len() <= previous {
            break;
        }
    }
    Refinement { pose, inliers, iterations }
}

/// One-sigma uncertainty of the pose from the Gauss-Newton covariance `s^2 H^-1` over
/// `points`: (rotation in radians, camera position in the world's units), worst axis each.
/// The camera centre moves by `-R^T dt` to first order, so its spread is that of `dt`.
pub(crate) fn pose_std(points: &Points, pose: &WorldToCamera) -> Option<(f64, f64)> {
    if points.len() < 4 {
        return None;
    }
    let normal = normal_equations(points, pose, None);
    let residual_variance = normal.cost / (2 * points.len() - 6) as f64;
    let covariance = normal.h.try_inverse()? * residual_variance;
    let worst = |offset: usize| {
        let block = covariance.fixed_view::<3, 3>(offset, offset).into_owned();
        block.symmetric_eigenvalues().max().max(0.0).sqrt()
    };
    let (rotation, position) = (worst(0), worst(3));
    (rotation.is_finite() && position.is_finite()).then_some((rotation, position))
}

impl WorldToCamera {
    /// Applies a left perturbation `(w, dt)` in the camera frame.
    fn retract(&self, step: &Vector6<f64>) -> WorldToCamera {
        let turn = Rotation3::new(Vector3::new(step[0], step[1], step[2]));
        WorldToCamera {
            rotation: turn * self.rotation,
            translation: turn * self.translation + Vector3::new(step[3], step[4], step[5]),
        }
    }
}

/// Gauss-Newton normal equations `H = sum w J^T J`, `g = sum w J^T r` and the robust cost.
#[derive(Clone, Copy)]
struct Normal {
    h: Matrix6<f64>,
    g: Vector6<f64>,
    cost: f64,
}

/// `loss: None` gives plain least squares (for the covariance).
fn normal_equations(points: &Points, pose: &WorldToCamera, loss: Option<&RobustLoss>) -> Normal {
    let motion = Motion::new(pose);
    let chunk = |c: usize| {
        let range = c * CHUNK..((c + 1) * CHUNK).min(points.len());
        accumulate(points, &motion, loss, range)
    };
    let chunks = points.len().div_ceil(CHUNK);
    let partial: Vec<Normal> = if points.len() >= PARALLEL_MIN {
        (0..chunks).into_par_iter().map(chunk).collect()
    } else {
        (0..chunks).map(chunk).collect()
    };
    let zero = Normal { h: Matrix6::zeros(), g: Vector6::zeros(), cost: 0.0 };
    partial.into_iter().fold(zero, |s, p| Normal { h: s.h + p.h, g: s.g + p.g, cost: s.cost + p.cost })
}

fn accumulate(
    points: &Points,
    motion: &Motion,
    loss: Option<&RobustLoss>,
    range: std::ops::Range<usize>,
) -> Normal {
    let (fx, fy) = (points.fx, points.fy);
    let mut h = [[0.0f64; 6]; 6];
    let mut g = [0.0f64; 6];
    let mut cost = 0.0;
    for i in range {
        let (x, y, z) = motion.apply(points.wx[i], points.wy[i], points.wz[i]);
        if !(z > 0.0) {
            continue;
        }
        let inv_z = 1.0 / z;
        let (u, v) = (x * inv_z, y * inv_z);
        let eu = fx * (u - points.xn[i]);
        let ev = fy * (v - points.yn[i]);
        let e2 = eu * eu + ev * ev;
        let (rho, w) = loss.map_or((e2, 1.0), |l| l.cost_and_weight(e2));
        cost += rho;
        // d(eu, ev) / d(w, dt) for Xc' = Xc + w x Xc + dt.
        let ju = [-fx * u * v, fx * (1.0 + u * u), -fx * v, fx * inv_z, 0.0, -fx * u * inv_z];
        let jv = [-fy * (1.0 + v * v), fy * u * v, fy * u, 0.0, fy * inv_z, -fy * v * inv_z];
        for a in 0..6 {
            let (wu, wv) = (w * ju[a], w * jv[a]);
            g[a] += wu * eu + wv * ev;
            for b in a..6 {
                h[a][b] += wu * ju[b] + wv * jv[b];
            }
        }
    }
    let h = Matrix6::from_fn(|a, b| if a <= b { h[a][b] } else { h[b][a] });
    Normal { h, g: Vector6::from(g), cost }
}
