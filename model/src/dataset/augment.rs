//! Geometric and photometric augmentation that keeps image, intrinsics, pose and ground truth
//! consistent.
//!
//! A sample is resampled from its source frame through a [`Warp`]: resize to the requested
//! size, scale about the principal point, turn about the optical axis, shift. Scale and shift
//! change the intrinsics; the turn is a rotation of the camera about its z axis, so it changes
//! the pose (`pose' = pose * Rz^T`) and not the intrinsics, which stays exact even when
//! fx != fy. Ground truth is then computed for the *output* camera: at each grid cell centre
//! the source depth is sampled where that centre comes from, and unprojected with the output
//! intrinsics and pose. An augmented coordinate therefore projects exactly onto its cell
//! centre, and it is the world point the image shows there.

use nalgebra::{Isometry3, UnitQuaternion, Vector3};
use rand::Rng;

use super::coords::{CoordGrid, STRIDE};
use super::frame::{DepthMap, resized_intrinsics};
use crate::camera::Intrinsics;

/// One draw of augmentation parameters.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Augmentation {
    /// Zoom about the principal point (> 1 magnifies).
    pub scale: f64,
    /// In-plane rotation in radians: the camera turns by `-rotation` about its optical axis.
    pub rotation: f64,
    /// Shift of the principal point in output pixels.
    pub shift: [f64; 2],
    /// Added to the normalised image (range [-1, 1]).
    pub brightness: f32,
    /// Multiplies the normalised image.
    pub contrast: f32,
}

impl Augmentation {
    pub const NONE: Augmentation = Augmentation {
        scale: 1.0,
        rotation: 0.0,
        shift: [0.0, 0.0],
        brightness: 0.0,
        contrast: 1.0,
    };

    /// A uniform draw from `ranges`; shifts are relative to the output size.
    pub fn random(
        rng: &mut impl Rng,
        ranges: &AugmentationRanges,
        width: usize,
        height: usize,
    ) -> Augmentation {
        let (low, high) = (ranges.scale[0].ln(), ranges.scale[1].ln());
        let scale = if high > low { rng.random_range(low..high).exp() } else { ranges.scale[0] };
        Augmentation {
            scale,
            rotation: symmetric(rng, ranges.rotation),
            shift: [
                symmetric(rng, ranges.shift * width as f64),
                symmetric(rng, ranges.shift * height as f64),
            ],
            ..Augmentation::random_photometric(rng, ranges)
        }
    }

    /// A draw of the photometric part alone (no geometric change).
    pub fn random_photometric(rng: &mut impl Rng, ranges: &AugmentationRanges) -> Augmentation {
        Augmentation {
            brightness: symmetric(rng, ranges.brightness as f64) as f32,
            contrast: 1.0 + symmetric(rng, ranges.contrast as f64) as f32,
            ..Augmentation::NONE
        }
    }

    /// Applies the photometric part (contrast, then brightness) to normalised values.
    pub fn apply_photometric(&self, data: &mut [f32]) {
        for value in data {
            *value = *value * self.contrast + self.brightness;
        }
    }
}

/// A uniform draw from [-limit, limit] (0 for a zero limit).
pub(super) fn symmetric(rng: &mut impl Rng, limit: f64) -> f64 {
    if limit > 0.0 { rng.random_range(-limit..limit) } else { 0.0 }
}

/// Limits for [`Augmentation::random`]; the defaults are DSAC*'s (scale 2/3 to 3/2, 30
/// degrees, brightness and contrast 10 %), plus a shift of up to 10 % of the image.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct AugmentationRanges {
    pub scale: [f64; 2],
    /// Largest rotation either way, radians.
    pub rotation: f64,
    /// Largest shift either way, as a fraction of the image size.
    pub shift: f64,
    pub brightness: f32,
    pub contrast: f32,
}

impl Default for AugmentationRanges {
    fn default() -> Self {
        AugmentationRanges {
            scale: [2.0 / 3.0, 1.5],
            rotation: 30f64.to_radians(),
            shift: 0.1,
            brightness: 0.1,
            contrast: 0.1,
        }
    }
}

/// The map from an output view to its source frame, with the output camera.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Warp {
    pub width: usize,
    pub height: usize,
    /// Intrinsics of the output image.
    pub intrinsics: Intrinsics,
    /// Camera-to-world pose of the output image.
    pub pose: Isometry3<f64>,
    source: Intrinsics,
    cos: f64,
    sin: f64,
}

impl Warp {
    /// The view of size `width` x `height` of a `source_size` frame, augmented.
    pub fn new(
        source: &Intrinsics,
        source_size: (u32, u32),
        pose: &Isometry3<f64>,
        width: usize,
        height: usize,
        augmentation: &Augmentation,
    ) -> Warp {
        let resized = resized_intrinsics(source, source_size, (width as u32, height as u32));
        let intrinsics = Intrinsics {
            fx: resized.fx * augmentation.scale,
            fy: resized.fy * augmentation.scale,
            cx: resized.cx + augmentation.shift[0],
            cy: resized.cy + augmentation.shift[1],
        };
        let turn = UnitQuaternion::from_axis_angle(&Vector3::z_axis(), -augmentation.rotation);
        let (sin, cos) = augmentation.rotation.sin_cos();
        Warp { width, height, intrinsics, pose: pose * turn, source: *source, cos, sin }
    }

    /// The source-image point an output pixel shows.
    #[inline]
    pub fn source_point(&self, u: f64, v: f64) -> (f64, f64) {
        let k = &self.intrinsics;
        let (x, y) = ((u - k.cx) / k.fx, (v - k.cy) / k.fy);
        let (sx, sy) = (self.cos * x + self.sin * y, -self.sin * x + self.cos * y);
        (self.source.fx * sx + self.source.cx, self.source.fy * sy + self.source.cy)
    }

    /// The same output view sampled from a resized copy of the source with these intrinsics.
    pub fn with_source(self, source: Intrinsics) -> Warp {
        Warp { source, ..self }
    }

    /// How many source pixels one output pixel spans (roughly), for choosing a prefilter.
    pub fn source_pixels_per_output_pixel(&self) -> f64 {
        (self.source.fx / self.intrinsics.fx).max(self.source.fy / self.intrinsics.fy)
    }

    /// Ground truth for the output view from the source depth (see the module docs).
    pub fn scene_coordinates(&self, depth: &DepthMap) -> CoordGrid {
        let (width, height) = (self.width / STRIDE, self.height / STRIDE);
        let mut grid = CoordGrid::empty(width, height);
        for y in 0..height {
            for x in 0..width {
                let (u, v) = CoordGrid::cell_centre(x, y);
                let (su, sv) = self.source_point(u, v);
                if let Some(z) = sample_depth(depth, su, sv) {
                    let world = self.pose * self.intrinsics.unproject(u, v, z as f64);
                    grid.set(x, y, [world.x as f32, world.y as f32, world.z as f32]);
                }
            }
        }
        grid
    }
}

/// Depth at a continuous source point: bilinear where the four neighbours are valid and lie
/// on one surface (within 2 %), else the nearest reading, so edges never blend foreground
/// with background. Points up to half a pixel outside the image take the border pixels.
fn sample_depth(depth: &DepthMap, u: f64, v: f64) -> Option<f32> {
    let (last_x, last_y) = (depth.width as f64 - 1.0, depth.height as f64 - 1.0);
    if !(u > -0.5 && v > -0.5 && u < last_x + 0.5 && v < last_y + 0.5) {
        return None;
    }
    let (u, v) = (u.clamp(0.0, last_x), v.clamp(0.0, last_y));
    let (x0, y0) = (u.floor(), v.floor());
    let (fx, fy) = ((u - x0) as f32, (v - y0) as f32);
    let (x0, y0) = (x0 as i64, y0 as i64);
    let (x1, y1) = ((x0 + 1).min(last_x as i64), (y0 + 1).min(last_y as i64));
    let corners = [depth.get(x0, y0), depth.get(x1, y0), depth.get(x0, y1), depth.get(x1, y1)];
    if let [Some(a), Some(b), Some(c), Some(d)] = corners {
        let (low, high) = (a.min(b).min(c).min(d), a.max(b).max(c).max(d));
        if high - low <= 0.02 * low {
            let top = a + (b - a) * fx;
            let bottom = c + (d - c) * fx;
            return Some(top + (bottom - top) * fy);
        }
    }
    depth.get(u.round() as i64, v.round() as i64)
}
