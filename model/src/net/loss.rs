//! Losses: the uncertainty-weighted scene-coordinate loss and the score penalty.
//!
//! Scene-coordinate loss (KFNet, the paper's eq.), with the *unsquared* distance as in the
//! authors' code: mean over valid cells of 3 log(sigma) + ||d - d^|| / (2 sigma^2).
//! Unsquared, because early in training errors are metres and a squared error with
//! sigma < 1 m gives gradients that grow with the error; the unsquared one is bounded per cell
//! (an L1-like robust loss, as DSAC*'s and the yardstick's). Its minimiser for a fixed error
//! e is sigma = sqrt(e / 3).

use candle_core::{DType, Tensor};

use crate::Error;

/// Added under the square root of the distance, so its gradient stays finite at zero.
const DIST_EPS: f64 = 1e-8;

/// Per-batch loss terms.
#[derive(Debug, Clone)]
pub struct CoordLoss {
    /// The scalar loss to differentiate.
    pub loss: Tensor,
    /// Mean distance (metres) over valid cells, for reporting.
    pub mean_error: f32,
    /// Number of valid cells.
    pub cells: usize,
}

/// `pred`, `gt`: [B, 3, h, w]; `sigma`, `mask`: [B, 1, h, w] (mask 1 = valid).
pub fn coord_loss(
    pred: &Tensor,
    sigma: &Tensor,
    gt: &Tensor,
    mask: &Tensor,
) -> Result<CoordLoss, Error> {
    if pred.dims() != gt.dims() || sigma.dims() != mask.dims() {
        return Err(Error::InvalidInput(format!(
            "loss shapes differ: prediction {:?} vs target {:?}, sigma {:?} vs mask {:?}",
            pred.dims(),
            gt.dims(),
            sigma.dims(),
            mask.dims()
        )));
    }
    let mask = mask.to_dtype(DType::F32)?;
    let cells = mask.sum_all()?.to_scalar::<f32>()?;
    let denom = f64::from(cells.max(1.0));
    let dist = ((pred - gt)?.sqr()?.sum_keepdim(1)? + DIST_EPS)?.sqrt()?;
    let per_cell = ((sigma.log()? * 3.0)? + dist.div(&(sigma.sqr()? * 2.0)?)?)?;
    let loss = (per_cell.mul(&mask)?.sum_all()? / denom)?;
    let mean_error = (dist.detach().mul(&mask)?.sum_all()? / denom)?.to_scalar::<f32>()?;
    Ok(CoordLoss { loss, mean_error, cells: cells as usize })
}

/// The penalty beta * mean|s| and its gradient beta * sign(s) / K for each score.
pub fn penalty(scores: &[f32], beta: f64) -> (f64, Vec<f64>) {
    if scores.is_empty() {
        return (0.0, Vec::new());
    }
    let k = scores.len() as f64;
    let value = beta * scores.iter().map(|s| f64::from(s.abs())).sum::<f64>() / k;
    let grads =
        scores.iter().map(|&s| beta * f64::from(s.signum()) * f64::from(s != 0.0) / k).collect();
    (value, grads)
}
