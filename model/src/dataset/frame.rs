//! One RGB-D frame of a dataset: where its files are, its intrinsics and pose, loaded on demand.

use std::path::PathBuf;

use image::RgbImage;
use nalgebra::Isometry3;

use super::coords::CoordGrid;
use super::files::{image_error, read_depth_png};
use crate::Error;
use crate::camera::Intrinsics;

/// A frame's files and calibration. The intrinsics are those of the colour image as
/// [`Frame::load_color`] delivers it (`width` x `height`), and the depth image must have that
/// size and be registered to it.
#[derive(Debug, Clone, PartialEq)]
pub struct Frame {
    pub color_path: PathBuf,
    /// `None` where the layout has no depth for this frame.
    pub depth_path: Option<PathBuf>,
    pub width: u32,
    pub height: u32,
    pub intrinsics: Intrinsics,
    /// Camera-to-world, metres.
    pub pose: Isometry3<f64>,
    /// Depth PNG units per metre (1000: millimetres).
    pub depth_units_per_metre: f32,
    /// Whether a colour file of another size is resized (12-Scenes) rather than refused.
    pub resize_color: bool,
}

/// Depth in metres along the optical axis, row-major; NaN where there is no reading.
#[derive(Debug, Clone, PartialEq)]
pub struct DepthMap {
    pub width: u32,
    pub height: u32,
    pub metres: Vec<f32>,
}

impl DepthMap {
    /// The reading at integer pixel (x, y), `None` outside the image or where invalid.
    #[inline]
    pub fn get(&self, x: i64, y: i64) -> Option<f32> {
        if x < 0 || y < 0 || x >= self.width as i64 || y >= self.height as i64 {
            return None;
        }
        let depth = self.metres[(y as usize) * self.width as usize + x as usize];
        depth.is_finite().then_some(depth)
    }
}

impl Frame {
    /// The colour image as 8-bit RGB at the frame's size.
    pub fn load_color(&self) -> Result<RgbImage, Error> {
        let path = &self.color_path;
        let reader = image::ImageReader::open(path).map_err(|e| Error::io(path, e))?;
        let image = reader.with_guessed_format().map_err(|e| Error::io(path, e))?.decode();
        let image = image.map_err(|e| image_error(path, e))?.into_rgb8();
        if image.dimensions() == (self.width, self.height) {
            return Ok(image);
        }
        if !self.resize_color {
            let (w, h) = image.dimensions();
            let message = format!(
                "image is {w}x{h}, the dataset's frames are {}x{}",
                self.width, self.height
            );
            return Err(Error::bad_file(path, message));
        }
        Ok(image::imageops::resize(
            &image,
            self.width,
            self.height,
            image::imageops::FilterType::Triangle,
        ))
    }

    /// The depth image in metres; it must have the colour image's size.
    pub fn load_depth(&self) -> Result<DepthMap, Error> {
        let path = self.depth_path.as_ref().ok_or_else(|| {
            Error::bad_file(
                &self.color_path,
                "this frame has no depth image, so no ground-truth coordinates",
            )
        })?;
        let (width, height, samples) = read_depth_png(path)?;
        if (width, height) != (self.width, self.height) {
            let message = format!(
                "depth image is {width}x{height}, the colour image is {}x{}",
                self.width, self.height
            );
            return Err(Error::bad_file(path, message));
        }
        let scale = 1.0 / self.depth_units_per_metre;
        let metres = samples
            .iter()
            .map(|&d| if d == 0 || d == u16::MAX { f32::NAN } else { d as f32 * scale })
            .collect();
        Ok(DepthMap { width, height, metres })
    }

    /// Ground-truth scene coordinates on the stride-8 grid of the full-size frame.
    pub fn scene_coordinates(&self) -> Result<CoordGrid, Error> {
        Ok(CoordGrid::from_depth(&self.load_depth()?, &self.intrinsics, &self.pose))
    }
}

/// Intrinsics after resizing an image from `from` to `to` pixels, with pixel centres aligned
/// (how image resampling maps them): pixel index i is the continuous coordinate i.
pub fn resized_intrinsics(intrinsics: &Intrinsics, from: (u32, u32), to: (u32, u32)) -> Intrinsics {
    if from == to {
        return *intrinsics;
    }
    let sx = to.0 as f64 / from.0 as f64;
    let sy = to.1 as f64 / from.1 as f64;
    Intrinsics {
        fx: intrinsics.fx * sx,
        fy: intrinsics.fy * sy,
        cx: (intrinsics.cx + 0.5) * sx - 0.5,
        cy: (intrinsics.cy + 0.5) * sy - 0.5,
    }
}
