//! RGB-D datasets with camera poses, read into one [`Frame`] type with per-frame intrinsics;
//! ground-truth scene coordinates ([`coords`]), consistent augmentation ([`augment`]) and
//! network-ready buffers ([`sample`]). [`Dataset::open`] recognises the layout:
//!
//! - **7-Scenes** (also what `ofvl synth` writes): `TrainSplit.txt` / `TestSplit.txt` of
//!   `sequenceN` lines, `seq-0N/frame-NNNNNN.{color.png,depth.png,pose.txt}`. Intrinsics from
//!   `calibration.json` at the scene root where present (our synthetic scenes), else the
//!   published camera, f = 525 and (320, 240) at 640x480, scaled to the image size. The real
//!   dataset's depth comes from the Kinect's depth camera (f = 585) and is *not* registered to
//!   colour, so ground truth from it is approximate (as in the authors' code); DSAC*'s
//!   rendered, registered depth in the DSAC* layout avoids that.
//! - **12-Scenes**: `info.txt` parsed by key, `split.txt` (its first `[frames=N]` are the test
//!   frames), `data/frame-NNNNNN.{color.jpg,depth.png,pose.txt}`; colour resized to 640x480
//!   with the intrinsics scaled; frames whose pose holds INF are skipped.
//! - **DSAC* / ACE**: `{train|training,test}/{rgb,poses,calibration,depth}/`, matched by sorted
//!   file name; a calibration file is one focal length (principal point at the image centre)
//!   or a 3x3 K; depth is optional (no depth, no ground truth).
//!
//! Conventions: poses are camera-to-world in metres, camera x right, y down, z forward; depth
//! PNGs are 16-bit millimetres with 0 and 65535 invalid; pixel index i is the continuous image
//! coordinate i (DSAC*'s), so grid cell x stands for pixel 8x + 4.

pub mod augment;
pub mod coords;
mod dsac;
mod files;
pub mod frame;
pub mod novel_view;
pub mod sample;
mod seven_scenes;
mod twelve_scenes;

use std::path::{Path, PathBuf};

pub use augment::{Augmentation, AugmentationRanges, Warp};
pub use coords::{CoordGrid, STRIDE};
pub use frame::{DepthMap, Frame, resized_intrinsics};
pub use novel_view::{NovelViewConfig, NovelViews};
pub use sample::{NetworkImage, TrainingSample, network_image, training_sample};
pub use seven_scenes::{CALIBRATION_FILE, Calibration};

use crate::Error;

/// At most `count` of `items`, evenly spread over them in order (all of them when there are
/// no more than `count`).
pub fn evenly_spread<T: Clone>(items: &[T], count: usize) -> Vec<T> {
    let count = count.min(items.len());
    if count == 0 {
        return Vec::new();
    }
    let stride = items.len() as f64 / count as f64;
    (0..count).map(|i| items[(i as f64 * stride) as usize].clone()).collect()
}

#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub enum Split {
    Train,
    Test,
}

/// The folder layouts [`Dataset::open`] recognises.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub enum Layout {
    SevenScenes,
    TwelveScenes,
    Dsac,
}

/// The frames of one split of one scene.
#[derive(Debug, Clone, PartialEq)]
pub struct Dataset {
    pub root: PathBuf,
    pub layout: Layout,
    pub split: Split,
    pub frames: Vec<Frame>,
}

impl Dataset {
    /// Reads the frame list of `dir` (poses and calibration now, images on demand), after
    /// recognising its layout.
    pub fn open(dir: impl AsRef<Path>, split: Split) -> Result<Dataset, Error> {
        let dir = dir.as_ref();
        let layout = Self::detect(dir)?;
        let frames = match layout {
            Layout::SevenScenes => seven_scenes::open(dir, split)?,
            Layout::TwelveScenes => twelve_scenes::open(dir, split)?,
            Layout::Dsac => dsac::open(dir, split)?,
        };
        Ok(Dataset { root: dir.to_path_buf(), layout, split, frames })
    }

    pub fn detect(dir: &Path) -> Result<Layout, Error> {
        if !dir.is_dir() {
            return Err(Error::io(
                dir,
                std::io::Error::new(std::io::ErrorKind::NotFound, "no such folder"),
            ));
        }
        if dsac::is_layout(dir) {
            Ok(Layout::Dsac)
        } else if twelve_scenes::is_layout(dir) {
            Ok(Layout::TwelveScenes)
        } else if seven_scenes::is_layout(dir) {
            Ok(Layout::SevenScenes)
        } else {
            Err(Error::bad_file(
                dir,
                "not a known dataset layout (7-Scenes: TrainSplit.txt; 12-Scenes: info.txt and data/; \
                 DSAC*/ACE: train/ and test/)",
            ))
        }
    }

    pub fn len(&self) -> usize {
        self.frames.len()
    }

    pub fn is_empty(&self) -> bool {
        self.frames.is_empty()
    }
}
