//! Augmentation keeps image, intrinsics, pose and ground truth consistent, and the network
//! buffers are laid out and normalised as documented.

use image::{Rgb, RgbImage};
use nalgebra::{Isometry3, Point3, Translation3, UnitQuaternion, Vector3};
use ofvl_model::camera::Intrinsics;
use ofvl_model::dataset::{
    Augmentation, AugmentationRanges, CoordGrid, DepthMap, network_image, training_sample,
};
use rand::SeedableRng;

const SOURCE: (u32, u32) = (64, 48);
const K: Intrinsics = Intrinsics { fx: 55.0, fy: 52.0, cx: 31.5, cy: 24.5 };

fn pose() -> Isometry3<f64> {
    Isometry3::from_parts(
        Translation3::new(0.3, 1.2, -0.4),
        UnitQuaternion::from_euler_angles(0.2, 0.4, -1.1),
    )
}

/// Camera-space normal and offset of a slanted plane n . X = d.
fn plane() -> (Vector3<f64>, f64) {
    (Vector3::new(0.25, -0.15, 1.0).normalize(), 2.0)
}

/// Depth of the plane at each pixel, as a registered depth camera would read it.
fn plane_depth() -> DepthMap {
    let (n, d) = plane();
    let metres = (0..SOURCE.0 * SOURCE.1)
        .map(|i| {
            let ray = K.unproject((i % SOURCE.0) as f64, (i / SOURCE.0) as f64, 1.0).coords;
            (d / n.dot(&ray)) as f32
        })
        .collect();
    DepthMap { width: SOURCE.0, height: SOURCE.1, metres }
}

/// A smooth colour pattern, so bilinear resampling is nearly exact.
fn colour_at(u: f64, v: f64) -> [f64; 3] {
    [128.0 + 90.0 * (u * 0.15).sin(), 128.0 + 90.0 * (v * 0.2).cos(), 2.0 * u + v]
}

fn source_image() -> RgbImage {
    RgbImage::from_fn(SOURCE.0, SOURCE.1, |x, y| {
        Rgb(colour_at(x as f64, y as f64).map(|c| c.round() as u8))
    })
}

#[test]
fn augmented_coordinates_project_onto_their_cells_and_show_the_image_content() {
    let augmentation = Augmentation {
        scale: 1.3,
        rotation: 0.35,
        shift: [3.0, -2.0],
        brightness: 0.05,
        contrast: 0.9,
    };
    let (width, height) = (48, 40);
    let sample = training_sample(
        &source_image(),
        &plane_depth(),
        &K,
        &pose(),
        (width, height),
        &augmentation,
    );
    let k = sample.image.intrinsics;
    let (n, d) = plane();
    let mut checked = 0;
    for y in 0..sample.coords.height {
        for x in 0..sample.coords.width {
            let Some(c) = sample.coords.get(x, y) else { continue };
            let world = Point3::new(c[0] as f64, c[1] as f64, c[2] as f64);
            // With the augmented camera it lands on its cell centre.
            let (u, v) = CoordGrid::cell_centre(x, y);
            let projected = k.project(&(sample.pose.inverse() * world)).unwrap();
            assert!(
                (projected.x - u).abs() < 1e-3 && (projected.y - v).abs() < 1e-3,
                "{projected} vs ({u}, {v})"
            );
            // With the original camera it is a point of the plane, inside the source image...
            let original = pose().inverse() * world;
            assert!(
                (n.dot(&original.coords) - d).abs() < 2e-3,
                "off the plane by {}",
                n.dot(&original.coords) - d
            );
            let source = K.project(&original).unwrap();
            assert!(
                source.x > -1.0
                    && source.y > -1.0
                    && source.x < SOURCE.0 as f64
                    && source.y < SOURCE.1 as f64
            );
            // ...and the augmented image shows there what the source shows at that point.
            let expected = colour_at(source.x, source.y);
            for (channel, expected) in expected.iter().enumerate() {
                let value =
                    sample.image.data[channel * width * height + v as usize * width + u as usize];
                let expected = (expected / 255.0 * 2.0 - 1.0) as f32 * 0.9 + 0.05;
                assert!(
                    (value - expected).abs() < 0.03,
                    "cell ({x}, {y}) channel {channel}: {value} vs {expected}"
                );
            }
            checked += 1;
        }
    }
    assert!(checked >= 15, "only {checked} valid cells");
    assert_eq!(sample.coords.valid_count(), checked);
}

#[test]
fn no_augmentation_at_full_size_is_the_plain_ground_truth() {
    let sample = training_sample(
        &source_image(),
        &plane_depth(),
        &K,
        &pose(),
        (64, 48),
        &Augmentation::NONE,
    );
    assert_eq!(sample.coords, CoordGrid::from_depth(&plane_depth(), &K, &pose()));
    assert_eq!(sample.image.intrinsics, K);
    assert_eq!(sample.pose, pose());
    let image = source_image();
    for (i, value) in sample.image.data.iter().enumerate() {
        let (channel, pixel) = (i / (64 * 48), i % (64 * 48));
        let byte = image.get_pixel((pixel % 64) as u32, (pixel / 64) as u32)[channel];
        assert!((value - (byte as f32 / 255.0 * 2.0 - 1.0)).abs() < 1e-5);
    }
}

#[test]
fn strong_downscaling_keeps_colour_aligned_with_the_intrinsics() {
    // A colour ramp survives both area filtering and bilinear sampling unchanged, so any
    // half-pixel slip between the prefiltered image and its intrinsics would show.
    let ramp = RgbImage::from_fn(256, 192, |x, y| Rgb([(x / 2 + 20) as u8, (y + 30) as u8, 100]));
    let k = Intrinsics { fx: 220.0, fy: 220.0, cx: 127.5, cy: 95.5 };
    let image = network_image(&ramp, &k, 32, 24);
    let scaled = image.intrinsics;
    for y in 3..21 {
        for x in 3..29 {
            let (u, v) = (
                (x as f64 - scaled.cx) / scaled.fx * k.fx + k.cx,
                (y as f64 - scaled.cy) / scaled.fy * k.fy + k.cy,
            );
            let red = image.data[y * 32 + x];
            let green = image.data[32 * 24 + y * 32 + x];
            let expected_red = ((u / 2.0 + 20.0) / 255.0 * 2.0 - 1.0) as f32;
            let expected_green = ((v + 30.0) / 255.0 * 2.0 - 1.0) as f32;
            assert!((red - expected_red).abs() < 0.015, "({x}, {y}) red {red} vs {expected_red}");
            assert!(
                (green - expected_green).abs() < 0.015,
                "({x}, {y}) green {green} vs {expected_green}"
            );
        }
    }
}

#[test]
fn network_image_is_channel_major_and_normalised() {
    let image = RgbImage::from_pixel(16, 8, Rgb([255, 0, 51]));
    let k = Intrinsics { fx: 20.0, fy: 20.0, cx: 8.0, cy: 4.0 };
    let out = network_image(&image, &k, 16, 8);
    assert_eq!(out.data.len(), 3 * 16 * 8);
    assert!(out.data[..128].iter().all(|&v| (v - 1.0).abs() < 1e-6));
    assert!(out.data[128..256].iter().all(|&v| (v + 1.0).abs() < 1e-6));
    assert!(out.data[256..].iter().all(|&v| (v + 0.6).abs() < 1e-6));
}

#[test]
fn random_draws_stay_in_their_ranges() {
    let ranges = AugmentationRanges::default();
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(1);
    for _ in 0..200 {
        let a = Augmentation::random(&mut rng, &ranges, 640, 480);
        assert!(a.scale >= 2.0 / 3.0 - 1e-12 && a.scale <= 1.5 + 1e-12);
        assert!(a.rotation.abs() <= 30f64.to_radians());
        assert!(a.shift[0].abs() <= 64.0 && a.shift[1].abs() <= 48.0);
        assert!(a.brightness.abs() <= 0.1 && (a.contrast - 1.0).abs() <= 0.1);
    }
}
