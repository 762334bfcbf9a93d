//! The OFVL-MS model crate: datasets and synthetic scenes, the multi-scene network and its
//! training, the pose solver and the photometric scene map that refines and checks its poses. It knows nothing of HTTP or SQL.

pub mod camera;
pub mod dataset;
mod error;
pub mod localize;
pub mod model_dir;
pub mod net;
pub mod new_scene;
pub mod pose;
pub mod scene_map;
pub mod synth;

pub use error::Error;
