//! Per-frame data (depth maps, detail images) for the frames around a chunk of a capture,
//! loaded as the chunk moves along it: map building compares each sampled frame with its
//! neighbours, and holding every frame's data at once would grow with the capture.

use std::collections::BTreeMap;
use std::ops::Range;

use rayon::prelude::*;

use crate::Error;

/// The data of the frames within `reach` of the current chunk (of `len` frames in capture
/// order): each frame's loaded once, dropped when no later chunk needs it.
pub(super) struct FrameWindow<T> {
    len: usize,
    reach: usize,
    loaded: BTreeMap<usize, T>,
}

impl<T: Send> FrameWindow<T> {
    pub fn new(len: usize, reach: usize) -> FrameWindow<T> {
        FrameWindow { len, reach, loaded: BTreeMap::new() }
    }

    /// Makes the data of `chunk` and of the `reach` frames on either side available:
    /// `load`s (in parallel) what is not yet, drops what comes before.
    pub fn cover(
        &mut self,
        chunk: Range<usize>,
        load: impl Fn(usize) -> Result<T, Error> + Sync,
    ) -> Result<(), Error> {
        let needed = chunk.start.saturating_sub(self.reach)..(chunk.end + self.reach).min(self.len);
        self.loaded.retain(|&j, _| j >= needed.start);
        let missing: Vec<usize> = needed.filter(|j| !self.loaded.contains_key(j)).collect();
        let data: Vec<T> = missing.par_iter().map(|&j| load(j)).collect::<Result<_, _>>()?;
        self.loaded.extend(missing.into_iter().zip(data));
        Ok(())
    }

    /// Frame `j`'s data; `j` must be within the covered chunk's reach.
    pub fn get(&self, j: usize) -> &T {
        &self.loaded[&j]
    }

    /// The frames within `reach` of frame `i`, but `i` itself, in capture order.
    pub fn neighbours(&self, i: usize) -> impl Iterator<Item = usize> {
        (i.saturating_sub(self.reach)..(i + self.reach + 1).min(self.len)).filter(move |&j| j != i)
    }
}
