//! Train-mode BatchNorm as fused CPU passes over channel planes (f32, NCHW).
//!
//! Composed from candle ops, batch statistics are reductions over dims (0, 2, 3), which
//! candle 0.11.1 runs as a strided gather, and the backward of the seven ops involved adds
//! further such reductions and temporaries: it took about a third of a training step. Here:
//! [`batch_stats`] reads `x` once per channel for mean and (biased) variance, and
//! [`batch_norm`] writes `y = (x - mean) inv gamma + beta`; its backward is the closed form
//! (mean and variance depend on `x`):
//! `dx = gamma inv (dy - mean(dy) - xhat mean(dy xhat))`, `dgamma = sum dy xhat`,
//! `dbeta = sum dy`, with one pass for the two sums and one for `dx`. A following ReLU can
//! be fused in (one tensor fewer for candle's backward to allocate and accumulate).

use candle_core::{CpuStorage, CustomOp1, CustomOp2, CustomOp3, Layout, Result, Shape, Tensor};
use candle_core::{IndexOp, bail};
use rayon::prelude::*;

use crate::net::cpu::{each_plane, planes, vector};
use crate::net::relu_grad::relu_grad;

/// Per-channel mean and biased variance of `x` [B, C, H, W], as a [2, C] tensor (no gradient).
pub fn batch_stats(x: &Tensor) -> Result<Tensor> {
    x.contiguous()?.apply_op1_no_bwd(&BatchStats)
}

/// `(x - mean) / sqrt(var + eps) * gamma + beta` per channel, with `stats` from
/// [`batch_stats`] of the same `x`, followed by a ReLU when `relu`; differentiable in `x`,
/// `gamma` and `beta`.
pub fn batch_norm(
    x: &Tensor,
    stats: &Tensor,
    gamma: &Tensor,
    beta: &Tensor,
    eps: f64,
    relu: bool,
) -> Result<Tensor> {
    let mean = stats.i(0)?.to_vec1::<f32>()?;
    let var = stats.i(1)?.to_vec1::<f32>()?;
    let inv = var.iter().map(|v| (1.0 / (f64::from(*v) + eps).sqrt()) as f32).collect();
    x.contiguous()?.apply_op3(
        &gamma.contiguous()?,
        &beta.contiguous()?,
        BatchNorm { mean, inv, relu },
    )
}

/// Per-channel sums over the batch: `f(channel, plane index)` gives one plane's part.
fn per_channel<const N: usize>(
    b: usize,
    c: usize,
    f: impl Fn(usize, usize) -> [f64; N] + Sync,
) -> Vec<[f64; N]> {
    (0..c)
        .into_par_iter()
        .map(|ch| {
            (0..b).fold([0.0; N], |mut acc, bi| {
                let part = f(ch, bi * c + ch);
                acc.iter_mut().zip(part).for_each(|(a, p)| *a += p);
                acc
            })
        })
        .collect()
}

struct BatchStats;

impl CustomOp1 for BatchStats {
    fn name(&self) -> &'static str {
        "ofvl-batch-stats"
    }

    fn cpu_fwd(&self, s: &CpuStorage, l: &Layout) -> Result<(CpuStorage, Shape)> {
        let (x, b, c, hw) = planes(s, l, self.name())?;
        let n = (b * hw) as f64;
        let plane = |p: usize| &x[p * hw..][..hw];
        let sums = per_channel(b, c, |_, p| [plane(p).iter().map(|&v| f64::from(v)).sum()]);
        let mean: Vec<f64> = sums.iter().map(|[s]| s / n).collect();
        let sq = per_channel(b, c, |ch, p| {
            [plane(p).iter().map(|&v| (f64::from(v) - mean[ch]).powi(2)).sum()]
        });
        let mut out: Vec<f32> = mean.iter().map(|&m| m as f32).collect();
        out.extend(sq.iter().map(|[s]| (s / n) as f32));
        Ok((CpuStorage::F32(out), Shape::from((2, c))))
    }
}

/// The normalisation with the batch statistics it was given, and an optional ReLU.
struct BatchNorm {
    mean: Vec<f32>,
    inv: Vec<f32>,
    relu: bool,
}

impl CustomOp3 for BatchNorm {
    fn name(&self) -> &'static str {
        "ofvl-batch-norm"
    }

    fn cpu_fwd(
        &self,
        xs: &CpuStorage,
        xl: &Layout,
        gs: &CpuStorage,
        gl: &Layout,
        bs: &CpuStorage,
        bl: &Layout,
    ) -> Result<(CpuStorage, Shape)> {
        let (x, _, c, hw) = planes(xs, xl, self.name())?;
        let (gamma, beta) = (vector(gs, gl, c, self.name())?, vector(bs, bl, c, self.name())?);
        if self.mean.len() != c {
            bail!("{}: statistics for {} channels, input has {c}", self.name(), self.mean.len())
        }
        let mut y = vec![0f32; x.len()];
        each_plane(&mut y, hw, |i, y| {
            let ch = i % c;
            let (scale, m, b) = (self.inv[ch] * gamma[ch], self.mean[ch], beta[ch]);
            let lo = if self.relu { 0.0 } else { f32::NEG_INFINITY };
            y.iter_mut().zip(&x[i * hw..]).for_each(|(y, x)| *y = ((x - m) * scale + b).max(lo));
        });
        Ok((CpuStorage::F32(y), xl.shape().clone()))
    }

    fn bwd(
        &self,
        x: &Tensor,
        gamma: &Tensor,
        beta: &Tensor,
        y: &Tensor,
        dy: &Tensor,
    ) -> Result<(Option<Tensor>, Option<Tensor>, Option<Tensor>)> {
        let dy = if self.relu { relu_grad(dy, y)? } else { dy.contiguous()? };
        let (mean, inv) = (self.mean.clone(), self.inv.clone());
        // [2, C]: sum dy, sum dy xhat.
        let sums = x.apply_op2_no_bwd(&dy, &GradSums { mean: mean.clone(), inv: inv.clone() })?;
        let dx = if x.track_op() {
            let n = (x.elem_count() / x.dim(1)?) as f32;
            let (s, g) = (sums.to_vec2::<f32>()?, gamma.to_vec1::<f32>()?);
            let op = InputGrad {
                mean,
                scale: g.iter().zip(&inv).map(|(g, i)| g * i).collect(),
                inv,
                dy_mean: s[0].iter().map(|v| v / n).collect(),
                dyx_mean: s[1].iter().map(|v| v / n).collect(),
            };
            Some(x.apply_op2_no_bwd(&dy, &op)?)
        } else {
            None
        };
        let dgamma = gamma.track_op().then(|| sums.i(1)).transpose()?;
        let dbeta = beta.track_op().then(|| sums.i(0)).transpose()?;
        Ok((dx, dgamma, dbeta))
    }
}

/// Per-channel `sum dy` and `sum dy xhat` from (x, dy).
struct GradSums {
    mean: Vec<f32>,
    inv: Vec<f32>,
}

impl CustomOp2 for GradSums {
    fn name(&self) -> &'static str {
        "ofvl-batch-norm-grad-sums"
    }

    fn cpu_fwd(
        &self,
        xs: &CpuStorage,
        xl: &Layout,
        ds: &CpuStorage,
        dl: &Layout,
    ) -> Result<(CpuStorage, Shape)> {
        let (x, b, c, hw) = planes(xs, xl, self.name())?;
        let (dy, ..) = planes(ds, dl, self.name())?;
        let sums = per_channel(b, c, |ch, p| {
            let (m, inv) = (self.mean[ch], self.inv[ch]);
            let (x, dy) = (&x[p * hw..][..hw], &dy[p * hw..][..hw]);
            let (mut s, mut sx) = (0f64, 0f64);
            for (x, d) in x.iter().zip(dy) {
                s += f64::from(*d);
                sx += f64::from(d * (x - m) * inv);
            }
            [s, sx]
        });
        let mut out: Vec<f32> = sums.iter().map(|[s, _]| *s as f32).collect();
        out.extend(sums.iter().map(|[_, sx]| *sx as f32));
        Ok((CpuStorage::F32(out), Shape::from((2, c))))
    }
}

/// `dx = gamma inv (dy - mean(dy) - xhat mean(dy xhat))` from (x, dy).
struct InputGrad {
    mean: Vec<f32>,
    inv: Vec<f32>,
    scale: Vec<f32>,
    dy_mean: Vec<f32>,
    dyx_mean: Vec<f32>,
}

impl CustomOp2 for InputGrad {
    fn name(&self) -> &'static str {
        "ofvl-batch-norm-input-grad"
    }

    fn cpu_fwd(
        &self,
        xs: &CpuStorage,
        xl: &Layout,
        ds: &CpuStorage,
        dl: &Layout,
    ) -> Result<(CpuStorage, Shape)> {
        let (x, _, c, hw) = planes(xs, xl, self.name())?;
        let (dy, ..) = planes(ds, dl, self.name())?;
        let mut dx = vec![0f32; x.len()];
        each_plane(&mut dx, hw, |i, dx| {
            let ch = i % c;
            let (m, inv, k) = (self.mean[ch], self.inv[ch], self.scale[ch]);
            let (a, bx) = (self.dy_mean[ch], self.dyx_mean[ch]);
            for ((dx, x), d) in dx.iter_mut().zip(&x[i * hw..]).zip(&dy[i * hw..]) {
                *dx = k * (d - a - (x - m) * inv * bx);
            }
        });
        Ok((CpuStorage::F32(dx), xl.shape().clone()))
    }
}
