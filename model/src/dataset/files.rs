//! Reading the small files every layout shares (pose matrices, number lists, folder listings,
//! image headers, 16-bit depth PNGs), with errors that name the file and the fault.

use std::fs;
use std::io::Cursor;
use std::path::{Path, PathBuf};

use nalgebra::{Isometry3, Matrix4};

use crate::Error;
use crate::camera::rigid_from_matrix;

pub fn read_text(path: &Path) -> Result<String, Error> {
    fs::read_to_string(path).map_err(|e| Error::io(path, e))
}

/// All whitespace- or comma-separated numbers of a text file.
pub fn parse_numbers(path: &Path, text: &str) -> Result<Vec<f64>, Error> {
    text.split(|c: char| c.is_whitespace() || c == ',')
        .filter(|token| !token.is_empty())
        .map(|token| {
            token.parse().map_err(|_| Error::bad_file(path, format!("{token:?} is not a number")))
        })
        .collect()
}

/// A camera-to-world pose from a text file of 16 numbers (a row-major 4x4 matrix), refused
/// unless it is finite and rigid.
pub fn read_pose(path: &Path) -> Result<Isometry3<f64>, Error> {
    parse_pose(path, &read_text(path)?)
}

pub fn parse_pose(path: &Path, text: &str) -> Result<Isometry3<f64>, Error> {
    let numbers = parse_numbers(path, text)?;
    if numbers.len() != 16 {
        return Err(Error::bad_file(
            path,
            format!("a pose needs 16 numbers (4x4), found {}", numbers.len()),
        ));
    }
    let matrix = Matrix4::from_row_slice(&numbers);
    rigid_from_matrix(&matrix).map_err(|e| match e {
        Error::InvalidInput(message) => Error::bad_file(path, message),
        other => other,
    })
}

/// The files in `dir` whose names end with `suffix`, sorted by name (hidden files skipped).
pub fn list_files(dir: &Path, suffix: &str) -> Result<Vec<PathBuf>, Error> {
    let entries = fs::read_dir(dir).map_err(|e| Error::io(dir, e))?;
    let mut files = Vec::new();
    for entry in entries {
        let entry = entry.map_err(|e| Error::io(dir, e))?;
        let name = entry.file_name();
        let name = name.to_string_lossy();
        if !name.starts_with('.') && name.ends_with(suffix) && entry.path().is_file() {
            files.push(entry.path());
        }
    }
    files.sort();
    Ok(files)
}

/// Width and height from an image file's header, without decoding it.
pub fn image_size(path: &Path) -> Result<(u32, u32), Error> {
    image::image_dimensions(path).map_err(|e| image_error(path, e))
}

/// A missing or unreadable file stays an I/O error; anything else, a truncated file included,
/// is a bad image.
pub fn image_error(path: &Path, error: image::ImageError) -> Error {
    match error {
        image::ImageError::IoError(source)
            if matches!(
                source.kind(),
                std::io::ErrorKind::NotFound | std::io::ErrorKind::PermissionDenied
            ) =>
        {
            Error::io(path, source)
        }
        other => Error::bad_file(path, format!("unreadable image: {other}")),
    }
}

/// A 16-bit greyscale PNG as (width, height, samples).
pub fn read_depth_png(path: &Path) -> Result<(u32, u32, Vec<u16>), Error> {
    let bytes = fs::read(path).map_err(|e| Error::io(path, e))?;
    let unreadable = |e: png::DecodingError| Error::bad_file(path, format!("unreadable PNG: {e}"));
    let mut reader = png::Decoder::new(Cursor::new(bytes)).read_info().map_err(unreadable)?;
    let info = reader.info();
    let (width, height, colour, bits) = (info.width, info.height, info.color_type, info.bit_depth);
    if colour != png::ColorType::Grayscale || bits != png::BitDepth::Sixteen {
        return Err(Error::bad_file(
            path,
            format!("depth must be a 16-bit greyscale PNG, found {colour:?} {bits:?}"),
        ));
    }
    let size =
        reader.output_buffer_size().ok_or_else(|| Error::bad_file(path, "PNG is too large"))?;
    let mut buffer = vec![0u8; size];
    reader.next_frame(&mut buffer).map_err(unreadable)?;
    let samples =
        buffer.chunks_exact(2).map(|pair| u16::from_be_bytes([pair[0], pair[1]])).collect();
    Ok((width, height, samples))
}
