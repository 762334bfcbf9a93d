//! The 7-Scenes layout, as published and as `ofvl synth` writes it:
//! `TrainSplit.txt` / `TestSplit.txt` list `sequenceN` lines naming `seq-0N/` folders of
//! `frame-NNNNNN.{color.png,depth.png,pose.txt}`.
//!
//! The published dataset has no calibration file: its colour camera is f = 525 with the
//! principal point at (320, 240) for 640x480 (scaled for other sizes). Its depth images come
//! from the Kinect's depth camera (f = 585) and are *not* registered to colour, so ground truth
//! computed from them with the colour intrinsics is approximate, as in the authors' code;
//! DSAC*'s rendered, registered depth (the DSAC* layout) avoids that. Our synthetic scenes
//! write `calibration.json` and registered depth.

use std::path::Path;

use serde::{Deserialize, Serialize};

use super::Split;
use super::files::{image_size, list_files, read_pose, read_text};
use super::frame::{Frame, resized_intrinsics};
use crate::Error;
use crate::camera::Intrinsics;

/// Optional per-scene calibration at the scene root.
pub const CALIBRATION_FILE: &str = "calibration.json";

const COLOR_SUFFIX: &str = ".color.png";

/// The content of [`CALIBRATION_FILE`]: the image size and the colour intrinsics.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct Calibration {
    pub width: u32,
    pub height: u32,
    #[serde(flatten)]
    pub intrinsics: Intrinsics,
}

pub fn is_layout(dir: &Path) -> bool {
    dir.join("TrainSplit.txt").is_file() || dir.join("TestSplit.txt").is_file()
}

pub fn open(dir: &Path, split: Split) -> Result<Vec<Frame>, Error> {
    let split_file = dir.join(match split {
        Split::Train => "TrainSplit.txt",
        Split::Test => "TestSplit.txt",
    });
    let mut calibration = read_calibration(dir)?;
    let mut frames = Vec::new();
    for sequence in sequences(&split_file)? {
        let sequence_dir = dir.join(format!("seq-{sequence:02}"));
        for color_path in list_files(&sequence_dir, COLOR_SUFFIX)? {
            let name = color_path.to_string_lossy();
            let stem = &name[..name.len() - COLOR_SUFFIX.len()];
            let calibration = match calibration {
                Some(calibration) => calibration,
                None => *calibration.insert(default_calibration(&color_path)?),
            };
            frames.push(Frame {
                depth_path: Some(format!("{stem}.depth.png").into()),
                pose: read_pose(Path::new(&format!("{stem}.pose.txt")))?,
                color_path,
                width: calibration.width,
                height: calibration.height,
                intrinsics: calibration.intrinsics,
                depth_units_per_metre: 1000.0,
                resize_color: false,
            });
        }
    }
    Ok(frames)
}

/// Sequence numbers from a split file of `sequenceN` lines.
fn sequences(path: &Path) -> Result<Vec<u32>, Error> {
    read_text(path)?
        .lines()
        .map(str::trim)
        .filter(|line| !line.is_empty())
        .map(|line| {
            line.strip_prefix("sequence").and_then(|number| number.trim().parse().ok()).ok_or_else(
                || Error::bad_file(path, format!("{line:?} is not a \"sequenceN\" line")),
            )
        })
        .collect()
}

fn read_calibration(dir: &Path) -> Result<Option<Calibration>, Error> {
    let path = dir.join(CALIBRATION_FILE);
    if !path.is_file() {
        return Ok(None);
    }
    let calibration: Calibration = serde_json::from_str(&read_text(&path)?)
        .map_err(|e| Error::bad_file(&path, format!("not a calibration: {e}")))?;
    calibration.intrinsics.validate().map_err(|e| Error::bad_file(&path, e.to_string()))?;
    Ok(Some(calibration))
}

/// The published 7-Scenes camera, scaled to the size of the first colour image.
fn default_calibration(first_color: &Path) -> Result<Calibration, Error> {
    let (width, height) = image_size(first_color)?;
    let intrinsics = resized_intrinsics(&Intrinsics::SEVEN_SCENES, (640, 480), (width, height));
    Ok(Calibration { width, height, intrinsics })
}
