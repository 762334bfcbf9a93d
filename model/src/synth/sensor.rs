//! The depth camera model: turns exact rendered depth into what a Kinect-like sensor writes,
//! millimetres in 16 bits with 65535 for "no reading", optionally with depth-dependent noise
//! and holes (blobs of dropout and missing readings along depth edges).

use rayon::prelude::*;

use super::noise::{gaussian, hash2, unit, value_noise};

/// The 7-Scenes marker for a pixel without a depth reading.
pub const INVALID_DEPTH: u16 = 65535;

#[derive(Debug, Clone, Copy, Default, PartialEq)]
pub struct DepthSensor {
    /// Standard deviation of the depth noise at 1 m, in metres; it grows with depth squared,
    /// as for structured-light sensors.
    pub noise_at_one_metre: f32,
    /// Strength of holes in [0, 1]: 0 none; 1 loses about a fifth of the pixels, in blobs and
    /// along depth edges (0.3: about 2 %).
    pub holes: f32,
}

impl DepthSensor {
    /// Millimetre readings for exact depths in metres (0 or non-finite: nothing hit). `seed`
    /// makes the noise of each frame different and reproducible.
    pub fn measure(&self, depth: &[f32], width: usize, seed: u32) -> Vec<u16> {
        let mut out = vec![0u16; depth.len()];
        out.par_chunks_mut(width).enumerate().for_each(|(y, row)| {
            for (x, reading) in row.iter_mut().enumerate() {
                *reading = self.reading(depth, width, x, y, seed);
            }
        });
        out
    }

    fn reading(&self, depth: &[f32], width: usize, x: usize, y: usize, seed: u32) -> u16 {
        let z = depth[y * width + x];
        if !(z.is_finite() && z > 0.0) {
            return INVALID_DEPTH;
        }
        let (xi, yi) = (x as i32, y as i32);
        if self.holes > 0.0 {
            let blob = value_noise(x as f32 / 14.0, y as f32 / 14.0, seed ^ 0x0bad_f00d);
            if blob < 0.3 * self.holes {
                return INVALID_DEPTH;
            }
            let height = depth.len() / width;
            let neighbour = depth[y * width + (x + 1).min(width - 1)]
                .min(depth[(y + 1).min(height - 1) * width + x]);
            let is_edge = (neighbour - z).abs() > 0.04 * z || !neighbour.is_finite();
            if is_edge && unit(hash2(xi, yi, seed)) < self.holes.min(1.0) * 0.8 {
                return INVALID_DEPTH;
            }
        }
        let noisy = if self.noise_at_one_metre > 0.0 {
            z + self.noise_at_one_metre * z * z * gaussian(xi, yi, seed)
        } else {
            z
        };
        let millimetres = (noisy * 1000.0).round();
        if millimetres >= 1.0 && millimetres < INVALID_DEPTH as f32 {
            millimetres as u16
        } else {
            INVALID_DEPTH
        }
    }
}
