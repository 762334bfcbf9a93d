//! The backbone: a stride-2 stem conv-BN-ReLU (no max-pool) and four residual stages,
//! output stride 8. It runs in *units* (the stem, then each block) so that a caller can run
//! a prefix once (frozen layers) and train on the rest.

use candle_core::Tensor;

use crate::Error;
use crate::net::block::{Block, BlockPlan, ConvBn, placements};
use crate::net::config::NetConfig;
use crate::net::params::ParamStore;

/// The blocks of a configuration in order.
pub fn plan(config: &NetConfig) -> Vec<BlockPlan> {
    let mut blocks = Vec::new();
    let mut cin = config.stem_channels;
    for (stage, ((&w, &d), &s)) in
        config.widths.iter().zip(&config.depths).zip(&config.strides).enumerate()
    {
        let cout = w * config.block.expansion();
        for index in 0..d {
            let stride = if index == 0 { s } else { 1 };
            blocks.push(BlockPlan {
                stage,
                index,
                in_channels: cin,
                width: w,
                out_channels: cout,
                stride,
            });
            cin = cout;
        }
    }
    blocks
}

#[derive(Debug, Clone)]
pub struct Backbone {
    pub stem: ConvBn,
    pub blocks: Vec<Block>,
}

impl Backbone {
    pub fn new(store: &mut ParamStore, config: &NetConfig, scenes: usize) -> Result<Self, Error> {
        let shape = (3, config.stem_channels, config.stem_kernel, 2);
        let stem = ConvBn::new(store, "backbone.stem", shape, placements(config.sharing), scenes)?;
        let blocks = plan(config)
            .into_iter()
            .map(|p| Block::new(store, config, p, scenes))
            .collect::<Result<Vec<_>, _>>()?;
        Ok(Backbone { stem, blocks })
    }

    /// Number of units: the stem plus every block.
    pub fn units(&self) -> usize {
        1 + self.blocks.len()
    }

    /// Runs units `range` (0 is the stem) on `x`.
    pub fn forward_units(
        &self,
        store: &ParamStore,
        scene: usize,
        x: &Tensor,
        range: std::ops::Range<usize>,
        train: bool,
    ) -> Result<Tensor, Error> {
        let mut y = x.clone();
        for unit in range {
            y = match unit {
                0 => self.stem.forward(store, scene, &y, train, true)?,
                i => self.blocks[i - 1].forward(store, scene, &y, train)?,
            };
        }
        Ok(y)
    }
}
