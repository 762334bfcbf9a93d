//! Task-specific squeeze-and-excitation attention (TSAM): global average pool, C -> r -> C
//! with ReLU and sigmoid, channel-wise rescaling. Every scene has its own copy.

use candle_core::Tensor;

use crate::Error;
use crate::net::params::{Init, Key, ParamStore, Role};

#[derive(Debug, Clone)]
pub struct SqueezeExcite {
    name: String,
    channels: usize,
    width: usize,
}

impl SqueezeExcite {
    pub fn new(
        store: &mut ParamStore,
        name: &str,
        channels: usize,
        width: usize,
        scenes: usize,
    ) -> Result<Self, Error> {
        let se = SqueezeExcite { name: name.to_string(), channels, width };
        for scene in 0..scenes {
            se.add_scene(store, scene)?;
        }
        Ok(se)
    }

    /// Fresh parameters for a scene, initialised as PyTorch's Linear.
    pub fn add_scene(&self, store: &mut ParamStore, scene: usize) -> Result<(), Error> {
        let (c, r) = (self.channels, self.width);
        let b1 = 1.0 / (c as f32).sqrt();
        let b2 = 1.0 / (r as f32).sqrt();
        let key = |t: &str| Key::scene(scene, &format!("{}.{t}", self.name));
        store.init(key("fc1.w"), &[r, c], Init::Uniform(-b1, b1), Role::Scene, true)?;
        store.init(key("fc1.b"), &[r], Init::Uniform(-b1, b1), Role::Scene, false)?;
        store.init(key("fc2.w"), &[c, r], Init::Uniform(-b2, b2), Role::Scene, true)?;
        store.init(key("fc2.b"), &[c], Init::Uniform(-b2, b2), Role::Scene, false)
    }

    /// The per-channel gates [B, C, 1, 1] for `x` [B, C, H, W].
    pub fn gates(&self, store: &ParamStore, scene: usize, x: &Tensor) -> Result<Tensor, Error> {
        let get = |t: &str| store.tensor(&Key::scene(scene, &format!("{}.{t}", self.name)));
        let (b, c, _, _) = x.dims4()?;
        let pooled = x.mean_keepdim((2, 3))?.reshape((b, c))?;
        let h = pooled.matmul(&get("fc1.w")?.t()?)?.broadcast_add(&get("fc1.b")?)?.relu()?;
        let g = h.matmul(&get("fc2.w")?.t()?)?.broadcast_add(&get("fc2.b")?)?;
        Ok(candle_nn::ops::sigmoid(&g)?.reshape((b, c, 1, 1))?)
    }

    pub fn name(&self) -> &str {
        &self.name
    }
}
