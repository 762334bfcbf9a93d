//! The end of a residual block as one op: `z = relu(y * gate + shortcut)` with one gate per
//! (image, channel), the SE attention's output.
//!
//! As candle ops this is a broadcast multiply, an add and a ReLU, three full-size tensors
//! whose gradients candle allocates, zeroes and accumulates one by one. Backward:
//! `d = dz (z > 0)`, `dshortcut = d`, `dy = d gate`, `dgate = sum over the plane of d y`.

use candle_core::{CpuStorage, CustomOp2, CustomOp3, Layout, Result, Shape, Tensor, bail};
use rayon::prelude::*;

use crate::net::cpu::{contiguous, each_plane, planes, vector};
use crate::net::relu_grad::relu_grad;

/// `relu(y * gate + shortcut)` for `y`, `shortcut` [B, C, H, W] and `gate` [B, C, 1, 1].
pub fn gated_residual(y: &Tensor, gate: &Tensor, shortcut: &Tensor) -> Result<Tensor> {
    y.contiguous()?.apply_op3(&gate.contiguous()?, &shortcut.contiguous()?, GatedResidual)
}

struct GatedResidual;

impl CustomOp3 for GatedResidual {
    fn name(&self) -> &'static str {
        "ofvl-gated-residual"
    }

    fn cpu_fwd(
        &self,
        ys: &CpuStorage,
        yl: &Layout,
        gs: &CpuStorage,
        gl: &Layout,
        ss: &CpuStorage,
        sl: &Layout,
    ) -> Result<(CpuStorage, Shape)> {
        let (y, b, c, hw) = planes(ys, yl, self.name())?;
        let gate = vector(gs, gl, b * c, self.name())?;
        if sl.dims() != yl.dims() {
            bail!("{}: shortcut {:?} for branch {:?}", self.name(), sl.dims(), yl.dims())
        }
        let shortcut = contiguous(ss, sl, self.name())?;
        let mut z = vec![0f32; y.len()];
        each_plane(&mut z, hw, |i, z| {
            let g = gate[i];
            let (y, s) = (&y[i * hw..], &shortcut[i * hw..]);
            for ((z, y), s) in z.iter_mut().zip(y).zip(s) {
                *z = (y * g + s).max(0.0);
            }
        });
        Ok((CpuStorage::F32(z), yl.shape().clone()))
    }

    fn bwd(
        &self,
        y: &Tensor,
        gate: &Tensor,
        shortcut: &Tensor,
        z: &Tensor,
        dz: &Tensor,
    ) -> Result<(Option<Tensor>, Option<Tensor>, Option<Tensor>)> {
        let d = relu_grad(dz, z)?;
        let dy = y.track_op().then(|| d.apply_op2_no_bwd(gate, &ScalePlanes)).transpose()?;
        let dgate = gate
            .track_op()
            .then(|| d.apply_op2_no_bwd(y, &PlaneDots)?.reshape(gate.shape()))
            .transpose()?;
        Ok((dy, dgate, shortcut.track_op().then_some(d)))
    }
}

/// `x [B, C, H, W] * s [B, C]` plane by plane.
struct ScalePlanes;

impl CustomOp2 for ScalePlanes {
    fn name(&self) -> &'static str {
        "ofvl-scale-planes"
    }

    fn cpu_fwd(
        &self,
        xs: &CpuStorage,
        xl: &Layout,
        ss: &CpuStorage,
        sl: &Layout,
    ) -> Result<(CpuStorage, Shape)> {
        let (x, b, c, hw) = planes(xs, xl, self.name())?;
        let s = vector(ss, sl, b * c, self.name())?;
        let mut out = vec![0f32; x.len()];
        each_plane(&mut out, hw, |i, o| {
            o.iter_mut().zip(&x[i * hw..]).for_each(|(o, x)| *o = x * s[i]);
        });
        Ok((CpuStorage::F32(out), xl.shape().clone()))
    }
}

/// `sum over each plane of a * b`, for a, b [B, C, H, W]: a [B * C] vector.
struct PlaneDots;

impl CustomOp2 for PlaneDots {
    fn name(&self) -> &'static str {
        "ofvl-plane-dots"
    }

    fn cpu_fwd(
        &self,
        as_: &CpuStorage,
        al: &Layout,
        bs: &CpuStorage,
        bl: &Layout,
    ) -> Result<(CpuStorage, Shape)> {
        if al.dims() != bl.dims() {
            bail!("{}: {:?} against {:?}", self.name(), al.dims(), bl.dims())
        }
        let (a, b, c, hw) = planes(as_, al, self.name())?;
        let bv = contiguous(bs, bl, self.name())?;
        let dots: Vec<f32> = a
            .par_chunks(hw)
            .zip(bv.par_chunks(hw))
            .map(|(a, b)| a.iter().zip(b).map(|(a, b)| f64::from(a * b)).sum::<f64>() as f32)
            .collect();
        Ok((CpuStorage::F32(dots), Shape::from(b * c)))
    }
}
