//! The training data interface: what the network needs from a dataset, nothing more.
//!
//! A [`SampleSource`] yields training samples of one scene. Augmentation belongs to the data
//! side (it must transform image and coordinate grid together); [`Augmented`] is the hook.

use candle_core::Tensor;
use rand_chacha::ChaCha8Rng;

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

/// Wraps a source with an augmentation applied to every sample.
pub struct Augmented<S> {
    pub inner: S,
    #[allow(clippy::type_complexity)]
    pub augment: Box<dyn Fn(Sample, &mut ChaCha8Rng) -> Result<Sample, Error> + Send>,
}

impl<S: SampleSource> SampleSource for Augmented<S> {
    fn sample(&mut self, rng: &mut ChaCha8Rng) -> Result<Sample, Error> {
        let s = self.inner.sample(rng)?;
        (self.augment)(s, rng)
    }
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
