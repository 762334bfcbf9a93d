//! Ground-truth scene coordinates on the network's output grid.
//!
//! A cell (x, y) of the stride-8 grid stands for pixel (8x + 4, 8y + 4), whose world point is
//! `pose * K^-1 [u v 1]^T * depth` (DSAC*'s convention: pixel index = continuous coordinate).
//! Cells without a depth reading are marked invalid and hold zeros.

use nalgebra::Isometry3;

use super::augment::{Augmentation, Warp};
use super::frame::DepthMap;
use crate::camera::Intrinsics;

/// The network's output stride in pixels.
pub const STRIDE: usize = 8;

/// World coordinates per grid cell, row-major, with a validity mask.
#[derive(Debug, Clone, PartialEq)]
pub struct CoordGrid {
    pub width: usize,
    pub height: usize,
    pub coords: Vec<[f32; 3]>,
    pub valid: Vec<bool>,
}

impl CoordGrid {
    /// A grid with every cell invalid.
    pub fn empty(width: usize, height: usize) -> CoordGrid {
        CoordGrid {
            width,
            height,
            coords: vec![[0.0; 3]; width * height],
            valid: vec![false; width * height],
        }
    }

    /// Ground truth of a whole frame: `depth.width / 8` by `depth.height / 8` cells.
    pub fn from_depth(
        depth: &DepthMap,
        intrinsics: &Intrinsics,
        pose: &Isometry3<f64>,
    ) -> CoordGrid {
        let size = (depth.width, depth.height);
        Warp::new(
            intrinsics,
            size,
            pose,
            depth.width as usize,
            depth.height as usize,
            &Augmentation::NONE,
        )
        .scene_coordinates(depth)
    }

    /// The pixel a cell stands for.
    #[inline]
    pub fn cell_centre(x: usize, y: usize) -> (f64, f64) {
        ((STRIDE * x + STRIDE / 2) as f64, (STRIDE * y + STRIDE / 2) as f64)
    }

    /// The coordinate of a cell, `None` where invalid.
    pub fn get(&self, x: usize, y: usize) -> Option<[f32; 3]> {
        let i = y * self.width + x;
        self.valid[i].then_some(self.coords[i])
    }

    pub fn set(&mut self, x: usize, y: usize, coord: [f32; 3]) {
        let i = y * self.width + x;
        self.coords[i] = coord;
        self.valid[i] = true;
    }

    pub fn valid_count(&self) -> usize {
        self.valid.iter().filter(|&&v| v).count()
    }
}
