//! The parameter store: every tensor of the multi-scene network, by name and role.
//!
//! Layers hold names, not tensors, and look their tensors up here at forward time. That
//! keeps the layer structs pure architecture, lets a scene be added to a trained network
//! without rebuilding it, and gives the trainer, the optimizer and the exporter one place
//! where each tensor's role (shared, score, a scene's parameter or statistic) is recorded.

use std::collections::BTreeMap;

use candle_core::{DType, Device, Tensor, Var};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

use crate::Error;

/// What a tensor is to training and export.
#[derive(Debug, Clone, Copy, PartialEq, Eq, PartialOrd, Ord)]
pub enum Role {
    /// A weight used by every scene that selects it (the shared blob).
    Shared,
    /// A layer's sharing score s (the shared blob; never weight-decayed).
    Score,
    /// A trainable parameter of one scene (its blob).
    Scene,
    /// A BatchNorm running statistic of one scene (its blob; updated in train mode, not by
    /// the optimizer).
    Stat,
}

/// Key of a tensor: the scene it belongs to (None for shared tensors and scores) and its name.
#[derive(Debug, Clone, PartialEq, Eq, PartialOrd, Ord)]
pub struct Key {
    pub scene: Option<usize>,
    pub name: String,
}

impl Key {
    pub fn shared(name: &str) -> Self {
        Key { scene: None, name: name.to_string() }
    }
    pub fn scene(scene: usize, name: &str) -> Self {
        Key { scene: Some(scene), name: name.to_string() }
    }
}

impl std::fmt::Display for Key {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        match self.scene {
            Some(s) => write!(f, "scene{s}/{}", self.name),
            None => f.write_str(&self.name),
        }
    }
}

/// One tensor of the store.
#[derive(Debug, Clone)]
pub struct Param {
    pub var: Var,
    pub role: Role,
    /// Whether AdamW's weight decay applies (conv and linear weights only).
    pub decay: bool,
}

/// How a fresh tensor is initialised.
#[derive(Debug, Clone, Copy)]
pub enum Init {
    Const(f32),
    /// Normal with this standard deviation.
    Normal(f32),
    /// Uniform on [lo, hi).
    Uniform(f32, f32),
}

/// A layer whose tensors are chosen per forward pass: shared, task-specific, or picked by a
/// score (see [`ParamStore::select`]).
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Slot {
    /// The layer's name; its score is `<name>.score`.
    pub name: String,
    /// Full names of the layer's tensors (e.g. `<name>.w`, or gamma and beta for BN).
    pub tensors: Vec<String>,
}

impl Slot {
    pub fn score_name(&self) -> String {
        format!("{}.score", self.name)
    }
}

/// All tensors of a multi-scene network.
pub struct ParamStore {
    params: BTreeMap<Key, Param>,
    /// Every layer registered through [`ParamStore::slot`], in build order.
    slots: Vec<Slot>,
    threshold: f32,
    device: Device,
    rng: ChaCha8Rng,
}

impl ParamStore {
    /// An empty store; `seed` drives every random initialisation, so two stores built the
    /// same way hold identical values.
    pub fn new(device: &Device, threshold: f32, seed: u64) -> Self {
        ParamStore {
            params: BTreeMap::new(),
            slots: Vec::new(),
            threshold,
            device: device.clone(),
            rng: ChaCha8Rng::seed_from_u64(seed),
        }
    }

    /// A store with the same layers (slots), threshold and device but no tensors.
    pub fn empty_like(&self) -> Self {
        ParamStore {
            params: BTreeMap::new(),
            slots: self.slots.clone(),
            threshold: self.threshold,
            device: self.device.clone(),
            rng: self.rng.clone(),
        }
    }

    pub fn device(&self) -> &Device {
        &self.device
    }

    pub fn threshold(&self) -> f32 {
        self.threshold
    }

    /// Draws a tensor from `init`.
    pub fn sample(&mut self, shape: &[usize], init: Init) -> Result<Tensor, Error> {
        let n: usize = shape.iter().product();
        let data: Vec<f32> = match init {
            Init::Const(v) => vec![v; n],
            Init::Uniform(lo, hi) => (0..n).map(|_| self.rng.random_range(lo..hi)).collect(),
            Init::Normal(std) => (0..n)
                .map(|_| {
                    // Box-Muller: rand 0.9 has no normal distribution without rand_distr.
                    let u1: f32 = 1.0 - self.rng.random::<f32>();
                    let u2: f32 = self.rng.random();
                    std * (-2.0 * u1.ln()).sqrt() * (std::f32::consts::TAU * u2).cos()
                })
                .collect(),
        };
        Ok(Tensor::from_vec(data, shape, &self.device)?)
    }

    /// Adds a tensor; refuses a key that exists.
    pub fn insert(
        &mut self,
        key: Key,
        value: Tensor,
        role: Role,
        decay: bool,
    ) -> Result<(), Error> {
        if self.params.contains_key(&key) {
            return Err(Error::InvalidInput(format!("tensor {key} exists already")));
        }
        let var = Var::from_tensor(&value.to_dtype(DType::F32)?)?;
        self.params.insert(key, Param { var, role, decay });
        Ok(())
    }

    /// Adds a freshly initialised tensor.
    pub fn init(
        &mut self,
        key: Key,
        shape: &[usize],
        init: Init,
        role: Role,
        decay: bool,
    ) -> Result<(), Error> {
        let value = self.sample(shape, init)?;
        self.insert(key, value, role, decay)
    }

    /// Records a layer whose tensors are chosen by [`ParamStore::select`].
    pub fn register_slot(&mut self, slot: Slot) {
        self.slots.push(slot);
    }

    pub fn slots(&self) -> &[Slot] {
        &self.slots
    }

    pub fn get(&self, key: &Key) -> Option<&Param> {
        self.params.get(key)
    }

    pub fn tensor(&self, key: &Key) -> Result<Tensor, Error> {
        self.params
            .get(key)
            .map(|p| p.var.as_tensor().clone())
            .ok_or_else(|| Error::InvalidInput(format!("network has no tensor {key}")))
    }

    pub fn iter(&self) -> impl Iterator<Item = (&Key, &Param)> {
        self.params.iter()
    }

    /// Removes a tensor (export leaves out what no scene uses).
    pub fn remove(&mut self, key: &Key) -> Option<Param> {
        self.params.remove(key)
    }

    /// The value of a layer's score, if it has one.
    pub fn score(&self, slot: &Slot) -> Result<Option<f32>, Error> {
        match self.params.get(&Key::shared(&slot.score_name())) {
            Some(p) => Ok(Some(
                p.var.as_tensor().to_dtype(DType::F32)?.flatten_all()?.to_vec1::<f32>()?[0],
            )),
            None => Ok(None),
        }
    }

    /// Which version of a slot's tensors `scene` uses: the task-specific one when the score
    /// is >= lambda or when the layer has no shared version, else the shared one.
    pub fn uses_specific(&self, slot: &Slot, scene: usize) -> Result<bool, Error> {
        Ok(match self.score(slot)? {
            Some(s) => s >= self.threshold,
            None => {
                !self.params.contains_key(&Key::shared(&slot.tensors[0]))
                    && self.params.contains_key(&Key::scene(scene, &slot.tensors[0]))
            }
        })
    }

    /// The tensors of `slot` that `scene` uses, as [`ParamStore::uses_specific`] decides.
    pub fn select(&self, slot: &Slot, scene: usize) -> Result<Vec<Tensor>, Error> {
        let specific = self.uses_specific(slot, scene)?;
        slot.tensors
            .iter()
            .map(|name| {
                let key = if specific { Key::scene(scene, name) } else { Key::shared(name) };
                self.tensor(&key)
            })
            .collect()
    }

    /// Copies every tensor of scene `from` into a new scene `to` (used to initialise a new
    /// scene from an existing one).
    pub fn copy_scene(&mut self, from: usize, to: usize) -> Result<(), Error> {
        let copies: Vec<(Key, Param)> = self
            .params
            .iter()
            .filter(|(k, _)| k.scene == Some(from))
            .map(|(k, p)| (k.clone(), p.clone()))
            .collect();
        for (k, p) in copies {
            let value = p.var.as_tensor().copy()?;
            self.insert(Key::scene(to, &k.name), value, p.role, p.decay)?;
        }
        Ok(())
    }
}
