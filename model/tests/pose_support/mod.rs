//! Synthetic correspondence sets for the pose tests: a camera somewhere in a room looking at
//! points 1-6 m away, with optional pixel noise and outliers.

// Each test file uses a part of this module.
#![allow(dead_code)]

use nalgebra::{Isometry3, Point3, Translation3, UnitQuaternion, Vector3};
use ofvl_model::camera::Intrinsics;
use ofvl_model::pose::Correspondences;
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

pub const CAMERA: Intrinsics = Intrinsics { fx: 525.0, fy: 520.0, cx: 320.0, cy: 240.0 };
pub const WIDTH: f64 = 640.0;
pub const HEIGHT: f64 = 480.0;

pub struct Scene {
    pub pixels: Vec<[f64; 2]>,
    pub points: Vec<[f64; 3]>,
    /// Lower for inliers on average, as a network's would be.
    pub uncertainties: Vec<f64>,
    pub inlier: Vec<bool>,
    /// Camera-to-world.
    pub truth: Isometry3<f64>,
}

impl Scene {
    pub fn correspondences(&self, with_uncertainties: bool) -> Correspondences<'_> {
        Correspondences {
            pixels: &self.pixels,
            points: &self.points,
            uncertainties: with_uncertainties.then_some(self.uncertainties.as_slice()),
        }
    }
}

pub fn rng(seed: u64) -> ChaCha8Rng {
    ChaCha8Rng::seed_from_u64(seed)
}

pub fn gaussian(rng: &mut impl Rng) -> f64 {
    let u1: f64 = rng.random_range(f64::EPSILON..1.0);
    let u2: f64 = rng.random();
    (-2.0 * u1.ln()).sqrt() * (std::f64::consts::TAU * u2).cos()
}

pub fn random_rotation(rng: &mut impl Rng) -> UnitQuaternion<f64> {
    let q = nalgebra::Quaternion::new(gaussian(rng), gaussian(rng), gaussian(rng), gaussian(rng));
    UnitQuaternion::from_quaternion(q)
}

/// Camera-to-world pose inside a 10 m room.
pub fn random_pose(rng: &mut impl Rng) -> Isometry3<f64> {
    let t = Vector3::new(
        rng.random_range(-5.0..5.0),
        rng.random_range(-5.0..5.0),
        rng.random_range(-2.0..2.0),
    );
    Isometry3::from_parts(Translation3::from(t), random_rotation(rng))
}

fn random_pixel(rng: &mut impl Rng) -> [f64; 2] {
    [rng.random_range(0.0..WIDTH), rng.random_range(0.0..HEIGHT)]
}

pub fn scene(seed: u64, n: usize, outlier_ratio: f64, noise_px: f64) -> Scene {
    let mut rng = rng(seed);
    let truth = random_pose(&mut rng);
    let outliers = (n as f64 * outlier_ratio).round() as usize;
    let mut scene =
        Scene { pixels: vec![], points: vec![], uncertainties: vec![], inlier: vec![], truth };
    for i in 0..n {
        let pixel = random_pixel(&mut rng);
        let depth = rng.random_range(1.0..6.0);
        let camera_point: Point3<f64> = CAMERA.unproject(pixel[0], pixel[1], depth);
        let world = truth * camera_point;
        let inlier = i >= outliers;
        let (pixel, sigma) = if inlier {
            let noisy = [
                pixel[0] + noise_px * gaussian(&mut rng),
                pixel[1] + noise_px * gaussian(&mut rng),
            ];
            (noisy, 0.05 * (0.5 * gaussian(&mut rng)).exp())
        } else {
            // A plausible scene point seen at the wrong pixel.
            (random_pixel(&mut rng), 0.15 * (0.7 * gaussian(&mut rng)).exp())
        };
        scene.pixels.push(pixel);
        scene.points.push([world.x, world.y, world.z]);
        scene.uncertainties.push(sigma);
        scene.inlier.push(inlier);
    }
    scene
}
