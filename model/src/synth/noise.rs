//! Hash-based value noise. Cheap (a few integer multiplies per lattice point), seedable and a
//! pure function of its input, so a texture evaluated at a world surface point looks the same
//! from every view, and a sensor effect keyed by pixel and frame is the same on every run and
//! every thread count.

/// A well-mixed 32-bit hash of a lattice point and a seed.
#[inline]
pub fn hash2(x: i32, y: i32, seed: u32) -> u32 {
    let mut h = (x as u32).wrapping_mul(0x8da6_b343)
        ^ (y as u32).wrapping_mul(0xd816_3841)
        ^ seed.wrapping_mul(0xcb1a_b31f);
    h ^= h >> 15;
    h = h.wrapping_mul(0x2c1b_3c6d);
    h ^= h >> 12;
    h = h.wrapping_mul(0x297a_2d39);
    h ^ (h >> 15)
}

/// A hash mapped to [0, 1).
#[inline]
pub fn unit(h: u32) -> f32 {
    (h >> 8) as f32 * (1.0 / 16_777_216.0)
}

/// `x.floor() as i32` without the libm call that `floor` is on baseline x86-64 (no SSE4.1);
/// it dominated texture time.
#[inline]
pub fn floor_i32(x: f32) -> i32 {
    let truncated = x as i32;
    truncated - i32::from((truncated as f32) > x)
}

/// Smoothly interpolated lattice noise in [0, 1] with one lattice cell per unit.
#[inline]
pub fn value_noise(x: f32, y: f32, seed: u32) -> f32 {
    let (ix, iy) = (floor_i32(x), floor_i32(y));
    let (fx, fy) = (x - ix as f32, y - iy as f32);
    let sx = fx * fx * (3.0 - 2.0 * fx);
    let sy = fy * fy * (3.0 - 2.0 * fy);
    let a = unit(hash2(ix, iy, seed));
    let b = unit(hash2(ix + 1, iy, seed));
    let c = unit(hash2(ix, iy + 1, seed));
    let d = unit(hash2(ix + 1, iy + 1, seed));
    let top = a + (b - a) * sx;
    let bottom = c + (d - c) * sx;
    top + (bottom - top) * sy
}

/// Fractal sum of `octaves` value-noise layers, each at twice the frequency and half the
/// amplitude of the last, normalised to [0, 1].
#[inline]
pub fn fractal_noise(x: f32, y: f32, octaves: u32, seed: u32) -> f32 {
    let (mut sum, mut amplitude, mut frequency, mut total) = (0.0, 1.0, 1.0, 0.0);
    for octave in 0..octaves {
        sum += amplitude * value_noise(x * frequency, y * frequency, seed.wrapping_add(octave));
        total += amplitude;
        amplitude *= 0.5;
        frequency *= 2.03;
    }
    sum / total
}

/// An approximately standard-normal value per (x, y, seed): the centred sum of four uniform
/// hashes, scaled to unit variance. Good enough for sensor noise and far cheaper than Box-Muller.
#[inline]
pub fn gaussian(x: i32, y: i32, seed: u32) -> f32 {
    let sum: f32 = (0..4u32).map(|k| unit(hash2(x, y, seed.wrapping_add(k * 0x9e37)))).sum();
    (sum - 2.0) * 1.732_050_8
}

/// Smooth one-dimensional noise: a sum of three sines with seeded frequencies and phases,
/// for camera roll and hand tremor. Roughly in [-1, 1].
#[derive(Debug, Clone, Copy)]
pub struct SmoothNoise {
    frequencies: [f64; 3],
    phases: [f64; 3],
}

impl SmoothNoise {
    /// `wavelength` is the typical period in the units of the argument.
    pub fn new(rng: &mut impl rand::Rng, wavelength: f64) -> Self {
        let tau = std::f64::consts::TAU;
        let mut frequency = || tau / (wavelength * rng.random_range(0.5..1.5));
        let frequencies = [frequency(), frequency() * 2.1, frequency() * 4.3];
        let phases =
            [rng.random_range(0.0..tau), rng.random_range(0.0..tau), rng.random_range(0.0..tau)];
        SmoothNoise { frequencies, phases }
    }

    pub fn at(&self, s: f64) -> f64 {
        let weights = [0.6, 0.3, 0.1];
        (0..3).map(|k| weights[k] * (self.frequencies[k] * s + self.phases[k]).sin()).sum()
    }
}
