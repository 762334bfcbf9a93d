//! Synthetic RGB-D scenes in the 7-Scenes format.
//!
//! No real dataset can be downloaded where this project builds, so it renders its own: seeded
//! rooms with furniture and procedural textures ([`room`], [`texture`]), lit simply
//! ([`lighting`]), seen by a CPU ray caster ([`render`], [`geometry`]) along hand-held camera
//! paths ([`trajectory`]), with a depth sensor model ([`sensor`]), written as 7-Scenes folders
//! ([`writer`]) that [`crate::dataset::Dataset`] reads like the real thing.
//!
//! Everything is a function of the seed: the same seed gives the same files whatever the
//! thread count.

pub mod geometry;
pub mod lighting;
pub mod noise;
pub mod render;
pub mod room;
pub mod scene;
pub mod sensor;
pub mod texture;
pub mod trajectory;
pub mod writer;

pub use render::{Camera, Rendering};
pub use scene::{SynthConfig, SyntheticFrame, SyntheticScene};
pub use sensor::{DepthSensor, INVALID_DEPTH};
pub use writer::{scene_seed, write_dataset, write_scene};
