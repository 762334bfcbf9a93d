//! The task-specific regression head: conv-BN-ReLU trunk, then two branches of
//! conv-BN-ReLU and a 1x1 conv giving 3 scene-coordinate channels (metres, relative to the
//! scene's centre) and 1 uncertainty channel (sigmoid, in metres).

use candle_core::Tensor;

use crate::Error;
use crate::net::block::ConvBn;
use crate::net::config::NetConfig;
use crate::net::conv::conv2d;
use crate::net::params::{Init, Key, ParamStore, Role};
use crate::net::shared_conv::Placement;

/// Lower bound of the predicted uncertainty (metres): keeps 1/sigma^2 in the loss finite.
pub const SIGMA_MIN: f64 = 1e-3;

/// Raw head outputs for a batch.
#[derive(Debug, Clone)]
pub struct HeadOutput {
    /// [B, 3, h, w] scene coordinates relative to the scene centre.
    pub coords: Tensor,
    /// [B, 1, h, w] uncertainty in (SIGMA_MIN, 1).
    pub sigma: Tensor,
}

/// A 1x1 (or kxk) conv with bias, per scene.
#[derive(Debug, Clone)]
pub struct OutConv {
    pub name: String,
    pub cin: usize,
    pub cout: usize,
}

impl OutConv {
    fn add_scene(
        &self,
        store: &mut ParamStore,
        scene: usize,
        weight_std: f32,
    ) -> Result<(), Error> {
        let key = |t: &str| Key::scene(scene, &format!("{}.{t}", self.name));
        store.init(
            key("w"),
            &[self.cout, self.cin, 1, 1],
            Init::Normal(weight_std),
            Role::Scene,
            true,
        )?;
        store.init(key("b"), &[self.cout], Init::Const(0.0), Role::Scene, false)
    }

    pub fn weights(&self, store: &ParamStore, scene: usize) -> Result<(Tensor, Tensor), Error> {
        let key = |t: &str| Key::scene(scene, &format!("{}.{t}", self.name));
        Ok((store.tensor(&key("w"))?, store.tensor(&key("b"))?))
    }

    fn forward(&self, store: &ParamStore, scene: usize, x: &Tensor) -> Result<Tensor, Error> {
        let (w, b) = self.weights(store, scene)?;
        Ok(conv2d(x, &w, 1, 0)?.broadcast_add(&b.reshape((1, self.cout, 1, 1))?)?)
    }
}

#[derive(Debug, Clone)]
pub struct Head {
    pub trunk: Vec<ConvBn>,
    pub coord_branch: ConvBn,
    pub coord_out: OutConv,
    pub sigma_branch: ConvBn,
    pub sigma_out: OutConv,
}

impl Head {
    pub fn new(store: &mut ParamStore, config: &NetConfig, scenes: usize) -> Result<Self, Error> {
        let at = (Placement::Scene, Placement::Scene);
        let mut cin = config.feature_channels();
        let (hk, bk) = (config.head_kernel, config.branch_kernel);
        let mut trunk = Vec::new();
        for (i, &w) in config.head_widths.iter().enumerate() {
            trunk.push(ConvBn::new(store, &format!("head.trunk{i}"), (cin, w, hk, 1), at, scenes)?);
            cin = w;
        }
        let bw = config.branch_width;
        let coord_branch = ConvBn::new(store, "head.coord.0", (cin, bw, bk, 1), at, scenes)?;
        let sigma_branch = ConvBn::new(store, "head.sigma.0", (cin, bw, bk, 1), at, scenes)?;
        let coord_out = OutConv { name: "head.coord.out".into(), cin: bw, cout: 3 };
        let sigma_out = OutConv { name: "head.sigma.out".into(), cin: bw, cout: 1 };
        let head = Head { trunk, coord_branch, coord_out, sigma_branch, sigma_out };
        for scene in 0..scenes {
            head.add_out_convs(store, scene)?;
        }
        Ok(head)
    }

    /// Fresh output convs for a scene: small weights, so predictions start near the
    /// scene's centre with sigma near 0.5 m.
    pub fn add_out_convs(&self, store: &mut ParamStore, scene: usize) -> Result<(), Error> {
        self.coord_out.add_scene(store, scene, 0.01)?;
        self.sigma_out.add_scene(store, scene, 0.01)
    }

    pub fn forward(
        &self,
        store: &ParamStore,
        scene: usize,
        x: &Tensor,
        train: bool,
    ) -> Result<HeadOutput, Error> {
        let mut y = x.clone();
        for cb in &self.trunk {
            y = cb.forward(store, scene, &y, train, true)?;
        }
        let c = self.coord_branch.forward(store, scene, &y, train, true)?;
        let coords = self.coord_out.forward(store, scene, &c)?;
        let s = self.sigma_branch.forward(store, scene, &y, train, true)?;
        let sigma = sigma_from_logit(&self.sigma_out.forward(store, scene, &s)?)?;
        Ok(HeadOutput { coords, sigma })
    }
}

/// sigma = SIGMA_MIN + (1 - SIGMA_MIN) * sigmoid(u).
pub fn sigma_from_logit(u: &Tensor) -> Result<Tensor, Error> {
    Ok(candle_nn::ops::sigmoid(u)?.affine(1.0 - SIGMA_MIN, SIGMA_MIN)?)
}
