//! A buffer of frozen backbone features, one row per valid cell, for training a scene's
//! head on many cells from many views at once (ACE's training buffer).
//!
//! With the whole backbone frozen, a cell's feature is a fixed function of the image, so it
//! is computed once per augmented view instead of once per training step. A training step
//! then draws thousands of cells from hundreds of views: gradients are far less correlated
//! than a batch of four frames, and a step costs only the head (1x1 convs). The head treats
//! a batch of cells as one image of 1 x n pixels, so its BatchNorm sees cell statistics,
//! exactly the per-cell statistics it sees in a whole frame.

use std::ops::ControlFlow;
use std::time::Instant;

use candle_core::Tensor;
use rand::Rng;
use rand_chacha::ChaCha8Rng;

use crate::Error;
use crate::net::data::{Batch, SampleSource};
use crate::net::model::MultiSceneNet;

/// Valid cells' features and ground-truth coordinates, cell-major.
pub struct FeatureBuffer {
    channels: usize,
    /// `len * channels` features.
    features: Vec<f32>,
    /// `len * 3` world coordinates (metres).
    coords: Vec<f32>,
}

impl FeatureBuffer {
    /// Runs the whole backbone of `scene` (eval mode) on `views` samples drawn from
    /// `source`, `batch` at a time, and keeps the valid cells; fewer views if `deadline`
    /// passes first (the views done by then, at least one batch). `on_view(done)` is called
    /// after each batch and may stop the build (cancellation) the same way.
    #[allow(clippy::too_many_arguments)]
    pub fn build(
        net: &MultiSceneNet,
        scene: usize,
        source: &mut dyn SampleSource,
        views: usize,
        batch: usize,
        deadline: Option<Instant>,
        rng: &mut ChaCha8Rng,
        mut on_view: impl FnMut(usize) -> ControlFlow<()>,
    ) -> Result<Self, Error> {
        let mut buffer = FeatureBuffer::new(net.config().feature_channels());
        let units = net.backbone().units();
        let mut done = 0;
        while done < views && (done == 0 || deadline.is_none_or(|d| Instant::now() < d)) {
            let n = batch.max(1).min(views - done);
            let b = Batch::draw(source, n, rng)?;
            let features = net.forward_units(&b.image, scene, 0..units, false)?;
            buffer.push(&features, &b.coords, &b.mask)?;
            done += n;
            if on_view(done).is_break() {
                break;
            }
        }
        if buffer.is_empty() {
            return Err(Error::InvalidInput("no valid ground-truth cell in the views".into()));
        }
        Ok(buffer)
    }

    /// An empty buffer for features of `channels` channels.
    pub fn new(channels: usize) -> Self {
        FeatureBuffer { channels, features: Vec::new(), coords: Vec::new() }
    }

    /// Appends the valid cells of features [B, C, h, w], coords [B, 3, h, w], mask [B, 1, h, w].
    pub fn push(&mut self, features: &Tensor, coords: &Tensor, mask: &Tensor) -> Result<(), Error> {
        let (b, c, h, w) = features.dims4()?;
        if c != self.channels {
            return Err(Error::InvalidInput(format!(
                "features have {c} channels, the buffer {}",
                self.channels
            )));
        }
        let cells = h * w;
        let f = features.flatten_all()?.to_vec1::<f32>()?;
        let x = coords.flatten_all()?.to_vec1::<f32>()?;
        let m = mask.flatten_all()?.to_vec1::<f32>()?;
        for image in 0..b {
            for cell in 0..cells {
                if m[image * cells + cell] <= 0.0 {
                    continue;
                }
                let fbase = image * c * cells + cell;
                self.features.extend((0..c).map(|ch| f[fbase + ch * cells]));
                let xbase = image * 3 * cells + cell;
                self.coords.extend((0..3).map(|axis| x[xbase + axis * cells]));
            }
        }
        Ok(())
    }

    /// Number of cells held.
    pub fn len(&self) -> usize {
        self.coords.len() / 3
    }

    pub fn is_empty(&self) -> bool {
        self.coords.is_empty()
    }

    pub fn channels(&self) -> usize {
        self.channels
    }

    /// Every cell's features, `channels()` values per cell.
    pub fn features(&self) -> &[f32] {
        &self.features
    }

    /// Every cell's ground-truth world coordinate, 3 values per cell.
    pub fn coords(&self) -> &[f32] {
        &self.coords
    }

    /// `n` cells drawn uniformly with replacement, as (features [1, C, 1, n], coordinates
    /// [1, 3, 1, n], mask [1, 1, 1, n] of ones): the shapes the head and the loss take.
    pub fn draw(
        &self,
        n: usize,
        rng: &mut ChaCha8Rng,
        device: &candle_core::Device,
    ) -> Result<(Tensor, Tensor, Tensor), Error> {
        let c = self.channels;
        let (mut features, mut coords) = (vec![0f32; c * n], vec![0f32; 3 * n]);
        for j in 0..n {
            let i = rng.random_range(0..self.len());
            for (ch, &v) in self.features[i * c..(i + 1) * c].iter().enumerate() {
                features[ch * n + j] = v;
            }
            for axis in 0..3 {
                coords[axis * n + j] = self.coords[i * 3 + axis];
            }
        }
        Ok((
            Tensor::from_vec(features, (1, c, 1, n), device)?,
            Tensor::from_vec(coords, (1, 3, 1, n), device)?,
            Tensor::ones((1, 1, 1, n), candle_core::DType::F32, device)?,
        ))
    }
}
