//! AdamW with decoupled weight decay applied only to tensors flagged for it (conv and
//! linear weights; never BN, biases or scores), and state that is saved and restored with a
//! checkpoint. candle-nn's AdamW decays every tensor and keeps its state private.

use std::collections::BTreeMap;

use candle_core::Tensor;
use serde::{Deserialize, Serialize};

use crate::Error;
use crate::net::params::{Key, Param};

#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct AdamWConfig {
    pub beta1: f64,
    pub beta2: f64,
    pub eps: f64,
    pub weight_decay: f64,
}

impl Default for AdamWConfig {
    fn default() -> Self {
        AdamWConfig { beta1: 0.9, beta2: 0.999, eps: 1e-8, weight_decay: 0.05 }
    }
}

/// First and second moments of one tensor and its own step count (a scene added later
/// starts its bias correction afresh).
#[derive(Debug, Clone)]
pub struct Moments {
    pub m: Tensor,
    pub v: Tensor,
    pub t: u64,
}

#[derive(Debug, Clone)]
pub struct AdamW {
    pub config: AdamWConfig,
    pub state: BTreeMap<Key, Moments>,
}

impl AdamW {
    pub fn new(config: AdamWConfig) -> Self {
        AdamW { config, state: BTreeMap::new() }
    }

    /// One AdamW step of `param` with gradient `grad` at rate `lr`.
    pub fn update(
        &mut self,
        key: &Key,
        param: &Param,
        grad: &Tensor,
        lr: f64,
    ) -> Result<(), Error> {
        let c = self.config;
        let value = param.var.as_tensor();
        if grad.dims() != value.dims() {
            return Err(Error::InvalidInput(format!(
                "gradient of {key} has shape {:?}, the tensor {:?}",
                grad.dims(),
                value.dims()
            )));
        }
        let entry = match self.state.remove(key) {
            Some(s) => s,
            None => Moments { m: value.zeros_like()?, v: value.zeros_like()?, t: 0 },
        };
        let t = entry.t + 1;
        let m = ((entry.m * c.beta1)? + (grad * (1.0 - c.beta1))?)?;
        let v = ((entry.v * c.beta2)? + (grad.sqr()? * (1.0 - c.beta2))?)?;
        let m_hat_scale = 1.0 / (1.0 - c.beta1.powi(t as i32));
        let v_hat_scale = 1.0 / (1.0 - c.beta2.powi(t as i32));
        let step =
            (m.affine(m_hat_scale, 0.0)? / ((v.affine(v_hat_scale, 0.0)?.sqrt()? + c.eps)?))?;
        let decayed =
            if param.decay { (value * (1.0 - lr * c.weight_decay))? } else { value.clone() };
        param.var.set(&(decayed - (step * lr)?)?)?;
        self.state.insert(key.clone(), Moments { m, v, t });
        Ok(())
    }

    /// Forgets the state of tensors for which `keep` is false.
    pub fn retain(&mut self, keep: impl Fn(&Key) -> bool) {
        self.state.retain(|k, _| keep(k));
    }
}
