//! The training data interface: what the network needs from a dataset, nothing more.
//!
//! A [`SampleSource`] yields training samples of one scene. Augmentation belongs to the data
//! side (it must transform image and coordinate grid together): [`FrameSource`] draws
//! augmented samples from a dataset's frames.

use candle_core::{Device, Tensor};
use rand::Rng;
use rand_chacha::ChaCha8Rng;

use crate::dataset::{Augmentation, AugmentationRanges, Frame, NovelViews, TrainingSample};

use crate::Error;

/// One training frame at network resolution.
#[derive(Debug, Clone)]
pub struct Sample {
    /// [3, H, W] RGB normalised as x/255*2-1.
    pub image: Tensor,
    /// [3, H/8, W/8] ground-truth scene coordinates (metres, world frame) at the cell
    /// centres u = 8x+4, v = 8y+4.
    pub coords: Tensor,
    /// [1, H/8, W/8] 1 where the coordinate is valid, else 0.
    pub mask: Tensor,
}

/// A stream of training samples for one scene.
pub trait SampleSource: Send {
    fn sample(&mut self, rng: &mut ChaCha8Rng) -> Result<Sample, Error>;
}

/// A batch stacked from samples.
#[derive(Debug, Clone)]
pub struct Batch {
    pub image: Tensor,
    pub coords: Tensor,
    pub mask: Tensor,
}

impl Batch {
    pub fn stack(samples: &[Sample]) -> Result<Batch, Error> {
        if samples.is_empty() {
            return Err(Error::InvalidInput("a batch needs at least one sample".into()));
        }
        let stack = |f: fn(&Sample) -> &Tensor| -> Result<Tensor, Error> {
            Ok(Tensor::stack(&samples.iter().map(f).collect::<Vec<_>>(), 0)?)
        };
        Ok(Batch {
            image: stack(|s| &s.image)?,
            coords: stack(|s| &s.coords)?,
            mask: stack(|s| &s.mask)?,
        })
    }

    pub fn draw(
        source: &mut dyn SampleSource,
        n: usize,
        rng: &mut ChaCha8Rng,
    ) -> Result<Batch, Error> {
        let samples = (0..n).map(|_| source.sample(rng)).collect::<Result<Vec<_>, _>>()?;
        Batch::stack(&samples)
    }
}

/// Training samples drawn uniformly from a dataset's frames, resampled to the network's input
/// size with a fresh random augmentation each time (image, intrinsics and ground truth move
/// together; see [`crate::dataset::augment`]). Frames are decoded on every draw: a few
/// milliseconds, small beside a training step, and memory stays flat for large scenes.
pub struct FrameSource {
    frames: Vec<Frame>,
    size: (usize, usize),
    augmentation: Option<AugmentationRanges>,
    device: Device,
}

impl FrameSource {
    /// `size` is (width, height) of the network input; `augmentation: None` draws frames as
    /// they are (held-out evaluation).
    pub fn new(
        frames: Vec<Frame>,
        size: (usize, usize),
        augmentation: Option<AugmentationRanges>,
        device: &Device,
    ) -> Result<Self, Error> {
        if frames.is_empty() {
            return Err(Error::InvalidInput("a training source needs at least one frame".into()));
        }
        Ok(FrameSource { frames, size, augmentation, device: device.clone() })
    }

    pub fn frames(&self) -> &[Frame] {
        &self.frames
    }

    /// The sample of frame `index` without augmentation.
    pub fn sample_at(&self, index: usize) -> Result<Sample, Error> {
        self.draw(index, &Augmentation::NONE)
    }

    fn draw(&self, index: usize, augmentation: &Augmentation) -> Result<Sample, Error> {
        let (width, height) = self.size;
        let sample = self.frames[index].training_sample(width, height, augmentation)?;
        to_sample(&sample, &self.device)
    }
}

impl SampleSource for FrameSource {
    fn sample(&mut self, rng: &mut ChaCha8Rng) -> Result<Sample, Error> {
        let index = rng.random_range(0..self.frames.len());
        let augmentation = match &self.augmentation {
            Some(ranges) => Augmentation::random(rng, ranges, self.size.0, self.size.1),
            None => Augmentation::NONE,
        };
        self.draw(index, &augmentation)
    }
}

/// Virtual cameras drawn for one novel view before an augmented frame is taken instead.
const NOVEL_VIEW_ATTEMPTS: usize = 8;

/// Samples of which a share are views rendered from virtual cameras near the training frames
/// ([`NovelViews`]), the rest augmented frames of a [`FrameSource`].
pub struct MixedSource {
    frames: FrameSource,
    novel: NovelViews,
    share: f64,
}

impl MixedSource {
    /// `share` of the samples (in [0, 1]) are novel views.
    pub fn new(frames: FrameSource, novel: NovelViews, share: f64) -> Result<Self, Error> {
        Self::check_share(share)?;
        Ok(MixedSource { frames, novel, share })
    }

    /// Refuses a share of novel views outside [0, 1] (NaN included); callers that load the
    /// views first check before loading.
    pub fn check_share(share: f64) -> Result<(), Error> {
        if !(0.0..=1.0).contains(&share) {
            return Err(Error::InvalidInput(format!(
                "the share of novel views must lie in [0, 1], not {share}"
            )));
        }
        Ok(())
    }
}

impl SampleSource for MixedSource {
    fn sample(&mut self, rng: &mut ChaCha8Rng) -> Result<Sample, Error> {
        if rng.random_bool(self.share) {
            for _ in 0..NOVEL_VIEW_ATTEMPTS {
                if let Some(sample) = self.novel.random(rng) {
                    return to_sample(&sample, &self.frames.device);
                }
            }
        }
        self.frames.sample(rng)
    }
}

/// Converts a framework-free training sample into tensors.
pub fn to_sample(sample: &TrainingSample, device: &Device) -> Result<Sample, Error> {
    let image = &sample.image;
    let grid = &sample.coords;
    let cells = grid.width * grid.height;
    let mut coords = vec![0f32; 3 * cells];
    for (i, c) in grid.coords.iter().enumerate() {
        for axis in 0..3 {
            coords[axis * cells + i] = c[axis];
        }
    }
    let mask: Vec<f32> = grid.valid.iter().map(|&v| if v { 1.0 } else { 0.0 }).collect();
    Ok(Sample {
        image: Tensor::from_slice(&image.data, (3, image.height, image.width), device)?,
        coords: Tensor::from_vec(coords, (3, grid.height, grid.width), device)?,
        mask: Tensor::from_vec(mask, (1, grid.height, grid.width), device)?,
    })
}

/// Mean of the valid coordinates over `n` samples: a scene's centre.
pub fn mean_coordinate(
    source: &mut dyn SampleSource,
    n: usize,
    rng: &mut ChaCha8Rng,
) -> Result<[f32; 3], Error> {
    let mut sum = [0f64; 3];
    let mut count = 0f64;
    for _ in 0..n {
        let s = source.sample(rng)?;
        let m = s.mask.flatten_all()?.to_vec1::<f32>()?;
        let c = s.coords.reshape((3, m.len()))?.to_vec2::<f32>()?;
        for (i, &valid) in m.iter().enumerate() {
            if valid > 0.0 {
                for (axis, total) in sum.iter_mut().enumerate() {
                    *total += f64::from(c[axis][i]);
                }
                count += 1.0;
            }
        }
    }
    if count == 0.0 {
        return Err(Error::InvalidInput("no valid coordinate in the samples".into()));
    }
    Ok(sum.map(|v| (v / count) as f32))
}
