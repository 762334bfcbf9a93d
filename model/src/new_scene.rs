//! Learning a new scene from its dataset folder against a frozen base: the one path that
//! `ofvl add-scene` and the service's fine-tune jobs share.
//!
//! Every `holdout_every`-th training frame is held out (never trained on) for early
//! stopping; the test split stays untouched for the evaluation that follows.

use std::ops::ControlFlow;
use std::path::Path;
use std::time::Duration;

use candle_core::Device;
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;

use crate::Error;
use crate::dataset::{AugmentationRanges, Dataset, Split};
use crate::net::data::{FrameSource, mean_coordinate};
use crate::net::finetune::{
    BufferConfig, FinetuneConfig, FinetuneEvent, FinetuneReport, add_scene,
};
use crate::net::{MultiSceneNet, SampleSource, SceneInit};

/// The most augmented views of one training frame in a feature buffer.
const MAX_VIEWS_PER_FRAME: usize = 8;

/// Budgets and knobs of learning a scene.
#[derive(Debug, Clone, PartialEq)]
pub struct NewSceneOptions {
    pub max_steps: usize,
    pub max_time: Option<Duration>,
    pub batch_size: usize,
    pub lr: f64,
    pub seed: u64,
    pub holdout_every: usize,
    pub eval_every: usize,
    /// Stop after this many held-out evaluations without improvement (0: never). The
    /// held-out error is a mean over cells; it flattens while the pose accuracy still gains,
    /// so the default waits long.
    pub patience: usize,
    /// Train the head on a buffer of frozen features (see [`BufferConfig`]); `None`: train
    /// the scene's backbone tensors and head on frames.
    pub buffer: Option<BufferConfig>,
    /// Report a checkpoint of the scene's tensors this often (see [`FinetuneEvent`]).
    pub checkpoint_every: Option<Duration>,
}

impl Default for NewSceneOptions {
    /// The head on a feature buffer: of the recipes measured (docs/network.md, "Adding a
    /// scene"), the one that fits a new room best per minute on 2 cores.
    fn default() -> Self {
        NewSceneOptions {
            max_steps: 20_000,
            max_time: None,
            batch_size: 4,
            lr: 3e-3,
            seed: 0,
            holdout_every: 10,
            eval_every: 500,
            patience: 10,
            buffer: Some(BufferConfig {
                views: 2048,
                cells_per_step: 1024,
                adapt_bn_batches: 30,
                ..BufferConfig::default()
            }),
            checkpoint_every: None,
        }
    }
}

/// Adds scene `name` to `net`, trained on the training split of `dataset`; returns the
/// report of [`add_scene`]. The callback may stop training early (cancellation).
pub fn learn_scene(
    net: &mut MultiSceneNet,
    name: &str,
    init: SceneInit,
    dataset: &Path,
    options: &NewSceneOptions,
    on_progress: impl FnMut(FinetuneEvent) -> ControlFlow<()>,
) -> Result<FinetuneReport, Error> {
    if net.scenes().iter().any(|s| s == name) {
        return Err(Error::InvalidInput(format!("the model already has a scene {name:?}")));
    }
    let device = Device::Cpu;
    let frames = Dataset::open(dataset, Split::Train)?.frames;
    let every = options.holdout_every.max(2);
    let (mut train, mut heldout) = (Vec::new(), Vec::new());
    for (i, frame) in frames.into_iter().enumerate() {
        if i % every == every - 1 { heldout.push(frame) } else { train.push(frame) }
    }
    if train.is_empty() || heldout.is_empty() {
        return Err(Error::bad_file(
            dataset,
            format!("too few training frames to hold one in {every} out"),
        ));
    }
    let size = (net.config().input_width, net.config().input_height);
    let heldout = FrameSource::new(heldout, size, None, &device)?;
    let heldout: Vec<_> =
        (0..heldout.frames().len()).map(|i| heldout.sample_at(i)).collect::<Result<_, _>>()?;
    let mut source = FrameSource::new(train, size, Some(AugmentationRanges::default()), &device)?;
    let centre = mean_coordinate(&mut source, 16, &mut ChaCha8Rng::seed_from_u64(options.seed))?;
    // Beyond a few augmented copies of each frame, more views add little but memory.
    let buffer = options.buffer.map(|b| BufferConfig {
        views: b.views.min(MAX_VIEWS_PER_FRAME * source.frames().len()),
        ..b
    });
    let config = FinetuneConfig {
        max_steps: options.max_steps,
        max_time: options.max_time,
        batch_size: options.batch_size,
        lr: options.lr,
        eval_every: options.eval_every,
        patience: options.patience,
        seed: options.seed,
        buffer,
        checkpoint_every: options.checkpoint_every,
        ..FinetuneConfig::default()
    };
    add_scene(
        net,
        name,
        init,
        centre,
        &mut source as &mut dyn SampleSource,
        &heldout,
        &config,
        on_progress,
    )
}

/// The test frames of a dataset, at most `max` of them evenly spread (all for `None`).
pub fn test_frames(
    dataset: &Path,
    max: Option<usize>,
) -> Result<Vec<crate::dataset::Frame>, Error> {
    let frames = Dataset::open(dataset, Split::Test)?.frames;
    Ok(match max.filter(|&m| m > 0 && m < frames.len()) {
        Some(max) => {
            let stride = frames.len() as f64 / max as f64;
            (0..max).map(|i| frames[(i as f64 * stride) as usize].clone()).collect()
        }
        None => frames,
    })
}
