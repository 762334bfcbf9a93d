//! A tiny synthetic scene for the network tests: a textured wall at z = `depth` seen by
//! cameras translated in its plane, with analytic scene coordinates.

use candle_core::{Device, Tensor};
use ofvl_model::Error;
use ofvl_model::net::data::{Sample, SampleSource};
use rand::Rng;
use rand_chacha::ChaCha8Rng;

/// Smooth, position-unique colours in [-1, 1].
fn texture(x: f32, y: f32, phase: f32) -> [f32; 3] {
    [(0.8 * x + phase).tanh(), (0.8 * y - phase).tanh(), (3.0 * x + 2.0 * y + phase).sin()]
}

/// One view: camera at (tx, ty, 0) looking down +z, focal `f` pixels.
pub fn view(h: usize, w: usize, tx: f32, ty: f32, depth: f32, phase: f32) -> Sample {
    let f = w as f32;
    let (cx, cy) = (w as f32 / 2.0, h as f32 / 2.0);
    let world = |u: f32, v: f32| (tx + (u - cx) / f * depth, ty + (v - cy) / f * depth);
    let mut img = vec![0f32; 3 * h * w];
    for v in 0..h {
        for u in 0..w {
            let (x, y) = world(u as f32 + 0.5, v as f32 + 0.5);
            let c = texture(x, y, phase);
            for ch in 0..3 {
                img[ch * h * w + v * w + u] = c[ch];
            }
        }
    }
    let (gh, gw) = (h / 8, w / 8);
    let mut coords = vec![0f32; 3 * gh * gw];
    for gy in 0..gh {
        for gx in 0..gw {
            let (x, y) = world((8 * gx + 4) as f32, (8 * gy + 4) as f32);
            let i = gy * gw + gx;
            coords[i] = x;
            coords[gh * gw + i] = y;
            coords[2 * gh * gw + i] = depth;
        }
    }
    let d = Device::Cpu;
    Sample {
        image: Tensor::from_vec(img, (3, h, w), &d).unwrap(),
        coords: Tensor::from_vec(coords, (3, gh, gw), &d).unwrap(),
        mask: Tensor::ones((1, gh, gw), candle_core::DType::F32, &d).unwrap(),
    }
}

/// A fixed set of views, sampled uniformly.
pub struct Views(pub Vec<Sample>);

impl Views {
    /// `n` views of a wall with texture `phase`, cameras spread over a 0.6 m square.
    pub fn wall(h: usize, w: usize, n: usize, phase: f32) -> Self {
        Views(
            (0..n)
                .map(|i| {
                    let a = i as f32 / n as f32;
                    view(h, w, 0.6 * a - 0.3, 0.3 * (a * 7.0).sin(), 2.0, phase)
                })
                .collect(),
        )
    }
}

impl SampleSource for Views {
    fn sample(&mut self, rng: &mut ChaCha8Rng) -> Result<Sample, Error> {
        Ok(self.0[rng.random_range(0..self.0.len())].clone())
    }
}
