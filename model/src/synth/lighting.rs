//! Simple lighting: ambient plus a few point lights with Lambert shading and a soft distance
//! falloff, no shadows. One ray per pixel keeps rendering fast, and the network needs texture
//! and geometry, not global illumination. A sequence may vary the lights, as real recordings
//! of one room on different days do.

use rand::Rng;

use super::geometry::Vec3;
use super::texture::Rgb;

#[derive(Debug, Clone, Copy)]
pub struct PointLight {
    pub position: Vec3,
    pub colour: Rgb,
}

#[derive(Debug, Clone)]
pub struct Lighting {
    pub ambient: Rgb,
    pub lights: Vec<PointLight>,
}

/// Distance (metres) at which a light's irradiance has halved.
const FALLOFF: f32 = 2.5;

impl Lighting {
    /// Two or three ceiling lights in a room of the given size.
    pub fn random(rng: &mut impl Rng, room: Vec3) -> Lighting {
        let count = rng.random_range(2..=3);
        let lights = (0..count)
            .map(|_| PointLight {
                position: Vec3::new(
                    rng.random_range(0.5..room.x - 0.5),
                    rng.random_range(0.5..room.y - 0.5),
                    room.z - 0.3,
                ),
                colour: [0.0; 3].map(|_: f32| rng.random_range(0.85..1.0) * 1.6 / count as f32),
            })
            .collect();
        let ambient = rng.random_range(0.25..0.4);
        Lighting { ambient: [ambient; 3], lights }
    }

    /// The same lights changed by up to `amount` (0 = unchanged, 1 = strongly): brightness,
    /// tint and position, staying inside the room.
    pub fn varied(&self, rng: &mut impl Rng, amount: f32, room: Vec3) -> Lighting {
        if amount <= 0.0 {
            return self.clone();
        }
        let mut jitter = |spread: f32| 1.0 + amount * rng.random_range(-spread..spread);
        let ambient = self.ambient.map(|a| a * jitter(0.5));
        let lights = self
            .lights
            .iter()
            .map(|light| {
                let brightness = jitter(0.6);
                let colour = light.colour.map(|c| c * brightness * jitter(0.15));
                let shift = Vec3::new(jitter(1.0) - 1.0, jitter(1.0) - 1.0, 0.0);
                let position = Vec3::new(
                    (light.position.x + shift.x).clamp(0.3, room.x - 0.3),
                    (light.position.y + shift.y).clamp(0.3, room.y - 0.3),
                    light.position.z,
                );
                PointLight { position, colour }
            })
            .collect();
        Lighting { ambient, lights }
    }

    /// Reflected radiance of a Lambertian point with the given albedo.
    #[inline]
    pub fn shade(&self, point: Vec3, normal: Vec3, albedo: Rgb) -> Rgb {
        let mut irradiance = self.ambient;
        for light in &self.lights {
            let to_light = light.position - point;
            let distance_squared = to_light.norm_squared();
            let cosine = normal.dot(&to_light) / distance_squared.sqrt();
            if cosine > 0.0 {
                let weight = cosine / (1.0 + distance_squared / (FALLOFF * FALLOFF));
                for (total, colour) in irradiance.iter_mut().zip(light.colour) {
                    *total += weight * colour;
                }
            }
        }
        [albedo[0] * irradiance[0], albedo[1] * irradiance[1], albedo[2] * irradiance[2]]
    }
}
