//! The OFVL-MS multi-scene network and its training, in candle.
//!
//! A caller builds a [`MultiSceneNet`] from a [`NetConfig`] and scene names, trains it
//! jointly with [`JointTrainer`] on one [`SampleSource`] per scene, exports it with
//! [`export::shared_blob`] / [`export::scene_blob`], loads blobs back with
//! [`export::load`], adds scenes against the frozen shared part with
//! [`finetune::add_scene`], and runs a scene with [`InferenceNet`]. `docs/network.md`
//! describes the choices made where the paper is silent.

pub mod backbone;
pub mod batch_norm;
pub mod batch_norm_op;
pub mod block;
pub mod config;
pub mod conv;
pub mod cpu;
pub mod data;
pub mod export;
pub mod feature_buffer;
pub mod finetune;
pub mod gradnorm;
pub mod head;
pub mod infer;
pub mod loss;
pub mod matmul;
pub mod model;
pub mod optim;
pub mod params;
pub mod relu_grad;
pub mod residual;
pub mod schedule;
pub mod se;
pub mod shared_conv;
pub mod threads;
pub mod train;

pub use config::{BlockKind, NetConfig, ParamCounts, Sharing};
pub use data::{Batch, Sample, SampleSource};
pub use infer::InferenceNet;
pub use model::{MultiSceneNet, Prediction, SceneInit};
pub use train::{JointTrainer, Progress, StepStats, TrainConfig};
