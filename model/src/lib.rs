//! The OFVL-MS model crate: datasets and synthetic scenes, the multi-scene network and its
//! training, and the pose solver. It knows nothing of HTTP or SQL.

pub mod camera;
mod error;
pub mod pose;

pub use error::Error;
