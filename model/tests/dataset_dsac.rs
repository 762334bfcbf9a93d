//! The DSAC* / ACE loader: files matched by sorted name, calibration as one focal length or
//! a 3x3 K, `train` or `training`, depth optional; ground truth against a plane.

mod dataset_fixtures;

use std::fs;
use std::path::Path;

use dataset_fixtures::{
    assert_plane_coordinates, test_pose, write_color, write_plane_depth, write_pose,
};
use ofvl_model::camera::Intrinsics;
use ofvl_model::dataset::{Dataset, Layout, Split};

const SIZE: (usize, usize) = (64, 48);

fn write_split(dir: &Path, calibration: &str, with_depth: bool) {
    for folder in ["rgb", "poses", "calibration", "depth"] {
        if folder != "depth" || with_depth {
            fs::create_dir_all(dir.join(folder)).unwrap();
        }
    }
    // Written out of order: pairing must follow the sorted names.
    for frame in [2, 0, 1] {
        let name = format!("frame-{frame:06}");
        write_color(&dir.join(format!("rgb/{name}.color.png")), SIZE.0, SIZE.1);
        write_pose(&dir.join(format!("poses/{name}.pose.txt")), &test_pose(frame));
        fs::write(dir.join(format!("calibration/{name}.calibration.txt")), calibration).unwrap();
        if with_depth {
            write_plane_depth(
                &dir.join(format!("depth/{name}.depth.png")),
                SIZE.0,
                SIZE.1,
                2500 + 10 * frame as u16,
            );
        }
    }
}

#[test]
fn focal_only_calibration_puts_the_principal_point_at_the_centre() {
    let dir = tempfile::tempdir().unwrap();
    write_split(&dir.path().join("train"), "52.0\n", true);
    write_split(&dir.path().join("test"), "50 0 30\n0 51 22\n0 0 1\n", true);
    let train = Dataset::open(dir.path(), Split::Train).unwrap();
    assert_eq!(train.layout, Layout::Dsac);
    assert_eq!(train.len(), 3);
    let frame = &train.frames[1];
    assert!(frame.color_path.ends_with("frame-000001.color.png"));
    let k = Intrinsics { fx: 52.0, fy: 52.0, cx: 32.0, cy: 24.0 };
    assert_eq!(frame.intrinsics, k);
    assert_plane_coordinates(&frame.scene_coordinates().unwrap(), &k, &test_pose(1), 2.51, SIZE);

    let test = Dataset::open(dir.path(), Split::Test).unwrap();
    let frame = &test.frames[2];
    let k = Intrinsics { fx: 50.0, fy: 51.0, cx: 30.0, cy: 22.0 };
    assert_eq!(frame.intrinsics, k);
    assert_plane_coordinates(&frame.scene_coordinates().unwrap(), &k, &test_pose(2), 2.52, SIZE);
}

#[test]
fn dsac_training_folder_and_missing_depth() {
    let dir = tempfile::tempdir().unwrap();
    write_split(&dir.path().join("training"), "52.0", false);
    write_split(&dir.path().join("test"), "52.0", false);
    let train = Dataset::open(dir.path(), Split::Train).unwrap();
    assert_eq!(train.len(), 3);
    assert!(train.frames[0].depth_path.is_none());
    let error = train.frames[0].scene_coordinates().unwrap_err().to_string();
    assert!(error.contains("frame-000000.color.png") && error.contains("no depth"), "{error}");
}
