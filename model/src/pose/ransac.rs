//! Hypothesise-and-verify: P3P on random samples of three, scored by MSAC.
//!
//! Hypotheses are drawn in batches that run in parallel. Hypothesis `i` uses its own random
//! stream (seed, i) and every decision inside a batch depends only on the state at the start
//! of the batch, so the result is the same on any number of threads.
//!
//! Each P3P solution is first checked on a probe of about a hundred fixed random
//! correspondences, which also picks among the (up to four) solutions; only a solution with
//! enough probe inliers gets the full score. Checking one extra "fourth point" instead (as
//! DSAC* does) would reject a correct solution whenever that point is an outlier, so at
//! inlier ratio w it needs 1/w times more samples: ten times more at 90 % outliers.

use rayon::prelude::*;

use super::input::{Points, Prepared};
use super::options::{HypothesisOptions, RansacOptions};
use super::{WorldToCamera, p3p, refine, vectorised};

/// Correspondences in the pre-test that every surviving hypothesis must pass.
const PROBE_SIZE: usize = 96;
/// Probe inliers a solution needs before any hypothesis has been scored: a wrong pose
/// rarely explains two random correspondences, a right one at 10 % inliers fails this once
/// in two thousand times.
const MIN_PROBE_INLIERS: usize = 2;
/// Correspondences in a minimal sample.
const SAMPLE: usize = 3;
/// Batch sizes double from the first to the last, so easy frames stop after few hypotheses
/// while hard ones amortise the parallel dispatch.
const FIRST_BATCH: usize = 8;
const LAST_BATCH: usize = 256;
/// Inliers used by the local optimisation inside RANSAC (a stride subset of all of them).
const LOCAL_OPTIMISATION_POINTS: usize = 192;
const LOCAL_OPTIMISATION_ITERATIONS: usize = 4;
/// Smallest pool the uncertainty-ordered sampling draws from.
const MIN_POOL: usize = 8;
/// A probe inlier count this many standard deviations below the best hypothesis's expected
/// count rejects the hypothesis.
const PROBE_SIGMAS: f64 = 2.0;

/// The best hypothesis found.
#[derive(Debug, Clone, Copy)]
pub(crate) struct Hypothesis {
    pub pose: WorldToCamera,
    /// MSAC cost over all correspondences.
    pub cost: f64,
    pub inliers: usize,
    /// Which hypothesis it came from: breaks cost ties so results are order-independent.
    index: usize,
}

pub(crate) struct RansacOutcome {
    pub best: Option<Hypothesis>,
    pub iterations: usize,
}

pub(crate) fn ransac(data: &Prepared, options: &RansacOptions) -> RansacOutcome {
    let points = &data.points;
    let n = points.len();
    let tau2 = options.inlier_threshold_px * options.inlier_threshold_px;
    let sampler = Sampler { n, order: data.order.as_deref(), growth: options.sampling_pool_growth };
    let probe = points.subset(probe_indices(n, options.seed).into_iter());

    let mut best: Option<Hypothesis> = None;
    // Inliers of the best hypothesis among the first k correspondences of the sampling order.
    let mut best_prefix_inliers: Vec<u32> = Vec::new();
    // log P(no drawn sample was all-inlier w.r.t. the best hypothesis's inliers).
    let mut log_miss = 0.0;
    let log_tolerance = (1.0 - options.confidence).ln();
    let mut drawn = 0;
    let mut batch = FIRST_BATCH;
    while drawn < options.max_iterations {
        if best.is_some() && drawn >= options.min_iterations && log_miss <= log_tolerance {
            break;
        }
        let end = (drawn + batch).min(options.max_iterations);
        let probe_min =
            best.map_or(0, |b| probe_threshold(b.inliers as f64 / n as f64)).max(MIN_PROBE_INLIERS);
        let context = Context {
            points,
            probe: &probe,
            sampler: &sampler,
            seed: options.seed,
            tau2,
            probe_min,
        };
        let generate = |i| context.hypothesis(i);
        let found =
            (drawn..end).into_par_iter().with_min_len(4).filter_map(generate).reduce_with(better);
        batch = (batch * 2).min(LAST_BATCH);

        // Later batches have higher indices, so a tie keeps the earlier best.
        match found.filter(|c| best.is_none_or(|b| c.cost < b.cost)) {
            Some(mut candidate) => {
                if options.local_optimisation {
                    locally_optimise(points, &mut candidate, options, tau2);
                }
                best_prefix_inliers = prefix_inliers(points, &sampler, &candidate.pose, tau2);
                best = Some(candidate);
                log_miss = sampler.log_miss_probability(0..end, &best_prefix_inliers);
            }
            None if best.is_some() => {
                log_miss += sampler.log_miss_probability(drawn..end, &best_prefix_inliers);
            }
            None => {}
        }
        drawn = end;
    }
    RansacOutcome { best, iterations: drawn }
}

/// What every hypothesis of a batch reads.
struct Context<'a> {
    points: &'a Points,
    probe: &'a Points,
    sampler: &'a Sampler<'a>,
    seed: u64,
    tau2: f64,
    probe_min: usize,
}

impl Context<'_> {
    /// One hypothesis from sample `index`, or `None` when it fails a pre-test.
    fn hypothesis(&self, index: usize) -> Option<Hypothesis> {
        if vectorised::available() {
            // SAFETY: the CPU has the features `hypothesis_avx2` is compiled for.
            return unsafe { self.hypothesis_avx2(index) };
        }
        self.hypothesis_portable(index)
    }

    #[cfg_attr(target_arch = "x86_64", target_feature(enable = "avx2,fma"))]
    fn hypothesis_avx2(&self, index: usize) -> Option<Hypothesis> {
        self.hypothesis_portable(index)
    }

    #[inline(always)]
    fn hypothesis_portable(&self, index: usize) -> Option<Hypothesis> {
        let Context { points, probe, sampler, seed, tau2, probe_min } = *self;
        let sample = sampler.draw(seed, index);
        let bearings = sample.map(|k| points.bearing(k));
        let world = sample.map(|k| points.world(k));
        let solutions = p3p::solve(&bearings, &world);
        let pose = if probe.len() < points.len() {
            let (pose, probe_inliers) = solutions
                .as_slice()
                .iter()
                .map(|pose| (*pose, probe.count_inliers(pose, tau2)))
                .reduce(|best, next| if next.1 > best.1 { next } else { best })?;
            if probe_inliers < probe_min {
                return None;
            }
            pose
        } else {
            // Few correspondences: the probe would be all of them, so score every solution.
            let (pose, cost, inliers) = solutions
                .as_slice()
                .iter()
                .map(|pose| {
                    let (cost, inliers) = points.msac(pose, tau2);
                    (*pose, cost, inliers)
                })
                .reduce(|best, next| if next.1 < best.1 { next } else { best })?;
            return Some(Hypothesis { pose, cost, inliers, index });
        };
        let (cost, inliers) = points.msac(&pose, tau2);
        Some(Hypothesis { pose, cost, inliers, index })
    }
}

/// The `options.keep` best-supported distinct poses of `options.samples` hypotheses, most
/// inliers first (ties by sample index, so the same on any thread count). Samples come from
/// the sampler's growing pool, which ends at the less uncertain half of the correspondences.
pub(crate) fn ranked_hypotheses(
    data: &Prepared,
    options: &HypothesisOptions,
) -> Vec<WorldToCamera> {
    let points = &data.points;
    let n = points.len();
    let growth = options.samples.saturating_mul(8).max(1);
    let sampler = Sampler { n, order: data.order.as_deref(), growth };
    let tau2 = options.inlier_threshold_px * options.inlier_threshold_px;
    let mut scored: Vec<(usize, usize, WorldToCamera)> = (0..options.samples)
        .into_par_iter()
        .with_min_len(16)
        .flat_map_iter(|index| {
            let sample = sampler.draw(options.seed, index);
            let bearings = sample.map(|k| points.bearing(k));
            let world = sample.map(|k| points.world(k));
            let solutions = p3p::solve(&bearings, &world);
            let scored: Vec<_> = solutions
                .as_slice()
                .iter()
                .map(|pose| (points.count_inliers(pose, tau2), index, *pose))
                .collect();
            scored
        })
        .collect();
    scored.sort_by(|a, b| b.0.cmp(&a.0).then(a.1.cmp(&b.1)));
    let mut kept: Vec<WorldToCamera> = Vec::with_capacity(options.keep);
    for (_, _, pose) in scored {
        if kept.len() >= options.keep {
            break;
        }
        if kept.iter().all(|k| !options.same_pose(k, &pose)) {
            kept.push(pose);
        }
    }
    kept
}

/// The better of two hypotheses: lower cost, then lower index.
fn better(a: Hypothesis, b: Hypothesis) -> Hypothesis {
    match a.cost.total_cmp(&b.cost).then(a.index.cmp(&b.index)) {
        std::cmp::Ordering::Greater => b,
        _ => a,
    }
}

/// Least-squares polish of a new best hypothesis on a subset of its inliers; kept only if
/// it lowers the cost over all correspondences.
fn locally_optimise(
    points: &Points,
    hypothesis: &mut Hypothesis,
    options: &RansacOptions,
    tau2: f64,
) {
    let inliers = points.inliers(&hypothesis.pose, tau2);
    if inliers.len() < 6 {
        return;
    }
    let stride = inliers.len().div_ceil(LOCAL_OPTIMISATION_POINTS);
    let subset = points.subset(inliers.iter().copied().step_by(stride));
    let polished =
        refine::optimise(&subset, hypothesis.pose, &options.loss, LOCAL_OPTIMISATION_ITERATIONS)
            .pose;
    let (cost, count) = points.msac(&polished, tau2);
    if cost < hypothesis.cost {
        hypothesis.pose = polished;
        hypothesis.cost = cost;
        hypothesis.inliers = count;
    }
}

/// Minimum probe inliers for a hypothesis that could match the best one's inlier ratio.
fn probe_threshold(ratio: f64) -> usize {
    let expected = PROBE_SIZE as f64 * ratio;
    let sd = (expected * (1.0 - ratio)).sqrt();
    (expected - PROBE_SIGMAS * sd).floor().max(0.0) as usize
}

/// A fixed pseudo-random subset of the correspondences for the probe.
fn probe_indices(n: usize, seed: u64) -> Vec<usize> {
    let mut rng = SplitMix64::stream(seed, u64::MAX);
    let mut indices: Vec<usize> = (0..n).collect();
    let take = PROBE_SIZE.min(n);
    for i in 0..take {
        let j = i + rng.below(n - i);
        indices.swap(i, j);
    }
    indices.truncate(take);
    indices
}

/// Running count of the hypothesis's inliers along the sampling order.
fn prefix_inliers(
    points: &Points,
    sampler: &Sampler<'_>,
    pose: &WorldToCamera,
    tau2: f64,
) -> Vec<u32> {
    let mut prefix = Vec::with_capacity(points.len() + 1);
    prefix.push(0);
    let mut count = 0;
    for rank in 0..points.len() {
        count += (points.squared_error(sampler.point_at(rank), pose) < tau2) as u32;
        prefix.push(count);
    }
    prefix
}

/// Draws samples of three, uniformly or (PROSAC-style) from a pool of the least uncertain
/// correspondences that grows with the hypothesis index: after `t` of `growth` hypotheses
/// it holds about n (t / growth)^(1/3) points, PROSAC's schedule for samples of three.
struct Sampler<'a> {
    n: usize,
    order: Option<&'a [u32]>,
    growth: usize,
}

impl Sampler<'_> {
    fn pool_size(&self, index: usize) -> usize {
        if self.order.is_none() {
            return self.n;
        }
        let share = ((index + 1) as f64 / self.growth as f64).cbrt();
        ((self.n as f64 * share).ceil() as usize).clamp(MIN_POOL.min(self.n), self.n)
    }

    /// log of the probability that none of the samples `range` was all-inlier, for a
    /// hypothesis with `prefix_inliers[k]` inliers among the first k points of the order.
    /// Summing per sample covers any mix of pool sizes: that is the RANSAC stopping rule
    /// for uniform sampling and PROSAC's for the growing pool.
    fn log_miss_probability(&self, range: std::ops::Range<usize>, prefix_inliers: &[u32]) -> f64 {
        let miss = |pool: usize| {
            let inliers = prefix_inliers[pool] as f64;
            let all_inlier: f64 =
                (0..SAMPLE).map(|j| ((inliers - j as f64) / (pool - j) as f64).max(0.0)).product();
            (-all_inlier).ln_1p()
        };
        match self.order {
            None => range.len() as f64 * miss(self.n),
            Some(_) => range.map(|i| miss(self.pool_size(i))).sum(),
        }
    }

    fn point_at(&self, rank: usize) -> usize {
        self.order.map_or(rank, |order| order[rank] as usize)
    }

    fn draw(&self, seed: u64, index: usize) -> [usize; SAMPLE] {
        let mut rng = SplitMix64::stream(seed, index as u64);
        let pool = self.pool_size(index);
        let mut sample = [0usize; SAMPLE];
        let mut len = 0;
        while len < SAMPLE {
            let rank = rng.below(pool);
            if !sample[..len].contains(&rank) {
                sample[len] = rank;
                len += 1;
            }
        }
        sample.map(|rank| self.point_at(rank))
    }
}

/// SplitMix64 (Steele, Lea & Flood 2014) with one stream per hypothesis: a few nanoseconds
/// to start and draw from, where seeding a ChaCha generator per hypothesis costs a hundred,
/// and its output is fixed by this code rather than by a dependency's version.
struct SplitMix64(u64);

impl SplitMix64 {
    const GAMMA: u64 = 0x9e37_79b9_7f4a_7c15;

    fn stream(seed: u64, index: u64) -> SplitMix64 {
        let mut start = SplitMix64(seed);
        let key = start.next();
        SplitMix64(key ^ SplitMix64(index).next())
    }

    fn next(&mut self) -> u64 {
        self.0 = self.0.wrapping_add(Self::GAMMA);
        let mut z = self.0;
        z = (z ^ (z >> 30)).wrapping_mul(0xbf58_476d_1ce4_e5b9);
        z = (z ^ (z >> 27)).wrapping_mul(0x94d0_49bb_1331_11eb);
        z ^ (z >> 31)
    }

    /// Uniform in `0..n` by multiply-shift; its bias of at most n / 2^64 is immaterial.
    fn below(&mut self, n: usize) -> usize {
        ((self.next() as u128 * n as u128) >> 64) as usize
    }
}
