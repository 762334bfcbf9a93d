//! The 7-Scenes loader reads a sample written here, with and without `calibration.json`, and
//! its ground-truth coordinates match the analytic world points of a plane.

mod dataset_fixtures;

use std::fs;
use std::path::Path;

use dataset_fixtures::{
    assert_plane_coordinates, test_pose, write_color, write_plane_depth, write_pose,
};
use ofvl_model::camera::Intrinsics;
use ofvl_model::dataset::{CALIBRATION_FILE, Calibration, Dataset, Layout, Split};

const SIZE: (usize, usize) = (64, 48);

/// Sequences 1 and 2 for training, 3 for testing, two frames each.
fn write_sample(root: &Path) {
    fs::write(root.join("TrainSplit.txt"), "sequence1\r\nsequence2\n").unwrap();
    fs::write(root.join("TestSplit.txt"), "sequence3\n\n").unwrap();
    for sequence in 1..=3 {
        let dir = root.join(format!("seq-{sequence:02}"));
        fs::create_dir_all(&dir).unwrap();
        for frame in 0..2 {
            let stem = dir.join(format!("frame-{frame:06}"));
            let path = |suffix: &str| format!("{}.{suffix}", stem.display());
            write_color(Path::new(&path("color.png")), SIZE.0, SIZE.1);
            write_plane_depth(
                Path::new(&path("depth.png")),
                SIZE.0,
                SIZE.1,
                2000 + 100 * sequence as u16,
            );
            write_pose(Path::new(&path("pose.txt")), &test_pose(sequence * 10 + frame));
        }
    }
}

#[test]
fn reads_splits_poses_and_default_intrinsics() {
    let dir = tempfile::tempdir().unwrap();
    write_sample(dir.path());
    let train = Dataset::open(dir.path(), Split::Train).unwrap();
    assert_eq!(train.layout, Layout::SevenScenes);
    assert_eq!(train.len(), 4);
    assert!(train.frames[2].color_path.ends_with("seq-02/frame-000000.color.png"));
    let test = Dataset::open(dir.path(), Split::Test).unwrap();
    assert_eq!(test.len(), 2);

    // No calibration file: the published camera (f = 525 at 640x480) scaled to 64x48.
    let frame = &test.frames[1];
    assert_eq!((frame.width, frame.height), (64, 48));
    let k = frame.intrinsics;
    assert!((k.fx - 52.5).abs() < 1e-9 && (k.fy - 52.5).abs() < 1e-9);
    assert!((k.cx - (320.5 * 0.1 - 0.5)).abs() < 1e-9 && (k.cy - (240.5 * 0.1 - 0.5)).abs() < 1e-9);
    assert!((frame.pose.to_homogeneous() - test_pose(31).to_homogeneous()).abs().max() < 1e-8);

    let grid = frame.scene_coordinates().unwrap();
    assert_plane_coordinates(&grid, &k, &frame.pose, 2.3, SIZE);
    assert_eq!(frame.load_color().unwrap().dimensions(), (64, 48));
}

#[test]
fn uses_calibration_file_where_present() {
    let dir = tempfile::tempdir().unwrap();
    write_sample(dir.path());
    let intrinsics = Intrinsics { fx: 60.0, fy: 58.0, cx: 31.0, cy: 25.0 };
    let calibration = Calibration { width: 64, height: 48, intrinsics };
    fs::write(dir.path().join(CALIBRATION_FILE), serde_json::to_string(&calibration).unwrap())
        .unwrap();
    let train = Dataset::open(dir.path(), Split::Train).unwrap();
    let frame = &train.frames[0];
    assert_eq!(frame.intrinsics, intrinsics);
    assert_plane_coordinates(
        &frame.scene_coordinates().unwrap(),
        &intrinsics,
        &frame.pose,
        2.1,
        SIZE,
    );
}
