//! The paper's gradient normalization of the shared parameters across scenes.
//!
//! For scene n at iteration i with shared gradient G_n (all shared tensors and scores as one
//! vector): r_n = |G_n,i| / |G_n,i-1|, W_n = r_n / sum_j r_j, D = sum_n W_n |G_n,i|,
//! G^_n = D G_n / |G_n|, and the update uses mean_n G^_n.
//!
//! First step (no previous norms): r_n = 1 for all n, so W_n = 1/N and D is the mean norm.
//! A scene whose previous norm was zero also gets r_n = 1; a scene whose current gradient is
//! zero contributes nothing (and its W_n is 0, so D is the scale of the others).

use candle_core::Tensor;

use crate::Error;

/// The per-scene factors c_n such that the combined gradient is sum_n c_n G_n, together with
/// the weights W_n and the common scale D (for reporting and tests).
#[derive(Debug, Clone, PartialEq)]
pub struct GradNormFactors {
    pub weights: Vec<f64>,
    pub scale: f64,
    /// c_n = D / (N |G_n|) (0 for a zero gradient).
    pub factors: Vec<f64>,
}

/// Computes the factors from the current and previous gradient norms.
pub fn factors(norms: &[f64], previous: Option<&[f64]>) -> GradNormFactors {
    let n = norms.len();
    let ratios: Vec<f64> = (0..n)
        .map(|i| match previous.map(|p| p[i]) {
            Some(prev) if prev > 0.0 => norms[i] / prev,
            _ if norms[i] > 0.0 => 1.0,
            _ => 0.0,
        })
        .collect();
    let total: f64 = ratios.iter().sum();
    let weights: Vec<f64> =
        if total > 0.0 { ratios.iter().map(|r| r / total).collect() } else { vec![0.0; n] };
    let scale: f64 = weights.iter().zip(norms).map(|(w, g)| w * g).sum();
    let factors =
        norms.iter().map(|&g| if g > 0.0 { scale / (n as f64 * g) } else { 0.0 }).collect();
    GradNormFactors { weights, scale, factors }
}

/// Keeps the previous norms between steps.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct GradNorm {
    pub previous: Option<Vec<f64>>,
}

impl GradNorm {
    /// Factors for this step from the scenes' gradient norms; remembers the norms.
    pub fn step(&mut self, norms: &[f64]) -> GradNormFactors {
        let previous = self.previous.as_deref().filter(|p| p.len() == norms.len());
        let f = factors(norms, previous);
        self.previous = Some(norms.to_vec());
        f
    }
}

/// Euclidean norm of a set of tensors viewed as one vector.
pub fn global_norm(tensors: &[&Tensor]) -> Result<f64, Error> {
    let mut total = 0.0f64;
    for t in tensors {
        total += f64::from(t.sqr()?.sum_all()?.to_scalar::<f32>()?);
    }
    Ok(total.sqrt())
}
