//! 2-D convolution for f32 on the CPU, im2col + gemm in both directions.
//!
//! candle 0.11.1's conv2d backward computes the input gradient with conv_transpose2d (a
//! direct loop) and the kernel gradient as a convolution whose kernel is the whole output
//! gradient; on this network that made the convolutions' backward most of a training step
//! (and it fails for stride-2 inputs of mixed parity). Here every direction is one gemm per
//! image on an im2col buffer:
//!
//! - forward: `y_b = W [Cout, K] * col(x_b) [K, P]` (K = Cin kh kw, P = oh ow);
//! - kernel gradient: `dW = sum_b dy_b [Cout, P] * col(x_b)^T`;
//! - input gradient: `dx_b = col2im(W^T * dy_b)`, skipped when `x` needs no gradient (the
//!   image at the stem, a detached frozen prefix).
//!
//! 1x1 stride-1 convolutions skip im2col (the image is its own column matrix). Batches of at
//! least as many images as threads run one image per thread with a sequential gemm; smaller
//! ones (inference) run the images in turn with a parallel gemm.

use std::cell::Cell;
use std::ops::Range;

use candle_core::{CpuStorage, CustomOp2, DType, Layout, Result, Shape, Tensor, bail};
use rayon::prelude::*;

use crate::net::cpu::contiguous;
use crate::net::matmul::{Mat, Parallelism, matmul};

/// `conv2d(x [B, Cin, H, W], w [Cout, Cin, kh, kw])` without bias, dilation 1, groups 1.
/// f32 CPU tensors take the im2col path; anything else falls back to candle's conv2d.
pub fn conv2d(x: &Tensor, w: &Tensor, stride: usize, padding: usize) -> Result<Tensor> {
    if x.dtype() != DType::F32 || w.dtype() != DType::F32 || !x.device().is_cpu() {
        return x.conv2d(w, padding, stride, 1, 1);
    }
    x.contiguous()?.apply_op2(&w.contiguous()?, Conv2d { stride, padding })
}

/// The shapes of one convolution.
#[derive(Debug, Clone, Copy)]
struct Geometry {
    batch: usize,
    cin: usize,
    h: usize,
    w: usize,
    cout: usize,
    kh: usize,
    kw: usize,
    stride: usize,
    padding: usize,
    oh: usize,
    ow: usize,
}

impl Geometry {
    fn new(x: &[usize], k: &[usize], stride: usize, padding: usize) -> Result<Self> {
        let (&[batch, cin, h, w], &[cout, kcin, kh, kw]) = (x, k) else {
            bail!("conv2d: input {x:?} and kernel {k:?} must both be 4-d")
        };
        if kcin != cin || stride == 0 || h + 2 * padding < kh || w + 2 * padding < kw {
            bail!("conv2d: input {x:?}, kernel {k:?}, stride {stride}, padding {padding}")
        }
        let out = |n: usize, k: usize| (n + 2 * padding - k) / stride + 1;
        let (oh, ow) = (out(h, kh), out(w, kw));
        Ok(Geometry { batch, cin, h, w, cout, kh, kw, stride, padding, oh, ow })
    }

    /// Rows of the column matrix (and columns of the flattened kernel).
    fn k(&self) -> usize {
        self.cin * self.kh * self.kw
    }

    /// Output pixels per image.
    fn p(&self) -> usize {
        self.oh * self.ow
    }

    fn in_image(&self) -> usize {
        self.cin * self.h * self.w
    }

    fn out_image(&self) -> usize {
        self.cout * self.p()
    }

    /// 1x1, stride 1, no padding: the image is already its column matrix.
    fn pointwise(&self) -> bool {
        self.kh == 1 && self.kw == 1 && self.stride == 1 && self.padding == 0
    }

    /// Output positions `o` (of `outputs`) whose input position `o stride + tap - padding`
    /// lies inside `0..inputs`.
    fn valid(&self, tap: usize, outputs: usize, inputs: usize) -> Range<usize> {
        let (s, p) = (self.stride, self.padding);
        let lo = p.saturating_sub(tap).div_ceil(s);
        let hi = (inputs + p).saturating_sub(tap).div_ceil(s).min(outputs);
        lo.min(hi)..hi
    }

    /// One image per thread (sequential gemm) when the batch can fill the threads.
    fn per_image(&self) -> bool {
        self.batch >= rayon::current_num_threads()
    }

    /// gemm's threading for a product run outside the per-image loop.
    fn gemm_threads(&self) -> Parallelism {
        match rayon::current_num_threads() {
            n if n > 1 && !self.per_image() => Parallelism::Rayon(n),
            _ => Parallelism::None,
        }
    }

    /// Walks row `row` = (c, i, j) of the column matrix: calls `f(out_row, src_row, x0)`
    /// for each output row `oy` whose input row is inside the image, with the valid output
    /// columns `cols` and the first input column `x0` they read (step `stride`).
    fn walk_row(&self, row: usize, mut f: impl FnMut(usize, usize, Range<usize>, usize)) {
        let (c, i, j) = (row / (self.kh * self.kw), (row / self.kw) % self.kh, row % self.kw);
        let cols = self.valid(j, self.ow, self.w);
        if cols.is_empty() {
            return;
        }
        let x0 = cols.start * self.stride + j - self.padding;
        for oy in self.valid(i, self.oh, self.h) {
            let iy = oy * self.stride + i - self.padding;
            f(oy, (c * self.h + iy) * self.w, cols.clone(), x0);
        }
    }

    /// Row `row` of the column matrix of image `x` into `dst` (length P).
    fn im2col_row(&self, x: &[f32], row: usize, dst: &mut [f32]) {
        dst.fill(0.0);
        let s = self.stride;
        self.walk_row(row, |oy, src, cols, x0| {
            let out = &mut dst[oy * self.ow..][cols];
            let src = &x[src + x0..];
            if s == 1 {
                out.copy_from_slice(&src[..out.len()]);
            } else {
                out.iter_mut().zip(src.iter().step_by(s)).for_each(|(o, v)| *o = *v);
            }
        });
    }

    /// The column matrix [K, P] of image `x` into `col`.
    fn im2col(&self, x: &[f32], col: &mut Vec<f32>, parallel: bool) {
        let p = self.p();
        col.resize(self.k() * p, 0.0);
        if parallel {
            col.par_chunks_mut(p).enumerate().for_each(|(r, dst)| self.im2col_row(x, r, dst));
        } else {
            col.chunks_mut(p).enumerate().for_each(|(r, dst)| self.im2col_row(x, r, dst));
        }
    }

    /// Adds the column-matrix rows of channel `c` (`taps` rows of P) into its input plane.
    fn col2im_channel(&self, c: usize, rows: &[f32], plane: &mut [f32]) {
        let (taps, p, s) = (self.kh * self.kw, self.p(), self.stride);
        let base = c * self.h * self.w;
        for (t, src_row) in rows.chunks(p).enumerate() {
            self.walk_row(c * taps + t, |oy, dst, cols, x0| {
                let grad = &src_row[oy * self.ow..][cols];
                let out = &mut plane[dst - base + x0..];
                if s == 1 {
                    out.iter_mut().zip(grad).for_each(|(o, g)| *o += g);
                } else {
                    out.iter_mut().step_by(s).zip(grad).for_each(|(o, g)| *o += g);
                }
            });
        }
    }

    /// Scatter-adds the column matrix `col` [K, P] into image gradient `dx`.
    fn col2im(&self, col: &[f32], dx: &mut [f32], parallel: bool) {
        let (plane, rows) = (self.h * self.w, self.kh * self.kw * self.p());
        let run = |(c, (dst, src)): (usize, (&mut [f32], &[f32]))| self.col2im_channel(c, src, dst);
        if parallel {
            dx.par_chunks_mut(plane).zip(col.par_chunks(rows)).enumerate().for_each(run);
        } else {
            dx.chunks_mut(plane).zip(col.chunks(rows)).enumerate().for_each(run);
        }
    }

    /// `y = W col(x)` for one image.
    fn forward_image(&self, x: &[f32], w: &[f32], y: &mut [f32], col: &mut Vec<f32>) {
        let par = !self.per_image();
        let rhs = if self.pointwise() {
            x
        } else {
            self.im2col(x, col, par);
            col
        };
        let (k, p) = (self.k(), self.p());
        let (lhs, rhs) = (Mat::rows(w, self.cout, k), Mat::rows(rhs, k, p));
        matmul(y, lhs, rhs, false, self.gemm_threads());
    }

    /// `dw = dy col(x)^T` for one image.
    fn kernel_grad_image(&self, x: &[f32], dy: &[f32], dw: &mut [f32], col: &mut Vec<f32>) {
        let par = !self.per_image();
        let cols = if self.pointwise() {
            x
        } else {
            self.im2col(x, col, par);
            col
        };
        let (k, p) = (self.k(), self.p());
        let (lhs, rhs) = (Mat::rows(dy, self.cout, p), Mat::rows(cols, k, p).t());
        matmul(dw, lhs, rhs, false, self.gemm_threads());
    }

    /// `dx += col2im(W^T dy)` for one image (`dx` starts zeroed).
    fn input_grad_image(&self, dy: &[f32], w: &[f32], dx: &mut [f32], col: &mut Vec<f32>) {
        let (k, p) = (self.k(), self.p());
        let (lhs, rhs) = (Mat::rows(w, self.cout, k).t(), Mat::rows(dy, self.cout, p));
        if self.pointwise() {
            matmul(dx, lhs, rhs, false, self.gemm_threads());
            return;
        }
        col.resize(k * p, 0.0);
        matmul(col, lhs, rhs, false, self.gemm_threads());
        self.col2im(col, dx, !self.per_image());
    }
}

thread_local! {
    /// The im2col buffer of each thread, kept between calls: a fresh one per call faulted in
    /// megabytes of zeroed pages every time.
    static SCRATCH: Cell<Vec<f32>> = const { Cell::new(Vec::new()) };
}

/// Runs `f` with this thread's scratch buffer (taken out while in use, so a nested call,
/// e.g. from a rayon job stolen inside `f`, gets a fresh one instead of a conflict).
fn with_scratch<R>(f: impl FnOnce(&mut Vec<f32>) -> R) -> R {
    let mut buf = SCRATCH.take();
    let r = f(&mut buf);
    SCRATCH.set(buf);
    r
}

/// Runs `f(image, out_chunk, scratch)` over the images, one per thread or in turn.
fn each_image(
    g: &Geometry,
    out: &mut [f32],
    chunk: usize,
    f: impl Fn(usize, &mut [f32], &mut Vec<f32>) + Sync,
) {
    if g.per_image() {
        out.par_chunks_mut(chunk).enumerate().for_each(|(b, o)| with_scratch(|col| f(b, o, col)));
    } else {
        with_scratch(|col| out.chunks_mut(chunk).enumerate().for_each(|(b, o)| f(b, o, col)));
    }
}

/// The forward op: inputs (x, w).
struct Conv2d {
    stride: usize,
    padding: usize,
}

impl CustomOp2 for Conv2d {
    fn name(&self) -> &'static str {
        "ofvl-conv2d"
    }

    fn cpu_fwd(
        &self,
        xs: &CpuStorage,
        xl: &Layout,
        ws: &CpuStorage,
        wl: &Layout,
    ) -> Result<(CpuStorage, Shape)> {
        let g = Geometry::new(xl.dims(), wl.dims(), self.stride, self.padding)?;
        let (x, w) = (contiguous(xs, xl, self.name())?, contiguous(ws, wl, self.name())?);
        let mut y = vec![0f32; g.batch * g.out_image()];
        each_image(&g, &mut y, g.out_image(), |b, y, col| {
            g.forward_image(&x[b * g.in_image()..][..g.in_image()], w, y, col)
        });
        Ok((CpuStorage::F32(y), Shape::from((g.batch, g.cout, g.oh, g.ow))))
    }

    fn bwd(
        &self,
        x: &Tensor,
        w: &Tensor,
        _y: &Tensor,
        dy: &Tensor,
    ) -> Result<(Option<Tensor>, Option<Tensor>)> {
        let dy = dy.contiguous()?;
        let (stride, padding) = (self.stride, self.padding);
        let dx = if x.track_op() {
            let (h, iw) = (x.dim(2)?, x.dim(3)?);
            Some(dy.apply_op2_no_bwd(w, &InputGrad { stride, padding, h, w: iw })?)
        } else {
            None
        };
        let dw = if w.track_op() {
            Some(x.apply_op2_no_bwd(&dy, &KernelGrad { stride, padding, kernel: w.dims4()? })?)
        } else {
            None
        };
        Ok((dx, dw))
    }
}

/// dL/dx from (dy, w); the input's spatial size is not implied by dy's (parity).
struct InputGrad {
    stride: usize,
    padding: usize,
    h: usize,
    w: usize,
}

impl CustomOp2 for InputGrad {
    fn name(&self) -> &'static str {
        "ofvl-conv2d-input-grad"
    }

    fn cpu_fwd(
        &self,
        dys: &CpuStorage,
        dyl: &Layout,
        ws: &CpuStorage,
        wl: &Layout,
    ) -> Result<(CpuStorage, Shape)> {
        let (batch, cout, oh, ow) = dyl.shape().dims4()?;
        let (_, cin, _, _) = wl.shape().dims4()?;
        let g = Geometry::new(&[batch, cin, self.h, self.w], wl.dims(), self.stride, self.padding)?;
        if (g.cout, g.oh, g.ow) != (cout, oh, ow) {
            bail!("{}: gradient {:?} does not fit kernel {:?}", self.name(), dyl.dims(), wl.dims())
        }
        let (dy, w) = (contiguous(dys, dyl, self.name())?, contiguous(ws, wl, self.name())?);
        let mut dx = vec![0f32; batch * g.in_image()];
        each_image(&g, &mut dx, g.in_image(), |b, dx, col| {
            g.input_grad_image(&dy[b * g.out_image()..][..g.out_image()], w, dx, col)
        });
        Ok((CpuStorage::F32(dx), Shape::from((batch, cin, self.h, self.w))))
    }
}

/// dL/dw from (x, dy).
struct KernelGrad {
    stride: usize,
    padding: usize,
    kernel: (usize, usize, usize, usize),
}

impl CustomOp2 for KernelGrad {
    fn name(&self) -> &'static str {
        "ofvl-conv2d-kernel-grad"
    }

    fn cpu_fwd(
        &self,
        xs: &CpuStorage,
        xl: &Layout,
        dys: &CpuStorage,
        dyl: &Layout,
    ) -> Result<(CpuStorage, Shape)> {
        let (cout, cin, kh, kw) = self.kernel;
        let g = Geometry::new(xl.dims(), &[cout, cin, kh, kw], self.stride, self.padding)?;
        if dyl.dims() != [g.batch, g.cout, g.oh, g.ow] {
            bail!("{}: gradient {:?} does not fit input {:?}", self.name(), dyl.dims(), xl.dims())
        }
        let (x, dy) = (contiguous(xs, xl, self.name())?, contiguous(dys, dyl, self.name())?);
        let size = g.cout * g.k();
        let image = |b: usize, dw: &mut [f32], col: &mut Vec<f32>| {
            let (xi, oi) = (g.in_image(), g.out_image());
            g.kernel_grad_image(&x[b * xi..][..xi], &dy[b * oi..][..oi], dw, col)
        };
        // One partial per image, summed in image order: the result does not depend on how
        // the work was split between threads (exact checkpoint/resume relies on that).
        let part = |b: usize| {
            let mut dw = vec![0f32; size];
            with_scratch(|col| image(b, &mut dw, col));
            dw
        };
        let parts: Vec<Vec<f32>> = if g.per_image() {
            (0..g.batch).into_par_iter().map(part).collect()
        } else {
            (0..g.batch).map(part).collect()
        };
        let mut parts = parts.into_iter();
        let mut dw = parts.next().unwrap_or_else(|| vec![0f32; size]);
        for p in parts {
            dw.iter_mut().zip(&p).for_each(|(a, b)| *a += b);
        }
        Ok((CpuStorage::F32(dw), Shape::from(self.kernel)))
    }
}
