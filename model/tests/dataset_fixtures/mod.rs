//! Helpers shared by the dataset tests: tiny RGB-D samples written by the tests themselves.

#![allow(dead_code)] // each test binary uses a different subset

use std::fs;
use std::path::Path;

use nalgebra::{Isometry3, Point3, Translation3, UnitQuaternion, Vector3};
use ofvl_model::camera::Intrinsics;
use ofvl_model::dataset::CoordGrid;
use ofvl_model::synth::writer::{encode_depth_png, encode_rgb_png, pose_text};

/// A camera pose with a non-trivial rotation and translation.
pub fn test_pose(index: usize) -> Isometry3<f64> {
    let rotation = UnitQuaternion::from_euler_angles(0.1 + 0.05 * index as f64, -0.3, 0.7);
    Isometry3::from_parts(Translation3::new(1.0, -2.0 + index as f64 * 0.1, 0.5), rotation)
}

/// A textured colour image, so resampling errors would show.
pub fn write_color(path: &Path, width: usize, height: usize) {
    let rgb: Vec<u8> = (0..width * height)
        .flat_map(|i| {
            let (x, y) = ((i % width) as f64, (i / width) as f64);
            [
                (128.0 + 100.0 * (x * 0.3).sin()) as u8,
                (128.0 + 100.0 * (y * 0.25).cos()) as u8,
                ((x + y) as u8),
            ]
        })
        .collect();
    fs::write(path, encode_rgb_png(width, height, &rgb)).unwrap();
}

/// A JPEG of the given size (for 12-Scenes).
pub fn write_jpeg(path: &Path, width: u32, height: u32) {
    let image = image::RgbImage::from_fn(width, height, |x, y| {
        image::Rgb([(x * 3) as u8, (y * 5) as u8, 90])
    });
    image.save(path).unwrap();
}

/// A depth PNG of a fronto-parallel plane at `millimetres`, with the top-left 8x8 block
/// invalid (0) and the pixel (12, 4) marked 65535.
pub fn write_plane_depth(path: &Path, width: usize, height: usize, millimetres: u16) {
    let depth: Vec<u16> = (0..width * height)
        .map(|i| {
            let (x, y) = (i % width, i / width);
            if x < 8 && y < 8 {
                0
            } else if (x, y) == (12, 4) {
                65535
            } else {
                millimetres
            }
        })
        .collect();
    fs::write(path, encode_depth_png(width, height, &depth)).unwrap();
}

pub fn write_pose(path: &Path, pose: &Isometry3<f64>) {
    fs::write(path, pose_text(pose)).unwrap();
}

/// Checks a grid against the analytic world points of a fronto-parallel plane at `depth`
/// metres, with the cells of `write_plane_depth`'s invalid pixels invalid.
pub fn assert_plane_coordinates(
    grid: &CoordGrid,
    k: &Intrinsics,
    pose: &Isometry3<f64>,
    depth: f64,
    size: (usize, usize),
) {
    assert_eq!((grid.width, grid.height), (size.0 / 8, size.1 / 8));
    for y in 0..grid.height {
        for x in 0..grid.width {
            let (u, v) = ((8 * x + 4) as f64, (8 * y + 4) as f64);
            let expected =
                pose * Point3::new((u - k.cx) / k.fx * depth, (v - k.cy) / k.fy * depth, depth);
            match grid.get(x, y) {
                None => assert!((x, y) == (0, 0) || (x, y) == (1, 0), "cell ({x}, {y}) invalid"),
                Some(c) => {
                    assert!(
                        (x, y) != (0, 0) && (x, y) != (1, 0),
                        "cell ({x}, {y}) should be invalid"
                    );
                    let error = (Vector3::new(c[0] as f64, c[1] as f64, c[2] as f64)
                        - expected.coords)
                        .norm();
                    assert!(error < 1e-5, "cell ({x}, {y}): {c:?} vs {expected:?}");
                }
            }
        }
    }
}
