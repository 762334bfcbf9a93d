//! Procedural surface textures. A material maps 2D surface coordinates in metres (fixed per
//! surface, derived from the world point) to an albedo, so a point has one colour whatever the
//! view. Patterns span scales from millimetre grain to metre-sized gradients, and some
//! materials are deliberately texture-poor, as painted walls and ceilings are.

use rand::Rng;

use super::noise::{floor_i32, fractal_noise, hash2, unit, value_noise};

pub type Rgb = [f32; 3];

/// The pattern family of a material; sizes are in metres.
#[derive(Debug, Clone, Copy)]
pub enum Pattern {
    /// Nearly uniform paint: only a faint large-scale shading.
    Plain,
    /// Fractal value noise (plaster, carpet, stone).
    Noise { cell: f32, octaves: u32 },
    /// Parallel bands along a direction (wallpaper, fabric).
    Stripes { period: f32, direction: [f32; 2], duty: f32 },
    /// Square tiles with grout lines and per-tile colour variation.
    Tiles { size: f32, grout: f32 },
    /// Alternating squares.
    Checker { size: f32 },
    /// Wood grain: rings around an axis warped by noise, stretched along the other.
    Wood { ring: f32 },
    /// Blocks of colour at two scales, like a poster or a picture.
    Poster { cell: f32 },
}

/// A pattern with its two colours and a seed for its noise.
#[derive(Debug, Clone, Copy)]
pub struct Material {
    pub pattern: Pattern,
    pub base: Rgb,
    pub accent: Rgb,
    pub seed: u32,
}

impl Material {
    /// The albedo at surface coordinates (s, t), in [0, 1] per channel.
    #[inline]
    pub fn albedo(&self, s: f32, t: f32) -> Rgb {
        let seed = self.seed;
        // A faint metre-scale shading on everything, so even repeated patterns differ by place.
        let shade = 0.88 + 0.24 * value_noise(s * 0.7, t * 0.7, seed ^ 0x5bd1);
        let mix = match self.pattern {
            Pattern::Plain => return scale(self.base, shade),
            Pattern::Noise { cell, octaves } => fractal_noise(s / cell, t / cell, octaves, seed),
            Pattern::Stripes { period, direction, duty } => {
                let phase = (s * direction[0] + t * direction[1]) / period;
                let band = if phase - (floor_i32(phase) as f32) < duty { 1.0 } else { 0.0 };
                0.85 * band + 0.15 * value_noise(s * 12.0, t * 12.0, seed)
            }
            Pattern::Tiles { size, grout } => {
                let (u, v) = (s / size, t / size);
                let (iu, iv) = (floor_i32(u), floor_i32(v));
                let (fu, fv) = (u - iu as f32, v - iv as f32);
                let edge = grout / size;
                if fu < edge || fv < edge {
                    return scale(self.accent, 0.5 * shade);
                }
                0.3 * unit(hash2(iu, iv, seed)) + 0.2 * value_noise(s * 20.0, t * 20.0, seed)
            }
            Pattern::Checker { size } => {
                let parity = (floor_i32(s / size) + floor_i32(t / size)) & 1;
                0.9 * parity as f32 + 0.1 * value_noise(s * 8.0, t * 8.0, seed)
            }
            Pattern::Wood { ring } => {
                let warp = 2.0 * fractal_noise(s * 1.5, t * 6.0, 2, seed);
                let rings = (t * 3.0 + warp) / ring;
                let grain = rings - floor_i32(rings) as f32;
                0.7 * grain * grain + 0.3 * value_noise(s * 40.0, t * 2.0, seed)
            }
            Pattern::Poster { cell } => {
                let (u, v) = (floor_i32(s / cell), floor_i32(t / cell));
                let coarse = hash2(u, v, seed);
                let fine = hash2(floor_i32(s * 3.0 / cell), floor_i32(t * 3.0 / cell), !seed);
                let hue =
                    [unit(coarse), unit(coarse.rotate_left(11)), unit(coarse.rotate_left(22))];
                let detail = 0.6 + 0.4 * unit(fine);
                return [hue[0] * detail * shade, hue[1] * detail * shade, hue[2] * detail * shade];
            }
        };
        let mixed = lerp(self.base, self.accent, mix);
        scale(mixed, shade)
    }

    /// A random material for one role in a room.
    pub fn random(rng: &mut impl Rng, role: Role) -> Material {
        let base = random_colour(rng);
        let accent = random_colour(rng);
        let seed = rng.random();
        let pattern = match role {
            Role::Wall => match rng.random_range(0..5) {
                0 | 1 => Pattern::Plain,
                2 => Pattern::Noise { cell: rng.random_range(0.05..0.6), octaves: 3 },
                3 => Pattern::Stripes {
                    period: rng.random_range(0.05..0.4),
                    direction: if rng.random_bool(0.7) { [1.0, 0.0] } else { [0.0, 1.0] },
                    duty: rng.random_range(0.2..0.6),
                },
                _ => Pattern::Tiles { size: rng.random_range(0.1..0.4), grout: 0.008 },
            },
            Role::Floor => match rng.random_range(0..4) {
                0 => Pattern::Wood { ring: rng.random_range(0.02..0.08) },
                1 => Pattern::Tiles { size: rng.random_range(0.2..0.6), grout: 0.01 },
                2 => Pattern::Checker { size: rng.random_range(0.2..0.5) },
                _ => Pattern::Noise { cell: rng.random_range(0.02..0.2), octaves: 4 },
            },
            Role::Ceiling => match rng.random_range(0..3) {
                0 => Pattern::Tiles { size: 0.6, grout: 0.015 },
                _ => Pattern::Plain,
            },
            Role::Furniture => match rng.random_range(0..6) {
                0 => Pattern::Plain,
                1 | 2 => Pattern::Wood { ring: rng.random_range(0.01..0.05) },
                3 => Pattern::Noise { cell: rng.random_range(0.01..0.1), octaves: 3 },
                4 => Pattern::Checker { size: rng.random_range(0.03..0.15) },
                _ => Pattern::Stripes {
                    period: rng.random_range(0.02..0.1),
                    direction: [0.6, 0.8],
                    duty: 0.5,
                },
            },
            Role::Poster => Pattern::Poster { cell: rng.random_range(0.05..0.25) },
        };
        Material { pattern, base, accent, seed }
    }
}

/// Where a material is used, which decides the patterns it may get.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Role {
    Wall,
    Floor,
    Ceiling,
    Furniture,
    Poster,
}

fn random_colour(rng: &mut impl Rng) -> Rgb {
    let grey: f32 = rng.random_range(0.25..0.9);
    let saturation: f32 = rng.random_range(0.0..0.8);
    [0; 3].map(|_| (grey * (1.0 - saturation + 2.0 * saturation * rng.random::<f32>())).min(1.0))
}

#[inline]
fn lerp(a: Rgb, b: Rgb, t: f32) -> Rgb {
    [a[0] + (b[0] - a[0]) * t, a[1] + (b[1] - a[1]) * t, a[2] + (b[2] - a[2]) * t]
}

#[inline]
fn scale(c: Rgb, k: f32) -> Rgb {
    [c[0] * k, c[1] * k, c[2] * k]
}
