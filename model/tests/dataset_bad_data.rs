//! Bad data gives an error that names the file and the fault, never a panic.

mod dataset_fixtures;

use std::fs;
use std::path::Path;

use dataset_fixtures::{test_pose, write_color, write_plane_depth, write_pose};
use ofvl_model::dataset::{Dataset, Split};
use ofvl_model::synth::writer::encode_rgb_png;

/// A one-sequence 7-Scenes sample of two 64x48 frames.
fn seven_scenes(root: &Path) {
    fs::write(root.join("TrainSplit.txt"), "sequence1\n").unwrap();
    let dir = root.join("seq-01");
    fs::create_dir_all(&dir).unwrap();
    for frame in 0..2 {
        write_color(&dir.join(format!("frame-{frame:06}.color.png")), 64, 48);
        write_plane_depth(&dir.join(format!("frame-{frame:06}.depth.png")), 64, 48, 2000);
        write_pose(&dir.join(format!("frame-{frame:06}.pose.txt")), &test_pose(frame));
    }
}

fn frame_file(root: &Path, name: &str) -> std::path::PathBuf {
    root.join("seq-01").join(name)
}

/// The error message of opening the training split, which must fail.
fn open_error(root: &Path) -> String {
    Dataset::open(root, Split::Train).expect_err("opening should fail").to_string()
}

fn assert_names(message: &str, file: &str, fault: &str) {
    assert!(message.contains(file), "{message:?} does not name {file}");
    assert!(message.contains(fault), "{message:?} does not say {fault:?}");
}

#[test]
fn missing_pose_file() {
    let dir = tempfile::tempdir().unwrap();
    seven_scenes(dir.path());
    fs::remove_file(frame_file(dir.path(), "frame-000001.pose.txt")).unwrap();
    assert_names(&open_error(dir.path()), "frame-000001.pose.txt", "No such file");
}

#[test]
fn missing_depth_file() {
    let dir = tempfile::tempdir().unwrap();
    seven_scenes(dir.path());
    fs::remove_file(frame_file(dir.path(), "frame-000000.depth.png")).unwrap();
    let dataset = Dataset::open(dir.path(), Split::Train).unwrap();
    let message = dataset.frames[0].load_depth().unwrap_err().to_string();
    assert_names(&message, "frame-000000.depth.png", "No such file");
}

#[test]
fn nan_non_rigid_and_short_poses() {
    let cases = [
        ("1 0 0 0\n0 1 0 0\n0 0 1 NaN\n0 0 0 1\n", "non-finite"),
        ("2 0 0 0\n0 1 0 0\n0 0 1 0\n0 0 0 1\n", "not rigid"),
        ("1 0 0 0\n0 1 0 0\n0 0 1 0\n0 0 1 1\n", "bottom row"),
        ("1 0 0 0\n0 1 0 0\n0 0 1 0\n", "16 numbers"),
        ("1 0 0 0\n0 1 0 0\n0 0 1 zero\n0 0 0 1\n", "\"zero\" is not a number"),
    ];
    for (text, fault) in cases {
        let dir = tempfile::tempdir().unwrap();
        seven_scenes(dir.path());
        fs::write(frame_file(dir.path(), "frame-000001.pose.txt"), text).unwrap();
        assert_names(&open_error(dir.path()), "frame-000001.pose.txt", fault);
    }
}

#[test]
fn depth_of_the_wrong_size_or_type() {
    let dir = tempfile::tempdir().unwrap();
    seven_scenes(dir.path());
    write_plane_depth(&frame_file(dir.path(), "frame-000000.depth.png"), 32, 24, 1000);
    fs::write(
        frame_file(dir.path(), "frame-000001.depth.png"),
        encode_rgb_png(64, 48, &vec![0; 64 * 48 * 3]),
    )
    .unwrap();
    let dataset = Dataset::open(dir.path(), Split::Train).unwrap();
    let message = dataset.frames[0].scene_coordinates().unwrap_err().to_string();
    assert_names(
        &message,
        "frame-000000.depth.png",
        "depth image is 32x24, the colour image is 64x48",
    );
    let message = dataset.frames[1].load_depth().unwrap_err().to_string();
    assert_names(&message, "frame-000001.depth.png", "16-bit greyscale");
}

#[test]
fn unreadable_and_truncated_pngs() {
    let dir = tempfile::tempdir().unwrap();
    seven_scenes(dir.path());
    let color = frame_file(dir.path(), "frame-000000.color.png");
    let depth = frame_file(dir.path(), "frame-000000.depth.png");
    let bytes = fs::read(&color).unwrap();
    fs::write(&color, &bytes[..bytes.len() / 2]).unwrap();
    fs::write(&depth, b"not a png at all").unwrap();
    let dataset = Dataset::open(dir.path(), Split::Train).unwrap();
    assert_names(
        &dataset.frames[0].load_color().unwrap_err().to_string(),
        "frame-000000.color.png",
        "unreadable",
    );
    assert_names(
        &dataset.frames[0].load_depth().unwrap_err().to_string(),
        "frame-000000.depth.png",
        "unreadable PNG",
    );
}

#[test]
fn colour_of_another_size_than_the_scene() {
    let dir = tempfile::tempdir().unwrap();
    seven_scenes(dir.path());
    write_color(&frame_file(dir.path(), "frame-000001.color.png"), 32, 24);
    let dataset = Dataset::open(dir.path(), Split::Train).unwrap();
    let message = dataset.frames[1].load_color().unwrap_err().to_string();
    assert_names(
        &message,
        "frame-000001.color.png",
        "image is 32x24, the dataset's frames are 64x48",
    );
}

#[test]
fn bad_split_files_and_unknown_layouts() {
    let dir = tempfile::tempdir().unwrap();
    seven_scenes(dir.path());
    let message = Dataset::open(dir.path(), Split::Test).unwrap_err().to_string();
    assert_names(&message, "TestSplit.txt", "No such file");
    fs::write(dir.path().join("TrainSplit.txt"), "seq1\n").unwrap();
    assert_names(&open_error(dir.path()), "TrainSplit.txt", "not a \"sequenceN\" line");

    let empty = tempfile::tempdir().unwrap();
    assert_names(
        &open_error(empty.path()),
        &empty.path().display().to_string(),
        "not a known dataset layout",
    );
    assert_names(&open_error(&empty.path().join("absent")), "absent", "no such folder");
}

#[test]
fn dsac_mismatched_files_and_bad_calibration() {
    let dir = tempfile::tempdir().unwrap();
    for split in ["train", "test"] {
        for folder in ["rgb", "poses", "calibration"] {
            fs::create_dir_all(dir.path().join(split).join(folder)).unwrap();
        }
    }
    let train = dir.path().join("train");
    for frame in 0..2 {
        write_color(&train.join(format!("rgb/{frame}.png")), 64, 48);
        write_pose(&train.join(format!("poses/{frame}.txt")), &test_pose(frame));
    }
    fs::write(train.join("calibration/0.txt"), "52").unwrap();
    assert_names(&open_error(dir.path()), "calibration", "1 files, but 2 colour images");
    fs::write(train.join("calibration/1.txt"), "52 53").unwrap();
    assert_names(&open_error(dir.path()), "1.txt", "one focal length or a 3x3 K, found 2 numbers");
    fs::write(train.join("calibration/1.txt"), "-52").unwrap();
    assert_names(&open_error(dir.path()), "1.txt", "focal length must be positive");
}

#[test]
fn twelve_scenes_info_without_intrinsics() {
    let dir = tempfile::tempdir().unwrap();
    fs::create_dir_all(dir.path().join("data")).unwrap();
    fs::write(dir.path().join("info.txt"), "m_colorWidth = 1296\nm_colorHeight = 968\n").unwrap();
    fs::write(dir.path().join("split.txt"), "sequence0 [frames=1]\n").unwrap();
    assert_names(&open_error(dir.path()), "info.txt", "no m_calibrationColorIntrinsic");
    fs::write(
        dir.path().join("info.txt"),
        "m_calibrationColorIntrinsic = 1 0 1 0 1 1 0 0 1\nm_colorWidth = 9\nm_colorHeight = 9\n",
    )
    .unwrap();
    fs::write(dir.path().join("split.txt"), "sequence0\n").unwrap();
    assert_names(&open_error(dir.path()), "split.txt", "has no [frames=N]");
}
