//! What the network consumes: a normalised CHW image at a chosen size with its intrinsics, and
//! for training the matching ground-truth grid. Plain `Vec<f32>`, so this module needs no
//! tensor library; the network code wraps the buffers.

use image::RgbImage;
use nalgebra::Isometry3;

use super::augment::{Augmentation, Warp};
use super::coords::CoordGrid;
use super::frame::{DepthMap, Frame, resized_intrinsics};
use crate::Error;
use crate::camera::Intrinsics;

/// Downscaling by more than this first shrinks the image with an area-aware filter, so the
/// bilinear warp does not alias.
const PREFILTER_BELOW: f64 = 0.75;

/// An RGB image as channel-major planes of `x / 255 * 2 - 1`.
#[derive(Debug, Clone, PartialEq)]
pub struct NetworkImage {
    pub width: usize,
    pub height: usize,
    /// `3 * height * width` values: all red, then all green, then all blue.
    pub data: Vec<f32>,
    pub intrinsics: Intrinsics,
}

/// A training example: the (augmented) image, its camera pose, and its ground truth.
#[derive(Debug, Clone, PartialEq)]
pub struct TrainingSample {
    pub image: NetworkImage,
    /// Camera-to-world pose of the image as augmented.
    pub pose: Isometry3<f64>,
    pub coords: CoordGrid,
}

/// A query image resized to `width` x `height` for the network, with its scaled intrinsics.
pub fn network_image(
    rgb: &RgbImage,
    intrinsics: &Intrinsics,
    width: usize,
    height: usize,
) -> NetworkImage {
    let warp = Warp::new(
        intrinsics,
        rgb.dimensions(),
        &Isometry3::identity(),
        width,
        height,
        &Augmentation::NONE,
    );
    warp_colour(rgb, intrinsics, &warp, &Augmentation::NONE)
}

/// A training sample from loaded colour and depth (depth registered to colour).
pub fn training_sample(
    rgb: &RgbImage,
    depth: &DepthMap,
    intrinsics: &Intrinsics,
    pose: &Isometry3<f64>,
    (width, height): (usize, usize),
    augmentation: &Augmentation,
) -> TrainingSample {
    let warp = Warp::new(intrinsics, rgb.dimensions(), pose, width, height, augmentation);
    TrainingSample {
        image: warp_colour(rgb, intrinsics, &warp, augmentation),
        pose: warp.pose,
        coords: warp.scene_coordinates(depth),
    }
}

impl Frame {
    /// Loads the frame and resamples it to `width` x `height` with `augmentation`.
    pub fn training_sample(
        &self,
        width: usize,
        height: usize,
        augmentation: &Augmentation,
    ) -> Result<TrainingSample, Error> {
        let rgb = self.load_color()?;
        let depth = self.load_depth()?;
        Ok(training_sample(
            &rgb,
            &depth,
            &self.intrinsics,
            &self.pose,
            (width, height),
            augmentation,
        ))
    }
}

/// Resamples colour through `warp` (bilinear; outside the source: mid-grey) and applies
/// the photometric augmentation.
fn warp_colour(
    rgb: &RgbImage,
    intrinsics: &Intrinsics,
    warp: &Warp,
    augmentation: &Augmentation,
) -> NetworkImage {
    let shrink = 1.0 / warp.source_pixels_per_output_pixel();
    let prefiltered;
    let (source, source_intrinsics) = if shrink < PREFILTER_BELOW {
        let size = (
            ((rgb.width() as f64 * shrink).round() as u32).max(1),
            ((rgb.height() as f64 * shrink).round() as u32).max(1),
        );
        prefiltered =
            image::imageops::resize(rgb, size.0, size.1, image::imageops::FilterType::Triangle);
        (&prefiltered, resized_intrinsics(intrinsics, rgb.dimensions(), size))
    } else {
        (rgb, *intrinsics)
    };
    let sampling = warp.with_source(source_intrinsics);
    let (width, height) = (warp.width, warp.height);
    let plane = width * height;
    let mut data = vec![0f32; 3 * plane];
    let (last_x, last_y) = (source.width() as f64 - 1.0, source.height() as f64 - 1.0);
    let raw = source.as_raw();
    let texel = |x: usize, y: usize, channel: usize| {
        raw[3 * (y * source.width() as usize + x) + channel] as f32
    };
    for y in 0..height {
        for x in 0..width {
            let (u, v) = sampling.source_point(x as f64, y as f64);
            // Within half a pixel of the border take the border pixels; beyond it, mid-grey.
            if !(u > -0.5 && v > -0.5 && u < last_x + 0.5 && v < last_y + 0.5) {
                continue;
            }
            let (u, v) = (u.clamp(0.0, last_x), v.clamp(0.0, last_y));
            let (x0, y0) = (u.floor() as usize, v.floor() as usize);
            let (x1, y1) = ((x0 + 1).min(last_x as usize), (y0 + 1).min(last_y as usize));
            let (fx, fy) = ((u - x0 as f64) as f32, (v - y0 as f64) as f32);
            for channel in 0..3 {
                let top = texel(x0, y0, channel) * (1.0 - fx) + texel(x1, y0, channel) * fx;
                let bottom = texel(x0, y1, channel) * (1.0 - fx) + texel(x1, y1, channel) * fx;
                let value = top * (1.0 - fy) + bottom * fy;
                data[channel * plane + y * width + x] = value / 255.0 * 2.0 - 1.0;
            }
        }
    }
    augmentation.apply_photometric(&mut data);
    NetworkImage { width, height, data, intrinsics: warp.intrinsics }
}
