//! Adding a scene to a trained network: the shared weights and the scores stay frozen; the
//! new scene's w~ (layers with s >= lambda), BN, SE and head are trained.
//!
//! The new scene starts from an existing scene's tensors ([`SceneInit::FromScene`], the
//! usual choice: the shared blob keeps no w for s >= lambda layers, see
//! [`crate::net::export`]) or fresh ([`SceneInit::Fresh`]). The first `frozen_units`
//! backbone units (stem = 0, then each block) can be kept as initialised and run in eval
//! mode: their output is then a fixed function of the image. With a [`BufferConfig`] the
//! whole backbone is frozen, its features are computed once per augmented view
//! ([`FeatureBuffer`]) and only the head trains, on thousands of cells from many views per
//! step (ACE's recipe; `docs/network.md` has the measurements).

use std::ops::ControlFlow;
use std::time::{Duration, Instant};

use candle_core::Tensor;
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use serde::{Deserialize, Serialize};

use crate::Error;
use crate::net::data::{Batch, Sample, SampleSource};
use crate::net::feature_buffer::FeatureBuffer;
use crate::net::loss::coord_loss;
use crate::net::model::{MultiSceneNet, SceneInit};
use crate::net::optim::{AdamW, AdamWConfig};
use crate::net::params::{Key, Role};
use crate::net::schedule::CosineSchedule;

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct FinetuneConfig {
    pub max_steps: usize,
    /// Wall-time budget; training stops at whichever of steps and time runs out first.
    pub max_time: Option<Duration>,
    pub batch_size: usize,
    pub lr: f64,
    pub warmup: usize,
    pub final_lr_fraction: f64,
    pub adamw: AdamWConfig,
    /// Evaluate on the held-out samples every this many steps (0: never).
    pub eval_every: usize,
    /// Stop after this many evaluations without improvement.
    pub patience: usize,
    /// Backbone units kept as initialised (0: train every scene tensor).
    pub frozen_units: usize,
    /// Report a [`FinetuneEvent::Checkpoint`] this often (`None`: never).
    pub checkpoint_every: Option<Duration>,
    /// First train the head alone on a buffer of frozen features (the whole backbone frozen),
    /// then, for the rest of the budget, on frames; `None`: train on frames throughout.
    pub buffer: Option<BufferConfig>,
    pub seed: u64,
}

/// The largest share of a wall-time budget spent computing the feature buffer; a short
/// budget gets fewer views rather than no time to train on them.
const MAX_CACHING_SHARE: f64 = 0.25;

/// The feature buffer of [`FinetuneConfig::buffer`].
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct BufferConfig {
    /// Augmented views whose features fill the buffer.
    pub views: usize,
    /// Cells per training step.
    pub cells_per_step: usize,
    /// Share of the budget (steps or time) spent training the head on the buffer; the rest
    /// trains every scene tensor on frames, starting from that head (1: the buffer only).
    pub share: f64,
    /// Batches of 8 of the scene's own views whose statistics replace the frozen backbone's
    /// BatchNorm running statistics (copied from the initial scene) before the features
    /// are computed (AdaBN); 0 keeps them.
    pub adapt_bn_batches: usize,
}

impl Default for BufferConfig {
    fn default() -> Self {
        BufferConfig { views: 1024, cells_per_step: 4096, share: 1.0, adapt_bn_batches: 0 }
    }
}

impl Default for FinetuneConfig {
    fn default() -> Self {
        FinetuneConfig {
            max_steps: 2000,
            max_time: None,
            batch_size: 4,
            lr: 1e-3,
            warmup: 50,
            final_lr_fraction: 0.01,
            adamw: AdamWConfig::default(),
            eval_every: 100,
            patience: 5,
            frozen_units: 0,
            buffer: None,
            checkpoint_every: None,
            seed: 0,
        }
    }
}

/// What [`add_scene`] reports to its callback; returning `Break` stops it.
#[derive(Clone)]
pub enum FinetuneEvent<'a> {
    /// Frozen features of `done` of `views` views are in the buffer.
    Caching { done: usize, views: usize },
    /// A training step finished.
    Step(&'a FinetuneProgress),
    /// Time for a checkpoint ([`FinetuneConfig::checkpoint_every`]): the scene's current
    /// tensors, to export, and how far training is.
    Checkpoint { net: &'a MultiSceneNet, scene: usize, at: ResumePoint },
    /// Training is over and [`crate::new_scene::learn_scene`] samples the scene's map from
    /// `frames` training frames (tens of seconds: most of it the calibration's descents);
    /// `Break` skips the map, for a caller that is stopping.
    Mapping { frames: usize },
    /// The map's calibration of the far threshold has measured `done` of its `frames`
    /// frames (one to a few seconds each); `Break` stops the map there.
    Calibrating { done: usize, frames: usize },
}

/// How far an interrupted fine-tune had come: with a checkpoint of the scene's tensors, what
/// a later run needs to go on with the rest of the budget.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct ResumePoint {
    pub steps: usize,
    pub elapsed_s: f64,
    /// Share of the budget used (the larger of steps and time).
    pub budget_used: f64,
    /// Whether training was still on the feature buffer (the head alone).
    pub on_buffer: bool,
}

#[derive(Debug, Clone)]
pub struct FinetuneProgress {
    pub step: usize,
    pub max_steps: usize,
    pub loss: f32,
    pub mean_error: f32,
    pub lr: f64,
    /// Mean coordinate error on the held-out samples, when evaluated at this step.
    pub heldout_error: Option<f32>,
    pub elapsed: Duration,
}

#[derive(Debug, Clone)]
pub struct FinetuneReport {
    pub scene: usize,
    pub steps: usize,
    /// Best held-out mean error (the scene's tensors are restored to that point).
    pub best_heldout_error: Option<f32>,
    pub stopped_early: bool,
    pub elapsed: Duration,
}

/// Mean coordinate error (metres) of `scene` on `samples`, eval mode.
pub fn heldout_error(
    net: &MultiSceneNet,
    scene: usize,
    samples: &[Sample],
    batch: usize,
) -> Result<f32, Error> {
    let (mut total, mut cells) = (0f64, 0usize);
    for chunk in samples.chunks(batch.max(1)) {
        let b = Batch::stack(chunk)?;
        let p = net.forward(&b.image, scene, false)?;
        let l = coord_loss(&p.coords, &p.sigma, &b.coords, &b.mask)?;
        total += f64::from(l.mean_error) * l.cells as f64;
        cells += l.cells;
    }
    Ok((total / cells.max(1) as f64) as f32)
}

fn unit_prefix(net: &MultiSceneNet, unit: usize) -> String {
    match unit {
        0 => "backbone.stem.".to_string(),
        i => format!("{}.", net.backbone().blocks[i - 1].plan.name()),
    }
}

/// Adds scene `name` with centre `centre`, trains it on `source` and returns a report; the
/// scene keeps the tensors of its best held-out evaluation.
#[allow(clippy::too_many_arguments)]
pub fn add_scene(
    net: &mut MultiSceneNet,
    name: &str,
    init: SceneInit,
    centre: [f32; 3],
    source: &mut dyn SampleSource,
    heldout: &[Sample],
    config: &FinetuneConfig,
    mut on_progress: impl FnMut(FinetuneEvent) -> ControlFlow<()>,
) -> Result<FinetuneReport, Error> {
    let units = net.backbone().units();
    if config.frozen_units > units {
        return Err(Error::InvalidInput(format!(
            "{} frozen units, the backbone has {units}",
            config.frozen_units
        )));
    }
    let start = Instant::now();
    let scene = net.add_scene(name, init)?;
    net.set_centre(scene, centre)?;
    net.prune_unused(scene)?;
    let mut rng = ChaCha8Rng::seed_from_u64(config.seed);
    let mut buffer = match config.buffer {
        Some(b) => {
            let deadline = config.max_time.map(|t| start + t.mul_f64(MAX_CACHING_SHARE));
            match fill_buffer(net, scene, source, &b, deadline, &mut rng, &mut on_progress)? {
                Some(buffer) => Some((buffer, b)),
                None => {
                    return Ok(FinetuneReport {
                        scene,
                        steps: 0,
                        best_heldout_error: None,
                        stopped_early: false,
                        elapsed: start.elapsed(),
                    });
                }
            }
        }
        None => None,
    };
    let trainable = |net: &MultiSceneNet, frozen_units: usize| -> Vec<Key> {
        let frozen: Vec<String> = (0..frozen_units).map(|u| unit_prefix(net, u)).collect();
        net.store
            .iter()
            .filter(|(k, p)| {
                k.scene == Some(scene)
                    && p.role == Role::Scene
                    && !frozen.iter().any(|f| k.name.starts_with(f))
            })
            .map(|(k, _)| k.clone())
            .collect()
    };
    let frame_keys = trainable(net, config.frozen_units);
    let head_keys = trainable(net, units);
    // Each phase warms up and anneals on its own, over its share of the budget.
    let schedule = CosineSchedule {
        base: config.lr,
        warmup: config.warmup,
        total: config.max_steps,
        final_fraction: config.final_lr_fraction,
    };
    let mut opt = AdamW::new(config.adamw);
    let snapshot = |net: &MultiSceneNet| -> Result<Vec<(Key, Tensor)>, Error> {
        net.store
            .iter()
            .filter(|(k, _)| k.scene == Some(scene))
            .map(|(k, p)| Ok((k.clone(), p.var.as_tensor().copy()?)))
            .collect()
    };
    let device = net.store.device().clone();
    let (mut best, mut best_state, mut stale, mut stopped_early, mut steps) =
        (None::<f32>, None, 0, false, 0);
    // The phase (head on the buffer, then frames) and where its own rate schedule starts.
    let (mut phase_start, mut phase_steps) = (0.0, 0);
    let mut last_checkpoint = Instant::now();
    while steps < config.max_steps && config.max_time.is_none_or(|t| start.elapsed() < t) {
        let used = budget_used(steps, config, start.elapsed());
        if buffer.as_ref().is_some_and(|(_, b)| used >= b.share) {
            buffer = None;
            (phase_start, phase_steps, stale) = (used, 0, 0);
        }
        let phase_end = buffer.as_ref().map_or(1.0, |(_, b)| b.share.min(1.0));
        let within = (used - phase_start) / (phase_end - phase_start).max(1e-9);
        let lr = schedule.lr_at(phase_steps, within);
        phase_steps += 1;
        let (loss, keys) = match &buffer {
            Some((buffer, b)) => {
                let (features, coords, mask) = buffer.draw(b.cells_per_step, &mut rng, &device)?;
                let pred = net.forward_head(&features, scene, true)?;
                (coord_loss(&pred.coords, &pred.sigma, &coords, &mask)?, &head_keys)
            }
            None => {
                let batch = Batch::draw(source, config.batch_size, &mut rng)?;
                let k = config.frozen_units;
                let features = net.forward_units(&batch.image, scene, 0..k, false)?.detach();
                let features = net.forward_units(&features, scene, k..units, true)?;
                let pred = net.forward_head(&features, scene, true)?;
                let loss = coord_loss(&pred.coords, &pred.sigma, &batch.coords, &batch.mask)?;
                (loss, &frame_keys)
            }
        };
        let grads = loss.loss.backward()?;
        for key in keys {
            let p = net.store.get(key).expect("trainable key exists");
            if let Some(g) = grads.get(p.var.as_tensor()) {
                opt.update(key, p, g, lr)?;
            }
        }
        steps += 1;
        let mut heldout_now = None;
        if config.eval_every > 0 && !heldout.is_empty() && steps % config.eval_every == 0 {
            let e = heldout_error(net, scene, heldout, config.batch_size)?;
            heldout_now = Some(e);
            if best.is_none_or(|b| e < b) {
                best = Some(e);
                best_state = Some(snapshot(net)?);
                stale = 0;
            } else {
                stale += 1;
            }
        }
        let progress = FinetuneProgress {
            step: steps,
            max_steps: config.max_steps,
            loss: loss.loss.to_scalar::<f32>()?,
            mean_error: loss.mean_error,
            lr,
            heldout_error: heldout_now,
            elapsed: start.elapsed(),
        };
        if on_progress(FinetuneEvent::Step(&progress)).is_break() {
            break;
        }
        if config.checkpoint_every.is_some_and(|every| last_checkpoint.elapsed() >= every) {
            last_checkpoint = Instant::now();
            let at = ResumePoint {
                steps,
                elapsed_s: start.elapsed().as_secs_f64(),
                budget_used: budget_used(steps, config, start.elapsed()),
                on_buffer: buffer.is_some(),
            };
            if on_progress(FinetuneEvent::Checkpoint { net, scene, at }).is_break() {
                break;
            }
        }
        if config.patience > 0 && stale >= config.patience {
            stopped_early = true;
            break;
        }
    }
    if !heldout.is_empty() {
        let e = heldout_error(net, scene, heldout, config.batch_size)?;
        if best.is_none_or(|b| e < b) {
            best = Some(e);
        } else if let Some(state) = best_state {
            for (k, t) in state {
                net.store.get(&k).expect("snapshot key exists").var.set(&t)?;
            }
        }
    }
    Ok(FinetuneReport {
        scene,
        steps,
        best_heldout_error: best,
        stopped_early,
        elapsed: start.elapsed(),
    })
}

/// Adapts the scene's BatchNorm statistics if asked, then computes the feature buffer;
/// `None` if the callback stopped it (cancellation).
fn fill_buffer(
    net: &MultiSceneNet,
    scene: usize,
    source: &mut dyn SampleSource,
    config: &BufferConfig,
    deadline: Option<Instant>,
    rng: &mut ChaCha8Rng,
    on_progress: &mut impl FnMut(FinetuneEvent) -> ControlFlow<()>,
) -> Result<Option<FeatureBuffer>, Error> {
    let units = net.backbone().units();
    for _ in 0..config.adapt_bn_batches {
        // Train-mode forward passes update the running statistics; no step is taken.
        let batch = Batch::draw(source, 8, rng)?;
        net.forward_units(&batch.image, scene, 0..units, true)?;
    }
    let mut stopped = false;
    let views = config.views;
    let buffer = FeatureBuffer::build(net, scene, source, views, 8, deadline, rng, |done| {
        let event = on_progress(FinetuneEvent::Caching { done, views });
        stopped = event.is_break();
        event
    })?;
    Ok((!stopped).then_some(buffer))
}

/// Share of the budget used after `steps` steps and `elapsed` time: whichever of the step
/// and time budgets is further along.
fn budget_used(steps: usize, config: &FinetuneConfig, elapsed: Duration) -> f64 {
    let by_steps = steps as f64 / config.max_steps.max(1) as f64;
    let by_time = config.max_time.map_or(0.0, |t| elapsed.as_secs_f64() / t.as_secs_f64());
    by_steps.max(by_time)
}
