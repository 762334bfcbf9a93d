//! From a query image to a camera pose: resize for the network, predict a scene coordinate
//! and an uncertainty per cell, solve RANSAC-PnP on those correspondences, and, for a scene
//! with a photometric map, align the image to the map from the solver's pose: the aligned
//! pose is reported when the map's detail agrees with the image there. Also the
//! evaluation of a scene's test split, which runs exactly this path per frame.

use std::cell::OnceCell;
use std::ops::ControlFlow;
use std::time::{Duration, Instant};

use candle_core::{Device, Tensor};
use image::RgbImage;
use serde::{Deserialize, Serialize};

use crate::Error;
use crate::camera::Intrinsics;
use crate::dataset::{Augmentation, Frame, STRIDE, network_image};
use crate::net::InferenceNet;
use crate::pose::metrics::{PoseError, Summary, Threshold, median, pose_error, summarize};
use crate::pose::{
    CameraPose, Correspondences, HypothesisOptions, NotLocalizedReason, PoseEstimate,
    RansacOptions, Verdict, WorldToCamera, ranked_hypotheses, solve_pose,
};
use crate::scene_map::{
    Alignment, AlignmentOptions, FeatureMatches, GrayImage, Query, SceneMap, Support, align,
    relocalize,
};

/// How a frame is localized from the network's output. The RANSAC defaults suit a dense grid
/// of network predictions: a higher inlier ratio than for generic correspondence sets, and a
/// limit on the network's own uncertainty over the inliers, so that a wrong but
/// self-consistent coordinate map is reported as "not localized", not as a pose.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct LocalizeOptions {
    pub ransac: RansacOptions,
    /// Largest median predicted sigma (metres) of the inliers for a pose to be trusted.
    pub max_inlier_sigma_m: f64,
    /// Alignment against the scene's map, for scenes that have one. With a map, its
    /// thresholds are the verdict (the solver's own checks are then not used: the map's
    /// evidence is stronger than the network's uncertainty).
    pub alignment: AlignmentOptions,
    /// The other poses the prediction supports, tried as alignment starts when the solver's
    /// pose does not align (scenes with a map only).
    pub hypotheses: HypothesisOptions,
    /// Milliseconds from the start of a localization after which the search against the
    /// map starts nothing new ([`Query::with_deadline`]): a frame not found and checked by
    /// then is `out_of_time`. `None`: the search runs to its end (seconds for a view the
    /// network does not know, docs/scene-map.md).
    #[serde(default)]
    pub time_budget_ms: Option<u64>,
}

impl LocalizeOptions {
    /// When a localization that started at `started` must stop searching, if it must.
    pub fn deadline(&self, started: Instant) -> Option<Instant> {
        self.time_budget_ms.map(|ms| started + Duration::from_millis(ms))
    }
}

impl Default for LocalizeOptions {
    fn default() -> Self {
        LocalizeOptions {
            ransac: RansacOptions { min_inlier_ratio: 0.2, ..RansacOptions::default() },
            max_inlier_sigma_m: 0.15,
            alignment: AlignmentOptions::default(),
            hypotheses: HypothesisOptions::default(),
            time_budget_ms: None,
        }
    }
}

/// What localizing in one scene needs: its network and, if it has one, its map.
#[derive(Clone, Copy)]
pub struct SceneModel<'a> {
    pub net: &'a InferenceNet,
    pub map: Option<&'a SceneMap>,
}

/// How the image agreed with the scene's map after alignment.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct AlignmentCheck {
    /// See [`crate::scene_map::Alignment::correlation`].
    pub correlation: f64,
    /// The threshold it had to reach (higher for a pose far from the solver's).
    pub required: f64,
    /// Map points visible at the aligned pose.
    pub points: usize,
    /// Where the alignment that is reported started.
    pub start: AlignmentStart,
    /// How far the aligned camera is from the solver's pose (metres), when there was one.
    pub shift_m: Option<f64>,
    /// How many of the image's distinctive corners matched to the map's features agree with
    /// the aligned pose ([`crate::scene_map::Alignment::agreeing`]); only where the search
    /// ran, which matches them.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub corners_agreeing: Option<usize>,
    /// The aligned pose whatever the verdict, for the evaluation's report of how far a
    /// refused pose was from the truth; never serialized, never reported as a pose.
    #[serde(skip)]
    pub(crate) aligned_pose: Option<WorldToCamera>,
}

#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum AlignmentStart {
    /// The solver's best hypothesis.
    Solver,
    /// The search from the other poses the network's coordinates support and from the
    /// map's keyframes (the solver's pose did not align, or only weakly and the search found
    /// a better one).
    #[serde(alias = "keyframes")]
    Search,
}

/// Where the time of one localization went, in milliseconds.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct Timings {
    /// Resizing and the network.
    pub network: f64,
    pub solver: f64,
    /// Alignment to the scene's map (0 without one).
    pub alignment: f64,
    pub total: f64,
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Localization {
    pub estimate: PoseEstimate,
    /// Present when the scene has a map that some alignment could be judged against.
    pub alignment: Option<AlignmentCheck>,
    pub timings_ms: Timings,
}

/// A localization's answer as the service and the command line report it: a pose only when
/// localized, else the reason.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct PoseReport {
    /// `localized` or `not_localized`.
    pub status: &'static str,
    #[serde(skip_serializing_if = "Option::is_none")]
    pub camera_to_world: Option<[[f64; 4]; 4]>,
    #[serde(skip_serializing_if = "Option::is_none")]
    pub quaternion_wxyz: Option<[f64; 4]>,
    #[serde(skip_serializing_if = "Option::is_none")]
    pub translation: Option<[f64; 3]>,
    #[serde(skip_serializing_if = "Option::is_none")]
    pub reason: Option<NotLocalizedReason>,
    pub inliers: usize,
    pub inlier_ratio: f64,
    pub correspondences: usize,
    pub reprojection_error_px: Option<crate::pose::ErrorStats>,
    #[serde(skip_serializing_if = "Option::is_none")]
    pub alignment: Option<AlignmentCheck>,
}

impl From<&Localization> for PoseReport {
    fn from(localization: &Localization) -> Self {
        let estimate = &localization.estimate;
        let pose = estimate.pose;
        let reason = match &estimate.verdict {
            Verdict::Localized => None,
            Verdict::NotLocalized { reason } => Some(reason.clone()),
        };
        PoseReport {
            status: if pose.is_some() { "localized" } else { "not_localized" },
            camera_to_world: pose.map(|p| {
                let (r, t) = (p.rotation, p.translation);
                [
                    [r[0][0], r[0][1], r[0][2], t[0]],
                    [r[1][0], r[1][1], r[1][2], t[1]],
                    [r[2][0], r[2][1], r[2][2], t[2]],
                    [0.0, 0.0, 0.0, 1.0],
                ]
            }),
            quaternion_wxyz: pose.map(|p| p.quaternion_wxyz),
            translation: pose.map(|p| p.translation),
            reason,
            inliers: estimate.inliers,
            inlier_ratio: estimate.inlier_ratio,
            correspondences: estimate.correspondences,
            reprojection_error_px: estimate.reprojection_error_px,
            alignment: localization.alignment,
        }
    }
}

/// The network's output for one image: a scene coordinate and an uncertainty per cell of the
/// stride-8 grid, with the intrinsics of the resized image those cells live in.
#[derive(Debug, Clone)]
pub struct CellPrediction {
    pub intrinsics: Intrinsics,
    pub rows: usize,
    pub cols: usize,
    /// Row-major, one per cell.
    pub coords: Vec<[f32; 3]>,
    pub sigma: Vec<f32>,
}

/// Runs the network on one image taken with `intrinsics` (of the image as given, any size).
pub fn predict(
    net: &InferenceNet,
    rgb: &RgbImage,
    intrinsics: &Intrinsics,
) -> Result<CellPrediction, Error> {
    intrinsics.validate()?;
    let config = net.config();
    let (width, height) = (config.input_width, config.input_height);
    let image = network_image(rgb, intrinsics, width, height);
    let input = Tensor::from_slice(&image.data, (1, 3, height, width), &Device::Cpu)?;
    let prediction = net.forward(&input)?;
    let coords = prediction.coords.squeeze(0)?.to_vec3::<f32>()?;
    let sigma = prediction.sigma.squeeze(0)?.to_vec3::<f32>()?;
    let (rows, cols) = (coords[0].len(), coords[0][0].len());
    let mut cells = CellPrediction {
        intrinsics: image.intrinsics,
        rows,
        cols,
        coords: Vec::with_capacity(rows * cols),
        sigma: Vec::with_capacity(rows * cols),
    };
    for y in 0..rows {
        for x in 0..cols {
            cells.coords.push([coords[0][y][x], coords[1][y][x], coords[2][y][x]]);
            cells.sigma.push(sigma[0][y][x]);
        }
    }
    Ok(cells)
}

/// The finite cells of a prediction as solver input: cell (x, y) is the pixel (8x + 4,
/// 8y + 4).
struct CellCorrespondences {
    pixels: Vec<[f64; 2]>,
    points: Vec<[f64; 3]>,
    uncertainties: Vec<f64>,
}

impl CellCorrespondences {
    fn new(prediction: &CellPrediction) -> CellCorrespondences {
        let n = prediction.coords.len();
        let mut cells = CellCorrespondences {
            pixels: Vec::with_capacity(n),
            points: Vec::with_capacity(n),
            uncertainties: Vec::with_capacity(n),
        };
        let centre = |i: usize| (STRIDE * i + STRIDE / 2) as f64;
        for (index, (point, sigma)) in prediction.coords.iter().zip(&prediction.sigma).enumerate() {
            let point = point.map(f64::from);
            let sigma = f64::from(*sigma);
            if point.iter().all(|v| v.is_finite()) && sigma.is_finite() {
                cells
                    .pixels
                    .push([centre(index % prediction.cols), centre(index / prediction.cols)]);
                cells.points.push(point);
                cells.uncertainties.push(sigma);
            }
        }
        cells
    }

    fn borrow(&self) -> Correspondences<'_> {
        Correspondences {
            pixels: &self.pixels,
            points: &self.points,
            uncertainties: Some(&self.uncertainties),
        }
    }
}

/// Solves the camera pose from a prediction (see [`CellCorrespondences`]).
pub fn solve(
    prediction: &CellPrediction,
    options: &LocalizeOptions,
) -> Result<PoseEstimate, Error> {
    let cells = CellCorrespondences::new(prediction);
    let (pixels, points, uncertainties) = (&cells.pixels, &cells.points, &cells.uncertainties);
    let mut estimate = solve_pose(&cells.borrow(), &prediction.intrinsics, &options.ransac)?;
    if let Some(pose) = estimate.pose {
        let world_to_camera = pose.isometry().inverse();
        let threshold = options.ransac.inlier_threshold_px;
        let k = prediction.intrinsics;
        let mut inlier_sigmas: Vec<f64> = pixels
            .iter()
            .zip(points)
            .zip(uncertainties)
            .filter(|((pixel, point), _)| {
                let p = world_to_camera * nalgebra::Point3::from(**point);
                k.project(&p).is_some_and(|q| (q.x - pixel[0]).hypot(q.y - pixel[1]) <= threshold)
            })
            .map(|(_, sigma)| *sigma)
            .collect();
        let median_sigma_m =
            if inlier_sigmas.is_empty() { f64::INFINITY } else { median(&mut inlier_sigmas) };
        if median_sigma_m > options.max_inlier_sigma_m {
            estimate.pose = None;
            estimate.verdict = Verdict::NotLocalized {
                reason: NotLocalizedReason::UncertainCoordinates {
                    median_sigma_m,
                    limit_m: options.max_inlier_sigma_m,
                },
            };
        }
    }
    Ok(estimate)
}

/// Matched corners agreeing with a pose distinct from the one the solver's descents settle
/// on, with at most a third as many agreeing with that one, that send it to the search: as
/// many as let a pose pass on a weak match (`align.rs`).
const CONTRADICTING_CORNERS: usize = 45;

/// Aligns the image to the map and replaces the verdict by the map's: the aligned pose when
/// the map's detail agrees with the image, else not localized. The alignment starts from the
/// solver's best hypothesis; when that does not align (or there is none), or aligns only
/// weakly, from the other poses the prediction supports and the map's keyframes
/// ([`relocalize`]). The search stops at `deadline` ([`LocalizeOptions::deadline`]).
pub fn check_with_map(
    estimate: &mut PoseEstimate,
    prediction: &CellPrediction,
    map: &SceneMap,
    rgb: &RgbImage,
    intrinsics: &Intrinsics,
    options: &LocalizeOptions,
    deadline: Option<Instant>,
) -> Result<Option<AlignmentCheck>, Error> {
    let candidate = estimate.candidate;
    estimate.pose = None;
    // The far threshold of this room, where its map measured one.
    let alignment = options.alignment.for_map(map);
    let gray = GrayImage::from_rgb(rgb);
    let query =
        Query::new(map, &gray, intrinsics, &alignment).map(|query| query.with_deadline(deadline));
    let out_of_time = || query.as_ref().is_some_and(Query::out_of_time);
    let from_solver = candidate
        .zip(query.as_ref())
        .and_then(|(start, query)| align(map, query, &start, &alignment))
        .map(|a| (a, AlignmentStart::Solver));
    // A pass below the settle bar, alone in passing, does not end the work: a near miss can
    // score that, so the search from the other starts runs too and its poses compete with
    // this one ([`relocalize`]); under a deadline it is then answered only if the search
    // ran to the end, as any pose that did not settle.
    let is_weak = |a: &Alignment| {
        a.passes() && a.rival.is_none() && a.correlation < alignment.settle_correlation
    };
    // The query's corners matched to the map's, and their pose: the search's evidence,
    // and a check on a pose that would settle (computed once, where needed).
    let matches = OnceCell::new();
    let features = || {
        matches.get_or_init(|| {
            let features = FeatureMatches::new(map, &gray, intrinsics);
            let matched = features.pose();
            (features, matched)
        })
    };
    // A pose that settles near the solver's pose is still set against the matched corners:
    // where many of them agree with a distinct pose and few with it, it is only a weak
    // pass, which the search's poses compete with. The network can be wrong with a pose
    // that aligns well: a plain wall slides along itself (the new room's last test views
    // after 2 and 5 minutes, 1.6-1.8 m and 23-28 deg off at 0.45-0.57).
    let contradicted = |a: &Alignment| {
        let (features, matched) = features();
        matched.as_ref().is_some_and(|matched| {
            let distinct = |x: &WorldToCamera, y: &WorldToCamera| alignment.distinct(x, y);
            features.contradict(matched, &a.pose, CONTRADICTING_CORNERS, distinct)
        })
    };
    let settles = |a: &Alignment| {
        a.passes() && a.rival.is_none() && a.correlation >= alignment.settle_correlation
    };
    let contradicted_pass =
        from_solver.filter(|(a, _)| !a.cut_short && settles(a) && contradicted(a)).map(|(a, _)| a);
    let aligned = match from_solver {
        // An ambiguous view stays ambiguous: searching elsewhere could find one copy alone.
        // A pose cut short by the deadline leaves no time for a search.
        Some((a, _))
            if contradicted_pass.is_none() && ((a.passes() && !is_weak(&a)) || a.cut_short) =>
        {
            from_solver
        }
        _ => {
            let weak_pass = from_solver.map(|(a, _)| a).filter(is_weak).or(contradicted_pass);
            let searched = match &query {
                Some(query) => {
                    let cells = CellCorrespondences::new(prediction);
                    let hypotheses = ranked_hypotheses(
                        &cells.borrow(),
                        &prediction.intrinsics,
                        &options.hypotheses,
                    )?;
                    let (features, matched) = features();
                    let support = Support {
                        solver: candidate.as_ref(),
                        hypotheses: &hypotheses,
                        matched: matched.as_ref(),
                        features: Some(features),
                    };
                    relocalize(map, query, &support, weak_pass, &alignment)
                }
                None => None,
            };
            match weak_pass {
                // The search's answer weighed the weak pass already (and is never `None`
                // with it); a pose the search brought back beside it is still the solver's.
                Some(weak) => searched.map(|a| {
                    let start = if alignment.distinct(&a.pose, &weak.pose) {
                        AlignmentStart::Search
                    } else {
                        AlignmentStart::Solver
                    };
                    (a, start)
                }),
                // One that passes if either does, else the better match (for the report).
                None => [from_solver, searched.map(|a| (a, AlignmentStart::Search))]
                    .into_iter()
                    .flatten()
                    .max_by(|a, b| {
                        let by_trust = a.0.passes().cmp(&b.0.passes());
                        by_trust.then(a.0.correlation.total_cmp(&b.0.correlation))
                    }),
            }
        }
    };
    let budget_ms = options.time_budget_ms.unwrap_or_default();
    let Some((aligned, start)) = aligned else {
        let reason = if out_of_time() {
            NotLocalizedReason::OutOfTime { budget_ms }
        } else {
            NotLocalizedReason::MapNotVisible { required: alignment.min_points }
        };
        estimate.verdict = Verdict::NotLocalized { reason };
        return Ok(None);
    };
    let check = AlignmentCheck {
        correlation: aligned.correlation,
        required: aligned.required,
        points: aligned.points,
        start,
        shift_m: candidate.map(|c| (aligned.pose.centre() - c.centre()).norm()),
        corners_agreeing: aligned.agreeing,
        aligned_pose: Some(aligned.pose),
    };
    estimate.verdict = if let Some(rival) = aligned.rival {
        Verdict::NotLocalized {
            reason: NotLocalizedReason::AmbiguousView {
                correlation: check.correlation,
                rival_correlation: rival.correlation,
                rival_distance_m: rival.distance_m,
            },
        }
    } else if !aligned.trusted() && out_of_time() {
        // The search stopped before it could find this pose, or a better one, or a copy.
        Verdict::NotLocalized { reason: NotLocalizedReason::OutOfTime { budget_ms } }
    } else if aligned.scores_enough() && !aligned.sees_enough() {
        // Too little of the map in view for a pose that the image alone has to carry.
        Verdict::NotLocalized {
            reason: NotLocalizedReason::MapNotVisible { required: aligned.required_points },
        }
    } else if !aligned.trusted() {
        Verdict::NotLocalized {
            reason: NotLocalizedReason::ImageMismatch {
                correlation: check.correlation,
                required: check.required,
            },
        }
    } else {
        estimate.pose = Some(CameraPose::from_world_to_camera(&aligned.pose));
        Verdict::Localized
    };
    Ok(Some(check))
}

/// Localizes one image taken with `intrinsics` (of the image as given, any size).
pub fn localize(
    scene: SceneModel<'_>,
    rgb: &RgbImage,
    intrinsics: &Intrinsics,
    options: &LocalizeOptions,
) -> Result<Localization, Error> {
    let start = Instant::now();
    let prediction = predict(scene.net, rgb, intrinsics)?;
    let predicted = Instant::now();
    let mut estimate = solve(&prediction, options)?;
    let solved = Instant::now();
    let deadline = options.deadline(start);
    let alignment = match scene.map {
        Some(map) => {
            check_with_map(&mut estimate, &prediction, map, rgb, intrinsics, options, deadline)?
        }
        None => None,
    };
    let done = Instant::now();
    let ms = |a: Instant, b: Instant| (b - a).as_secs_f64() * 1e3;
    Ok(Localization {
        estimate,
        alignment,
        timings_ms: Timings {
            network: ms(start, predicted),
            solver: ms(predicted, solved),
            alignment: ms(solved, done),
            total: ms(start, done),
        },
    })
}

/// The outcome of one test frame.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct FrameResult {
    pub frame: String,
    /// `None` when the frame was not localized.
    pub error: Option<PoseError>,
    pub inliers: usize,
    /// Median distance of the predicted scene coordinates from the ground truth over the
    /// frame's valid cells (metres); `None` without depth.
    pub median_cell_error_m: Option<f64>,
    /// The map's check, for scenes with a map (absent in files written before maps).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub alignment: Option<AlignmentCheck>,
    /// Why a frame was not localized, and how far the pose the map refused was from the
    /// truth: whether the verdict's thresholds refuse right poses or wrong ones (absent in
    /// files written before it and for localized frames).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub refused: Option<Refusal>,
    pub time_ms: f64,
}

/// A frame the verdict did not localize.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Refusal {
    pub reason: NotLocalizedReason,
    /// The error of the best aligned pose, when the map aligned one.
    pub aligned_error: Option<PoseError>,
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Evaluation {
    pub summary: Summary,
    pub frames: Vec<FrameResult>,
}

/// Localizes every frame and compares with its ground-truth pose. `on_frame` is called after
/// each frame (progress reporting); when it breaks, the evaluation ends there and covers the
/// frames so far (a cancelled job stops within one frame).
pub fn evaluate(
    scene: &SceneModel<'_>,
    frames: &[Frame],
    options: &LocalizeOptions,
    extra_thresholds: &[Threshold],
    mut on_frame: impl FnMut(usize, &FrameResult) -> ControlFlow<()>,
) -> Result<Evaluation, Error> {
    let mut results = Vec::with_capacity(frames.len());
    for (index, frame) in frames.iter().enumerate() {
        let started = Instant::now();
        let rgb = frame.load_color()?;
        // As the service counts it: from a decoded image.
        let deadline = options.deadline(Instant::now());
        let prediction = predict(scene.net, &rgb, &frame.intrinsics)?;
        let mut estimate = solve(&prediction, options)?;
        let alignment = match scene.map {
            Some(map) => check_with_map(
                &mut estimate,
                &prediction,
                map,
                &rgb,
                &frame.intrinsics,
                options,
                deadline,
            )?,
            None => None,
        };
        let time_ms = started.elapsed().as_secs_f64() * 1e3;
        let refused = match &estimate.verdict {
            Verdict::Localized => None,
            Verdict::NotLocalized { reason } => Some(Refusal {
                reason: reason.clone(),
                aligned_error: alignment.and_then(|a| a.aligned_pose).map(|pose| {
                    let camera_to_world = CameraPose::from_world_to_camera(&pose).isometry();
                    pose_error(&camera_to_world, &frame.pose)
                }),
            }),
        };
        let result = FrameResult {
            frame: frame.color_path.display().to_string(),
            error: estimate.pose.as_ref().map(|p| pose_error(&p.isometry(), &frame.pose)),
            inliers: estimate.inliers,
            median_cell_error_m: cell_error(scene.net, frame, &prediction)?,
            alignment,
            refused,
            time_ms,
        };
        let flow = on_frame(index, &result);
        results.push(result);
        if flow.is_break() {
            break;
        }
    }
    let errors: Vec<Option<PoseError>> = results.iter().map(|r| r.error).collect();
    Ok(Evaluation { summary: summarize(&errors, extra_thresholds), frames: results })
}

/// Median distance between predicted and ground-truth coordinates over the valid cells.
fn cell_error(
    net: &InferenceNet,
    frame: &Frame,
    prediction: &CellPrediction,
) -> Result<Option<f64>, Error> {
    if frame.depth_path.is_none() {
        return Ok(None);
    }
    let config = net.config();
    let truth =
        frame.training_sample(config.input_width, config.input_height, &Augmentation::NONE)?;
    let mut errors: Vec<f64> = truth
        .coords
        .coords
        .iter()
        .zip(&truth.coords.valid)
        .zip(&prediction.coords)
        .filter(|((_, valid), _)| **valid)
        .map(|((t, _), p)| {
            let d = [0, 1, 2].map(|i| f64::from(t[i] - p[i]));
            (d[0] * d[0] + d[1] * d[1] + d[2] * d[2]).sqrt()
        })
        .collect();
    Ok((!errors.is_empty()).then(|| median(&mut errors)))
}
