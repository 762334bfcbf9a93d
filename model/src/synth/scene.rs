//! One synthetic scene: a room, its lights, and the camera paths of its sequences, all from one
//! seed. Frames are rendered on demand, so any frame can be rendered alone, in any order, on
//! any thread, with the same result.

use nalgebra::Isometry3;
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;

use super::lighting::Lighting;
use super::noise::hash2;
use super::render::{Camera, Rendering, average_colour, render};
use super::room::Room;
use super::sensor::DepthSensor;
use super::trajectory::Trajectory;
use crate::Error;
use crate::camera::Intrinsics;

/// Renderings blended for one motion-blurred frame.
const BLUR_SAMPLES: usize = 5;

/// What to render; the defaults give 7-Scenes-like frames (640x480, f = 525).
#[derive(Debug, Clone, PartialEq)]
pub struct SynthConfig {
    pub width: usize,
    pub height: usize,
    pub train_sequences: usize,
    pub test_sequences: usize,
    pub frames_per_sequence: usize,
    pub sensor: DepthSensor,
    /// How much the lights change from one sequence to the next, in [0, 1].
    pub lighting_change: f32,
    /// Exposure time as a fraction of the time between frames (0 = sharp); blurs colour only.
    pub motion_blur: f32,
}

impl Default for SynthConfig {
    fn default() -> Self {
        SynthConfig {
            width: 640,
            height: 480,
            train_sequences: 2,
            test_sequences: 1,
            frames_per_sequence: 300,
            sensor: DepthSensor::default(),
            lighting_change: 0.3,
            motion_blur: 0.0,
        }
    }
}

impl SynthConfig {
    /// The 7-Scenes camera (f = 525 at 640 pixels wide, principal point at the image centre),
    /// scaled to the configured width.
    pub fn intrinsics(&self) -> Intrinsics {
        let size = |v: usize| u32::try_from(v).unwrap_or(u32::MAX);
        Intrinsics::complete(size(self.width), size(self.height), None, None, (None, None))
    }

    pub fn validate(&self) -> Result<(), Error> {
        if self.width < 8 || self.height < 8 {
            return Err(Error::InvalidInput(format!(
                "image size {}x{} is below 8x8",
                self.width, self.height
            )));
        }
        if self.frames_per_sequence == 0 || self.train_sequences + self.test_sequences == 0 {
            return Err(Error::InvalidInput(
                "a scene needs at least one sequence and one frame".into(),
            ));
        }
        if !(0.0..=1.0).contains(&self.lighting_change) || !(0.0..=1.0).contains(&self.sensor.holes)
        {
            return Err(Error::InvalidInput(
                "lighting change and depth holes must lie in [0, 1]".into(),
            ));
        }
        if !(self.motion_blur >= 0.0 && self.sensor.noise_at_one_metre >= 0.0) {
            return Err(Error::InvalidInput(
                "motion blur and depth noise must not be negative".into(),
            ));
        }
        Ok(())
    }
}

/// A frame as the sensor delivers it.
#[derive(Debug, Clone)]
pub struct SyntheticFrame {
    pub rgb: Vec<u8>,
    /// Millimetres, [`super::INVALID_DEPTH`] where there is no reading.
    pub depth_mm: Vec<u16>,
    /// Camera-to-world.
    pub pose: Isometry3<f64>,
}

struct Sequence {
    trajectory: Trajectory,
    lighting: Lighting,
}

pub struct SyntheticScene {
    pub room: Room,
    pub camera: Camera,
    config: SynthConfig,
    seed: u64,
    sequences: Vec<Sequence>,
}

impl SyntheticScene {
    pub fn generate(seed: u64, config: &SynthConfig) -> Result<SyntheticScene, Error> {
        config.validate()?;
        let mut rng = ChaCha8Rng::seed_from_u64(seed);
        let room = Room::generate(&mut rng);
        let lighting = Lighting::random(&mut rng, room.shell.size);
        let waypoints = (5 + config.frames_per_sequence / 250).min(12);
        let sequence_count = config.train_sequences + config.test_sequences;
        let sequences = (0..sequence_count)
            .map(|index| {
                // One stream per sequence: adding sequences leaves the earlier ones unchanged.
                let mut rng = ChaCha8Rng::seed_from_u64(seed);
                rng.set_stream(index as u64 + 1);
                let trajectory = Trajectory::hand_held(&room, waypoints, &mut rng);
                let lighting = match index {
                    0 => lighting.clone(),
                    _ => lighting.varied(&mut rng, config.lighting_change, room.shell.size),
                };
                Sequence { trajectory, lighting }
            })
            .collect();
        let camera =
            Camera { intrinsics: config.intrinsics(), width: config.width, height: config.height };
        Ok(SyntheticScene { room, camera, config: config.clone(), seed, sequences })
    }

    pub fn config(&self) -> &SynthConfig {
        &self.config
    }

    /// Training sequences come first, then test sequences.
    pub fn sequence_count(&self) -> usize {
        self.sequences.len()
    }

    /// Camera-to-world pose of a frame.
    pub fn pose(&self, sequence: usize, frame: usize) -> Isometry3<f64> {
        self.sequences[sequence].trajectory.pose(self.fraction(frame, 0.0))
    }

    /// Exact colour and depth of a frame, without sensor effects or blur.
    pub fn render_exact(&self, sequence: usize, frame: usize) -> Rendering {
        render(
            &self.room,
            &self.sequences[sequence].lighting,
            &self.camera,
            &self.pose(sequence, frame),
        )
    }

    /// A frame as the configured sensor sees it: motion blur on colour, noise and holes in depth.
    pub fn render_frame(&self, sequence: usize, frame: usize) -> SyntheticFrame {
        let pose = self.pose(sequence, frame);
        let sharp = self.render_exact(sequence, frame);
        let rgb = if self.config.motion_blur > 0.0 {
            let lighting = &self.sequences[sequence].lighting;
            let trajectory = &self.sequences[sequence].trajectory;
            let mut renderings: Vec<Rendering> = (0..BLUR_SAMPLES)
                .filter(|&k| k != BLUR_SAMPLES / 2)
                .map(|k| {
                    let offset =
                        (k as f32 / (BLUR_SAMPLES - 1) as f32 - 0.5) * self.config.motion_blur;
                    let pose = trajectory.pose(self.fraction(frame, offset));
                    render(&self.room, lighting, &self.camera, &pose)
                })
                .collect();
            renderings.push(sharp.clone());
            average_colour(&renderings)
        } else {
            sharp.rgb
        };
        let noise_seed =
            hash2(sequence as i32, frame as i32, self.seed as u32 ^ (self.seed >> 32) as u32);
        let depth_mm = self.config.sensor.measure(&sharp.depth, self.camera.width, noise_seed);
        SyntheticFrame { rgb, depth_mm, pose }
    }

    /// The path fraction of a frame, shifted by `offset` frame intervals.
    fn fraction(&self, frame: usize, offset: f32) -> f64 {
        let frames = self.config.frames_per_sequence;
        if frames < 2 {
            return 0.5;
        }
        (frame as f64 + offset as f64) / (frames - 1) as f64
    }
}
