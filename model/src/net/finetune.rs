//! Adding a scene to a trained network: the shared weights and the scores stay frozen; the
//! new scene's w~ (layers with s >= lambda), BN, SE and head are trained.
//!
//! The new scene starts from an existing scene's tensors ([`SceneInit::FromScene`], the
//! usual choice: the shared blob keeps no w for s >= lambda layers, see
//! [`crate::net::export`]) or fresh ([`SceneInit::Fresh`]). The first `frozen_units`
//! backbone units (stem = 0, then each block) can be kept as initialised and run in eval
//! mode: their output is then a fixed function of the image, the hook for computing frozen
//! features once and training only the tail on them.

use std::ops::ControlFlow;
use std::time::{Duration, Instant};

use candle_core::Tensor;
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use serde::{Deserialize, Serialize};

use crate::Error;
use crate::net::data::{Batch, Sample, SampleSource};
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
    pub seed: u64,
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
            seed: 0,
        }
    }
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
    mut on_progress: impl FnMut(&FinetuneProgress) -> ControlFlow<()>,
) -> Result<FinetuneReport, Error> {
    let units = net.backbone().units();
    if config.frozen_units > units {
        return Err(Error::InvalidInput(format!(
            "{} frozen units, the backbone has {units}",
            config.frozen_units
        )));
    }
    let scene = net.add_scene(name, init)?;
    net.set_centre(scene, centre)?;
    net.prune_unused(scene)?;
    let frozen: Vec<String> = (0..config.frozen_units).map(|u| unit_prefix(net, u)).collect();
    let trainable: Vec<Key> = net
        .store
        .iter()
        .filter(|(k, p)| {
            k.scene == Some(scene)
                && p.role == Role::Scene
                && !frozen.iter().any(|f| k.name.starts_with(f))
        })
        .map(|(k, _)| k.clone())
        .collect();
    let schedule = CosineSchedule {
        base: config.lr,
        warmup: config.warmup,
        total: config.max_steps,
        final_fraction: config.final_lr_fraction,
    };
    let mut opt = AdamW::new(config.adamw);
    let mut rng = ChaCha8Rng::seed_from_u64(config.seed);
    let start = Instant::now();
    let snapshot = |net: &MultiSceneNet| -> Result<Vec<(Key, Tensor)>, Error> {
        net.store
            .iter()
            .filter(|(k, _)| k.scene == Some(scene))
            .map(|(k, p)| Ok((k.clone(), p.var.as_tensor().copy()?)))
            .collect()
    };
    let (mut best, mut best_state, mut stale, mut stopped_early, mut steps) =
        (None::<f32>, None, 0, false, 0);
    while steps < config.max_steps && config.max_time.is_none_or(|t| start.elapsed() < t) {
        let lr = schedule.lr(steps);
        let batch = Batch::draw(source, config.batch_size, &mut rng)?;
        let k = config.frozen_units;
        let features = net.forward_units(&batch.image, scene, 0..k, false)?.detach();
        let features = net.forward_units(&features, scene, k..units, true)?;
        let pred = net.forward_head(&features, scene, true)?;
        let loss = coord_loss(&pred.coords, &pred.sigma, &batch.coords, &batch.mask)?;
        let grads = loss.loss.backward()?;
        for key in &trainable {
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
        if on_progress(&progress).is_break() {
            break;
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
