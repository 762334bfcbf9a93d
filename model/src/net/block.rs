//! Residual blocks (BasicBlock and Bottleneck) built from adaptive convs, BN and SE.

use candle_core::Tensor;

use crate::Error;
use crate::net::batch_norm::BatchNorm;
use crate::net::config::{BlockKind, NetConfig, Sharing};
use crate::net::params::ParamStore;
use crate::net::residual::gated_residual;
use crate::net::se::SqueezeExcite;
use crate::net::shared_conv::{AdaptiveConv, Placement};

/// The shape of one block, derived from the configuration alone.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct BlockPlan {
    pub stage: usize,
    pub index: usize,
    pub in_channels: usize,
    /// Inner width (equal to the output width for basic blocks).
    pub width: usize,
    pub out_channels: usize,
    pub stride: usize,
}

impl BlockPlan {
    pub fn name(&self) -> String {
        format!("backbone.layer{}.{}", self.stage + 1, self.index)
    }

    pub fn has_downsample(&self) -> bool {
        self.stride != 1 || self.in_channels != self.out_channels
    }

    /// (in, out, kernel, stride) of each conv, the downsampling conv last.
    pub fn convs(&self, kind: BlockKind) -> Vec<(usize, usize, usize, usize)> {
        let (cin, w, cout, s) = (self.in_channels, self.width, self.out_channels, self.stride);
        let mut convs = match kind {
            BlockKind::Basic => vec![(cin, w, 3, s), (w, cout, 3, 1)],
            BlockKind::Bottleneck => vec![(cin, w, 1, 1), (w, w, 3, s), (w, cout, 1, 1)],
        };
        if self.has_downsample() {
            convs.push((cin, cout, 1, s));
        }
        convs
    }
}

/// Placements of backbone convs and BNs under a sharing mode.
pub fn placements(sharing: Sharing) -> (Placement, Placement) {
    match sharing {
        Sharing::AllShared => (Placement::Shared, Placement::Shared),
        Sharing::ScoredConvAndBn => (Placement::Scored, Placement::Scored),
        Sharing::ScoredConvSceneBn => (Placement::Scored, Placement::Scene),
    }
}

/// A conv followed by its BatchNorm.
#[derive(Debug, Clone)]
pub struct ConvBn {
    pub conv: AdaptiveConv,
    pub bn: BatchNorm,
}

impl ConvBn {
    #[allow(clippy::too_many_arguments)]
    pub fn new(
        store: &mut ParamStore,
        name: &str,
        (cin, cout, k, stride): (usize, usize, usize, usize),
        (conv_at, bn_at): (Placement, Placement),
        scenes: usize,
    ) -> Result<Self, Error> {
        let conv = AdaptiveConv::new(
            store,
            &format!("{name}.conv"),
            cin,
            cout,
            k,
            stride,
            conv_at,
            scenes,
        )?;
        let bn = BatchNorm::new(store, &format!("{name}.bn"), cout, bn_at, scenes)?;
        Ok(ConvBn { conv, bn })
    }

    /// conv, BN and, when `relu`, a ReLU.
    pub fn forward(
        &self,
        store: &ParamStore,
        scene: usize,
        x: &Tensor,
        train: bool,
        relu: bool,
    ) -> Result<Tensor, Error> {
        self.bn.forward(store, scene, &self.conv.forward(store, scene, x)?, train, relu)
    }
}

/// A residual block with optional SE before the addition.
#[derive(Debug, Clone)]
pub struct Block {
    pub plan: BlockPlan,
    /// The branch's conv-BN pairs (ReLU between them, none after the last).
    pub branch: Vec<ConvBn>,
    pub downsample: Option<ConvBn>,
    pub se: Option<SqueezeExcite>,
}

impl Block {
    pub fn new(
        store: &mut ParamStore,
        config: &NetConfig,
        plan: BlockPlan,
        scenes: usize,
    ) -> Result<Self, Error> {
        let at = placements(config.sharing);
        let name = plan.name();
        let mut convs = plan.convs(config.block);
        let downsample = if plan.has_downsample() {
            let shape = convs.pop().expect("a downsample conv");
            Some(ConvBn::new(store, &format!("{name}.downsample"), shape, at, scenes)?)
        } else {
            None
        };
        let branch = convs
            .into_iter()
            .enumerate()
            .map(|(i, shape)| ConvBn::new(store, &format!("{name}.{}", i + 1), shape, at, scenes))
            .collect::<Result<Vec<_>, _>>()?;
        let se = if config.tsam {
            let width = NetConfig::se_width(plan.out_channels);
            Some(SqueezeExcite::new(
                store,
                &format!("{name}.se"),
                plan.out_channels,
                width,
                scenes,
            )?)
        } else {
            None
        };
        Ok(Block { plan, branch, downsample, se })
    }

    pub fn forward(
        &self,
        store: &ParamStore,
        scene: usize,
        x: &Tensor,
        train: bool,
    ) -> Result<Tensor, Error> {
        let mut y = x.clone();
        for (i, cb) in self.branch.iter().enumerate() {
            y = cb.forward(store, scene, &y, train, i + 1 < self.branch.len())?;
        }
        let shortcut = match &self.downsample {
            Some(ds) => ds.forward(store, scene, x, train, false)?,
            None => x.clone(),
        };
        match &self.se {
            Some(se) => Ok(gated_residual(&y, &se.gates(store, scene, &y)?, &shortcut)?),
            None => Ok((y + shortcut)?.relu()?),
        }
    }
}
