//! The DSAC* / ACE layout: `{train,test}/{rgb,poses,calibration,depth}/` (DSAC* names the
//! training folder `training`), files matched by sorted name. A calibration file holds one
//! focal length (principal point at the image centre) or a 3x3 matrix K. Depth, where present,
//! is 16-bit millimetres registered to the colour image.

use std::path::{Path, PathBuf};

use super::Split;
use super::files::{image_size, list_files, parse_numbers, read_pose, read_text};
use super::frame::Frame;
use crate::Error;
use crate::camera::Intrinsics;

pub fn is_layout(dir: &Path) -> bool {
    dir.join("test").is_dir() && (dir.join("train").is_dir() || dir.join("training").is_dir())
}

pub fn open(dir: &Path, split: Split) -> Result<Vec<Frame>, Error> {
    let split_dir = match split {
        Split::Test => dir.join("test"),
        Split::Train if dir.join("train").is_dir() => dir.join("train"),
        Split::Train => dir.join("training"),
    };
    let rgb = list_files(&split_dir.join("rgb"), "")?;
    let poses = matching(&split_dir.join("poses"), rgb.len())?;
    let calibrations = matching(&split_dir.join("calibration"), rgb.len())?;
    let depth_dir = split_dir.join("depth");
    let depths = if depth_dir.is_dir() { Some(matching(&depth_dir, rgb.len())?) } else { None };
    let size = match rgb.first() {
        Some(first) => image_size(first)?,
        None => return Ok(Vec::new()),
    };
    rgb.into_iter()
        .enumerate()
        .map(|(i, color_path)| {
            Ok(Frame {
                intrinsics: read_calibration(&calibrations[i], size)?,
                pose: read_pose(&poses[i])?,
                depth_path: depths.as_ref().map(|depths| depths[i].clone()),
                color_path,
                width: size.0,
                height: size.1,
                depth_units_per_metre: 1000.0,
                resize_color: false,
            })
        })
        .collect()
}

/// The sorted files of a folder that pairs one-to-one with the colour images.
fn matching(dir: &Path, count: usize) -> Result<Vec<PathBuf>, Error> {
    let files = list_files(dir, "")?;
    if files.len() != count {
        return Err(Error::bad_file(
            dir,
            format!("{} files, but {count} colour images", files.len()),
        ));
    }
    Ok(files)
}

fn read_calibration(path: &Path, (width, height): (u32, u32)) -> Result<Intrinsics, Error> {
    let numbers = parse_numbers(path, &read_text(path)?)?;
    let intrinsics = match numbers.as_slice() {
        [focal] => {
            Intrinsics { fx: *focal, fy: *focal, cx: width as f64 / 2.0, cy: height as f64 / 2.0 }
        }
        [fx, _, cx, _, fy, cy, _, _, _] => Intrinsics { fx: *fx, fy: *fy, cx: *cx, cy: *cy },
        other => {
            let message = format!(
                "calibration must be one focal length or a 3x3 K, found {} numbers",
                other.len()
            );
            return Err(Error::bad_file(path, message));
        }
    };
    intrinsics.validate().map_err(|e| Error::bad_file(path, e.to_string()))?;
    Ok(intrinsics)
}
