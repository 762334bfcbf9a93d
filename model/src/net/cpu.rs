//! Storage views and loops shared by this crate's CPU ops (f32, contiguous NCHW).

use candle_core::backend::BackendStorage;
use candle_core::{CpuStorage, Layout, Result, bail};
use rayon::prelude::*;

/// The contiguous f32 data of a storage.
pub fn contiguous<'a>(s: &'a CpuStorage, l: &Layout, op: &str) -> Result<&'a [f32]> {
    let CpuStorage::F32(v) = s else { bail!("{op}: expected f32, got {:?}", s.dtype()) };
    match l.contiguous_offsets() {
        Some((start, end)) => Ok(&v[start..end]),
        None => bail!("{op}: expected a contiguous tensor, got strides {:?}", l.stride()),
    }
}

/// A contiguous f32 [B, C, H, W] tensor as (data, batch, channels, plane size).
pub fn planes<'a>(
    s: &'a CpuStorage,
    l: &Layout,
    op: &str,
) -> Result<(&'a [f32], usize, usize, usize)> {
    let &[b, c, h, w] = l.dims() else { bail!("{op}: expected [B, C, H, W], got {:?}", l.dims()) };
    Ok((contiguous(s, l, op)?, b, c, h * w))
}

/// A contiguous f32 tensor of exactly `len` elements.
pub fn vector<'a>(s: &'a CpuStorage, l: &Layout, len: usize, op: &str) -> Result<&'a [f32]> {
    let v = contiguous(s, l, op)?;
    if v.len() != len {
        bail!("{op}: expected {len} elements, got {:?}", l.dims())
    }
    Ok(v)
}

/// Runs `f(plane index, plane)` over the `hw`-sized planes of `out` in parallel, several
/// planes per task when they are small (rayon's per-task cost would dominate).
pub fn each_plane(out: &mut [f32], hw: usize, f: impl Fn(usize, &mut [f32]) + Sync) {
    let min = (16_384 / hw.max(1)).max(1);
    out.par_chunks_mut(hw).with_min_len(min).enumerate().for_each(|(i, o)| f(i, o));
}
