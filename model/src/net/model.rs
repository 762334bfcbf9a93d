//! The multi-scene network: backbone + head, all tensors in one [`ParamStore`].

use candle_core::{Device, Tensor};

use crate::Error;
use crate::net::backbone::Backbone;
use crate::net::config::NetConfig;
use crate::net::head::{Head, HeadOutput};
use crate::net::params::{Init, Key, ParamStore, Role};

/// Name of the per-scene centre tensor ([3], metres): predictions are offsets from it.
pub const CENTRE: &str = "centre";

/// How a new scene's tensors start.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum SceneInit {
    /// From the shared weights where the store has them (layers with s < lambda, whose w
    /// the scene uses anyway, and any w kept for s >= lambda layers); BN, SE and head fresh,
    /// drawn with this seed.
    Fresh { seed: u64 },
    /// A copy of an existing scene's tensors (w~, BN with statistics, SE, head).
    FromScene(usize),
}

/// Output of a forward pass.
#[derive(Debug, Clone)]
pub struct Prediction {
    /// [B, 3, h, w] scene coordinates in metres (world frame).
    pub coords: Tensor,
    /// [B, 1, h, w] uncertainty (metres).
    pub sigma: Tensor,
}

pub struct MultiSceneNet {
    config: NetConfig,
    pub store: ParamStore,
    backbone: Backbone,
    head: Head,
    scenes: Vec<String>,
}

impl MultiSceneNet {
    /// A freshly initialised network for `scenes` (every w~ a copy of its w, centres 0).
    pub fn new(
        config: NetConfig,
        scenes: &[&str],
        seed: u64,
        device: &Device,
    ) -> Result<Self, Error> {
        config.validate()?;
        let mut store = ParamStore::new(device, config.threshold, seed);
        let n = scenes.len();
        let backbone = Backbone::new(&mut store, &config, n)?;
        let head = Head::new(&mut store, &config, n)?;
        for s in 0..n {
            store.init(Key::scene(s, CENTRE), &[3], Init::Const(0.0), Role::Stat, false)?;
        }
        let scenes = scenes.iter().map(|s| s.to_string()).collect();
        Ok(MultiSceneNet { config, store, backbone, head, scenes })
    }

    /// Replaces every tensor and the scene list (loading); the architecture stays.
    pub(crate) fn replace_store(&mut self, store: ParamStore, scenes: Vec<String>) {
        self.store = store;
        self.scenes = scenes;
    }

    pub fn config(&self) -> &NetConfig {
        &self.config
    }

    pub fn scenes(&self) -> &[String] {
        &self.scenes
    }

    pub fn backbone(&self) -> &Backbone {
        &self.backbone
    }

    pub fn head(&self) -> &Head {
        &self.head
    }

    pub fn scene_index(&self, name: &str) -> Result<usize, Error> {
        self.scenes
            .iter()
            .position(|s| s == name)
            .ok_or_else(|| Error::InvalidInput(format!("no scene named {name:?}")))
    }

    /// Sets a scene's centre (the mean of its training coordinates).
    pub fn set_centre(&self, scene: usize, centre: [f32; 3]) -> Result<(), Error> {
        let p = self.store.get(&Key::scene(scene, CENTRE)).ok_or_else(|| no_scene(scene))?;
        p.var.set(&Tensor::new(&centre, self.store.device())?)?;
        Ok(())
    }

    pub fn centre(&self, scene: usize) -> Result<[f32; 3], Error> {
        let v = self.store.tensor(&Key::scene(scene, CENTRE))?.to_vec1::<f32>()?;
        Ok([v[0], v[1], v[2]])
    }

    /// Runs backbone units `range` (0 = stem, then each residual block).
    pub fn forward_units(
        &self,
        x: &Tensor,
        scene: usize,
        range: std::ops::Range<usize>,
        train: bool,
    ) -> Result<Tensor, Error> {
        self.backbone.forward_units(&self.store, scene, x, range, train)
    }

    /// Runs the head on backbone features and adds the scene centre.
    pub fn forward_head(
        &self,
        features: &Tensor,
        scene: usize,
        train: bool,
    ) -> Result<Prediction, Error> {
        let HeadOutput { coords, sigma } =
            self.head.forward(&self.store, scene, features, train)?;
        let centre = self.store.tensor(&Key::scene(scene, CENTRE))?.reshape((1, 3, 1, 1))?;
        Ok(Prediction { coords: coords.broadcast_add(&centre)?, sigma })
    }

    /// Full forward pass of `x` [B, 3, H, W] (RGB, x/255*2-1) for one scene. In train mode
    /// BN uses batch statistics and updates the scene's running statistics.
    pub fn forward(&self, x: &Tensor, scene: usize, train: bool) -> Result<Prediction, Error> {
        if scene >= self.scenes.len() {
            return Err(no_scene(scene));
        }
        let (_, c, h, w) = x.dims4()?;
        if c != 3 || !h.is_multiple_of(8) || !w.is_multiple_of(8) {
            return Err(Error::InvalidInput(format!(
                "input must be [B, 3, H, W] with H and W multiples of 8, got {:?}",
                x.dims()
            )));
        }
        let f = self.forward_units(x, scene, 0..self.backbone.units(), train)?;
        self.forward_head(&f, scene, train)
    }

    /// Every layer's score, by layer name (the catalogue records them with the base model).
    pub fn scores(&self) -> Result<std::collections::BTreeMap<String, f32>, Error> {
        let mut scores = std::collections::BTreeMap::new();
        for slot in self.store.slots() {
            if let Some(s) = self.store.score(slot)? {
                scores.insert(slot.name.clone(), s);
            }
        }
        Ok(scores)
    }

    /// Share of scored layers whose score is below lambda (shared by every scene); 1 when
    /// nothing is scored.
    pub fn shared_fraction(&self) -> Result<f64, Error> {
        let mut scored = 0usize;
        let mut shared = 0usize;
        for slot in self.store.slots() {
            if let Some(s) = self.store.score(slot)? {
                scored += 1;
                shared += usize::from(s < self.config.threshold);
            }
        }
        Ok(if scored == 0 { 1.0 } else { shared as f64 / scored as f64 })
    }

    /// Removes the scene's versions of scored layers it does not use (s < lambda): the
    /// shared w serves it there.
    pub fn prune_unused(&mut self, scene: usize) -> Result<(), Error> {
        let mut unused = Vec::new();
        for slot in self.store.slots() {
            if self.store.score(slot)?.is_some() && !self.store.uses_specific(slot, scene)? {
                unused.extend(slot.tensors.iter().map(|t| Key::scene(scene, t)));
            }
        }
        for key in unused {
            self.store.remove(&key);
        }
        Ok(())
    }

    /// Adds a scene and returns its index. See [`SceneInit`].
    pub fn add_scene(&mut self, name: &str, init: SceneInit) -> Result<usize, Error> {
        if self.scenes.iter().any(|s| s == name) {
            return Err(Error::InvalidInput(format!("scene {name:?} exists already")));
        }
        let new = self.scenes.len();
        match init {
            SceneInit::FromScene(from) => {
                if from >= new {
                    return Err(no_scene(from));
                }
                self.store.copy_scene(from, new)?;
            }
            SceneInit::Fresh { seed } => {
                let template = MultiSceneNet::new(
                    self.config.clone(),
                    &["template"],
                    seed,
                    self.store.device(),
                )?;
                for (key, p) in template.store.iter().filter(|(k, _)| k.scene == Some(0)) {
                    let shared = self.store.get(&Key::shared(&key.name));
                    let value = match shared {
                        Some(s) if p.role == Role::Scene => s.var.as_tensor().copy()?,
                        _ => p.var.as_tensor().copy()?,
                    };
                    self.store.insert(Key::scene(new, &key.name), value, p.role, p.decay)?;
                }
            }
        }
        self.scenes.push(name.to_string());
        Ok(new)
    }
}

fn no_scene(scene: usize) -> Error {
    Error::InvalidInput(format!("the network has no scene {scene}"))
}
