//! BatchNorm with per-scene running statistics and affine parameters that are shared,
//! per scene or chosen by a score (the paper's EXP1/EXP3/EXP2).

use candle_core::{IndexOp, Tensor};

use crate::Error;
use crate::net::batch_norm_op::{batch_norm, batch_stats};
use crate::net::params::{Init, Key, ParamStore, Role, Slot};
use crate::net::shared_conv::{Placement, register};

pub const EPS: f64 = 1e-5;
const MOMENTUM: f64 = 0.1;

#[derive(Debug, Clone)]
pub struct BatchNorm {
    pub slot: Slot,
    mean: String,
    var: String,
}

impl BatchNorm {
    pub fn new(
        store: &mut ParamStore,
        name: &str,
        channels: usize,
        placement: Placement,
        scenes: usize,
    ) -> Result<Self, Error> {
        let c = [channels];
        let slot = register(
            store,
            name,
            &[("gamma", &c, Init::Const(1.0), false), ("beta", &c, Init::Const(0.0), false)],
            placement,
            scenes,
        )?;
        let bn = BatchNorm {
            slot,
            mean: format!("{name}.running_mean"),
            var: format!("{name}.running_var"),
        };
        for scene in 0..scenes {
            bn.add_stats(store, scene, channels)?;
        }
        Ok(bn)
    }

    /// Fresh running statistics for a scene (mean 0, variance 1).
    pub fn add_stats(
        &self,
        store: &mut ParamStore,
        scene: usize,
        channels: usize,
    ) -> Result<(), Error> {
        store.init(
            Key::scene(scene, &self.mean),
            &[channels],
            Init::Const(0.0),
            Role::Stat,
            false,
        )?;
        store.init(Key::scene(scene, &self.var), &[channels], Init::Const(1.0), Role::Stat, false)
    }

    /// Per-channel (scale, shift) of the eval-mode transform y = x * scale + shift.
    pub fn folded(&self, store: &ParamStore, scene: usize) -> Result<(Tensor, Tensor), Error> {
        let p = store.select(&self.slot, scene)?;
        let mean = store.tensor(&Key::scene(scene, &self.mean))?;
        let var = store.tensor(&Key::scene(scene, &self.var))?;
        let scale = p[0].div(&(var + EPS)?.sqrt()?)?;
        let shift = p[1].sub(&mean.mul(&scale)?)?;
        Ok((scale, shift))
    }

    /// In train mode, normalises with batch statistics and updates the scene's running
    /// statistics in place (unbiased variance, momentum 0.1, as PyTorch). A ReLU follows
    /// when `relu` (fused into the normalisation in train mode).
    pub fn forward(
        &self,
        store: &ParamStore,
        scene: usize,
        x: &Tensor,
        train: bool,
        relu: bool,
    ) -> Result<Tensor, Error> {
        let c = x.dim(1)?;
        let bshape = (1, c, 1, 1);
        if !train {
            let (scale, shift) = self.folded(store, scene)?;
            let y =
                x.broadcast_mul(&scale.reshape(bshape)?)?.broadcast_add(&shift.reshape(bshape)?)?;
            return Ok(if relu { y.relu()? } else { y });
        }
        let p = store.select(&self.slot, scene)?;
        let n = x.elem_count() / c;
        let stats = batch_stats(x)?;
        let y = batch_norm(x, &stats, &p[0], &p[1], EPS, relu)?;
        let (mean, var) = (stats.i(0)?, stats.i(1)?);
        let running_mean =
            store.get(&Key::scene(scene, &self.mean)).ok_or_else(|| missing(&self.mean))?;
        let running_var =
            store.get(&Key::scene(scene, &self.var)).ok_or_else(|| missing(&self.var))?;
        let unbiased = (var * (n as f64 / (n.max(2) - 1) as f64))?;
        let m = running_mean.var.as_tensor();
        running_mean.var.set(&((m * (1.0 - MOMENTUM))? + (mean * MOMENTUM)?)?)?;
        let v = running_var.var.as_tensor();
        running_var.var.set(&((v * (1.0 - MOMENTUM))? + (unbiased * MOMENTUM)?)?)?;
        Ok(y)
    }
}

fn missing(name: &str) -> Error {
    Error::InvalidInput(format!("network has no running statistic {name} for this scene"))
}
