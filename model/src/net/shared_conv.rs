//! The layer-adaptive convolution: a shared weight w, a task-specific weight w~ per scene and
//! one score s shared by all scenes; Theta(s) picks w~ when s >= lambda, else w.
//!
//! The forward pass only *selects* a tensor (no arithmetic on the weights), so the gradient
//! candle computes for the selected tensor is dL/dw_bar. The straight-through gradient of the
//! score is then derived from it by the trainer ([`score_gradient`]): with
//! w_bar = Theta(s) w + (1 - Theta(s)) w~ and dTheta/ds := -1 (the step *decreases* in s),
//! dL/ds = <dL/dw_bar, w~ - w>. Raising s lowers the loss exactly when moving from w towards
//! w~ does, so the penalty (pulling s to 0) and the task loss compete in the intended way.

use candle_core::Tensor;

use crate::Error;
use crate::net::conv::conv2d;
use crate::net::params::{Init, Key, ParamStore, Role, Slot};

/// Where a layer's parameters live.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Placement {
    /// One copy for all scenes.
    Shared,
    /// A shared and a per-scene copy, chosen by a score.
    Scored,
    /// Per scene only.
    Scene,
}

/// Registers the tensors of one slot: the shared version (initialised by `init`), a copy per
/// scene (so all scenes start from the same point) and, for scored layers, a score drawn
/// uniformly from [0, 1) as in the authors' code.
pub fn register(
    store: &mut ParamStore,
    name: &str,
    tensors: &[(&str, &[usize], Init, bool)],
    placement: Placement,
    scenes: usize,
) -> Result<Slot, Error> {
    let slot = Slot {
        name: name.to_string(),
        tensors: tensors.iter().map(|(t, ..)| format!("{name}.{t}")).collect(),
    };
    for (full, (_, shape, init, decay)) in slot.tensors.iter().zip(tensors) {
        let value = store.sample(shape, *init)?;
        if placement != Placement::Scene {
            store.insert(Key::shared(full), value.clone(), Role::Shared, *decay)?;
        }
        if placement != Placement::Shared {
            for scene in 0..scenes {
                store.insert(Key::scene(scene, full), value.copy()?, Role::Scene, *decay)?;
            }
        }
    }
    if placement == Placement::Scored {
        store.init(
            Key::shared(&slot.score_name()),
            &[1],
            Init::Uniform(0.0, 1.0),
            Role::Score,
            false,
        )?;
    }
    store.register_slot(slot.clone());
    Ok(slot)
}

/// A bias-free convolution whose weight is chosen per scene (see the module doc).
#[derive(Debug, Clone)]
pub struct AdaptiveConv {
    pub slot: Slot,
    stride: usize,
    padding: usize,
}

impl AdaptiveConv {
    /// Kaiming-normal (fan-out) initialisation, as torchvision's ResNet.
    #[allow(clippy::too_many_arguments)]
    pub fn new(
        store: &mut ParamStore,
        name: &str,
        cin: usize,
        cout: usize,
        kernel: usize,
        stride: usize,
        placement: Placement,
        scenes: usize,
    ) -> Result<Self, Error> {
        let std = (2.0 / (cout * kernel * kernel) as f32).sqrt();
        let shape = [cout, cin, kernel, kernel];
        let slot =
            register(store, name, &[("w", &shape, Init::Normal(std), true)], placement, scenes)?;
        Ok(AdaptiveConv { slot, stride, padding: kernel / 2 })
    }

    pub fn forward(&self, store: &ParamStore, scene: usize, x: &Tensor) -> Result<Tensor, Error> {
        let w = store.select(&self.slot, scene)?;
        Ok(conv2d(x, &w[0], self.stride, self.padding)?)
    }

    pub fn stride(&self) -> usize {
        self.stride
    }

    pub fn padding(&self) -> usize {
        self.padding
    }
}

/// Straight-through gradient of a slot's score from one scene: sum over the slot's tensors
/// of <dL/dw_bar, w~ - w> (dTheta/ds = -1; see the module doc).
pub fn score_gradient(
    grads_of_selected: &[Tensor],
    specific: &[Tensor],
    shared: &[Tensor],
) -> Result<f64, Error> {
    let mut total = 0.0;
    for ((g, ws), w) in grads_of_selected.iter().zip(specific).zip(shared) {
        total += g.mul(&ws.sub(w)?)?.sum_all()?.to_scalar::<f32>()? as f64;
    }
    Ok(total)
}
