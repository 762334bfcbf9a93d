//! Learning a new scene from its dataset folder against a frozen base: the one path that
//! `ofvl add-scene` and the service's fine-tune jobs share.
//!
//! Every `holdout_every`-th training frame is held out (never trained on) for early
//! stopping; the test split stays untouched for the evaluation that follows.

use std::ops::ControlFlow;
use std::path::Path;
use std::time::{Duration, Instant};

use candle_core::Device;
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;

use crate::Error;
use crate::dataset::{AugmentationRanges, Dataset, NovelViewConfig, NovelViews, Split};
use crate::net::data::{FrameSource, MixedSource, mean_coordinate};
use crate::net::finetune::{
    BufferConfig, FinetuneConfig, FinetuneEvent, FinetuneReport, add_scene,
};
use crate::net::{MultiSceneNet, SampleSource, SceneInit};
use crate::scene_map::{Calibrated, MapOptions, SceneMap};

/// The most augmented views of one training frame in a feature buffer.
const MAX_VIEWS_PER_FRAME: usize = 8;
/// The most training frames held in memory to render novel views from (about 0.35 MB each
/// at the default preset's input size); larger captures are thinned evenly.
const MAX_NOVEL_VIEW_FRAMES: usize = 1024;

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
    /// Share of the training views rendered from virtual cameras near the training frames
    /// (see [`NovelViews`]); 0: augmented frames only.
    pub novel_view_share: f64,
    pub novel_view_config: NovelViewConfig,
    /// Sample a photometric map from the training frames after training (stored in the
    /// scene's blob; localization refines and checks poses against it); `None`: no map.
    pub map: Option<MapOptions>,
}

/// A learned scene: the fine-tune's report and the scene's map.
#[derive(Debug, Clone)]
pub struct LearnedScene {
    pub report: FinetuneReport,
    pub map: Option<SceneMap>,
    /// Time spent sampling the map (after training).
    pub map_time: Duration,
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
            novel_view_share: 0.0,
            novel_view_config: NovelViewConfig::default(),
            map: Some(MapOptions::default()),
        }
    }
}

/// Adds scene `name` to `net`, trained on the training split of `dataset`, then samples its
/// map from all training frames. The callback may stop training early (cancellation), and
/// skip the map when it stops at [`FinetuneEvent::Mapping`] or
/// [`FinetuneEvent::Calibrating`].
pub fn learn_scene(
    net: &mut MultiSceneNet,
    name: &str,
    init: SceneInit,
    dataset: &Path,
    options: &NewSceneOptions,
    mut on_progress: impl FnMut(FinetuneEvent) -> ControlFlow<()>,
) -> Result<LearnedScene, Error> {
    if net.scenes().iter().any(|s| s == name) {
        return Err(Error::InvalidInput(format!("the model already has a scene {name:?}")));
    }
    MixedSource::check_share(options.novel_view_share)?;
    let device = Device::Cpu;
    let frames = Dataset::open(dataset, Split::Train)?.frames;
    let all_frames = frames.clone();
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
    let loading = Instant::now();
    let mut source: Box<dyn SampleSource> = if options.novel_view_share > 0.0 {
        let novel = NovelViews::load(
            source.frames(),
            size,
            MAX_NOVEL_VIEW_FRAMES,
            options.novel_view_config,
            AugmentationRanges::default(),
        )?;
        Box::new(MixedSource::new(source, novel, options.novel_view_share)?)
    } else {
        Box::new(source)
    };
    let config = FinetuneConfig {
        max_steps: options.max_steps,
        // Loading the frames for novel views counts against the time budget.
        max_time: options.max_time.map(|t| t.saturating_sub(loading.elapsed())),
        batch_size: options.batch_size,
        lr: options.lr,
        eval_every: options.eval_every,
        patience: options.patience,
        seed: options.seed,
        buffer,
        checkpoint_every: options.checkpoint_every,
        ..FinetuneConfig::default()
    };
    let report =
        add_scene(net, name, init, centre, source.as_mut(), &heldout, &config, &mut on_progress)?;
    let sampling = Instant::now();
    let mapping = FinetuneEvent::Mapping { frames: all_frames.len() };
    let map = match &options.map {
        Some(map_options) if on_progress(mapping).is_continue() => {
            let calibrating = |Calibrated { done, frames }| {
                on_progress(FinetuneEvent::Calibrating { done, frames })
            };
            SceneMap::build_until(&all_frames, map_options, calibrating)?.continue_value()
        }
        _ => None,
    };
    Ok(LearnedScene { report, map, map_time: sampling.elapsed() })
}

/// The test frames of a dataset, at most `max` of them evenly spread (all for `None`).
pub fn test_frames(
    dataset: &Path,
    max: Option<usize>,
) -> Result<Vec<crate::dataset::Frame>, Error> {
    let frames = Dataset::open(dataset, Split::Test)?.frames;
    Ok(match max.filter(|&m| m > 0) {
        Some(max) => crate::dataset::evenly_spread(&frames, max),
        None => frames,
    })
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::net::NetConfig;
    use crate::synth::{SynthConfig, write_dataset};

    #[test]
    fn a_scene_learns_from_novel_views() {
        let dir = tempfile::tempdir().unwrap();
        let config = SynthConfig {
            width: 96,
            height: 64,
            frames_per_sequence: 12,
            ..SynthConfig::default()
        };
        let scene = write_dataset(dir.path(), 1, 5, &config, &|| {}).unwrap().remove(0);
        let mut net = MultiSceneNet::new(NetConfig::tiny(), &["base"], 0, &Device::Cpu).unwrap();
        let options = NewSceneOptions {
            max_steps: 30,
            eval_every: 10,
            novel_view_share: 1.0,
            buffer: Some(BufferConfig {
                views: 32,
                cells_per_step: 64,
                adapt_bn_batches: 2,
                ..BufferConfig::default()
            }),
            ..NewSceneOptions::default()
        };
        let (mut mapping, mut calibrated) = (Vec::new(), Vec::new());
        let learned =
            learn_scene(&mut net, "room", SceneInit::FromScene(0), &scene, &options, |event| {
                match event {
                    FinetuneEvent::Mapping { frames } => mapping.push(frames),
                    FinetuneEvent::Calibrating { done, frames } => calibrated.push((done, frames)),
                    _ => {}
                }
                ControlFlow::Continue(())
            })
            .unwrap();
        let report = learned.report;
        assert!(learned.map.is_some_and(|m| !m.is_empty()), "the default samples a map");
        // The map's phase is announced once, with every training frame (2 sequences of 12),
        // then each frame of its calibration (the 12 frames the map does not sample).
        assert_eq!(mapping, [24]);
        assert_eq!(calibrated, (1..=12).map(|done| (done, 12)).collect::<Vec<_>>());
        assert_eq!(net.scenes(), ["base", "room"]);
        assert_eq!(report.steps, 30);
        assert!(report.best_heldout_error.is_some_and(f32::is_finite));

        // Novel views of this tiny scene at the tiny preset's size are drawn, not refused.
        let frames = Dataset::open(&scene, Split::Train).unwrap().frames;
        let size = (net.config().input_width, net.config().input_height);
        let novel = NovelViews::load(
            &frames,
            size,
            64,
            options.novel_view_config,
            AugmentationRanges::default(),
        )
        .unwrap();
        let mut rng = ChaCha8Rng::seed_from_u64(0);
        assert!((0..20).filter(|_| novel.random(&mut rng).is_some()).count() >= 5);

        // A caller that stops while the map is due, or while it is calibrated, gets the
        // scene without one.
        let stopped = NewSceneOptions { max_steps: 2, ..options.clone() };
        for (name, stop_at_calibration) in [("stopped", false), ("stopped-later", true)] {
            let mut calibrated = 0;
            let learned =
                learn_scene(&mut net, name, SceneInit::FromScene(0), &scene, &stopped, |event| {
                    match event {
                        FinetuneEvent::Mapping { .. } if !stop_at_calibration => {
                            ControlFlow::Break(())
                        }
                        FinetuneEvent::Calibrating { .. } => {
                            calibrated += 1;
                            ControlFlow::Break(())
                        }
                        _ => ControlFlow::Continue(()),
                    }
                })
                .unwrap();
            assert!(learned.map.is_none());
            assert_eq!(calibrated, usize::from(stop_at_calibration), "stops at once");
        }

        let wrong = NewSceneOptions { novel_view_share: 1.5, ..options };
        let refused =
            learn_scene(&mut net, "other", SceneInit::FromScene(0), &scene, &wrong, |_| {
                ControlFlow::Continue(())
            });
        assert!(matches!(refused, Err(Error::InvalidInput(_))), "{refused:?}");
    }
}
