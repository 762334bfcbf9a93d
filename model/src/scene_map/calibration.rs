//! How well a wrong pose can match a map: the measurement behind a room's far threshold.
//!
//! A pose that none of the network's poses supports is trusted on the image alone, and how
//! high a wrong pose's correlation climbs depends on the room: along a striped wall a copy
//! of the view one period away scores like the truth, while in a room of plain walls wrong
//! poses stay near 0 and right ones of its plainer views score 0.05-0.45. One threshold for
//! every room refuses those right poses (base room b1 lost 37 of 100 frames so) or trusts
//! the copies. The calibration measures the room instead: on training frames the map did
//! not sample, whose poses are known, descents from starts beside, before, behind and turned
//! away from the truth, and from the nearest keyframes some way off, and the highest
//! correlation of those that land elsewhere ([`AlignmentOptions::for_map`] adds a margin).

use std::ops::ControlFlow;

use nalgebra::{Vector3, Vector6};
use rayon::prelude::*;

use super::align::{AlignmentOptions, Query, rough_descent};
use super::{GrayImage, SceneMap};
use crate::Error;
use crate::camera::Intrinsics;
use crate::dataset::Frame;
use crate::pose::WorldToCamera;

/// Camera shifts (x right, y down, z forward; metres) of the wrong starts: as far as the
/// period of a repeated texture or a row of equal shelves.
const SHIFTS_M: [[f64; 3]; 10] = [
    [0.3, 0.0, 0.0],
    [-0.3, 0.0, 0.0],
    [0.6, 0.0, 0.0],
    [-0.6, 0.0, 0.0],
    [1.0, 0.0, 0.0],
    [-1.0, 0.0, 0.0],
    [0.0, 0.3, 0.0],
    [0.0, -0.3, 0.0],
    [0.0, 0.0, 0.5],
    [0.0, 0.0, -0.5],
];

/// Turns about the camera's y axis (degrees) of the wrong starts.
const TURNS_DEG: [f64; 4] = [-50.0, -25.0, 25.0, 50.0];

/// Keyframes tried as starts too: the nearest this many at least [`KEYFRAME_MIN_M`] from the
/// frame (where the search of a lost query starts from).
const KEYFRAME_STARTS: usize = 3;
const KEYFRAME_MIN_M: f64 = 0.75;

/// The highest correlation of a wrong pose over `frames` ([`wrong_pose_correlation`] of
/// each): -1 when every descent came back to the truth, `None` when none saw enough of the
/// map to say. One frame at a time (its descents in parallel), `on_frame` told how many are
/// done after each; `Break` when it stops the calibration.
pub(super) fn calibrate(
    map: &SceneMap,
    frames: &[&Frame],
    options: &AlignmentOptions,
    mut on_frame: impl FnMut(usize) -> ControlFlow<()>,
) -> Result<ControlFlow<(), Option<f32>>, Error> {
    let mut highest: Option<f64> = None;
    for (index, frame) in frames.iter().enumerate() {
        let image = GrayImage::from_rgb(&frame.load_color()?);
        let truth = WorldToCamera::from_camera_to_world(&frame.pose);
        let wrong = wrong_pose_correlation(map, &image, &frame.intrinsics, &truth, options);
        highest = highest.into_iter().chain(wrong).reduce(f64::max);
        if on_frame(index + 1).is_break() {
            return Ok(ControlFlow::Break(()));
        }
    }
    Ok(ControlFlow::Continue(highest.map(|c| c as f32)))
}

/// The highest correlation that a pose away from `truth` (farther than
/// [`AlignmentOptions::distinct_m`] or turned more than [`AlignmentOptions::distinct_deg`])
/// with [`AlignmentOptions::min_points_far`] map points in view reaches for `image` from
/// the wrong starts: -1 when every such descent came back to the truth, `None` when none
/// saw that much of the map (nothing measured).
pub fn wrong_pose_correlation(
    map: &SceneMap,
    image: &GrayImage,
    k: &Intrinsics,
    truth: &WorldToCamera,
    options: &AlignmentOptions,
) -> Option<f64> {
    let query = Query::new(map, image, k, options)?;
    let landed: Vec<_> = wrong_starts(map, truth)
        .par_iter()
        .filter_map(|start| rough_descent(map, &query, start, options))
        .filter(|a| a.points >= options.min_points_far)
        .collect();
    (!landed.is_empty()).then(|| {
        landed
            .iter()
            .filter(|a| options.distinct(&a.pose, truth))
            .map(|a| a.correlation)
            .fold(-1.0, f64::max)
    })
}

/// Starts that are not the truth: shifted, turned, and the nearest keyframes some way off.
/// Also where [`super::relocalize`] looks around a pose that does not pass.
pub(super) fn wrong_starts(map: &SceneMap, truth: &WorldToCamera) -> Vec<WorldToCamera> {
    let shifted = SHIFTS_M.iter().map(|&[x, y, z]| truth.moved(Vector3::new(x, y, z)));
    let turned = TURNS_DEG
        .iter()
        .map(|deg| truth.retract(&Vector6::new(0.0, deg.to_radians(), 0.0, 0.0, 0.0, 0.0)));
    let centre = truth.centre();
    let mut keyframes: Vec<(f64, &WorldToCamera)> = map
        .keyframes
        .iter()
        .map(|k| ((k.centre() - centre).norm(), k))
        .filter(|(distance, _)| *distance >= KEYFRAME_MIN_M)
        .collect();
    keyframes.sort_by(|a, b| a.0.total_cmp(&b.0));
    let nearest = keyframes.into_iter().take(KEYFRAME_STARTS).map(|(_, k)| *k);
    shifted.chain(turned).chain(nearest).collect()
}
