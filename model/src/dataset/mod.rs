//! RGB-D datasets with camera poses: the 7-Scenes layout (also what `ofvl synth` writes),
//! 12-Scenes, and the DSAC* / ACE layout, read into one [`Frame`] type with per-frame
//! intrinsics; ground-truth scene coordinates ([`coords`]), consistent augmentation
//! ([`augment`]) and network-ready buffers ([`sample`]).
//!
//! Conventions: poses are camera-to-world in metres, camera x right, y down, z forward; pixel
//! index i is the continuous image coordinate i (DSAC*'s), so the principal point of a
//! 640x480 7-Scenes image is (320, 240) and grid cell x stands for pixel 8x + 4.

pub mod augment;
pub mod coords;
mod dsac;
mod files;
pub mod frame;
pub mod sample;
mod seven_scenes;
mod twelve_scenes;

use std::path::{Path, PathBuf};

pub use augment::{Augmentation, AugmentationRanges, Warp};
pub use coords::{CoordGrid, STRIDE};
pub use frame::{DepthMap, Frame, resized_intrinsics};
pub use sample::{NetworkImage, TrainingSample, network_image, training_sample};
pub use seven_scenes::{CALIBRATION_FILE, Calibration};

use crate::Error;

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
