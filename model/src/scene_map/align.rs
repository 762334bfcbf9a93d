//! Direct image alignment of a query against a scene map: the pose (and a brightness gain
//! and offset, for lighting that differs from the capture's) that makes the map's points land
//! on pixels of their own brightness. Levenberg-Marquardt with Huber weights on an image
//! pyramid, coarse to fine; each step's visible points are those nearest the camera in
//! their 4-pixel bin (a z-buffer), so surfaces behind others do not pull.

use std::time::Instant;

use nalgebra::{SMatrix, SVector, Vector3, Vector6};
use rayon::prelude::*;
use serde::{Deserialize, Serialize};

use super::calibration::wrong_starts;
use super::features::FeatureMatches;
use super::views::ViewsFrom;
use super::{GrayImage, SceneMap, detail_image};
use crate::camera::Intrinsics;
use crate::pose::WorldToCamera;

type Mat8 = SMatrix<f64, 8, 8>;
/// Regions per side for the verdict's spatial check.
const REGIONS: usize = 4;
type Vec8 = SVector<f64, 8>;

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct AlignmentOptions {
    /// Pyramid levels; the coarsest is 2^(levels-1) times smaller than the map's scale.
    pub levels: usize,
    /// Most Levenberg-Marquardt iterations per level.
    pub iterations: usize,
    /// Fewest visible map points for an alignment (at the finest level).
    pub min_points: usize,
    /// Fewest for a pose near none of the network's ([`AlignmentOptions::min_correlation_far`]):
    /// a view that shows only a corner of the map can fit a wrong pose well (base room b0:
    /// 0.79 m off at 0.80 with 1090 points, 0.33 m off at 0.77 with 1733; of 869 right
    /// poses on the base rooms, none had fewer than 2354; docs/scene-map.md). Also for any
    /// pose that scores under [`AlignmentOptions::settle_correlation`], whatever its
    /// support: base room b1 reported a pose 10 cm off at 0.29 near the solver's with 1842
    /// points, while the base rooms' right poses with under 2000 scored 0.73 or more.
    pub min_points_far: usize,
    /// Before the coarsest level, the start pose is turned about the camera's x and y axes
    /// on a grid of this reach and step (degrees), and the turn whose view correlates best
    /// starts the descent: a solver pose decimetres off shifts the image like a turn of a
    /// few degrees, more than the descent's basin.
    pub search_deg: f64,
    pub search_step_deg: f64,
    /// Descents tried from the best turns of the search (each at least 3 steps from the
    /// others), best first, until one is trusted.
    pub starts: usize,
    /// Views of the map from the keyframes' positions in every direction that look most
    /// like the query ([`super::views`]), tried as rough starts by [`relocalize`] besides
    /// the network's hypotheses and the keyframes themselves (0: none).
    pub retrieved_views: usize,
    /// Views of the map from positions across the room's free space ([`super::views`]),
    /// tried after the keyframes' views (0: none): a camera can stand metres from every
    /// keyframe.
    pub free_space_views: usize,
    /// The verdict's threshold on [`Alignment::correlation`] for a pose within `near_m` of
    /// the solver's: the network corroborates it ([`Support`]).
    pub min_correlation: f64,
    /// The threshold for a pose within `near_m` of one of the network's other hypotheses
    /// ([`relocalize`]): weaker evidence than the solver's best pose (one of dozens), so
    /// a higher bar (a wrong pose near one scored 0.29, docs/scene-map.md).
    pub min_correlation_hypothesis: f64,
    /// The threshold for a pose near none of the network's poses (found from the
    /// keyframes, or moved far by its descent): the image alone has to carry it (a view of
    /// one repetitive texture can fit a wrong pose at 0.4, docs/scene-map.md).
    pub min_correlation_far: f64,
    /// The threshold for a pose that at least [`CORROBORATING_CORNERS`] of the query's
    /// distinctive matched corners agree with, wherever it is: the corners carry it where
    /// the brightness correlates weakly (base room b0's right poses at 0.15-0.30 with 45-63
    /// corners agreeing, docs/scene-map.md).
    pub min_correlation_corroborated: f64,
    /// The threshold, whatever its support, for a pose that [`relocalize`] finds only by
    /// looking around the search's best pose where that does not pass: at least the far
    /// threshold, and on a calibrated map at least the highest correlation a wrong pose
    /// reached there plus [`AlignmentOptions::wrong_pose_margin`], above the far threshold's
    /// cap ([`AlignmentOptions::for_map`]). Base room a0's wallpaper (wrong poses up to 0.78,
    /// far threshold 0.45): two copies 0.9-1.0 m off passed at 0.76 found so
    /// (docs/scene-map.md).
    pub min_correlation_around: f64,
    /// The threshold for the search's best pose where none passes its own, if it stands
    /// alone ([`stands_alone`]): the query's own measure of how well a wrong pose matches
    /// it, where the room's calibration takes the highest over other images; by default the
    /// bar near the solver's pose ([`AlignmentOptions::min_correlation`]). Base room b1
    /// (thin-lined tiles, far threshold 0.42): 17 right poses refused at 0.26-0.42 pass so,
    /// and one 5.6 cm off (docs/scene-map.md).
    pub min_correlation_alone: f64,
    /// On a calibrated map ([`SceneMap::wrong_pose_correlation`]), the far threshold is the
    /// highest correlation a wrong pose reached there plus this margin, within
    /// [`AlignmentOptions::min_correlation`]..[`AlignmentOptions::min_correlation_far`]
    /// ([`AlignmentOptions::for_map`]): a room without repeated texture has no wrong pose
    /// near 0.45, and right poses of its plain views score 0.05-0.45 (docs/scene-map.md).
    pub wrong_pose_margin: f64,
    /// A pose that the descents from the solver's pose ([`align`]) bring to this
    /// correlation near the solver's ends them at once, unchecked against the remaining
    /// starts and the look beside ([`RIVAL_SHIFTS_M`]); a pose from [`relocalize`]'s search
    /// never does. Not lowered by a room's calibration, which counts copies of a view, not
    /// near misses: settling at room-a3's 0.40 reported a pose 5 cm off at 0.43 where the
    /// look beside had found one within 5 cm at 0.54.
    pub settle_correlation: f64,
    pub near_m: f64,
    /// Two aligned poses whose camera centres are farther apart than this (metres), or
    /// whose rotations differ by more than `distinct_deg`, are different answers: when both
    /// pass, the view is ambiguous ([`Alignment::rival`]), unless the rival's correlation is
    /// under `rival_ratio` times the first's (a ratio test: one match clearly better).
    pub distinct_m: f64,
    pub distinct_deg: f64,
    pub rival_ratio: f64,
}

impl Default for AlignmentOptions {
    fn default() -> Self {
        AlignmentOptions {
            levels: 3,
            iterations: 20,
            min_points: 1000,
            min_points_far: 2000,
            search_deg: 14.0,
            search_step_deg: 2.0,
            starts: 6,
            retrieved_views: 48,
            free_space_views: 24,
            min_correlation: 0.25,
            min_correlation_hypothesis: 0.35,
            min_correlation_far: 0.45,
            min_correlation_corroborated: 0.15,
            min_correlation_around: 0.45,
            min_correlation_alone: 0.25,
            wrong_pose_margin: 0.1,
            settle_correlation: 0.45,
            near_m: 0.5,
            distinct_m: 0.1,
            distinct_deg: 3.0,
            rival_ratio: 0.85,
        }
    }
}

impl AlignmentOptions {
    /// These options with the far threshold of `map`'s calibration, the hypotheses'
    /// threshold not above it, and the threshold of a pose found around a refused one not
    /// below the calibration's measure, uncapped; as they are for a map without one.
    pub fn for_map(&self, map: &SceneMap) -> AlignmentOptions {
        let Some(wrong) = map.wrong_pose_correlation else { return self.clone() };
        let measured = f64::from(wrong) + self.wrong_pose_margin;
        let far = measured.min(self.min_correlation_far).max(self.min_correlation);
        AlignmentOptions {
            min_correlation_far: far,
            min_correlation_around: self.min_correlation_around.min(far).max(measured),
            min_correlation_hypothesis: self.min_correlation_hypothesis.min(far),
            ..self.clone()
        }
    }

    /// Whether two poses are different answers: farther apart than `distinct_m` or turned
    /// by more than `distinct_deg`.
    pub fn distinct(&self, a: &WorldToCamera, b: &WorldToCamera) -> bool {
        let difference = a.difference(b);
        difference.translation_m > self.distinct_m || difference.rotation_deg > self.distinct_deg
    }
}

/// An aligned pose and how well the map agrees with the image there.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Alignment {
    pub pose: WorldToCamera,
    /// How well the map's detail ([`super::detail_image`]) agrees with the image's across
    /// the view: the normalized correlation of the visible points' detail with the image's
    /// in each of 4 x 4 regions, the lower quartile over regions. Near 0 when the pose is
    /// off by more than a pixel or two in some part of the view (a pose that fits one wall
    /// but not the rest), mostly above 0.25 when it is right (docs/scene-map.md).
    pub correlation: f64,
    /// The lowest of the same regions' correlations: a copy of the view along a wallpaper's
    /// stripes matches the stripes, but not the picture hung on them ([`answer`]).
    pub worst_region: f64,
    /// The threshold that applies to this alignment (near its start or not).
    pub required: f64,
    /// Visible map points at the finest level.
    pub points: usize,
    /// How many of the query's distinctive corners matched to the map's features this pose
    /// agrees with ([`FeatureMatches::agreeing`]); `None` where the query's corners were not
    /// matched.
    pub agreeing: Option<usize>,
    /// The fewest visible points this alignment needs (more for a pose the image alone
    /// has to carry).
    pub required_points: usize,
    /// Whether it is within [`AlignmentOptions::near_m`] of the solver's pose, whose
    /// threshold it then has (only such a pose can settle the descents at once).
    pub near_solver: bool,
    /// Another pose, distinct from this one, that passed its threshold too (a room that
    /// repeats its structure aligns a view to each copy): then neither is trusted.
    pub rival: Option<Rival>,
    /// The query's deadline ([`Query::with_deadline`]) passed before this pose, which had
    /// not settled, was checked against every start and beside it: never trusted, since
    /// the check it missed is what catches a copy of the view.
    pub cut_short: bool,
}

/// The other passing pose of an ambiguous view.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Rival {
    pub correlation: f64,
    /// Between the two camera centres (metres).
    pub distance_m: f64,
}

impl Alignment {
    /// Whether the correlation reaches the threshold, with enough of the map in view.
    pub fn passes(&self) -> bool {
        self.scores_enough() && self.sees_enough()
    }

    /// Whether the correlation reaches the threshold.
    pub fn scores_enough(&self) -> bool {
        self.correlation >= self.required
    }

    /// Whether enough of the map is in view for this pose.
    pub fn sees_enough(&self) -> bool {
        self.points >= self.required_points
    }

    /// Whether the verdict trusts this pose: it passes, no distinct pose passed too, and
    /// the search was not cut short before it could find one.
    pub fn trusted(&self) -> bool {
        self.passes() && self.rival.is_none() && !self.cut_short
    }
}

/// One pyramid level: image, its gradients and intrinsics.
struct Level {
    /// 0 at the map's scale, 1 once blurred and halved, ...
    depth: usize,
    image: GrayImage,
    gx: GrayImage,
    gy: GrayImage,
    k: Intrinsics,
}

/// Intrinsics of an image resized by `scale` whose pixel x is centred at (x + 0.5) / scale
/// - 0.5 in the original.
pub(super) fn resized(k: &Intrinsics, scale: f64) -> Intrinsics {
    Intrinsics {
        fx: k.fx * scale,
        fy: k.fy * scale,
        cx: (k.cx + 0.5) * scale - 0.5,
        cy: (k.cy + 0.5) * scale - 0.5,
    }
}

/// The query's pyramid at the map's scale; empty for an image too small to align (under 16
/// pixels a side at that scale).
fn pyramid(image: &GrayImage, k: &Intrinsics, focal_px: f64, levels: usize) -> Vec<Level> {
    let scale = focal_px / k.fx;
    let (mut image, mut k) =
        if scale < 0.95 { (image.shrunk(scale), resized(k, scale)) } else { (image.clone(), *k) };
    let mut out = Vec::with_capacity(levels);
    if image.width < 16 || image.height < 16 {
        return out;
    }
    for level in 0..levels {
        if level > 0 {
            if image.width < 16 || image.height < 16 {
                break;
            }
            image = image.pyramid_down();
            k = resized(&k, 0.5);
        }
        let (gx, gy) = image.sobel();
        out.push(Level { depth: level, image: image.clone(), gx, gy, k });
    }
    out
}

/// A query image prepared for alignment against one map: its pyramid at the map's scale and
/// the finest level's detail, built once for every start that is tried, and when the
/// search for its pose must stop.
pub struct Query {
    levels: Vec<Level>,
    detail: GrayImage,
    deadline: Option<Instant>,
}

impl Query {
    /// `None` for an image too small to align (under 16 pixels a side at the map's scale).
    pub fn new(
        map: &SceneMap,
        image: &GrayImage,
        k: &Intrinsics,
        options: &AlignmentOptions,
    ) -> Option<Query> {
        let levels = pyramid(image, k, f64::from(map.focal_px), options.levels.max(1));
        let detail = detail_image(&levels.first()?.image);
        Some(Query { levels, detail, deadline: None })
    }

    /// This query with a time limit, if `deadline` is one: once it passes, [`align`] and
    /// [`relocalize`] start no more descents or searches and return the best pose so far,
    /// trusted only if it had settled ([`Alignment::cut_short`]). The work under way
    /// finishes first, so the answer comes at most one descent or one stage of the search
    /// late.
    pub fn with_deadline(self, deadline: Option<Instant>) -> Query {
        Query { deadline, ..self }
    }

    /// Whether the deadline, if any, has passed.
    pub fn out_of_time(&self) -> bool {
        self.deadline.is_some_and(|deadline| Instant::now() >= deadline)
    }

    fn coarsest(&self) -> (usize, &Level) {
        let depth = self.levels.len() - 1;
        (depth, &self.levels[depth])
    }
}

/// Sums over the visible points at one pose.
struct Sums {
    points: usize,
    cost: f64,
    hessian: Mat8,
    gradient: Vec8,
    /// Brightness pairs (image, map) for the correlation and the brightness fit; only
    /// when the sums are not for a descent's step (no Huber threshold).
    pairs: Vec<(f64, f64)>,
    /// The visible points: index and pixel; as the pairs.
    visible: Vec<(usize, f32, f32)>,
}

/// Points per parallel chunk; a multiple of every stride used, so that chunks see the same
/// points as one pass would, and sums are merged in chunk order (the same on any thread
/// count).
const CHUNK: usize = 8192;

impl Sums {
    fn empty() -> Sums {
        Sums {
            points: 0,
            cost: 0.0,
            hessian: Mat8::zeros(),
            gradient: Vec8::zeros(),
            pairs: Vec::new(),
            visible: Vec::new(),
        }
    }

    fn merge(mut self, other: Sums) -> Sums {
        self.points += other.points;
        self.cost += other.cost;
        self.hessian += other.hessian;
        self.gradient += other.gradient;
        self.pairs.extend(other.pairs);
        self.visible.extend(other.visible);
        self
    }
}

/// Projects the map (every `stride`-th point) at `pose` and collects the visible points'
/// brightness pairs; with `huber` (a Huber threshold), also the robust normal equations of
/// the residual image(u) - (gain * map + offset).
fn evaluate(
    map: &SceneMap,
    level: &Level,
    pose: &WorldToCamera,
    brightness: (f64, f64),
    huber: Option<f64>,
    stride: usize,
) -> Sums {
    const BIN: f64 = 4.0;
    debug_assert!(CHUNK.is_multiple_of(stride));
    let (w, h) = (level.image.width, level.image.height);
    let k = level.k;
    let (bins_x, bins_y) = ((w as f64 / BIN) as usize + 1, (h as f64 / BIN) as usize + 1);
    let projected: Vec<(usize, usize, f64, f64, Vector3<f64>)> = map
        .points
        .par_chunks(CHUNK)
        .enumerate()
        .flat_map_iter(|(chunk, points)| {
            points.iter().enumerate().step_by(stride).filter_map(move |(offset, p)| {
                let world = Vector3::from(*p).cast::<f64>();
                let c = pose.rotation * world + pose.translation;
                if c.z < 0.1 {
                    return None;
                }
                let (u, v) = (k.fx * c.x / c.z + k.cx, k.fy * c.y / c.z + k.cy);
                if u < 1.0 || v < 1.0 || u >= (w - 2) as f64 || v >= (h - 2) as f64 {
                    return None;
                }
                let bin = (v / BIN) as usize * bins_x + (u / BIN) as usize;
                Some((chunk * CHUNK + offset, bin, u, v, c))
            })
        })
        .collect();
    let mut nearest = vec![f64::INFINITY; bins_x * bins_y];
    for &(_, bin, _, _, c) in &projected {
        nearest[bin] = nearest[bin].min(c.z);
    }
    let partial: Vec<Sums> = projected
        .par_chunks(CHUNK)
        .map(|chunk| {
            let mut sums = Sums::empty();
            for &(index, bin, u, v, c) in chunk {
                if c.z <= nearest[bin] * 1.03 + 0.02 {
                    accumulate(
                        &mut sums,
                        map,
                        level,
                        index,
                        (u as f32, v as f32),
                        &c,
                        brightness,
                        huber,
                    );
                }
            }
            sums
        })
        .collect();
    partial.into_iter().fold(Sums::empty(), Sums::merge)
}

/// Adds one visible point (map `index`, seen at pixel `at`, camera point `c`) to `sums`.
#[allow(clippy::too_many_arguments)]
fn accumulate(
    sums: &mut Sums,
    map: &SceneMap,
    level: &Level,
    index: usize,
    at: (f32, f32),
    c: &Vector3<f64>,
    (gain, offset): (f64, f64),
    huber: Option<f64>,
) {
    let (uf, vf) = at;
    let k = level.k;
    let observed = f64::from(level.image.bilinear(uf, vf));
    let expected = f64::from(map.intensity_at(index, level.depth)) / 255.0;
    sums.points += 1;
    // The pairs and the visible points are for judging a pose, the normal equations for
    // moving it: one or the other.
    let Some(huber) = huber else {
        sums.pairs.push((observed, expected));
        sums.visible.push((index, uf, vf));
        return;
    };
    let r = observed - (gain * expected + offset);
    let (dx, dy) = (f64::from(level.gx.bilinear(uf, vf)), f64::from(level.gy.bilinear(uf, vf)));
    // d(image)/d(camera point), then the left perturbation [translation, rotation]:
    // d(camera point) = v + w x c, so d/dw = c x d/dc.
    let iz = 1.0 / c.z;
    let d_camera = Vector3::new(
        dx * k.fx * iz,
        dy * k.fy * iz,
        -(dx * k.fx * c.x + dy * k.fy * c.y) * iz * iz,
    );
    let d_rotation = c.cross(&d_camera);
    let jacobian = Vec8::from_column_slice(&[
        d_camera.x,
        d_camera.y,
        d_camera.z,
        d_rotation.x,
        d_rotation.y,
        d_rotation.z,
        -expected,
        -1.0,
    ]);
    let a = r.abs();
    let (weight, cost) =
        if a <= huber { (1.0, 0.5 * r * r) } else { (huber / a, huber * (a - 0.5 * huber)) };
    sums.cost += cost;
    sums.hessian += weight * jacobian * jacobian.transpose();
    sums.gradient += weight * r * jacobian;
}

/// Least-squares gain and offset mapping map brightness to image brightness.
fn fit_brightness(pairs: &[(f64, f64)]) -> (f64, f64) {
    let n = pairs.len() as f64;
    let (mi, mm) = pairs.iter().fold((0.0, 0.0), |(a, b), (i, m)| (a + i, b + m));
    let (mi, mm) = (mi / n, mm / n);
    let (cov, var) = pairs
        .iter()
        .fold((0.0, 0.0), |(c, v), (i, m)| (c + (i - mi) * (m - mm), v + (m - mm).powi(2)));
    let gain = if var > 1e-12 { cov / var } else { 1.0 };
    (gain, mi - gain * mm)
}

/// The lower quartile and the lowest over image regions of the correlation between the
/// visible map points' detail and the image's (regions with fewer than 30 points are left
/// out; 0 for a view with none).
fn region_correlation(
    map: &SceneMap,
    detail: &GrayImage,
    visible: &[(usize, f32, f32)],
) -> (f64, f64) {
    let (w, h) = (detail.width as f32, detail.height as f32);
    let mut regions = vec![Vec::new(); REGIONS * REGIONS];
    for &(i, u, v) in visible.iter().filter(|(i, ..)| map.counts_in_verdict(*i)) {
        let expected = f64::from(map.detail_at(i));
        let row = ((v / h * REGIONS as f32) as usize).min(REGIONS - 1);
        let column = ((u / w * REGIONS as f32) as usize).min(REGIONS - 1);
        regions[row * REGIONS + column].push((f64::from(detail.bilinear(u, v)), expected));
    }
    let mut by_region: Vec<f64> =
        regions.iter().filter(|r| r.len() >= 30).map(|r| correlation(r)).collect();
    by_region.sort_by(f64::total_cmp);
    let quartile = by_region.get(by_region.len() / 4).copied().unwrap_or(0.0);
    (quartile, by_region.first().copied().unwrap_or(0.0))
}

/// Pearson correlation of the pairs (0 when either side is constant).
fn correlation(pairs: &[(f64, f64)]) -> f64 {
    let n = pairs.len() as f64;
    let (mi, mm) = pairs.iter().fold((0.0, 0.0), |(a, b), (i, m)| (a + i, b + m));
    let (mi, mm) = (mi / n, mm / n);
    let (mut c, mut vi, mut vm) = (0.0, 0.0, 0.0);
    for (i, m) in pairs {
        c += (i - mi) * (m - mm);
        vi += (i - mi).powi(2);
        vm += (m - mm).powi(2);
    }
    if vi > 1e-12 && vm > 1e-12 { c / (vi * vm).sqrt() } else { 0.0 }
}

/// The median absolute residual of the pairs under a brightness model.
fn median_abs_residual(pairs: &[(f64, f64)], (gain, offset): (f64, f64)) -> f64 {
    let mut r: Vec<f64> = pairs.iter().map(|(i, m)| (i - gain * m - offset).abs()).collect();
    crate::pose::metrics::median(&mut r)
}

/// The pose after a step's motion part ([translation, rotation] here, [rotation,
/// translation] for [`WorldToCamera::retract`]).
fn updated(pose: &WorldToCamera, step: &Vec8) -> WorldToCamera {
    pose.retract(&Vector6::new(step[3], step[4], step[5], step[0], step[1], step[2]))
}

/// A grid of camera turns to score.
struct Search {
    reach_deg: f64,
    step_deg: f64,
    /// Every this many map points is projected.
    stride: usize,
    /// Turns returned at most.
    keep: usize,
}

impl Search {
    /// A narrower, sparser search than around a solver's pose, for the many rough starts
    /// of [`relocalize`] and of the look beside a pose ([`RIVAL_SHIFTS_M`]); the best `keep`
    /// turns of each.
    fn rough(options: &AlignmentOptions, keep: usize) -> Search {
        Search {
            reach_deg: options.search_deg / 2.0,
            step_deg: options.search_step_deg,
            stride: 16,
            keep,
        }
    }
}

/// Turns of `pose` about its camera's x and y axes on the `search` grid, best first by how
/// well their view of the map correlates with `level` (with that score): the best and, up
/// to `search.keep` in all, the next best at least 3 steps from those taken; none when too
/// few points are in view.
fn search_turns(
    map: &SceneMap,
    level: &Level,
    pose: &WorldToCamera,
    search: &Search,
    min_points: usize,
) -> Vec<(f64, WorldToCamera)> {
    let steps = if search.step_deg > 0.0 {
        (search.reach_deg / search.step_deg).floor().max(0.0) as i64
    } else {
        0
    };
    let step = search.step_deg.to_radians();
    let grid: Vec<(i64, i64)> =
        (-steps..=steps).flat_map(|i| (-steps..=steps).map(move |j| (i, j))).collect();
    let turned = |&(i, j): &(i64, i64)| {
        pose.retract(&Vector6::new(i as f64 * step, j as f64 * step, 0.0, 0.0, 0.0, 0.0))
    };
    let mut scored: Vec<(f64, usize)> = grid
        .par_iter()
        .enumerate()
        .map(|(index, cell)| {
            let sums = evaluate(map, level, &turned(cell), (1.0, 0.0), None, search.stride);
            let enough = sums.points * search.stride >= min_points;
            (if enough { correlation(&sums.pairs) } else { -1.0 }, index)
        })
        .collect();
    // Best first; ties keep grid order, so the result does not depend on the thread count.
    scored.sort_by(|a, b| b.0.total_cmp(&a.0).then(a.1.cmp(&b.1)));
    let mut chosen: Vec<(f64, (i64, i64))> = Vec::new();
    for &(score, index) in &scored {
        if chosen.len() >= search.keep.max(1) || score < -0.5 {
            break;
        }
        let (i, j) = grid[index];
        if chosen.iter().all(|&(_, (a, b))| (a - i).abs().max((b - j).abs()) >= 3) {
            chosen.push((score, (i, j)));
        }
    }
    chosen.iter().map(|(score, cell)| (*score, turned(cell))).collect()
}

/// The poses the network's coordinates support, each lowering the correlation that an
/// aligned pose near it needs (within [`AlignmentOptions::near_m`]): the network's
/// agreement is evidence too. A pose near none needs [`AlignmentOptions::min_correlation_far`]
/// and [`AlignmentOptions::min_points_far`] map points in view.
#[derive(Debug, Clone, Copy, Default)]
pub struct Support<'a> {
    /// RANSAC's best pose: [`AlignmentOptions::min_correlation`] near it.
    pub solver: Option<&'a WorldToCamera>,
    /// The network's other hypotheses ([`crate::pose::ranked_hypotheses`]):
    /// [`AlignmentOptions::min_correlation_hypothesis`] near any of them.
    pub hypotheses: &'a [WorldToCamera],
    /// The pose of the query's corners matched to the map's features
    /// ([`super::FeatureMatches::pose`]): evidence of the image's own, independent of the
    /// network, as strong as one of its hypotheses
    /// ([`AlignmentOptions::min_correlation_hypothesis`] near it); [`relocalize`] descends
    /// from it first.
    pub matched: Option<&'a WorldToCamera>,
    /// The query's corners matched to the map's features, which each aligned pose is
    /// counted against ([`Alignment::agreeing`]).
    pub features: Option<&'a FeatureMatches>,
}

impl Support<'_> {
    /// Sets what `alignment` needs, from the lowest of the supports near its pose (or
    /// [`AlignmentOptions::min_correlation_corroborated`] where enough matched corners agree
    /// with it): the correlation, and for a pose near none of them or a weak match, more of
    /// the map in view.
    fn judge(&self, alignment: &mut Alignment, options: &AlignmentOptions) {
        let centre = alignment.pose.centre();
        let near = |support: &WorldToCamera| (centre - support.centre()).norm() <= options.near_m;
        alignment.near_solver = self.solver.is_some_and(near);
        alignment.agreeing = self.features.map(|f| f.agreeing(&alignment.pose));
        let supported =
            alignment.near_solver || self.hypotheses.iter().chain(self.matched).any(near);
        let by_support = if alignment.near_solver {
            options.min_correlation
        } else if supported {
            options.min_correlation_hypothesis
        } else {
            options.min_correlation_far
        };
        let corroborated = alignment.agreeing.is_some_and(|n| n >= CORROBORATING_CORNERS);
        alignment.required = if corroborated {
            by_support.min(options.min_correlation_corroborated)
        } else {
            by_support
        };
        alignment.required_points = required_points(supported, alignment.correlation, options);
    }
}

/// The map points in view that a pose of `correlation` needs: more where the image alone
/// carries it (near none of the supports) or where it matches weakly
/// ([`AlignmentOptions::min_points_far`]).
fn required_points(supported: bool, correlation: f64, options: &AlignmentOptions) -> usize {
    let weak = correlation < options.settle_correlation;
    if supported && !weak {
        options.min_points
    } else {
        options.min_points_far.max(options.min_points)
    }
}

/// Aligns `query` to `map` starting at the solver's pose `start`: descents from the best
/// turns of the search until one is trusted (or the best of them); `None` when too few map
/// points are visible to judge.
pub fn align(
    map: &SceneMap,
    query: &Query,
    start: &WorldToCamera,
    options: &AlignmentOptions,
) -> Option<Alignment> {
    let (coarsest, level) = query.coarsest();
    let search = Search {
        reach_deg: options.search_deg,
        step_deg: options.search_step_deg,
        stride: 4,
        keep: options.starts,
    };
    let turns = search_turns(map, level, start, &search, min_points(options, coarsest));
    let support = Support { solver: Some(start), ..Support::default() };
    let turns = turns.into_iter().map(|(_, turn)| turn);
    descend_from(map, query, Vec::new(), turns, &support, Settle::Now, options)
}

/// Aligns `query` to `map` from many rough starts: first the pose of the query's corners
/// matched to the map's (`support.matched`), descended from the level below the coarsest
/// and from the best turn around it, then the search around each of the network's
/// other hypotheses (`support.hypotheses`) and each keyframe of the map; the best turns of
/// them all are refined on the coarsest level and ranked again by how well they correlate
/// there and on the next finer level, and full descents start from the best of those (as
/// many as [`AlignmentOptions::starts`]); then from the views of the map most like the query
/// ([`AlignmentOptions::retrieved_views`]), climbed, searched and ranked the same way, and
/// from the turns of the best of those views as the search found them. For
/// a query whose solver pose does not align, or aligns only weakly: `weak` is a pose that
/// [`align`] brought to pass below [`AlignmentOptions::settle_correlation`], where a near
/// miss passes as a right pose does (base room c3: 32 cm off at 0.26 near the solver's
/// pose, where the search finds the truth at 0.90), or one above it that the query's
/// matched corners speak against (`localize.rs`); it competes with the search's poses.
/// `None` when no start sees enough of the map.
pub fn relocalize(
    map: &SceneMap,
    query: &Query,
    support: &Support<'_>,
    weak: Option<Alignment>,
    options: &AlignmentOptions,
) -> Option<Alignment> {
    let (coarsest, level) = query.coarsest();
    let min_points = min_points(options, coarsest);
    let search = Search::rough(options, 2);
    // The matched pose is a few centimetres off where its matches are right: close enough
    // to descend from below the coarsest level, whose blur can pull a right start away where
    // the lighting differs from the capture's (base room c3: from matched poses 6-8 mm
    // off, full descents ended 5-36 cm away; from the level below, within 4 mm). Then, for
    // a matched pose decimetres off, one full descent from the best turn around it, before
    // any other start.
    let polished: Vec<Alignment> = weak
        .into_iter()
        .chain(support.matched.iter().filter_map(|pose| {
            descend_below(map, query, **pose, coarsest.saturating_sub(1), options)
        }))
        .map(|mut alignment| {
            support.judge(&mut alignment, options);
            alignment
        })
        .collect();
    let from_features: Vec<WorldToCamera> = support
        .matched
        .iter()
        .flat_map(|pose| search_turns(map, level, pose, &Search::rough(options, 1), min_points))
        .map(|(_, turn)| turn)
        .collect();
    let mut turns: Vec<(f64, WorldToCamera)> = support
        .hypotheses
        .iter()
        .chain(&map.keyframes)
        .take_while(|_| !query.out_of_time())
        .flat_map(|start| search_turns(map, level, start, &search, min_points))
        .collect();
    // Best first; the sort is stable, so ties keep the order of the starts.
    turns.sort_by(|a, b| b.0.total_cmp(&a.0));
    turns.truncate(options.starts.max(1) * PRE_RANKED_PER_START);
    // Each turn refined on the coarsest level (every 4th map point) and scored there.
    let refine_all = |turns: Vec<(f64, WorldToCamera)>, keep: usize| {
        best_first(
            turns
                .into_iter()
                .take_while(|_| !query.out_of_time())
                .filter_map(|(_, turn)| descend_scored(map, level, turn, min_points, 4, options)),
            keep,
        )
    };
    // The search's score is coarse: a start in the right basin often ranks below a dozen
    // wrong ones until a few steps of descent have pulled it in, on the coarsest level and
    // then on the next finer one (docs/scene-map.md).
    let refined = refine_all(turns, NETWORK_RANKED_FINER);
    let from_network = ranked_finer(map, query, refined, options.starts.max(1), options);
    // The views of the map most like the query have their own descents: ranked with the
    // rest, their wrong ones would crowd out the network's right ones, and vice versa.
    // They are found only once the network's descents have not settled: the climbs and
    // their finer ranking take seconds. The views from across the room come last, with
    // descents of their own for the same reason: ranked with the keyframes' views, they
    // crowded out right ones (base room c1, docs/scene-map.md).
    let view_starts = |from: ViewsFrom, count: usize| {
        if count == 0 || query.out_of_time() {
            return Vec::new();
        }
        let finest = &query.levels[0];
        let out_of_time = || query.out_of_time();
        let views = map.views().starts(map, &finest.image, &finest.k, from, count, &out_of_time);
        let turns_per_view: Vec<Vec<(f64, WorldToCamera)>> = views
            .iter()
            .take_while(|_| !query.out_of_time())
            .map(|view| search_turns(map, level, view, &search, min_points))
            .collect();
        // The best views' own turns are descended from as they are, after the ranked ones:
        // on a floor, whose view barely changes with position, the coarsest level's
        // refinement moved turns whose full descents land within 6 cm of the truth 0.4-2.5
        // m away, so they lost the ranking (base room a3, docs/scene-map.md).
        let unranked: Vec<WorldToCamera> =
            turns_per_view.iter().take(UNRANKED_VIEWS).flatten().map(|(_, turn)| *turn).collect();
        // Climbed views that look alike on thumbnails and on the coarsest level (the same
        // wall from half a metre nearer, say) part on the next finer one: of 48 climbed
        // views, the start in the truth's basin ranked 1st-3rd there where the coarsest
        // level put it 10th-21st (docs/scene-map.md).
        let refined_views =
            refine_all(turns_per_view.into_iter().flatten().collect(), RETRIEVED_RANKED_FINER);
        let mut ranked = ranked_finer(map, query, refined_views, RETRIEVED_DESCENTS, options);
        ranked.extend(unranked);
        ranked
    };
    let from_views = [
        (ViewsFrom::Keyframes, options.retrieved_views),
        (ViewsFrom::FreeSpace, options.free_space_views),
    ]
    .into_iter()
    .flat_map(move |(from, count)| view_starts(from, count));
    // No pose of the search settles: the solver's own did not align (or only weakly), so
    // the network vouches for none of them as it does for the solver's. Each is checked
    // against every start and beside it (base room c3: two poses 21 and 40 cm off, a copy
    // of the view along its stripes, had settled at 0.83; the look beside alone caught one
    // of them).
    let starts = from_features.into_iter().chain(from_network).chain(from_views);
    // A weak pass that stays the answer is looked beside again, as [`align`] did: not the
    // same check twice, since the poses found there are judged now with the network's
    // other hypotheses and the matched pose as support, which can make one of them pass.
    descend_from(map, query, polished, starts, support, Settle::Never, options)
}

/// The best `keep` of `poses` by the brightness correlation a descent from each reaches on
/// the level below the coarsest (in their given order for a query of one level). The poses
/// are returned as given: full descents from where the finer level had moved them landed
/// 6-10 cm off on two frames of base room a3 that the given poses align to the truth.
fn ranked_finer(
    map: &SceneMap,
    query: &Query,
    poses: impl Iterator<Item = WorldToCamera>,
    keep: usize,
    options: &AlignmentOptions,
) -> Vec<WorldToCamera> {
    let Some(finer) = query.coarsest().0.checked_sub(1) else {
        return poses.take(keep).collect();
    };
    let level = &query.levels[finer];
    let scored = poses.take_while(|_| !query.out_of_time()).filter_map(|pose| {
        let (score, _) = descend_scored(map, level, pose, min_points(options, finer), 1, options)?;
        Some((score, pose))
    });
    best_first(scored, keep).collect()
}

/// The poses of the `keep` highest scores, best first; the sort is stable, so ties keep
/// the given order.
fn best_first(
    scored: impl Iterator<Item = (f64, WorldToCamera)>,
    keep: usize,
) -> impl Iterator<Item = WorldToCamera> {
    let mut scored: Vec<(f64, WorldToCamera)> = scored.collect();
    scored.sort_by(|a, b| b.0.total_cmp(&a.0));
    scored.into_iter().take(keep).map(|(_, pose)| pose)
}

/// Refined turns of the network's hypotheses and the keyframes that [`relocalize`] ranks
/// again on the level below the coarsest.
const NETWORK_RANKED_FINER: usize = 12;
/// Refined turns of the climbed views of the map that [`relocalize`] ranks again there.
const RETRIEVED_RANKED_FINER: usize = 24;

/// Full descents [`relocalize`] starts from the views of the map most like the query.
const RETRIEVED_DESCENTS: usize = 3;
/// Climbed views whose turns [`relocalize`] also descends from unranked.
const UNRANKED_VIEWS: usize = 8;

/// How many turns per full descent [`relocalize`] refines on the coarsest level.
const PRE_RANKED_PER_START: usize = 4;

/// Whether a pose that passes near the solver's pose with
/// [`AlignmentOptions::settle_correlation`] is [`descend_from`]'s answer at once.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum Settle {
    /// [`align`]'s descents from the solver's pose. Where none passes, the caller goes on to
    /// [`relocalize`], so the refused pose is not looked around here: that would be done
    /// twice.
    Now,
    /// [`relocalize`]'s search, the last word: where none of its poses passes, the best is
    /// looked around.
    Never,
}

/// Descents from `starts` in order, and the answer among them and the poses `aligned`
/// already (judged by `support`) ([`answer`]). Where `settle`
/// allows, a pose that passes near the solver's with
/// [`AlignmentOptions::settle_correlation`] ends the descents at once; any other passing
/// pose is checked against the remaining starts and then beside it ([`RIVAL_SHIFTS_M`]):
/// a better pose there replaces it (a descent can stop one period of a texture short of
/// the truth), an about equal one makes the view ambiguous. Where none passes and nothing
/// settles ([`relocalize`]), the best is looked around first, from the calibration's wrong
/// starts, then a hand's breadth around ([`NEAR_SHIFTS_M`]).
fn descend_from(
    map: &SceneMap,
    query: &Query,
    mut aligned: Vec<Alignment>,
    starts: impl Iterator<Item = WorldToCamera>,
    support: &Support<'_>,
    settle: Settle,
    options: &AlignmentOptions,
) -> Option<Alignment> {
    let settled = |a: &Alignment| {
        // By the support, not by the threshold: a calibrated room's far threshold can be
        // the solver's too, and a pose the image alone carries is still looked beside.
        a.passes() && a.near_solver && a.correlation >= options.settle_correlation
    };
    // A pose that has not settled is trusted only once every check ran before the
    // deadline.
    let checked = |best: Alignment| Alignment { cut_short: query.out_of_time(), ..best };
    for start in starts {
        if query.out_of_time() {
            break;
        }
        let Some(mut alignment) = descend(map, query, start, options) else { continue };
        support.judge(&mut alignment, options);
        aligned.push(alignment);
        let best = answer(&aligned, options)?;
        if best.rival.is_some() || (settle == Settle::Now && settled(&best)) {
            return Some(best);
        }
    }
    // Descents (`descent`) from each of `starts`, judged and added (needing at least
    // `bar`), until the view turns out ambiguous.
    let look_from = |starts: Vec<WorldToCamera>,
                     descent: &dyn Fn(&WorldToCamera) -> Option<Alignment>,
                     bar: f64,
                     aligned: &mut Vec<Alignment>| {
        for start in starts {
            if query.out_of_time() {
                break;
            }
            let Some(mut alignment) = descent(&start) else {
                continue;
            };
            support.judge(&mut alignment, options);
            alignment.required = alignment.required.max(bar);
            aligned.push(alignment);
            if answer(aligned, options).is_some_and(|best| best.rival.is_some()) {
                break;
            }
        }
    };
    let refused = answer(&aligned, options)?;
    // The search's best pose does not pass: a near miss a stripe or a shelf short of the
    // truth, or a pose on the wrong wall. Descents from around it (the calibration's wrong
    // starts: shifted up to a metre, turned, the keyframes some way off) can reach the
    // truth, which then competes, but needs what the room's wrong poses scored
    // ([`AlignmentOptions::min_correlation_around`]).
    let rough = |start: &WorldToCamera| rough_descent(map, query, start, options);
    if !refused.passes() && settle == Settle::Never {
        let around = wrong_starts(map, &refused.pose);
        look_from(around, &rough, options.min_correlation_around, &mut aligned);
        // Still none passes: the truth can lie a hand's breadth away, where a descent from
        // the coarsest level slides back into the refused pose's basin. Descents from the
        // level below it, as for a matched pose, from the refused pose shifted a little
        // along each axis (base rooms: the truth of 7 of 17 frames refused 5-27 cm off,
        // docs/scene-map.md).
        if answer(&aligned, options).is_some_and(|best| !best.passes()) {
            let near =
                NEAR_SHIFTS_M.iter().map(|&[x, y, z]| refused.pose.moved(Vector3::new(x, y, z)));
            let below = query.coarsest().0.saturating_sub(1);
            let finer = |start: &WorldToCamera| descend_below(map, query, *start, below, options);
            look_from(near.collect(), &finer, options.min_correlation_around, &mut aligned);
        }
        // Still none passes: the room's bar is what wrong poses scored on other images,
        // and this image's own descents say how well a wrong pose matches it.
        trust_if_alone(&mut aligned, options);
    }
    let first = answer(&aligned, options)?;
    if !first.passes() || first.rival.is_some() {
        return Some(checked(first));
    }
    let beside = RIVAL_SHIFTS_M.iter().map(|&[x, y]| first.pose.moved(Vector3::new(x, y, 0.0)));
    look_from(beside.collect(), &rough, f64::NEG_INFINITY, &mut aligned);
    answer(&aligned, options).map(checked)
}

/// Where none of `aligned` passes and the best [`stands_alone`], lowers its bar to
/// [`AlignmentOptions::min_correlation_alone`], and asks of its view what a pose the
/// network supports needs ([`required_points`]): standing alone is the query's own support.
fn trust_if_alone(aligned: &mut [Alignment], options: &AlignmentOptions) {
    if aligned.iter().any(Alignment::passes) {
        return;
    }
    let best = aligned
        .iter()
        .enumerate()
        .max_by(|(_, a), (_, b)| a.correlation.total_cmp(&b.correlation))
        .map(|(index, _)| index);
    let Some(best) = best else { return };
    if stands_alone(&aligned[best], aligned, options) {
        let alone = &mut aligned[best];
        alone.required = alone.required.min(options.min_correlation_alone);
        alone.required_points = required_points(true, alone.correlation, options);
    }
}

/// Whether `best` stands alone among the descents that `landed`: at least
/// [`ALONE_RETURNS`] of them came back to it, every distinct one scored under
/// [`AlignmentOptions::rival_ratio`] times it (the ambiguity test's ratio), and it reaches
/// [`AlignmentOptions::min_correlation_alone`]. The truth's basin is wide and nothing else
/// in the room looks like the view: of base room b1's 65-69 descents per refused frame,
/// 13-46 came back to its right poses, 0-9 to wrong ones, whose only exceptions were near
/// misses 5-16 cm off (docs/scene-map.md).
fn stands_alone(best: &Alignment, landed: &[Alignment], options: &AlignmentOptions) -> bool {
    let (returns, distinct): (Vec<&Alignment>, Vec<&Alignment>) =
        landed.iter().partition(|a| !options.distinct(&a.pose, &best.pose));
    best.correlation >= options.min_correlation_alone
        && returns.len() >= ALONE_RETURNS
        && distinct.iter().all(|a| a.correlation < options.rival_ratio * best.correlation)
}

/// Fewest descents that land on a pose for it to stand alone ([`stands_alone`]).
const ALONE_RETURNS: usize = 10;

/// A descent from the best turn of a rough search around `start` (the look beside a pose,
/// the calibration's wrong starts); `None` when too few map points are in view.
pub(super) fn rough_descent(
    map: &SceneMap,
    query: &Query,
    start: &WorldToCamera,
    options: &AlignmentOptions,
) -> Option<Alignment> {
    let (coarsest, level) = query.coarsest();
    let search = Search::rough(options, 1);
    let turns = search_turns(map, level, start, &search, min_points(options, coarsest));
    let (_, turn) = turns.into_iter().next()?;
    descend(map, query, turn, options)
}

/// The answer among aligned poses: the passing one of highest correlation, with a rival
/// when a distinct pose passes too within [`AlignmentOptions::rival_ratio`] of it (a ratio
/// test: one match clearly better), unless the query's matched corners single out one of
/// those poses ([`singled_out`]) or only one matches in every region of the view
/// ([`whole_view`]); when none passes, the best match, for the report.
fn answer(aligned: &[Alignment], options: &AlignmentOptions) -> Option<Alignment> {
    let by_correlation = |a: &&Alignment, b: &&Alignment| a.correlation.total_cmp(&b.correlation);
    let Some(best) = aligned.iter().filter(|a| a.passes()).max_by(by_correlation) else {
        return aligned.iter().max_by(by_correlation).copied();
    };
    let contenders: Vec<&Alignment> = aligned
        .iter()
        .filter(|a| a.passes() && a.correlation >= options.rival_ratio * best.correlation)
        .collect();
    let rival = contenders.iter().find_map(|other| {
        options.distinct(&other.pose, &best.pose).then(|| Rival {
            correlation: other.correlation,
            distance_m: other.pose.difference(&best.pose).translation_m,
        })
    });
    let chosen = singled_out(&contenders, options).or_else(|| whole_view(&contenders, options));
    match rival.and(chosen) {
        Some(chosen) => Some(Alignment { rival: None, ..*chosen }),
        None => Some(Alignment { rival, ..*best }),
    }
}

/// Of poses that match the image about equally well, the one (the best match of those near
/// it) that at least [`MIN_AGREEING`] of the query's distinctive matched corners agree with
/// and every distinct one a [`AGREEING_MARGIN`]th as many at most. A copy of the view along
/// a texture's stripes repeats the texture, not the corners of what stands in front of it
/// (base room c3: right poses agreeing with 8-52 distinctive corners, their copies 0.1-0.6
/// m along with none; docs/scene-map.md).
fn singled_out<'a>(
    contenders: &[&'a Alignment],
    options: &AlignmentOptions,
) -> Option<&'a Alignment> {
    let agreeing = |a: &Alignment| a.agreeing.unwrap_or(0);
    standing_out(
        contenders,
        options,
        |chosen| agreeing(chosen) >= MIN_AGREEING,
        |chosen, other| agreeing(other) * AGREEING_MARGIN <= agreeing(chosen),
    )
}

/// Of poses that match the image about equally well, the one (the best match of those near
/// it) whose every region matches as well as its threshold asks of the quartile, where every
/// distinct one has a region at least [`WORST_REGION_MARGIN`] worse: a copy of the view one
/// stripe of a wallpaper along matches the stripes but not the picture on them. Base room
/// a0's right poses, lowest regions 0.70-0.82, against copies 0.2-0.9 m along with 0.00-0.53
/// in the picture's region; where the map holds no picture in view, some copy's lowest
/// region is within 0.05 of the truth's, and the view stays ambiguous (docs/scene-map.md).
fn whole_view<'a>(
    contenders: &[&'a Alignment],
    options: &AlignmentOptions,
) -> Option<&'a Alignment> {
    standing_out(
        contenders,
        options,
        |chosen| chosen.worst_region >= chosen.required,
        |chosen, other| other.worst_region + WORST_REGION_MARGIN <= chosen.worst_region,
    )
}

/// The best match of the contenders that `qualifies` and that `beats` every contender
/// distinct from it ([`singled_out`], [`whole_view`]).
fn standing_out<'a>(
    contenders: &[&'a Alignment],
    options: &AlignmentOptions,
    qualifies: impl Fn(&Alignment) -> bool,
    beats: impl Fn(&Alignment, &Alignment) -> bool,
) -> Option<&'a Alignment> {
    contenders
        .iter()
        .filter(|chosen| {
            qualifies(chosen)
                && contenders.iter().all(|other| {
                    !options.distinct(&other.pose, &chosen.pose) || beats(chosen, other)
                })
        })
        .max_by(|a, b| a.correlation.total_cmp(&b.correlation))
        .copied()
}

/// How much worse than a pose's lowest region a distinct pose's must be for [`whole_view`]
/// to single the pose out.
const WORST_REGION_MARGIN: f64 = 0.2;

/// Fewest matched corners agreeing with a pose for them to single it out ([`singled_out`]).
/// Fewer than a matched pose needs (15): the margin over the copy carries the evidence, and
/// base room c3's right poses that only 8-10 corners singled out had copies with none
/// (docs/scene-map.md).
const MIN_AGREEING: usize = 8;
/// Fewest distinctive matched corners agreeing with a pose for it to need only
/// [`AlignmentOptions::min_correlation_corroborated`]: three times as many as a matched
/// pose needs (15), so a handful of chance agreements cannot lower the bar.
const CORROBORATING_CORNERS: usize = 45;
/// How many times more matched corners agree with a pose that they single out than with
/// any distinct pose about as good.
const AGREEING_MARGIN: usize = 3;

/// Camera shifts (x right, y down; metres) from which [`descend_from`] looks beside a pose
/// for a copy of the view (a wall of stripes or a row of equal shelves aligns it again one
/// period along, docs/scene-map.md) or for a better pose: descents from the best turn of a
/// search there; for a view that is unique they fail or come back.
const RIVAL_SHIFTS_M: [[f64; 2]; 6] =
    [[0.3, 0.0], [-0.3, 0.0], [0.6, 0.0], [-0.6, 0.0], [0.0, 0.3], [0.0, -0.3]];

/// Camera shifts (x right, y down, z forward; metres) from which [`descend_from`] descends
/// again, from the level below the coarsest, where nothing around the search's best pose
/// passes: 0.15 m put a floor view of base room a3 7 cm off at 0.78 (docs/scene-map.md).
const NEAR_SHIFTS_M: [[f64; 3]; 6] = [
    [0.1, 0.0, 0.0],
    [-0.1, 0.0, 0.0],
    [0.0, 0.1, 0.0],
    [0.0, -0.1, 0.0],
    [0.0, 0.0, 0.1],
    [0.0, 0.0, -0.1],
];

/// Fewest visible points at pyramid level `depth` (a quarter per level down).
fn min_points(options: &AlignmentOptions, depth: usize) -> usize {
    (options.min_points >> (2 * depth)).max(20)
}

/// Levenberg-Marquardt from `pose`, coarse to fine.
fn descend(
    map: &SceneMap,
    query: &Query,
    pose: WorldToCamera,
    options: &AlignmentOptions,
) -> Option<Alignment> {
    descend_below(map, query, pose, query.coarsest().0, options)
}

/// [`descend`] from pyramid level `first` (0: the finest) down, for a start already near.
fn descend_below(
    map: &SceneMap,
    query: &Query,
    mut pose: WorldToCamera,
    first: usize,
    options: &AlignmentOptions,
) -> Option<Alignment> {
    let levels = &query.levels;
    for (depth, level) in levels.iter().enumerate().take(first + 1).rev() {
        pose = descend_level(map, level, pose, min_points(options, depth), 1, options)?;
    }
    let finest = evaluate(map, &levels[0], &pose, (1.0, 0.0), None, 1);
    (finest.points >= options.min_points).then(|| {
        let (correlation, worst_region) = region_correlation(map, &query.detail, &finest.visible);
        Alignment {
            pose,
            correlation,
            worst_region,
            // Set by the caller, which knows the poses the network supports; until then the
            // strictest.
            required: options.min_correlation_far,
            points: finest.points,
            agreeing: None,
            required_points: options.min_points_far.max(options.min_points),
            near_solver: false,
            rival: None,
            cut_short: false,
        }
    })
}

/// [`descend_level`], then the brightness correlation of the map with the image where it
/// ended (every `stride`-th point), with the pose reached: how [`relocalize`] ranks the
/// starts of full descents.
fn descend_scored(
    map: &SceneMap,
    level: &Level,
    pose: WorldToCamera,
    min_points: usize,
    stride: usize,
    options: &AlignmentOptions,
) -> Option<(f64, WorldToCamera)> {
    let pose = descend_level(map, level, pose, min_points, stride, options)?;
    let judged = evaluate(map, level, &pose, (1.0, 0.0), None, stride);
    Some((correlation(&judged.pairs), pose))
}

/// Levenberg-Marquardt on one pyramid level from `pose`, over every `stride`-th map point,
/// with a brightness gain and offset fitted first; the pose reached. `None` when fewer than
/// `min_points` are visible at the start.
fn descend_level(
    map: &SceneMap,
    level: &Level,
    mut pose: WorldToCamera,
    min_points: usize,
    stride: usize,
    options: &AlignmentOptions,
) -> Option<WorldToCamera> {
    let enough = |sums: &Sums| sums.points * stride >= min_points;
    let probe = evaluate(map, level, &pose, (1.0, 0.0), None, stride);
    if !enough(&probe) {
        return None;
    }
    let mut brightness = fit_brightness(&probe.pairs);
    let huber = (1.345 * 1.4826 * median_abs_residual(&probe.pairs, brightness)).max(1e-4);
    let mut current = evaluate(map, level, &pose, brightness, Some(huber), stride);
    let mut damping = 1e-3;
    for _ in 0..options.iterations {
        let n = current.points.max(1) as f64;
        let mut system = current.hessian;
        for i in 0..8 {
            system[(i, i)] += damping * current.hessian[(i, i)] + 1e-9;
        }
        let Some(step) = system.cholesky().map(|c| -c.solve(&current.gradient)) else {
            break;
        };
        let candidate = updated(&pose, &step);
        let gains = (brightness.0 + step[6], brightness.1 + step[7]);
        let next = evaluate(map, level, &candidate, gains, Some(huber), stride);
        if enough(&next) && next.cost / (next.points as f64) < current.cost / n {
            pose = candidate;
            brightness = gains;
            current = next;
            damping = (damping / 3.0).max(1e-7);
            if step.fixed_rows::<6>(0).norm() < 1e-6 {
                break;
            }
        } else {
            damping *= 4.0;
            if damping > 1e4 {
                break;
            }
        }
    }
    Some(pose)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn at(x: f64, correlation: f64) -> Alignment {
        Alignment {
            pose: WorldToCamera { translation: Vector3::new(x, 0.0, 0.0), ..Default::default() },
            correlation,
            worst_region: correlation,
            required: 0.25,
            points: 5000,
            agreeing: None,
            required_points: 1000,
            near_solver: true,
            rival: None,
            cut_short: false,
        }
    }

    #[test]
    fn a_calibrated_map_sets_the_far_threshold_within_the_bounds() {
        let options = AlignmentOptions::default();
        let map = |wrong| SceneMap {
            points: Vec::new(),
            intensity: Vec::new(),
            intensity_coarse: Vec::new(),
            detail: Vec::new(),
            detail_repeatable: Vec::new(),
            focal_px: 100.0,
            keyframes: Vec::new(),
            wrong_pose_correlation: wrong,
            features: Vec::new(),
            views: Default::default(),
        };
        let thresholds = |wrong| {
            let o = options.for_map(&map(wrong));
            (o.min_correlation, o.min_correlation_hypothesis, o.min_correlation_far)
        };
        // Not measured: as configured.
        assert_eq!(thresholds(None), (0.25, 0.35, 0.45));
        // Wrong poses up to 0.2: 0.3 for a pose the image alone carries, and for one near a
        // hypothesis no more than that.
        let (near, hypothesis, far) = thresholds(Some(0.2));
        assert_eq!(near, 0.25);
        assert!((far - 0.3).abs() < 1e-6 && hypothesis == far, "{far} {hypothesis}");
        // Never under the solver's threshold, never above the configured far one.
        assert_eq!(thresholds(Some(-1.0)), (0.25, 0.25, 0.25));
        assert_eq!(thresholds(Some(0.7)), (0.25, 0.35, 0.45));
        // A pose found around a refused one needs the far threshold, and above its cap
        // what the room's wrong poses scored plus the margin.
        let around = |wrong| options.for_map(&map(wrong)).min_correlation_around;
        assert_eq!(around(None), 0.45);
        assert_eq!(around(Some(-1.0)), 0.25);
        assert!((around(Some(0.2)) - 0.3).abs() < 1e-6, "{}", around(Some(0.2)));
        assert!((around(Some(0.7)) - 0.8).abs() < 1e-6, "{}", around(Some(0.7)));
    }

    #[test]
    fn the_answer_is_the_best_match_unless_a_distinct_one_is_about_as_good() {
        let options = AlignmentOptions::default();
        let answer = |aligned: &[Alignment]| answer(aligned, &options).unwrap();
        // A descent that stopped short passes weakly; one beside it fits far better.
        let better = answer(&[at(0.0, 0.32), at(0.3, 0.64)]);
        assert_eq!((better.pose, better.rival), (at(0.3, 0.0).pose, None));
        // Two copies of the view about as good: ambiguous, whichever came first.
        for pair in [[at(0.0, 0.5), at(0.5, 0.45)], [at(0.5, 0.45), at(0.0, 0.5)]] {
            let ambiguous = answer(&pair);
            assert_eq!(ambiguous.pose, at(0.0, 0.0).pose);
            let rival = ambiguous.rival.unwrap();
            assert_eq!((rival.correlation, rival.distance_m), (0.45, 0.5));
        }
        // The same pose twice is no rival; a distinct one that fails is none either.
        assert_eq!(answer(&[at(0.0, 0.5), at(0.01, 0.49), at(0.6, 0.2)]).rival, None);
        // None passes: the best match, for the report.
        assert_eq!(answer(&[at(0.0, 0.1), at(0.5, 0.2)]).correlation, 0.2);
    }

    #[test]
    fn matched_corners_single_out_one_of_two_copies_only_when_they_clearly_agree() {
        let options = AlignmentOptions::default();
        let answer = |aligned: &[Alignment]| answer(aligned, &options).unwrap();
        let agreeing =
            |x, correlation, agreeing| Alignment { agreeing: Some(agreeing), ..at(x, correlation) };
        // The copy scores a little better, the corners agree with the other pose alone.
        let chosen = answer(&[agreeing(0.0, 0.8, 40), agreeing(0.3, 0.85, 1)]);
        assert_eq!((chosen.pose, chosen.rival), (at(0.0, 0.0).pose, None));
        // A few corners are enough where the copy has almost none.
        let few = answer(&[agreeing(0.0, 0.8, 8), agreeing(0.3, 0.85, 2)]);
        assert_eq!((few.pose, few.rival), (at(0.0, 0.0).pose, None));
        // Too few corners, or too many on the copy too: ambiguous as before.
        for pair in [
            [agreeing(0.0, 0.8, 7), agreeing(0.3, 0.85, 0)],
            [agreeing(0.0, 0.8, 8), agreeing(0.3, 0.85, 3)],
            [agreeing(0.0, 0.8, 40), agreeing(0.3, 0.85, 14)],
        ] {
            let ambiguous = answer(&pair);
            assert_eq!(ambiguous.pose, at(0.3, 0.0).pose);
            assert!(ambiguous.rival.is_some());
        }
        // Without a rival the best match answers, however few corners agree with it.
        let alone = answer(&[agreeing(0.0, 0.8, 0), agreeing(0.02, 0.75, 40)]);
        assert_eq!((alone.pose, alone.rival), (at(0.0, 0.0).pose, None));
    }

    #[test]
    fn a_pose_whose_whole_view_matches_is_chosen_over_a_copy_that_misses_a_region() {
        let options = AlignmentOptions::default();
        let answer = |aligned: &[Alignment]| answer(aligned, &options).unwrap();
        let worst = |x, correlation, worst_region| Alignment { worst_region, ..at(x, correlation) };
        // The copy scores a little better over most regions, but one region (the picture on
        // the wallpaper) does not match it.
        let chosen = answer(&[worst(0.0, 0.8, 0.7), worst(0.3, 0.85, 0.1)]);
        assert_eq!((chosen.pose, chosen.rival), (at(0.0, 0.0).pose, None));
        for pair in [
            // Both fit every region about as well: ambiguous as before.
            [worst(0.0, 0.8, 0.7), worst(0.3, 0.85, 0.55)],
            // The better region is still under the pose's threshold (0.25).
            [worst(0.0, 0.8, 0.24), worst(0.3, 0.85, -0.2)],
        ] {
            let ambiguous = answer(&pair);
            assert_eq!(ambiguous.pose, at(0.3, 0.0).pose);
            assert!(ambiguous.rival.is_some());
        }
    }

    #[test]
    fn a_refused_pose_that_many_descents_return_to_and_nothing_rivals_is_trusted() {
        let options = AlignmentOptions::default();
        // Refused under a room's far threshold of 0.42: the pose at 0, ten descents back to
        // it (within 10 cm), and a distinct one 0.6 m away.
        let refused = |x: f64, correlation: f64| Alignment { required: 0.42, ..at(x, correlation) };
        let landed = |best: f64, returns: usize, elsewhere: f64| {
            let mut aligned: Vec<Alignment> =
                (0..returns).map(|i| refused(0.005 * i as f64, best - 0.01 * i as f64)).collect();
            aligned.push(refused(0.6, elsewhere));
            trust_if_alone(&mut aligned, &options);
            answer(&aligned, &options).unwrap()
        };
        let trusted = landed(0.35, 10, 0.2);
        assert!(trusted.passes() && trusted.rival.is_none(), "{trusted:?}");
        assert_eq!((trusted.pose, trusted.required), (at(0.0, 0.0).pose, 0.25));
        for refused in [
            // A distinct pose within the ambiguity test's ratio (0.85) of it.
            landed(0.35, 10, 0.3),
            // Nine descents back.
            landed(0.35, 9, 0.2),
            // Under the lowest bar, that near the solver's pose.
            landed(0.24, 10, 0.0),
        ] {
            assert!(!refused.passes(), "{refused:?}");
        }
        // Standing alone is support: a good match needs 1000 map points in view, a weak one
        // 2000, as near the network's poses.
        let seen = |correlation: f64, points: usize| {
            let mut aligned: Vec<Alignment> = (0..10)
                .map(|_| Alignment { points, required_points: 2000, ..refused(0.0, correlation) })
                .collect();
            trust_if_alone(&mut aligned, &options);
            answer(&aligned, &options).unwrap()
        };
        assert!(seen(0.8, 1500).passes());
        let weak = seen(0.35, 1500);
        assert!(weak.scores_enough() && !weak.sees_enough(), "{weak:?}");
    }

    #[test]
    fn a_pose_near_no_support_or_matching_weakly_needs_more_of_the_map_in_view() {
        let options = AlignmentOptions::default();
        let solver = at(0.0, 0.0).pose;
        let support = Support { solver: Some(&solver), ..Support::default() };
        let judged = |x: f64, correlation: f64, points: usize| {
            let mut alignment = Alignment { points, ..at(x, correlation) };
            support.judge(&mut alignment, &options);
            alignment
        };
        // Near the solver's pose, the view of 1500 points is enough for a good match.
        let near = judged(0.2, 0.8, 1500);
        assert_eq!((near.required, near.required_points), (0.25, 1000));
        assert!(near.passes());
        // A weak one needs as much of the map in view as a pose the image alone carries.
        let weak = judged(0.2, 0.3, 1500);
        assert_eq!((weak.required, weak.required_points), (0.25, 2000));
        assert!(weak.scores_enough() && !weak.passes());
        // A metre away the image alone has to carry it: the same score and view are not.
        let far = judged(1.0, 0.8, 1500);
        assert_eq!((far.required, far.required_points), (0.45, 2000));
        assert!(!far.passes());
        assert!(judged(1.0, 0.8, 2500).passes());
    }

    #[test]
    fn a_pose_that_many_matched_corners_agree_with_passes_on_a_weak_match() {
        let options = AlignmentOptions::default();
        let solver = at(0.0, 0.0).pose;
        let far = at(1.0, 0.2);
        let k = Intrinsics { fx: 100.0, fy: 100.0, cx: 80.0, cy: 60.0 };
        // Corners on a grid 2 m in front of the far pose's camera (whose centre is at world
        // x = -1).
        let corners = |count: usize| -> Vec<[f64; 3]> {
            (0..count)
                .map(|i| [(i % 10) as f64 * 0.2 - 2.0, (i / 10) as f64 * 0.2 - 0.5, 2.0])
                .collect()
        };
        let judged_near = |count: usize, matched: Option<&WorldToCamera>| {
            let features = FeatureMatches::seen_at(&far.pose, &corners(count), &k);
            let support = Support {
                solver: Some(&solver),
                matched,
                features: Some(&features),
                ..Support::default()
            };
            let mut alignment = far;
            support.judge(&mut alignment, &options);
            alignment
        };
        let judged = |count: usize| judged_near(count, None);
        let corroborated = judged(CORROBORATING_CORNERS);
        assert_eq!(corroborated.agreeing, Some(CORROBORATING_CORNERS));
        assert_eq!(corroborated.required, options.min_correlation_corroborated);
        assert!(corroborated.passes());
        // One corner fewer: the image alone carries it, and 0.2 is not enough.
        let alone = judged(CORROBORATING_CORNERS - 1);
        assert_eq!(alone.required, options.min_correlation_far);
        assert!(!alone.passes());
        // Near the matched pose, the hypotheses' threshold, unless the corners corroborate.
        let matched = far.pose;
        let near_matched = judged_near(CORROBORATING_CORNERS - 1, Some(&matched));
        assert_eq!(near_matched.required, options.min_correlation_hypothesis);
        let corroborated = judged_near(CORROBORATING_CORNERS, Some(&matched));
        assert_eq!(corroborated.required, options.min_correlation_corroborated);
    }
}
