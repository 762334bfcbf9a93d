//! Levenberg-Marquardt on SE(3) with a robust loss (IRLS weights), and the final
//! "optimise, re-collect inliers" loop.
//!
//! The pose is perturbed on the left in the camera frame: `Xc' = exp(w) Xc + dt`, i.e.
//! `R' = exp(w) R`, `t' = exp(w) t + dt`. Normal equations are summed in fixed chunks of
//! correspondences and the chunk sums are added in order, so the result does not depend on
//! whether the chunks ran in parallel.

use nalgebra::{Matrix6, Vector6};
use rayon::prelude::*;

use super::input::{Motion, Points};
use super::options::{RansacOptions, RobustLoss};
use super::{WorldToCamera, vectorised};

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
            // Gauss-Newton converges quadratically near the minimum: a relative decrease this
            // small moves the pose far below the noise.
            if tiny_step || decrease <= 1e-6 * current.cost {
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

/// Gauss-Newton normal equations `H = sum w J^T J`, `g = sum w J^T r` and the robust cost.
#[derive(Clone, Copy)]
struct Normal {
    h: Matrix6<f64>,
    g: Vector6<f64>,
    cost: f64,
}

/// `loss: None` gives plain least squares (for the covariance).
fn normal_equations(points: &Points, pose: &WorldToCamera, loss: Option<&RobustLoss>) -> Normal {
    match loss {
        None => chunked(points, pose, &Squared),
        Some(&RobustLoss::Huber { scale_px }) => chunked(points, pose, &Huber { scale: scale_px }),
        Some(&RobustLoss::Cauchy { scale_px }) => {
            chunked(points, pose, &Cauchy { scale2: scale_px * scale_px })
        }
    }
}

fn chunked<K: Kernel>(points: &Points, pose: &WorldToCamera, kernel: &K) -> Normal {
    let motion = Motion::new(pose);
    let chunk = |c: usize| {
        let range = c * CHUNK..((c + 1) * CHUNK).min(points.len());
        if vectorised::available() {
            // SAFETY: the CPU has the features `accumulate_avx2` is compiled for.
            unsafe { accumulate_avx2(points, &motion, kernel, range) }
        } else {
            accumulate(points, &motion, kernel, range)
        }
    };
    let chunks = points.len().div_ceil(CHUNK);
    let partial: Vec<Normal> = if points.len() >= PARALLEL_MIN {
        (0..chunks).into_par_iter().map(chunk).collect()
    } else {
        (0..chunks).map(chunk).collect()
    };
    let zero = Normal { h: Matrix6::zeros(), g: Vector6::zeros(), cost: 0.0 };
    partial.into_iter().fold(zero, |s, p| Normal {
        h: s.h + p.h,
        g: s.g + p.g,
        cost: s.cost + p.cost,
    })
}

/// Correspondences processed side by side: the per-lane arithmetic is written so that the
/// compiler turns it into SIMD.
const LANES: usize = 8;

/// A robust loss in the form the vectorised loop wants: per squared error the IRLS weight and
/// a per-lane cost term, and how a block of terms becomes cost.
trait Kernel: Sync {
    /// The cost term of a padding lane.
    const PAD: f64;
    fn weight_and_term(&self, squared_error: f64) -> (f64, f64);
    fn block_cost(&self, terms: &[f64; LANES]) -> f64;
}

struct Squared;
struct Huber {
    scale: f64,
}
/// The terms are `1 + e^2 / c^2`; one logarithm of their product per block replaces eight.
struct Cauchy {
    scale2: f64,
}

impl Kernel for Squared {
    const PAD: f64 = 0.0;
    #[inline(always)]
    fn weight_and_term(&self, squared_error: f64) -> (f64, f64) {
        (1.0, squared_error)
    }
    #[inline(always)]
    fn block_cost(&self, terms: &[f64; LANES]) -> f64 {
        terms.iter().sum()
    }
}

impl Kernel for Huber {
    const PAD: f64 = 0.0;
    #[inline(always)]
    fn weight_and_term(&self, squared_error: f64) -> (f64, f64) {
        let e = squared_error.sqrt();
        let inside = e <= self.scale;
        let weight = if inside { 1.0 } else { self.scale / e };
        let term =
            if inside { squared_error } else { 2.0 * self.scale * e - self.scale * self.scale };
        (weight, term)
    }
    #[inline(always)]
    fn block_cost(&self, terms: &[f64; LANES]) -> f64 {
        terms.iter().sum()
    }
}

impl Kernel for Cauchy {
    const PAD: f64 = 1.0;
    #[inline(always)]
    fn weight_and_term(&self, squared_error: f64) -> (f64, f64) {
        let term = 1.0 + squared_error / self.scale2;
        (1.0 / term, term)
    }
    #[inline(always)]
    fn block_cost(&self, terms: &[f64; LANES]) -> f64 {
        self.scale2 * terms.iter().product::<f64>().ln()
    }
}

#[cfg_attr(target_arch = "x86_64", target_feature(enable = "avx2,fma"))]
fn accumulate_avx2<K: Kernel>(
    points: &Points,
    motion: &Motion,
    kernel: &K,
    range: std::ops::Range<usize>,
) -> Normal {
    accumulate(points, motion, kernel, range)
}

#[inline(always)]
fn accumulate<K: Kernel>(
    points: &Points,
    motion: &Motion,
    kernel: &K,
    range: std::ops::Range<usize>,
) -> Normal {
    let (fx, fy) = (points.fx, points.fy);
    // 21 entries of the upper triangle of H, then the 6 of g, per lane.
    let mut sums = [[0.0f64; LANES]; 27];
    let mut cost = 0.0;
    let mut start = range.start;
    while start < range.end {
        let len = (range.end - start).min(LANES);
        let load = |v: &[f64]| {
            let mut lanes = [0.0; LANES];
            lanes[..len].copy_from_slice(&v[start..start + len]);
            lanes
        };
        let (xn, yn) = (load(&points.xn), load(&points.yn));
        let (wx, wy, wz) = (load(&points.wx), load(&points.wy), load(&points.wz));
        let mut jacobian = [[0.0f64; LANES]; 12];
        let mut residual = [[0.0f64; LANES]; 2];
        let mut weight = [0.0f64; LANES];
        let mut terms = [K::PAD; LANES];
        for l in 0..LANES {
            let (x, y, z) = motion.apply(wx[l], wy[l], wz[l]);
            // Padding lanes and points behind the camera get weight 0 and finite values.
            let valid = l < len && z > 0.0;
            let inv_z = if valid { 1.0 / z } else { 1.0 };
            let (u, v) = (x * inv_z, y * inv_z);
            let eu = fx * (u - xn[l]);
            let ev = fy * (v - yn[l]);
            let (w, term) = kernel.weight_and_term(eu * eu + ev * ev);
            weight[l] = if valid { w } else { 0.0 };
            terms[l] = if valid { term } else { K::PAD };
            residual[0][l] = eu;
            residual[1][l] = ev;
            // d(eu, ev) / d(w, dt) for Xc' = Xc + w x Xc + dt.
            let d_u = [-fx * u * v, fx * (1.0 + u * u), -fx * v, fx * inv_z, 0.0, -fx * u * inv_z];
            let d_v = [-fy * (1.0 + v * v), fy * u * v, fy * u, 0.0, fy * inv_z, -fy * v * inv_z];
            for k in 0..6 {
                jacobian[k][l] = d_u[k];
                jacobian[6 + k][l] = d_v[k];
            }
        }
        let mut entry = 0;
        for a in 0..6 {
            for b in a..6 {
                for l in 0..LANES {
                    sums[entry][l] += weight[l]
                        * (jacobian[a][l] * jacobian[b][l]
                            + jacobian[6 + a][l] * jacobian[6 + b][l]);
                }
                entry += 1;
            }
        }
        for a in 0..6 {
            for l in 0..LANES {
                sums[21 + a][l] += weight[l]
                    * (jacobian[a][l] * residual[0][l] + jacobian[6 + a][l] * residual[1][l]);
            }
        }
        cost += kernel.block_cost(&terms);
        start += len;
    }
    let total = |k: usize| sums[k].iter().sum::<f64>();
    let mut h = Matrix6::zeros();
    let mut entry = 0;
    for a in 0..6 {
        for b in a..6 {
            h[(a, b)] = total(entry);
            h[(b, a)] = h[(a, b)];
            entry += 1;
        }
    }
    Normal { h, g: Vector6::from_fn(|a, _| total(21 + a)), cost }
}
