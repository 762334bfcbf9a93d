//! The backward of a ReLU fused into the op before it: `dy` where that op's output `y` is
//! positive. (candle's own ReLU backward takes four passes and three temporaries.)

use candle_core::{CpuStorage, CustomOp2, Layout, Result, Shape, Tensor, bail};
use rayon::prelude::*;

use crate::net::cpu::contiguous;

/// Elements per parallel task.
const CHUNK: usize = 16_384;

/// `dy * (y > 0)`, no gradient of its own.
pub fn relu_grad(dy: &Tensor, y: &Tensor) -> Result<Tensor> {
    dy.contiguous()?.apply_op2_no_bwd(&y.contiguous()?, &ReluGrad)
}

struct ReluGrad;

impl CustomOp2 for ReluGrad {
    fn name(&self) -> &'static str {
        "ofvl-relu-grad"
    }

    fn cpu_fwd(
        &self,
        ds: &CpuStorage,
        dl: &Layout,
        ys: &CpuStorage,
        yl: &Layout,
    ) -> Result<(CpuStorage, Shape)> {
        if dl.dims() != yl.dims() {
            bail!("{}: gradient {:?} for output {:?}", self.name(), dl.dims(), yl.dims())
        }
        let (dy, y) = (contiguous(ds, dl, self.name())?, contiguous(ys, yl, self.name())?);
        let mut dx = vec![0f32; dy.len()];
        dx.par_chunks_mut(CHUNK).zip(dy.par_chunks(CHUNK).zip(y.par_chunks(CHUNK))).for_each(
            |(dx, (dy, y))| {
                for ((dx, dy), y) in dx.iter_mut().zip(dy).zip(y) {
                    *dx = if *y > 0.0 { *dy } else { 0.0 };
                }
            },
        );
        Ok((CpuStorage::F32(dx), dl.shape().clone()))
    }
}
