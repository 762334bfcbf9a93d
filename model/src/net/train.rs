//! Joint multi-scene training (the paper's optimisation), with exact checkpoint/resume.
//!
//! Each step draws a batch from every scene; scene n's loss L_n = L_sc,n + beta L_pe gives
//! gradients of the shared tensors and scores (combined across scenes by gradient
//! normalization, [`crate::net::gradnorm`]) and of scene n's own tensors (applied from scene
//! n's gradient alone).
//!
//! Both versions of a scored layer follow their gradients whichever one the forward pass
//! selected: w~_n gets scene n's gradient of the selected weight and w the combined one.
//! With the paper's rule (only the selected version trains), the straight-through score
//! gradient <g, w~ - w> compares a live weight with a stale one, so a layer that is shared
//! once never sees evidence for specialising; keeping both live makes the score gradient a
//! measure of how far scene n's own optimum drifted from the consensus.

use std::collections::BTreeMap;
use std::ops::ControlFlow;
use std::path::Path;
use std::time::{Duration, Instant};

use candle_core::backprop::GradStore;
use candle_core::{Device, Tensor};
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use serde::{Deserialize, Serialize};

use crate::Error;
use crate::net::config::NetConfig;
use crate::net::data::{Batch, SampleSource};
use crate::net::gradnorm::{GradNorm, global_norm};
use crate::net::loss::{coord_loss, penalty};
use crate::net::model::MultiSceneNet;
use crate::net::optim::{AdamW, AdamWConfig, Moments};
use crate::net::params::{Key, ParamStore, Role};
use crate::net::schedule::CosineSchedule;
use crate::net::shared_conv::score_gradient;

/// Hyper-parameters of joint training (defaults: the paper's, scaled to short CPU runs).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct TrainConfig {
    pub steps: usize,
    pub batch_size: usize,
    pub lr: f64,
    pub warmup: usize,
    pub final_lr_fraction: f64,
    pub adamw: AdamWConfig,
    /// Penalty weight beta (0.25); the penalty is off when `penalty` is false.
    pub beta: f64,
    pub penalty: bool,
    /// Gradient normalization of the shared gradients; off: their plain mean.
    pub gradnorm: bool,
    /// Seed of the batch sampling.
    pub seed: u64,
}

impl Default for TrainConfig {
    fn default() -> Self {
        TrainConfig {
            steps: 10_000,
            batch_size: 4,
            lr: 1.4e-3,
            warmup: 200,
            final_lr_fraction: 0.01,
            adamw: AdamWConfig::default(),
            beta: 0.25,
            penalty: true,
            gradnorm: true,
            seed: 0,
        }
    }
}

impl TrainConfig {
    pub fn schedule(&self) -> CosineSchedule {
        CosineSchedule {
            base: self.lr,
            warmup: self.warmup,
            total: self.steps,
            final_fraction: self.final_lr_fraction,
        }
    }
}

/// What one step measured.
#[derive(Debug, Clone, PartialEq)]
pub struct StepStats {
    /// Scene-coordinate loss per scene.
    pub coord_loss: Vec<f32>,
    /// Mean coordinate error (metres) over valid cells, per scene.
    pub mean_error: Vec<f32>,
    /// beta * mean|s| (0 when off).
    pub penalty: f64,
    pub lr: f64,
    /// Norm of each scene's shared gradient (before normalization).
    pub shared_grad_norms: Vec<f64>,
}

/// Reported to the progress callback after every step.
#[derive(Debug, Clone)]
pub struct Progress {
    /// Steps done (1-based).
    pub step: usize,
    pub total: usize,
    pub stats: StepStats,
    /// Share of scored layers that every scene shares.
    pub shared_fraction: f64,
    pub elapsed: Duration,
    pub remaining: Duration,
}

/// Gradients from one scene's backward pass, routed to the tensors they update.
#[derive(Default)]
pub(crate) struct SceneGrads {
    pub shared: BTreeMap<Key, Tensor>,
    pub scores: BTreeMap<Key, f64>,
    pub scene: BTreeMap<Key, Tensor>,
}

/// Routes `grads` of scene `scene`'s loss. With `both_versions`, the unselected version of
/// each scored layer receives the selected one's gradient too (see the module doc) and
/// scores get their straight-through gradient.
pub(crate) fn route(
    store: &ParamStore,
    scene: usize,
    grads: &GradStore,
    both_versions: bool,
) -> Result<SceneGrads, Error> {
    let mut out = SceneGrads::default();
    for (key, p) in store.iter() {
        let wanted = match p.role {
            Role::Shared => true,
            Role::Scene => key.scene == Some(scene),
            Role::Score | Role::Stat => false,
        };
        if wanted && let Some(g) = grads.get(p.var.as_tensor()) {
            let target = if key.scene.is_some() { &mut out.scene } else { &mut out.shared };
            target.insert(key.clone(), g.clone());
        }
    }
    if !both_versions {
        return Ok(out);
    }
    for slot in store.slots() {
        let score_key = Key::shared(&slot.score_name());
        let has_score = store.get(&score_key).is_some();
        let specific = store.uses_specific(slot, scene)?;
        let mut selected_grads = Vec::new();
        let (mut w_s, mut w) = (Vec::new(), Vec::new());
        for name in &slot.tensors {
            let (sh, sc) = (Key::shared(name), Key::scene(scene, name));
            if store.get(&sh).is_none() || store.get(&sc).is_none() {
                continue;
            }
            let g = if specific { out.scene.get(&sc) } else { out.shared.get(&sh) };
            let Some(g) = g.cloned() else { continue };
            if specific {
                out.shared.insert(sh.clone(), g.clone());
            } else {
                out.scene.insert(sc.clone(), g.clone());
            }
            selected_grads.push(g);
            w_s.push(store.tensor(&sc)?);
            w.push(store.tensor(&sh)?);
        }
        if has_score && !selected_grads.is_empty() {
            out.scores.insert(score_key, score_gradient(&selected_grads, &w_s, &w)?);
        }
    }
    Ok(out)
}

/// Trains a [`MultiSceneNet`] on all its scenes at once.
pub struct JointTrainer {
    pub net: MultiSceneNet,
    pub config: TrainConfig,
    opt: AdamW,
    gradnorm: GradNorm,
    step: usize,
    rng: ChaCha8Rng,
}

impl JointTrainer {
    pub fn new(net: MultiSceneNet, config: TrainConfig) -> Self {
        let rng = ChaCha8Rng::seed_from_u64(config.seed);
        JointTrainer {
            net,
            opt: AdamW::new(config.adamw),
            config,
            gradnorm: GradNorm::default(),
            step: 0,
            rng,
        }
    }

    /// Continues training a network loaded from its blobs, which keep no optimizer state (a
    /// model folder without its checkpoint), at `step` of `config`'s schedule. The optimizer
    /// moments and the gradient-norm history start afresh. A scene's version of a scored
    /// layer that its blob does not hold (the scene used the shared weights there) starts as
    /// a copy of the shared weights, as in a new network; a shared weight no scene used
    /// (not exported) starts from the initialisation.
    pub fn warm_start(
        loaded: &MultiSceneNet,
        config: TrainConfig,
        step: usize,
    ) -> Result<Self, Error> {
        let names: Vec<&str> = loaded.scenes().iter().map(String::as_str).collect();
        let net = MultiSceneNet::new(
            loaded.config().clone(),
            &names,
            config.seed,
            loaded.store.device(),
        )?;
        for (key, p) in net.store.iter() {
            let from = match loaded.store.get(key) {
                Some(found) => Some(found),
                None if key.scene.is_some() && p.role == Role::Scene => {
                    loaded.store.get(&Key::shared(&key.name))
                }
                None => None,
            };
            if let Some(from) = from {
                p.var.set(from.var.as_tensor())?;
            }
        }
        let mut trainer = JointTrainer::new(net, config);
        trainer.step = step;
        Ok(trainer)
    }

    /// Steps done so far.
    pub fn steps_done(&self) -> usize {
        self.step
    }

    /// One joint step over every scene; `sources[n]` feeds scene n.
    pub fn step(&mut self, sources: &mut [&mut dyn SampleSource]) -> Result<StepStats, Error> {
        let n_scenes = self.net.scenes().len();
        if sources.len() != n_scenes {
            return Err(Error::InvalidInput(format!(
                "{} sources for {n_scenes} scenes",
                sources.len()
            )));
        }
        let lr = self.config.schedule().lr(self.step);
        let store = &self.net.store;
        let score_keys: Vec<Key> =
            store.iter().filter(|(_, p)| p.role == Role::Score).map(|(k, _)| k.clone()).collect();
        let score_values = score_keys
            .iter()
            .map(|k| Ok(store.tensor(k)?.flatten_all()?.to_vec1::<f32>()?[0]))
            .collect::<Result<Vec<f32>, Error>>()?;
        let (pen, pen_grads) = if self.config.penalty {
            penalty(&score_values, self.config.beta)
        } else {
            (0.0, vec![0.0; score_keys.len()])
        };

        let mut per_scene = Vec::with_capacity(n_scenes);
        let mut norms = Vec::with_capacity(n_scenes);
        let mut stats = StepStats {
            coord_loss: vec![],
            mean_error: vec![],
            penalty: pen,
            lr,
            shared_grad_norms: vec![],
        };
        for (scene, source) in sources.iter_mut().enumerate() {
            let batch = Batch::draw(&mut **source, self.config.batch_size, &mut self.rng)?;
            let pred = self.net.forward(&batch.image, scene, true)?;
            let loss = coord_loss(&pred.coords, &pred.sigma, &batch.coords, &batch.mask)?;
            let grads = loss.loss.backward()?;
            let mut g = route(&self.net.store, scene, &grads, true)?;
            drop(grads);
            for (k, pg) in score_keys.iter().zip(&pen_grads) {
                *g.scores.entry(k.clone()).or_insert(0.0) += pg;
            }
            // Scene n's own tensors move on scene n's gradient alone.
            for (key, grad) in &g.scene {
                let param = self.net.store.get(key).expect("routed key exists");
                self.opt.update(key, param, grad, lr)?;
            }
            let shared: Vec<&Tensor> = g.shared.values().collect();
            let s2: f64 = g.scores.values().map(|v| v * v).sum();
            norms.push((global_norm(&shared)?.powi(2) + s2).sqrt());
            stats.coord_loss.push(loss.loss.to_scalar::<f32>()?);
            stats.mean_error.push(loss.mean_error);
            per_scene.push((g.shared, g.scores));
        }
        let factors = if self.config.gradnorm {
            self.gradnorm.step(&norms).factors
        } else {
            vec![1.0 / n_scenes as f64; n_scenes]
        };
        let mut combined: BTreeMap<Key, Tensor> = BTreeMap::new();
        let mut combined_scores: BTreeMap<Key, f64> = BTreeMap::new();
        for ((shared, scores), &c) in per_scene.into_iter().zip(&factors) {
            for (k, g) in shared {
                let scaled = (g * c)?;
                let next = match combined.remove(&k) {
                    Some(acc) => (acc + scaled)?,
                    None => scaled,
                };
                combined.insert(k, next);
            }
            for (k, v) in scores {
                *combined_scores.entry(k).or_insert(0.0) += c * v;
            }
        }
        let device = self.net.store.device().clone();
        for (key, grad) in &combined {
            let param = self.net.store.get(key).expect("routed key exists");
            self.opt.update(key, param, grad, lr)?;
        }
        for (key, v) in &combined_scores {
            let param = self.net.store.get(key).expect("score exists");
            self.opt.update(key, param, &Tensor::new(&[*v as f32], &device)?, lr)?;
        }
        stats.shared_grad_norms = norms;
        self.step += 1;
        Ok(stats)
    }

    /// Runs until `config.steps` steps are done or the callback breaks.
    pub fn train(
        &mut self,
        sources: &mut [&mut dyn SampleSource],
        mut on_progress: impl FnMut(&Progress) -> ControlFlow<()>,
    ) -> Result<(), Error> {
        let start = Instant::now();
        let first = self.step;
        while self.step < self.config.steps {
            let stats = self.step(sources)?;
            let done = self.step - first;
            let elapsed = start.elapsed();
            let remaining = elapsed.mul_f64((self.config.steps - self.step) as f64 / done as f64);
            let progress = Progress {
                step: self.step,
                total: self.config.steps,
                stats,
                shared_fraction: self.net.shared_fraction()?,
                elapsed,
                remaining,
            };
            if on_progress(&progress).is_break() {
                break;
            }
        }
        Ok(())
    }

    /// Writes everything needed to continue exactly: tensors, optimizer moments, step,
    /// gradient-norm history, sampling RNG position and both configurations.
    pub fn save_checkpoint(&self, path: &Path) -> Result<(), Error> {
        let mut tensors: Vec<(String, Tensor)> = Vec::new();
        for (key, p) in self.net.store.iter() {
            tensors.push((format!("param/{key}"), p.var.as_tensor().clone()));
        }
        let mut steps = BTreeMap::new();
        for (key, m) in &self.opt.state {
            tensors.push((format!("adam.m/{key}"), m.m.clone()));
            tensors.push((format!("adam.v/{key}"), m.v.clone()));
            steps.insert(key.to_string(), m.t);
        }
        let meta = CheckpointMeta {
            net: self.net.config().clone(),
            train: self.config.clone(),
            scenes: self.net.scenes().to_vec(),
            step: self.step,
            gradnorm_previous: self.gradnorm.previous.clone(),
            rng_seed: self.rng.get_seed(),
            rng_stream: self.rng.get_stream(),
            rng_word_pos: self.rng.get_word_pos().to_string(),
            adam_steps: steps,
        };
        let json = serde_json::to_string(&meta).map_err(|e| Error::InvalidInput(e.to_string()))?;
        let metadata = std::collections::HashMap::from([(CHECKPOINT_KEY.to_string(), json)]);
        let bytes =
            safetensors::serialize(tensors.iter().map(|(n, t)| (n.as_str(), t)), Some(metadata))
                .map_err(|e| Error::bad_file(path, e.to_string()))?;
        crate::net::export::write_atomic(path, &bytes)
    }

    /// Restores a trainer written by [`JointTrainer::save_checkpoint`]. Every tensor of the
    /// architecture must be present with its shape.
    pub fn load_checkpoint(path: &Path, device: &Device) -> Result<Self, Error> {
        let bytes = std::fs::read(path).map_err(|e| Error::io(path, e))?;
        let bad = |m: String| Error::bad_file(path, m);
        let (_, header) =
            safetensors::SafeTensors::read_metadata(&bytes).map_err(|e| bad(e.to_string()))?;
        let json =
            header.metadata().as_ref().and_then(|m| m.get(CHECKPOINT_KEY)).ok_or_else(|| {
                bad(format!("no {CHECKPOINT_KEY:?} metadata: not a training checkpoint"))
            })?;
        let meta: CheckpointMeta = serde_json::from_str(json).map_err(|e| bad(e.to_string()))?;
        let mut tensors = candle_core::safetensors::load_buffer(&bytes, device)?;
        let names: Vec<&str> = meta.scenes.iter().map(String::as_str).collect();
        let net = MultiSceneNet::new(meta.net.clone(), &names, 0, device)?;
        let keys: Vec<Key> = net.store.iter().map(|(k, _)| k.clone()).collect();
        for key in &keys {
            let name = format!("param/{key}");
            let t = tensors.remove(&name).ok_or_else(|| bad(format!("missing tensor {name}")))?;
            let p = net.store.get(key).expect("key listed");
            if t.dims() != p.var.dims() {
                return Err(bad(format!(
                    "{name} has shape {:?}, expected {:?}",
                    t.dims(),
                    p.var.dims()
                )));
            }
            p.var.set(&t)?;
        }
        let mut opt = AdamW::new(meta.train.adamw);
        for key in &keys {
            if let Some(&t) = meta.adam_steps.get(&key.to_string()) {
                let mut take = |prefix: &str| {
                    let name = format!("{prefix}/{key}");
                    tensors.remove(&name).ok_or_else(|| bad(format!("missing tensor {name}")))
                };
                let m = take("adam.m")?;
                let v = take("adam.v")?;
                opt.state.insert(key.clone(), Moments { m, v, t });
            }
        }
        if let Some(extra) = tensors.keys().next() {
            return Err(bad(format!("unexpected tensor {extra}")));
        }
        let mut rng = ChaCha8Rng::from_seed(meta.rng_seed);
        rng.set_stream(meta.rng_stream);
        rng.set_word_pos(meta.rng_word_pos.parse().map_err(|_| bad("bad rng position".into()))?);
        Ok(JointTrainer {
            net,
            config: meta.train,
            opt,
            gradnorm: GradNorm { previous: meta.gradnorm_previous },
            step: meta.step,
            rng,
        })
    }
}

const CHECKPOINT_KEY: &str = "ofvl.checkpoint";

#[derive(Serialize, Deserialize)]
struct CheckpointMeta {
    net: NetConfig,
    train: TrainConfig,
    scenes: Vec<String>,
    step: usize,
    gradnorm_previous: Option<Vec<f64>>,
    rng_seed: [u8; 32],
    rng_stream: u64,
    rng_word_pos: String,
    adam_steps: BTreeMap<String, u64>,
}
