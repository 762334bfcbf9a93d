//! From a query image to a camera pose: resize for the network, predict a scene coordinate
//! and an uncertainty per cell, solve RANSAC-PnP on those correspondences. Also the
//! evaluation of a scene's test split, which runs exactly this path per frame.

use std::time::Instant;

use candle_core::{Device, Tensor};
use image::RgbImage;
use serde::{Deserialize, Serialize};

use crate::Error;
use crate::camera::Intrinsics;
use crate::dataset::{Frame, STRIDE, network_image};
use crate::net::InferenceNet;
use crate::pose::metrics::{PoseError, Summary, Threshold, pose_error, summarize};
use crate::pose::{Correspondences, PoseEstimate, RansacOptions, solve_pose};

/// Where the time of one localization went, in milliseconds.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct Timings {
    pub preprocess: f64,
    pub network: f64,
    pub solver: f64,
    pub total: f64,
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Localization {
    pub estimate: PoseEstimate,
    pub timings_ms: Timings,
}

/// Localizes one image taken with `intrinsics` (of the image as given, any size).
pub fn localize(
    net: &InferenceNet,
    rgb: &RgbImage,
    intrinsics: &Intrinsics,
    options: &RansacOptions,
) -> Result<Localization, Error> {
    intrinsics.validate()?;
    let start = Instant::now();
    let config = net.config();
    let (width, height) = (config.input_width, config.input_height);
    let image = network_image(rgb, intrinsics, width, height);
    let input = Tensor::from_slice(&image.data, (1, 3, height, width), &Device::Cpu)?;
    let preprocessed = Instant::now();

    let prediction = net.forward(&input)?;
    let coords = prediction.coords.squeeze(0)?.to_vec3::<f32>()?;
    let sigma = prediction.sigma.squeeze(0)?.to_vec3::<f32>()?;
    let predicted = Instant::now();

    let (rows, cols) = (coords[0].len(), coords[0][0].len());
    let mut pixels = Vec::with_capacity(rows * cols);
    let mut points = Vec::with_capacity(rows * cols);
    let mut uncertainties = Vec::with_capacity(rows * cols);
    for y in 0..rows {
        for x in 0..cols {
            let point = [coords[0][y][x], coords[1][y][x], coords[2][y][x]].map(f64::from);
            let s = f64::from(sigma[0][y][x]);
            if point.iter().all(|v| v.is_finite()) && s.is_finite() {
                let centre = |i: usize| (STRIDE * i + STRIDE / 2) as f64;
                pixels.push([centre(x), centre(y)]);
                points.push(point);
                uncertainties.push(s);
            }
        }
    }
    let correspondences =
        Correspondences { pixels: &pixels, points: &points, uncertainties: Some(&uncertainties) };
    let estimate = solve_pose(&correspondences, &image.intrinsics, options)?;
    let ms = |a: Instant, b: Instant| (b - a).as_secs_f64() * 1e3;
    let done = Instant::now();
    Ok(Localization {
        estimate,
        timings_ms: Timings {
            preprocess: ms(start, preprocessed),
            network: ms(preprocessed, predicted),
            solver: ms(predicted, done),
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
    pub time_ms: f64,
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Evaluation {
    pub summary: Summary,
    pub frames: Vec<FrameResult>,
}

/// Localizes every frame and compares with its ground-truth pose. `on_frame` is called after
/// each frame (progress reporting).
pub fn evaluate(
    net: &InferenceNet,
    frames: &[Frame],
    options: &RansacOptions,
    extra_thresholds: &[Threshold],
    mut on_frame: impl FnMut(usize, &FrameResult),
) -> Result<Evaluation, Error> {
    let mut results = Vec::with_capacity(frames.len());
    for (index, frame) in frames.iter().enumerate() {
        let rgb = frame.load_color()?;
        let localization = localize(net, &rgb, &frame.intrinsics, options)?;
        let estimate = &localization.estimate;
        let result = FrameResult {
            frame: frame.color_path.display().to_string(),
            error: estimate.pose.as_ref().map(|p| pose_error(&p.isometry(), &frame.pose)),
            inliers: estimate.inliers,
            time_ms: localization.timings_ms.total,
        };
        on_frame(index, &result);
        results.push(result);
    }
    let errors: Vec<Option<PoseError>> = results.iter().map(|r| r.error).collect();
    Ok(Evaluation { summary: summarize(&errors, extra_thresholds), frames: results })
}
