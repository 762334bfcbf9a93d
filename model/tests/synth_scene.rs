//! Synthetic scenes: seeded and reproducible, a different room per scene, camera paths that
//! stay in the free space, the 7-Scenes layout, and the depth sensor options.

use std::fs;
use std::path::Path;

use ofvl_model::dataset::{Calibration, Dataset, Split};
use ofvl_model::synth::{DepthSensor, INVALID_DEPTH, SynthConfig, SyntheticScene, write_dataset};

fn tiny(frames: usize) -> SynthConfig {
    SynthConfig { width: 32, height: 24, frames_per_sequence: frames, ..Default::default() }
}

fn all_files(dir: &Path) -> Vec<(String, Vec<u8>)> {
    let mut files = Vec::new();
    for entry in fs::read_dir(dir).unwrap() {
        let path = entry.unwrap().path();
        if path.is_dir() {
            files.extend(all_files(&path));
        } else {
            files.push((
                path.strip_prefix(dir).unwrap().display().to_string(),
                fs::read(&path).unwrap(),
            ));
        }
    }
    files.sort();
    files
}

#[test]
fn same_seed_same_bytes_whatever_the_thread_count() {
    let (a, b) = (tempfile::tempdir().unwrap(), tempfile::tempdir().unwrap());
    let config =
        SynthConfig { sensor: DepthSensor { noise_at_one_metre: 0.002, holes: 0.5 }, ..tiny(3) };
    write_dataset(a.path(), 2, 5, &config, &|| {}).unwrap();
    let single = rayon::ThreadPoolBuilder::new().num_threads(1).build().unwrap();
    single.install(|| write_dataset(b.path(), 2, 5, &config, &|| {})).unwrap();
    assert_eq!(all_files(a.path()), all_files(b.path()));
}

#[test]
fn each_scene_is_a_different_room() {
    let config = tiny(2);
    let rooms: Vec<_> =
        (0..4).map(|seed| SyntheticScene::generate(seed, &config).unwrap().room).collect();
    for (i, a) in rooms.iter().enumerate() {
        for b in &rooms[i + 1..] {
            assert_ne!(a.shell.size, b.shell.size);
        }
        let size = a.shell.size;
        assert!(
            (4.0..=8.0).contains(&size.x)
                && (3.0..=7.0).contains(&size.y)
                && (2.5..=3.2).contains(&size.z)
        );
        assert!(a.solids.len() >= 5, "a room with only {} solids", a.solids.len());
    }
}

#[test]
fn camera_paths_stay_in_the_free_space_and_differ_between_sequences() {
    for seed in 0..6 {
        let scene = SyntheticScene::generate(seed, &tiny(60)).unwrap();
        let size = scene.room.shell.size;
        let mut starts = Vec::new();
        for sequence in 0..scene.sequence_count() {
            let mut previous: Option<nalgebra::Vector3<f64>> = None;
            for frame in 0..60 {
                let pose = scene.pose(sequence, frame);
                let p = pose.translation.vector;
                assert!(
                    (0.5..size.z as f64 - 0.2).contains(&p.z),
                    "seed {seed}: camera height {}",
                    p.z
                );
                let clearance = scene.room.clearance(p.x as f32, p.y as f32);
                assert!(
                    clearance > 0.1,
                    "seed {seed}: camera {clearance} m from a wall or furniture"
                );
                // Hand-held: smooth, no jumps between neighbouring frames.
                if let Some(q) = previous {
                    let step: f64 = (p - q).norm();
                    assert!(step < 0.5, "seed {seed}: a {step} m jump between frames");
                }
                previous = Some(p);
            }
            starts.push(scene.pose(sequence, 0).translation.vector);
        }
        assert!((starts[0] - starts[2]).norm() > 1e-3, "train and test paths start at one point");
    }
}

#[test]
fn writes_the_seven_scenes_layout() {
    let dir = tempfile::tempdir().unwrap();
    let config = SynthConfig { train_sequences: 2, test_sequences: 2, ..tiny(3) };
    let counter = std::sync::atomic::AtomicUsize::new(0);
    let scenes = write_dataset(dir.path(), 1, 1, &config, &|| {
        counter.fetch_add(1, std::sync::atomic::Ordering::Relaxed);
    })
    .unwrap();
    assert_eq!(counter.into_inner(), 12);
    let scene = &scenes[0];
    assert!(scene.ends_with("scene-000"));
    assert_eq!(fs::read_to_string(scene.join("TrainSplit.txt")).unwrap(), "sequence1\nsequence2\n");
    assert_eq!(fs::read_to_string(scene.join("TestSplit.txt")).unwrap(), "sequence3\nsequence4\n");
    let calibration: Calibration =
        serde_json::from_str(&fs::read_to_string(scene.join("calibration.json")).unwrap()).unwrap();
    assert_eq!((calibration.width, calibration.height), (32, 24));
    assert!((calibration.intrinsics.fx - 525.0 * 32.0 / 640.0).abs() < 1e-9);
    for suffix in ["color.png", "depth.png", "pose.txt"] {
        assert!(scene.join(format!("seq-04/frame-000002.{suffix}")).is_file());
    }
    let test = Dataset::open(scene, Split::Test).unwrap();
    assert_eq!(test.len(), 6);
    let colour = test.frames[0].load_color().unwrap();
    assert_eq!(colour.dimensions(), (32, 24));
    // A closed room: without sensor effects every pixel has depth.
    let depth = test.frames[0].load_depth().unwrap();
    assert!(depth.metres.iter().all(|d| d.is_finite() && *d > 0.05 && *d < 12.0));
}

#[test]
fn depth_noise_and_holes() {
    let base = SynthConfig { width: 64, height: 48, ..tiny(2) };
    let clean = SyntheticScene::generate(3, &base).unwrap().render_frame(0, 1);
    let noisy_config =
        SynthConfig { sensor: DepthSensor { noise_at_one_metre: 0.01, holes: 1.0 }, ..base };
    let noisy = SyntheticScene::generate(3, &noisy_config).unwrap().render_frame(0, 1);
    assert_eq!(clean.rgb, noisy.rgb);
    assert!(clean.depth_mm.iter().all(|&d| d != INVALID_DEPTH));
    let holes = noisy.depth_mm.iter().filter(|&&d| d == INVALID_DEPTH).count();
    let share = holes as f64 / noisy.depth_mm.len() as f64;
    assert!((0.02..0.6).contains(&share), "{share} of the pixels are holes");
    let changed = clean
        .depth_mm
        .iter()
        .zip(&noisy.depth_mm)
        .filter(|(c, n)| c != n && **n != INVALID_DEPTH)
        .count();
    assert!(changed > noisy.depth_mm.len() / 2, "noise changed only {changed} readings");
}

#[test]
fn lighting_changes_between_sequences_and_blur_softens() {
    let config = SynthConfig { width: 64, height: 48, lighting_change: 1.0, ..tiny(20) };
    let scene = SyntheticScene::generate(2, &config).unwrap();
    assert_ne!(scene.render_frame(0, 5).rgb, scene.render_frame(1, 5).rgb);
    let blurred =
        SyntheticScene::generate(2, &SynthConfig { motion_blur: 1.0, ..config.clone() }).unwrap();
    let (sharp, soft) = (scene.render_frame(0, 5), blurred.render_frame(0, 5));
    assert_eq!(sharp.depth_mm, soft.depth_mm, "blur affects colour only");
    let gradient = |rgb: &[u8]| -> u64 {
        rgb.windows(4).map(|w| (w[0] as i64 - w[3] as i64).unsigned_abs()).sum()
    };
    assert!(gradient(&soft.rgb) < gradient(&sharp.rgb));
}

#[test]
fn unusable_configurations_are_refused() {
    let bad = [
        SynthConfig { width: 4, ..tiny(2) },
        SynthConfig { frames_per_sequence: 0, ..tiny(2) },
        SynthConfig { train_sequences: 0, test_sequences: 0, ..tiny(2) },
        SynthConfig { lighting_change: 2.0, ..tiny(2) },
        SynthConfig { motion_blur: f32::NAN, ..tiny(2) },
        SynthConfig { sensor: DepthSensor { noise_at_one_metre: -1.0, holes: 0.0 }, ..tiny(2) },
    ];
    for config in bad {
        assert!(SyntheticScene::generate(0, &config).is_err(), "{config:?} accepted");
    }
}
