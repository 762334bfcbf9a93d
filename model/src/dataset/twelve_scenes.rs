//! The 12-Scenes layout: `info.txt` (calibration, parsed by key), `split.txt` (its first line
//! `sequence0 [frames=N] ...` marks the first N frames as the test set, the rest train, as
//! DSAC* reads it), and `data/frame-NNNNNN.{color.jpg,depth.png,pose.txt}`.
//!
//! Colour (1296x968) is delivered resized to 640x480 with the intrinsics scaled (focal about
//! 578); depth is registered to colour at 640x480. Frames whose pose holds INF (tracking lost)
//! are skipped.

use std::collections::HashMap;
use std::path::{Path, PathBuf};

use super::Split;
use super::files::{list_files, parse_numbers, parse_pose, read_text};
use super::frame::{Frame, resized_intrinsics};
use crate::Error;
use crate::camera::Intrinsics;

/// The size colour is delivered at.
const SIZE: (u32, u32) = (640, 480);
const COLOR_SUFFIX: &str = ".color.jpg";

pub fn is_layout(dir: &Path) -> bool {
    dir.join("info.txt").is_file() && dir.join("data").is_dir()
}

pub fn open(dir: &Path, split: Split) -> Result<Vec<Frame>, Error> {
    let info = Info::read(&dir.join("info.txt"))?;
    let test_frames = test_frame_count(&dir.join("split.txt"))?;
    let intrinsics = resized_intrinsics(&info.color_intrinsics, info.color_size, SIZE);
    let mut frames = Vec::new();
    for (index, color_path) in list_files(&dir.join("data"), COLOR_SUFFIX)?.into_iter().enumerate()
    {
        if (index < test_frames) != (split == Split::Test) {
            continue;
        }
        let name = color_path.to_string_lossy();
        let stem = name[..name.len() - COLOR_SUFFIX.len()].to_string();
        let pose_path = PathBuf::from(format!("{stem}.pose.txt"));
        let pose_text = read_text(&pose_path)?;
        if pose_text.to_ascii_lowercase().contains("inf") {
            continue;
        }
        frames.push(Frame {
            depth_path: Some(format!("{stem}.depth.png").into()),
            pose: parse_pose(&pose_path, &pose_text)?,
            color_path,
            width: SIZE.0,
            height: SIZE.1,
            intrinsics,
            depth_units_per_metre: info.depth_shift,
            resize_color: true,
        });
    }
    Ok(frames)
}

/// What we need from `info.txt`.
struct Info {
    color_size: (u32, u32),
    color_intrinsics: Intrinsics,
    depth_shift: f32,
}

impl Info {
    fn read(path: &Path) -> Result<Info, Error> {
        let text = read_text(path)?;
        let entries: HashMap<&str, &str> = text
            .lines()
            .filter_map(|line| line.split_once('='))
            .map(|(k, v)| (k.trim(), v.trim()))
            .collect();
        let numbers = |key: &str| -> Result<Vec<f64>, Error> {
            let value =
                entries.get(key).ok_or_else(|| Error::bad_file(path, format!("no {key}")))?;
            parse_numbers(path, value)
        };
        let number = |key: &str| -> Result<f64, Error> {
            match numbers(key)?.as_slice() {
                [value] => Ok(*value),
                _ => Err(Error::bad_file(path, format!("{key} must be one number"))),
            }
        };
        let k = numbers("m_calibrationColorIntrinsic")?;
        if k.len() != 16 && k.len() != 9 {
            return Err(Error::bad_file(
                path,
                "m_calibrationColorIntrinsic must be a 4x4 or 3x3 matrix",
            ));
        }
        let row = if k.len() == 16 { 4 } else { 3 };
        let color_intrinsics = Intrinsics { fx: k[0], cx: k[2], fy: k[row + 1], cy: k[row + 2] };
        color_intrinsics.validate().map_err(|e| Error::bad_file(path, e.to_string()))?;
        let (width, height) = (number("m_colorWidth")?, number("m_colorHeight")?);
        if !(width >= 1.0 && height >= 1.0) {
            return Err(Error::bad_file(path, "colour size must be positive"));
        }
        let depth_shift = if entries.contains_key("m_depthShift") {
            number("m_depthShift")? as f32
        } else {
            1000.0
        };
        if depth_shift.is_nan() || depth_shift <= 0.0 {
            return Err(Error::bad_file(path, "m_depthShift must be positive"));
        }
        Ok(Info { color_size: (width as u32, height as u32), color_intrinsics, depth_shift })
    }
}

/// N from the first line of `split.txt`, `sequence0 [frames=N] [start=0 ; end=N-1]`.
fn test_frame_count(path: &Path) -> Result<usize, Error> {
    let text = read_text(path)?;
    let first = text.lines().next().unwrap_or("");
    first
        .split_once("frames=")
        .and_then(|(_, rest)| rest.split(|c: char| !c.is_ascii_digit()).next())
        .and_then(|digits| digits.parse().ok())
        .ok_or_else(|| Error::bad_file(path, format!("first line {first:?} has no [frames=N]")))
}
