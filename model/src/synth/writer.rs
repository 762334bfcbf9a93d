//! Writes synthetic scenes in the 7-Scenes layout:
//!
//! ```text
//! scene-000/
//!   calibration.json         intrinsics and image size (the real 7-Scenes has none)
//!   TrainSplit.txt           "sequence1", "sequence2", ...
//!   TestSplit.txt            the sequences after the training ones
//!   seq-01/frame-000000.color.png   8-bit RGB
//!          frame-000000.depth.png   16-bit millimetres, 65535 = invalid
//!          frame-000000.pose.txt    4x4 camera-to-world, metres
//! ```
//!
//! PNGs use fdeflate's fast mode with the Up filter: several times faster than the default
//! and still a fraction of the raw size, which keeps writing from limiting the frame rate.

use std::fs;
use std::path::{Path, PathBuf};

use nalgebra::Isometry3;
use rayon::prelude::*;

use super::scene::{SynthConfig, SyntheticScene};
use crate::Error;
use crate::dataset::{CALIBRATION_FILE, Calibration};

/// Renders and writes `count` scenes under `out` (`scene-000`, `scene-001`, ...), scene `i`
/// from a seed derived from `seed` and `i`. `on_frame` is called after each written frame.
pub fn write_dataset(
    out: &Path,
    count: usize,
    seed: u64,
    config: &SynthConfig,
    on_frame: &(dyn Fn() + Sync),
) -> Result<Vec<PathBuf>, Error> {
    (0..count)
        .map(|index| {
            let scene = SyntheticScene::generate(scene_seed(seed, index), config)?;
            let dir = out.join(format!("scene-{index:03}"));
            write_scene(&scene, &dir, on_frame)?;
            Ok(dir)
        })
        .collect()
}

/// The seed of scene `index` of a dataset generated from `seed`.
pub fn scene_seed(seed: u64, index: usize) -> u64 {
    seed ^ (index as u64 + 1).wrapping_mul(0x9e37_79b9_7f4a_7c15)
}

/// Renders every frame of a scene and writes the scene folder; frames render and encode in
/// parallel.
pub fn write_scene(
    scene: &SyntheticScene,
    dir: &Path,
    on_frame: &(dyn Fn() + Sync),
) -> Result<(), Error> {
    let config = scene.config();
    create_dir(dir)?;
    let calibration = Calibration {
        width: config.width as u32,
        height: config.height as u32,
        intrinsics: scene.camera.intrinsics,
    };
    let json = serde_json::to_string_pretty(&calibration).expect("calibration serialises");
    write_file(&dir.join(CALIBRATION_FILE), json.as_bytes())?;
    let split = |range: std::ops::Range<usize>| {
        range.map(|s| format!("sequence{}\n", s + 1)).collect::<String>()
    };
    let train = config.train_sequences;
    write_file(&dir.join("TrainSplit.txt"), split(0..train).as_bytes())?;
    write_file(&dir.join("TestSplit.txt"), split(train..scene.sequence_count()).as_bytes())?;

    for sequence in 0..scene.sequence_count() {
        let sequence_dir = dir.join(format!("seq-{:02}", sequence + 1));
        create_dir(&sequence_dir)?;
        (0..config.frames_per_sequence).into_par_iter().try_for_each(
            |index| -> Result<(), Error> {
                let frame = scene.render_frame(sequence, index);
                let stem = sequence_dir.join(format!("frame-{index:06}"));
                let path = |suffix: &str| PathBuf::from(format!("{}.{suffix}", stem.display()));
                write_file(
                    &path("color.png"),
                    &encode_rgb_png(config.width, config.height, &frame.rgb),
                )?;
                write_file(
                    &path("depth.png"),
                    &encode_depth_png(config.width, config.height, &frame.depth_mm),
                )?;
                write_file(&path("pose.txt"), pose_text(&frame.pose).as_bytes())?;
                on_frame();
                Ok(())
            },
        )?;
    }
    Ok(())
}

/// A pose as 7-Scenes writes it: four rows of four numbers.
pub fn pose_text(pose: &Isometry3<f64>) -> String {
    let m = pose.to_homogeneous();
    (0..4)
        .map(|r| {
            format!("{:.9e}\t{:.9e}\t{:.9e}\t{:.9e}\n", m[(r, 0)], m[(r, 1)], m[(r, 2)], m[(r, 3)])
        })
        .collect()
}

/// An 8-bit RGB PNG.
pub fn encode_rgb_png(width: usize, height: usize, rgb: &[u8]) -> Vec<u8> {
    encode_png(width, height, png::ColorType::Rgb, png::BitDepth::Eight, rgb)
}

/// A 16-bit greyscale PNG (PNG stores 16-bit samples big-endian).
pub fn encode_depth_png(width: usize, height: usize, depth: &[u16]) -> Vec<u8> {
    let bytes: Vec<u8> = depth.iter().flat_map(|d| d.to_be_bytes()).collect();
    encode_png(width, height, png::ColorType::Grayscale, png::BitDepth::Sixteen, &bytes)
}

fn encode_png(
    width: usize,
    height: usize,
    colour: png::ColorType,
    depth: png::BitDepth,
    data: &[u8],
) -> Vec<u8> {
    let mut out = Vec::with_capacity(data.len() / 2);
    let mut encoder = png::Encoder::new(&mut out, width as u32, height as u32);
    encoder.set_color(colour);
    encoder.set_depth(depth);
    encoder.set_compression(png::Compression::Fast);
    encoder.set_filter(png::Filter::Up);
    // Writing into memory can only fail on a size mismatch, which the callers rule out.
    let mut writer = encoder.write_header().expect("PNG header to memory");
    writer.write_image_data(data).expect("PNG data matches its header");
    writer.finish().expect("PNG to memory");
    out
}

fn create_dir(dir: &Path) -> Result<(), Error> {
    fs::create_dir_all(dir).map_err(|e| Error::io(dir, e))
}

fn write_file(path: &Path, bytes: &[u8]) -> Result<(), Error> {
    fs::write(path, bytes).map_err(|e| Error::io(path, e))
}
